//! `.npz` archives (a zip of `.npy` files): read 2-D arrays of any numeric dtype as `i64` or
//! `f32`, and write the synthetic views' `depth` / `instances_*` arrays.
//!
//! Every size an archive states is checked before memory is set aside for it: an entry may
//! claim no more uncompressed bytes than its compressed bytes can produce, its `.npy` header's
//! shape × item size must add up to exactly the entry's uncompressed size, and the entry must
//! really hold that many bytes. A forged or truncated file is an error naming the file and
//! the array, never an allocation failure.

use std::io::{Cursor, Read};
use std::path::{Path, PathBuf};

use ndarray::{Array2, ArrayView2};
use ndarray_npy::npy::header::Header;
use ndarray_npy::{NpzWriter, ReadNpyError, ReadNpyExt, ReadableElement};
use zip::{CompressionMethod, ZipArchive};

use crate::error::{DataError, Result};

/// Deflate's largest possible expansion: 258 output bytes from 2 bits of input.
const DEFLATE_MAX_RATIO: u64 = 1032;

/// Slack on [`DEFLATE_MAX_RATIO`] for the block headers of a very short stream.
const DEFLATE_SLACK: u64 = 1024;

/// The longest `.npy` header read (NumPy itself refuses headers over 10,000 bytes by default).
const MAX_NPY_HEADER: u64 = 1 << 20;

/// Bytes set aside up front for an entry; larger ones grow as their bytes arrive.
const INITIAL_CAPACITY: u64 = 64 << 20;

/// An `.npz` archive held in memory.
pub struct Npz {
    path: PathBuf,
    archive_len: u64,
    zip: ZipArchive<Cursor<Vec<u8>>>,
}

/// Outcome of reading one key with one element type.
enum Attempt<T> {
    Ok(Array2<T>),
    WrongType,
    Err(DataError),
}

/// The bytes of one `.npy` file whose header agrees with its length.
struct NpyBytes {
    bytes: Vec<u8>,
    /// The dtype has no fixed item size this reader knows (strings, records, dates, ...).
    unsupported: bool,
}

impl Npz {
    /// Opens an archive (reads the file into memory).
    pub fn open(path: &Path) -> Result<Npz> {
        let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
        let archive_len = bytes.len() as u64;
        let zip = ZipArchive::new(Cursor::new(bytes)).map_err(|e| DataError::Npz {
            path: path.to_path_buf(),
            problem: format!("not a valid npz archive: zip file error: {e}"),
        })?;
        Ok(Npz {
            path: path.to_path_buf(),
            archive_len,
            zip,
        })
    }

    fn problem(&self, problem: String) -> DataError {
        DataError::Npz {
            path: self.path.clone(),
            problem,
        }
    }

    /// The array names in the archive (a single `.npy` suffix stripped, as NumPy does).
    pub fn names(&mut self) -> Result<Vec<String>> {
        Ok((0..self.zip.len())
            .filter_map(|i| self.zip.name_for_index(i))
            .map(|name| name.strip_suffix(".npy").unwrap_or(name).to_owned())
            .collect())
    }

    /// The checked bytes of array `key` (the entry `key`, else `key.npy`, as NumPy looks
    /// them up).
    fn entry(&mut self, key: &str) -> Result<NpyBytes> {
        let index = self
            .zip
            .index_for_name(key)
            .or_else(|| self.zip.index_for_name(&format!("{key}.npy")));
        let Some(index) = index else {
            let present = self.names().map(|n| n.join(", ")).unwrap_or_default();
            return Err(DataError::NpzKey {
                path: self.path.clone(),
                key: key.to_string(),
                present,
            });
        };
        let archive_len = self.archive_len;
        let checked = match self.zip.by_index(index) {
            Ok(mut file) => {
                let (declared, compressed) = (file.size(), file.compressed_size());
                let method = file.compression();
                read_checked(&mut file, declared, compressed, method, archive_len)
            }
            Err(e) => Err(format!("zip file error: {e}")),
        };
        checked.map_err(|problem| self.problem(format!("array `{key}`: {problem}")))
    }

    /// Reads a 2-D array of any integer, float or bool dtype as `i64` (floats must be
    /// whole numbers; NaN is an error naming the array).
    pub fn array_i64(&mut self, key: &str) -> Result<Array2<i64>> {
        let npy = self.entry(key)?;
        npy.to_i64(&self.path, &format!("array `{key}`"))
    }

    /// Reads a 2-D array of any numeric dtype as `f32` (NaN is kept).
    pub fn array_f32(&mut self, key: &str) -> Result<Array2<f32>> {
        let npy = self.entry(key)?;
        npy.to_f32(&self.path, &format!("array `{key}`"))
    }
}

/// Reads a standalone 2-D `.npy` file of any numeric dtype as `f32` (NaN is kept), with the
/// same checks as an array of an archive: the header's shape × item size must be the file's
/// length before anything is set aside for the values.
pub fn read_npy_f32(path: &Path) -> Result<Array2<f32>> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    let len = bytes.len() as u64;
    let npy = read_checked(
        &mut bytes.as_slice(),
        len,
        len,
        CompressionMethod::Stored,
        len,
    )
    .map_err(|problem| DataError::Npz {
        path: path.to_path_buf(),
        problem: problem.replace("the zip entry", "the file"),
    })?;
    npy.to_f32(path, "the array")
}

impl NpyBytes {
    fn attempt<T: ReadableElement>(&self, path: &Path, what: &str) -> Attempt<T> {
        match Array2::<T>::read_npy(self.bytes.as_slice()) {
            Ok(a) => Attempt::Ok(a),
            Err(ReadNpyError::WrongDescriptor(_)) => Attempt::WrongType,
            Err(e) => Attempt::Err(DataError::Npz {
                path: path.to_path_buf(),
                problem: format!("{what}: error reading npy file: {e}"),
            }),
        }
    }

    fn unsupported(path: &Path, what: &str) -> DataError {
        DataError::Npz {
            path: path.to_path_buf(),
            problem: format!(
                "{what} has an unsupported dtype (expected a 2-D integer, float or bool array)"
            ),
        }
    }

    fn to_i64(&self, path: &Path, what: &str) -> Result<Array2<i64>> {
        if self.unsupported {
            return Err(Self::unsupported(path, what));
        }
        macro_rules! try_int {
            ($($t:ty),*) => {$(
                match self.attempt::<$t>(path, what) {
                    Attempt::Ok(a) => return Ok(a.mapv(|v| v as i64)),
                    Attempt::Err(e) => return Err(e),
                    Attempt::WrongType => {}
                }
            )*};
        }
        try_int!(u8, u16, i32, i64, i16, i8, u32, u64);
        if let Attempt::Ok(a) = self.attempt::<bool>(path, what) {
            return Ok(a.mapv(i64::from));
        }
        let floats = match self.attempt::<f64>(path, what) {
            Attempt::Ok(a) => a,
            Attempt::Err(e) => return Err(e),
            Attempt::WrongType => match self.attempt::<f32>(path, what) {
                Attempt::Ok(a) => a.mapv(f64::from),
                Attempt::Err(e) => return Err(e),
                Attempt::WrongType => return Err(Self::unsupported(path, what)),
            },
        };
        if let Some(bad) = floats.iter().find(|v| !v.is_finite() || v.fract() != 0.0) {
            return Err(DataError::Npz {
                path: path.to_path_buf(),
                problem: format!("{what} holds {bad}, not an integer id"),
            });
        }
        Ok(floats.mapv(|v| v as i64))
    }

    fn to_f32(&self, path: &Path, what: &str) -> Result<Array2<f32>> {
        if self.unsupported {
            return Err(Self::unsupported(path, what));
        }
        macro_rules! try_num {
            ($($t:ty),*) => {$(
                match self.attempt::<$t>(path, what) {
                    Attempt::Ok(a) => return Ok(a.mapv(|v| v as f32)),
                    Attempt::Err(e) => return Err(e),
                    Attempt::WrongType => {}
                }
            )*};
        }
        try_num!(f32, f64, u16, u8, i32, i64, i16, i8, u32, u64);
        Err(Self::unsupported(path, what))
    }
}

/// The size of one element of a NumPy type string such as `<f4`, `|u1` or `B`, for the
/// kinds this reader can hold (bool, signed and unsigned integers, floats, complex).
fn item_size(descr: &str) -> Option<u64> {
    match descr {
        "B" | "b" | "?" => return Some(1),
        _ => {}
    }
    let rest = descr.strip_prefix(['<', '>', '|', '=']).unwrap_or(descr);
    let mut chars = rest.chars();
    let kind = chars.next()?;
    let digits = chars.as_str();
    if !matches!(kind, 'b' | 'i' | 'u' | 'f' | 'c')
        || digits.is_empty()
        || !digits.bytes().all(|b| b.is_ascii_digit())
    {
        return None;
    }
    digits.parse().ok().filter(|&n| n > 0)
}

/// Reads one `.npy` stream of `declared` uncompressed bytes (as its zip entry states) that
/// were stored in `compressed` bytes with `method`, checking every size before it is used.
fn read_checked(
    file: &mut impl Read,
    declared: u64,
    compressed: u64,
    method: CompressionMethod,
    archive_len: u64,
) -> std::result::Result<NpyBytes, String> {
    if compressed > archive_len {
        return Err(format!(
            "the zip entry claims {compressed} compressed bytes, the whole archive is {archive_len} bytes"
        ));
    }
    let most = match method {
        CompressionMethod::Stored => compressed,
        _ => compressed
            .saturating_mul(DEFLATE_MAX_RATIO)
            .saturating_add(DEFLATE_SLACK),
    };
    if declared > most {
        return Err(format!(
            "the zip entry claims {declared} bytes uncompressed, more than its {compressed} compressed bytes can hold"
        ));
    }
    let io = |e: std::io::Error| format!("zip file error: {e}");
    const PREFIX: u64 = 10;
    if declared < PREFIX {
        return Err(format!(
            "the zip entry holds {declared} bytes, too few for a .npy header"
        ));
    }
    let mut bytes = vec![0u8; PREFIX as usize];
    file.read_exact(&mut bytes).map_err(io)?;
    if !bytes.starts_with(b"\x93NUMPY") {
        return Err("not a .npy file (no \\x93NUMPY magic string)".into());
    }
    let header_len = match bytes[6] {
        1 => u64::from(u16::from_le_bytes([bytes[8], bytes[9]])),
        2 | 3 => {
            let mut more = [0u8; 2];
            file.read_exact(&mut more).map_err(io)?;
            bytes.extend_from_slice(&more);
            u64::from(u32::from_le_bytes([bytes[8], bytes[9], more[0], more[1]]))
        }
        v => return Err(format!("unsupported .npy format version {v}.{}", bytes[7])),
    };
    let header_end = bytes.len() as u64 + header_len;
    if header_len > MAX_NPY_HEADER || header_end > declared {
        return Err(format!(
            "its .npy header claims {header_len} header bytes, the zip entry holds {declared} bytes in all"
        ));
    }
    let start = bytes.len();
    bytes.resize(header_end as usize, 0);
    file.read_exact(&mut bytes[start..]).map_err(io)?;
    let header =
        Header::from_reader(&mut bytes.as_slice()).map_err(|e| format!("bad .npy header: {e}"))?;
    let Some(item) = header
        .type_descriptor
        .as_string()
        .and_then(|d| item_size(d))
    else {
        return Ok(NpyBytes {
            bytes,
            unsupported: true,
        });
    };
    let expected = header
        .shape
        .iter()
        .try_fold(item, |acc, &d| acc.checked_mul(d as u64))
        .and_then(|data| data.checked_add(header_end));
    if expected != Some(declared) {
        let claimed = match expected {
            Some(n) => format!("{n} bytes"),
            None => "more bytes than 64 bits count".to_string(),
        };
        return Err(format!(
            "its .npy header claims shape {:?} of {} ({claimed} with the header), but the zip entry holds {declared} bytes uncompressed",
            header.shape, header.type_descriptor
        ));
    }
    bytes.reserve((declared.min(INITIAL_CAPACITY) as usize).saturating_sub(bytes.len()));
    let rest = declared - header_end;
    let got = file.take(rest + 1).read_to_end(&mut bytes).map_err(io)? as u64;
    if got < rest {
        return Err(format!(
            "the zip entry claims {declared} bytes uncompressed but holds only {}",
            header_end + got
        ));
    }
    if got > rest {
        return Err(format!(
            "the zip entry claims {declared} bytes uncompressed but holds more"
        ));
    }
    Ok(NpyBytes {
        bytes,
        unsupported: false,
    })
}

/// Writes `depth` (f32), `instances_objects` and `instances_semantic` (u8) as a compressed
/// npz (deflate level 1, which NumPy's `np.load` reads like any other).
pub fn write_view(
    path: &Path,
    depth: ArrayView2<f32>,
    instances: ArrayView2<u8>,
    semantic: ArrayView2<u8>,
) -> Result<()> {
    let npz_err = |e: ndarray_npy::WriteNpzError| DataError::Npz {
        path: path.to_path_buf(),
        problem: format!("write: {e}"),
    };
    let options = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated)
        .compression_level(Some(1));
    let mut writer = NpzWriter::new_with_options(Cursor::new(Vec::new()), options);
    writer.add_array("depth", &depth).map_err(npz_err)?;
    writer
        .add_array("instances_objects", &instances)
        .map_err(npz_err)?;
    writer
        .add_array("instances_semantic", &semantic)
        .map_err(npz_err)?;
    let bytes = writer.finish().map_err(npz_err)?.into_inner();
    std::fs::write(path, bytes).map_err(|e| DataError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::array;

    fn write_one<T: ndarray_npy::WritableElement>(path: &Path, key: &str, a: &Array2<T>) {
        let mut w = NpzWriter::new(std::fs::File::create(path).unwrap());
        w.add_array(key, a).unwrap();
        w.finish().unwrap();
    }

    #[test]
    fn any_dtype_reads_as_i64() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.npz");
        write_one(&p, "m", &array![[0u16, 3], [2, 1]]);
        assert_eq!(
            Npz::open(&p).unwrap().array_i64("m").unwrap(),
            array![[0i64, 3], [2, 1]]
        );
        write_one(&p, "m", &array![[0.0f32, 3.0], [2.0, 1.0]]);
        assert_eq!(
            Npz::open(&p).unwrap().array_i64("m").unwrap(),
            array![[0i64, 3], [2, 1]]
        );
        write_one(&p, "m", &array![[-1i32, 7]]);
        assert_eq!(
            Npz::open(&p).unwrap().array_f32("m").unwrap(),
            array![[-1.0f32, 7.0]]
        );
        write_one(&p, "m", &array![[f64::NAN, 1.0]]);
        let err = Npz::open(&p)
            .unwrap()
            .array_i64("m")
            .unwrap_err()
            .to_string();
        assert!(err.contains("a.npz") && err.contains("NaN"), "{err}");
    }

    #[test]
    fn missing_key_lists_present_ones() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("0.npz");
        write_one(&p, "depth", &array![[1.0f32]]);
        let err = Npz::open(&p)
            .unwrap()
            .array_i64("instances_objects")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("0.npz: no array `instances_objects` (arrays present: depth)"),
            "{err}"
        );
    }

    /// A version-1 `.npy` file: `header` is the dict literal, padded as NumPy pads it.
    fn npy(header: &str, data: &[u8]) -> Vec<u8> {
        let mut dict = header.to_string();
        while !(10 + dict.len() + 1).is_multiple_of(64) {
            dict.push(' ');
        }
        dict.push('\n');
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
        out.extend_from_slice(dict.as_bytes());
        out.extend_from_slice(data);
        out
    }

    /// An archive of one entry `name` holding `bytes`, stored or deflated.
    fn zip_of(path: &Path, name: &str, bytes: &[u8], method: zip::CompressionMethod) {
        use std::io::Write;
        let mut w = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
        let options = zip::write::SimpleFileOptions::default().compression_method(method);
        w.start_file(name, options).unwrap();
        w.write_all(bytes).unwrap();
        w.finish().unwrap();
    }

    fn f32_err(path: &Path, key: &str) -> String {
        Npz::open(path)
            .unwrap()
            .array_f32(key)
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn a_header_claiming_more_than_the_entry_holds_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("forged.npz");
        let header = "{'descr': '<f4', 'fortran_order': False, 'shape': (100000, 100000), }";
        for method in [
            zip::CompressionMethod::Stored,
            zip::CompressionMethod::Deflated,
        ] {
            zip_of(&p, "depth.npy", &npy(header, &[0; 16]), method);
            let err = f32_err(&p, "depth");
            assert!(
                err.contains("forged.npz: array `depth`: its .npy header claims shape [100000, 100000] of '<f4'"),
                "{err}"
            );
            // Both sizes: the header's 4·10¹⁰ data bytes + 128, and the entry's 128 + 16.
            assert!(
                err.contains("40000000128 bytes") && err.contains("holds 144 bytes"),
                "{err}"
            );
            let err = Npz::open(&p)
                .unwrap()
                .array_i64("depth")
                .unwrap_err()
                .to_string();
            assert!(err.contains("40000000128 bytes"), "{err}");
        }
        // Far past any address space, and past 64 bits.
        let huge = "{'descr': '<f4', 'fortran_order': False, 'shape': (10000000, 10000000), }";
        zip_of(
            &p,
            "depth.npy",
            &npy(huge, &[0; 16]),
            zip::CompressionMethod::Stored,
        );
        assert!(f32_err(&p, "depth").contains("400000000000128 bytes"));
        let over = format!(
            "{{'descr': '<f8', 'fortran_order': False, 'shape': ({}, {}), }}",
            u64::MAX / 2,
            4
        );
        zip_of(
            &p,
            "depth.npy",
            &npy(&over, &[0; 16]),
            zip::CompressionMethod::Stored,
        );
        let err = f32_err(&p, "depth");
        assert!(err.contains("more bytes than 64 bits count"), "{err}");
        // A header shorter than its data is as wrong as a longer one.
        let small = "{'descr': '|u1', 'fortran_order': False, 'shape': (2, 2), }";
        zip_of(
            &p,
            "m.npy",
            &npy(small, &[1; 5]),
            zip::CompressionMethod::Stored,
        );
        let err = f32_err(&p, "m");
        assert!(
            err.contains("132 bytes with the header") && err.contains("holds 133 bytes"),
            "{err}"
        );
    }

    #[test]
    fn a_header_longer_than_its_entry_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("long.npz");
        // Version 2 with a 4 GiB header length and 20 bytes in all.
        let mut bytes = b"\x93NUMPY\x02\x00".to_vec();
        bytes.extend_from_slice(&u32::MAX.to_le_bytes());
        bytes.extend_from_slice(&[b' '; 8]);
        zip_of(&p, "m.npy", &bytes, zip::CompressionMethod::Deflated);
        let err = f32_err(&p, "m");
        assert!(
            err.contains("long.npz: array `m`: its .npy header claims 4294967295 header bytes"),
            "{err}"
        );
        zip_of(&p, "m.npy", b"\x93NUM", zip::CompressionMethod::Stored);
        assert!(f32_err(&p, "m").contains("too few for a .npy header"));
        zip_of(
            &p,
            "m.npy",
            b"not an npy file",
            zip::CompressionMethod::Stored,
        );
        assert!(f32_err(&p, "m").contains("not a .npy file"));
    }

    /// Overwrites the uncompressed size of the archive's only entry, in its local header
    /// and in the central directory.
    fn forge_uncompressed_size(path: &Path, size: u32) {
        let mut bytes = std::fs::read(path).unwrap();
        let find = |bytes: &[u8], sig: &[u8; 4]| bytes.windows(4).position(|w| w == sig).unwrap();
        let local = find(&bytes, b"PK\x03\x04");
        bytes[local + 22..local + 26].copy_from_slice(&size.to_le_bytes());
        let central = find(&bytes, b"PK\x01\x02");
        bytes[central + 24..central + 28].copy_from_slice(&size.to_le_bytes());
        std::fs::write(path, bytes).unwrap();
    }

    #[test]
    fn an_entry_claiming_more_bytes_than_it_can_hold_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bomb.npz");
        // Header and zip entry agree on 1 GB, the archive stores 132 bytes.
        let claim = "{'descr': '|u1', 'fortran_order': False, 'shape': (1000, 1000000), }";
        zip_of(
            &p,
            "m.npy",
            &npy(claim, &[1; 4]),
            zip::CompressionMethod::Stored,
        );
        forge_uncompressed_size(&p, 1_000_000_128);
        let err = f32_err(&p, "m");
        assert!(
            err.contains("bomb.npz: array `m`: the zip entry claims 1000000128 bytes uncompressed"),
            "{err}"
        );
        // Deflated: more than deflate can expand the stored bytes to.
        zip_of(
            &p,
            "m.npy",
            &npy(claim, &[1; 4]),
            zip::CompressionMethod::Deflated,
        );
        forge_uncompressed_size(&p, 1_000_000_128);
        let err = f32_err(&p, "m");
        assert!(
            err.contains("claims 1000000128 bytes uncompressed"),
            "{err}"
        );
        // Header and entry agree on 140 bytes, within deflate's reach, but the stream ends
        // after 132.
        let twelve = "{'descr': '|u1', 'fortran_order': False, 'shape': (3, 4), }";
        zip_of(
            &p,
            "m.npy",
            &npy(twelve, &[1; 4]),
            zip::CompressionMethod::Deflated,
        );
        forge_uncompressed_size(&p, 140);
        let err = f32_err(&p, "m");
        assert!(
            err.contains("bomb.npz: array `m`: the zip entry claims 140 bytes uncompressed but holds only 132"),
            "{err}"
        );
    }

    #[test]
    fn every_supported_dtype_passes_the_size_check() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("ok.npz");
        let a = array![[1.0f64, 2.0], [3.0, 4.0]];
        write_one(&p, "m", &a);
        assert_eq!(
            Npz::open(&p).unwrap().array_f32("m").unwrap(),
            a.mapv(|v| v as f32)
        );
        write_one(&p, "m", &array![[true, false]]);
        assert_eq!(
            Npz::open(&p).unwrap().array_i64("m").unwrap(),
            array![[1i64, 0]]
        );
        write_one(&p, "m", &array![[-3i8, 4]]);
        assert_eq!(
            Npz::open(&p).unwrap().array_i64("m").unwrap(),
            array![[-3i64, 4]]
        );
        write_one(&p, "m", &Array2::<u16>::zeros((0, 5)));
        assert_eq!(Npz::open(&p).unwrap().array_i64("m").unwrap().dim(), (0, 5));
        // A fixed-size kind this reader does not hold stays "unsupported".
        let header = "{'descr': '<U3', 'fortran_order': False, 'shape': (1, 1), }";
        zip_of(
            &p,
            "s.npy",
            &npy(header, &[0; 12]),
            zip::CompressionMethod::Stored,
        );
        assert!(f32_err(&p, "s").contains("unsupported dtype"));
        for (descr, size) in [("<f4", 4), ("|u1", 1), ("B", 1), ("|b1", 1), (">i8", 8)] {
            assert_eq!(item_size(descr), Some(size), "{descr}");
        }
        for descr in ["<U3", "|S4", "<M8[ns]", "|V8", "<f", ""] {
            assert_eq!(item_size(descr), None, "{descr}");
        }
    }

    #[test]
    fn standalone_npy_files_get_the_same_checks() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.npy");
        let a = array![[1.5f64, 2.0], [f64::NAN, 4.0]];
        ndarray_npy::write_npy(&p, &a).unwrap();
        let back = read_npy_f32(&p).unwrap();
        assert_eq!(back[[0, 0]], 1.5);
        assert!(back[[1, 0]].is_nan());
        let header = "{'descr': '<f4', 'fortran_order': False, 'shape': (100000, 100000), }";
        std::fs::write(&p, npy(header, &[0; 16])).unwrap();
        let err = read_npy_f32(&p).unwrap_err().to_string();
        assert!(
            err.contains("d.npy: its .npy header claims shape [100000, 100000]")
                && err.contains("40000000128 bytes")
                && err.contains("the file holds 144 bytes"),
            "{err}"
        );
    }

    #[test]
    fn garbage_is_not_an_archive() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.npz");
        std::fs::write(&p, b"not a zip").unwrap();
        let err = Npz::open(&p).err().unwrap().to_string();
        assert!(err.contains("bad.npz: not a valid npz archive"), "{err}");
    }
}
