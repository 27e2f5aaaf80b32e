//! `.npz` archives (a zip of `.npy` files): read 2-D arrays of any numeric dtype as `i64` or
//! `f32`, and write the synthetic views' `depth` / `instances_*` arrays.
//!
//! Every size an archive states is checked before memory is set aside for it: an entry may
//! claim no more uncompressed bytes than its compressed bytes can produce, its `.npy` header's
//! shape × item size must add up to exactly the entry's uncompressed size, and the entry must
//! really hold that many bytes. A forged or truncated file is an error naming the file and
//! the array, never an allocation failure.
//!
//! Before an array's values are inflated, its header's shape is held against
//! [`MAX_ARRAY_VALUES`], and [`Npz::shape`] /
//! [`npy_shape`] read the shape alone, so that a caller can compare it with the image the
//! array belongs to first: a 2.4 MB archive of 25,000 × 25,000 zeros is refused from its
//! header, not after 2.5 GB were inflated and copied.

use std::fs::File;
use std::io::{BufReader, Cursor, Read};
use std::path::{Path, PathBuf};

use ndarray::{Array2, ArrayView2};
use ndarray_npy::npy::header::Header;
use ndarray_npy::{NpzWriter, ReadNpyError, ReadNpyExt, ReadableElement};
use zip::{CompressionMethod, ZipArchive};

use crate::error::{DataError, Result};
use crate::limits::{MAX_ARRAY_FILE_BYTES, MAX_ARRAY_VALUES};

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

/// Why an `.npy` stream was refused.
enum Refusal {
    /// Malformed, or its sizes disagree.
    Bad(String),
    /// Well formed, but larger than a limit of [`crate::limits`].
    TooLarge(String),
}

impl From<String> for Refusal {
    fn from(problem: String) -> Self {
        Refusal::Bad(problem)
    }
}

impl Refusal {
    fn into_error(self, path: &Path, what: impl Fn(String) -> String) -> DataError {
        let path = path.to_path_buf();
        match self {
            Refusal::Bad(problem) => DataError::Npz {
                path,
                problem: what(problem),
            },
            Refusal::TooLarge(problem) => DataError::TooLarge {
                path,
                problem: what(problem),
            },
        }
    }
}

/// The length of the file at `path`, refused above [`MAX_ARRAY_FILE_BYTES`] before it is
/// read.
fn checked_file_len(path: &Path) -> Result<u64> {
    let len = std::fs::metadata(path)
        .map_err(|e| DataError::io(path, e))?
        .len();
    if len > MAX_ARRAY_FILE_BYTES {
        return Err(DataError::TooLarge {
            path: path.to_path_buf(),
            problem: format!(
                "the file is {len} bytes, more than the limit of {MAX_ARRAY_FILE_BYTES} bytes \
                 for a .npz / .npy file (MAX_ARRAY_FILE_BYTES)"
            ),
        });
    }
    Ok(len)
}

impl Npz {
    /// Opens an archive (reads the file into memory, at most
    /// [`MAX_ARRAY_FILE_BYTES`]).
    pub fn open(path: &Path) -> Result<Npz> {
        checked_file_len(path)?;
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

    /// The array names in the archive (a single `.npy` suffix stripped, as NumPy does).
    pub fn names(&mut self) -> Result<Vec<String>> {
        Ok((0..self.zip.len())
            .filter_map(|i| self.zip.name_for_index(i))
            .map(|name| name.strip_suffix(".npy").unwrap_or(name).to_owned())
            .collect())
    }

    /// Runs `read` on the entry of array `key` (the entry `key`, else `key.npy`, as NumPy
    /// looks them up) with its declared and compressed sizes and its compression method.
    fn with_entry<T>(
        &mut self,
        key: &str,
        read: impl FnOnce(&mut dyn Read, u64, u64, CompressionMethod, u64) -> Result<T, Refusal>,
    ) -> Result<T> {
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
        let result = match self.zip.by_index(index) {
            Ok(mut file) => {
                let (declared, compressed) = (file.size(), file.compressed_size());
                let method = file.compression();
                read(&mut file, declared, compressed, method, archive_len)
            }
            Err(e) => Err(Refusal::Bad(format!("zip file error: {e}"))),
        };
        result.map_err(|r| r.into_error(&self.path, |p| format!("array `{key}`: {p}")))
    }

    /// The shape of array `key` as its `.npy` header states it, reading (and inflating)
    /// only the header, with the checks of [`Npz::array_f32`] that need no values (sizes
    /// consistent, within [`MAX_ARRAY_VALUES`]): callers compare it with the image before
    /// the values are read.
    pub fn shape(&mut self, key: &str) -> Result<Vec<usize>> {
        self.with_entry(key, |file, declared, compressed, method, archive_len| {
            let head = read_head(file, declared, compressed, method, archive_len)?;
            check_head(&head, declared)?;
            Ok(head.header.shape)
        })
    }

    /// The checked bytes of array `key`.
    fn entry(&mut self, key: &str) -> Result<NpyBytes> {
        self.with_entry(key, |file, declared, compressed, method, archive_len| {
            read_checked(file, declared, compressed, method, archive_len)
        })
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

/// Opens a standalone `.npy` file (at most [`MAX_ARRAY_FILE_BYTES`]) with its length.
fn open_npy(path: &Path) -> Result<(BufReader<File>, u64)> {
    let len = checked_file_len(path)?;
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    Ok((BufReader::new(file), len))
}

fn npy_error(path: &Path, refusal: Refusal) -> DataError {
    refusal.into_error(path, |problem| problem.replace("the zip entry", "the file"))
}

/// The shape of a standalone `.npy` file as its header states it (only the header is
/// read), checked as [`Npz::shape`] checks an archive's.
pub fn npy_shape(path: &Path) -> Result<Vec<usize>> {
    let (mut file, len) = open_npy(path)?;
    let checked = read_head(&mut file, len, len, CompressionMethod::Stored, len)
        .map_err(Refusal::Bad)
        .and_then(|head| check_head(&head, len).map(|_| head.header.shape));
    checked.map_err(|refusal| npy_error(path, refusal))
}

/// Reads a standalone 2-D `.npy` file of any numeric dtype as `f32` (NaN is kept), with the
/// same checks as an array of an archive: the header's shape × item size must be the file's
/// length, and the shape within [`MAX_ARRAY_VALUES`], before anything is set aside for the
/// values.
pub fn read_npy_f32(path: &Path) -> Result<Array2<f32>> {
    let (mut file, len) = open_npy(path)?;
    let npy = read_checked(&mut file, len, len, CompressionMethod::Stored, len)
        .map_err(|refusal| npy_error(path, refusal))?;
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
        // f32 as it is, without a converted copy.
        match self.attempt::<f32>(path, what) {
            Attempt::Ok(a) => return Ok(a),
            Attempt::Err(e) => return Err(e),
            Attempt::WrongType => {}
        }
        try_num!(f64, u16, u8, i32, i64, i16, i8, u32, u64);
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

/// The prefix and header of one `.npy` stream, read and parsed.
struct NpyHead {
    /// The bytes read so far: magic string, version, header length and header.
    bytes: Vec<u8>,
    /// Where the values start.
    header_end: u64,
    /// The parsed header.
    header: Header,
}

/// Reads the header of one `.npy` stream of `declared` uncompressed bytes (as its zip entry
/// states) that were stored in `compressed` bytes with `method`, checking every size before
/// it is used; nothing past the header is read.
fn read_head(
    file: &mut dyn Read,
    declared: u64,
    compressed: u64,
    method: CompressionMethod,
    archive_len: u64,
) -> std::result::Result<NpyHead, String> {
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
    Ok(NpyHead {
        bytes,
        header_end,
        header,
    })
}

/// Checks a header against its stream's `declared` size: for a dtype of known item size
/// (else `Ok(None)`), shape × item size + header must be exactly `declared`, and the shape
/// and each of its axes within [`MAX_ARRAY_VALUES`]. Returns the item size.
fn check_head(head: &NpyHead, declared: u64) -> std::result::Result<Option<u64>, Refusal> {
    let header = &head.header;
    let Some(item) = header
        .type_descriptor
        .as_string()
        .and_then(|d| item_size(d))
    else {
        return Ok(None);
    };
    let values = header
        .shape
        .iter()
        .try_fold(1u64, |acc, &d| acc.checked_mul(d as u64));
    let expected = values
        .and_then(|n| n.checked_mul(item))
        .and_then(|data| data.checked_add(head.header_end));
    if expected != Some(declared) {
        let claimed = match expected {
            Some(n) => format!("{n} bytes"),
            None => "more bytes than 64 bits count".to_string(),
        };
        return Err(Refusal::Bad(format!(
            "its .npy header claims shape {:?} of {} ({claimed} with the header), but the zip entry holds {declared} bytes uncompressed",
            header.shape, header.type_descriptor
        )));
    }
    // An axis longer than the value limit is refused even where another axis is 0 (no
    // values): no array type can hold an axis beyond `isize::MAX`.
    if let Some(&axis) = header.shape.iter().find(|&&d| d as u64 > MAX_ARRAY_VALUES) {
        return Err(Refusal::TooLarge(format!(
            "its .npy header gives shape {:?}, an axis of {axis}, more than the limit of \
             {MAX_ARRAY_VALUES} values per array (MAX_ARRAY_VALUES)",
            header.shape
        )));
    }
    if let Some(n) = values.filter(|&n| n > MAX_ARRAY_VALUES) {
        return Err(Refusal::TooLarge(format!(
            "its .npy header gives shape {:?}, {n} values, more than the limit of \
             {MAX_ARRAY_VALUES} values per array (MAX_ARRAY_VALUES)",
            header.shape
        )));
    }
    Ok(Some(item))
}

/// Reads one whole `.npy` stream ([`read_head`]'s arguments): [`check_head`] before the
/// values are read, then the stream must hold exactly the declared bytes.
fn read_checked(
    file: &mut dyn Read,
    declared: u64,
    compressed: u64,
    method: CompressionMethod,
    archive_len: u64,
) -> std::result::Result<NpyBytes, Refusal> {
    let head = read_head(file, declared, compressed, method, archive_len)?;
    let known = check_head(&head, declared)?;
    let NpyHead {
        mut bytes,
        header_end,
        ..
    } = head;
    if known.is_none() {
        return Ok(NpyBytes {
            bytes,
            unsupported: true,
        });
    }
    let io = |e: std::io::Error| format!("zip file error: {e}");
    bytes.reserve((declared.min(INITIAL_CAPACITY) as usize).saturating_sub(bytes.len()));
    let rest = declared - header_end;
    let got = file.take(rest + 1).read_to_end(&mut bytes).map_err(io)? as u64;
    if got < rest {
        return Err(Refusal::Bad(format!(
            "the zip entry claims {declared} bytes uncompressed but holds only {}",
            header_end + got
        )));
    }
    if got > rest {
        return Err(Refusal::Bad(format!(
            "the zip entry claims {declared} bytes uncompressed but holds more"
        )));
    }
    Ok(NpyBytes {
        bytes,
        unsupported: false,
    })
}

/// Writes `depth` (f32), `instances_objects` and `instances_semantic` (u8) as a compressed
/// npz (deflate level 1, which NumPy's `np.load` reads like any other), replacing `path`
/// atomically (through `d3g_fsio::write_atomic`).
pub fn write_view(
    path: &Path,
    depth: ArrayView2<f32>,
    instances: ArrayView2<u8>,
    semantic: ArrayView2<u8>,
) -> Result<()> {
    crate::fsio::write_atomic(path, &view_bytes(path, depth, instances, semantic)?)
}

/// The bytes [`write_view`] writes; `path` only names the file in errors.
pub(crate) fn view_bytes(
    path: &Path,
    depth: ArrayView2<f32>,
    instances: ArrayView2<u8>,
    semantic: ArrayView2<u8>,
) -> Result<Vec<u8>> {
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
    Ok(writer.finish().map_err(npz_err)?.into_inner())
}

#[cfg(test)]
mod tests;
