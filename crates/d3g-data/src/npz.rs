//! `.npz` archives (a zip of `.npy` files): read 2-D arrays of any numeric dtype as `i64` or
//! `f32`, and write the synthetic views' `depth` / `instances_*` arrays.

use std::io::Cursor;
use std::path::{Path, PathBuf};

use ndarray::{Array2, ArrayView2};
use ndarray_npy::{NpzReader, NpzWriter, ReadNpyError, ReadNpzError, ReadableElement};

use crate::error::{DataError, Result};

/// An `.npz` archive held in memory.
pub struct Npz {
    path: PathBuf,
    reader: NpzReader<Cursor<Vec<u8>>>,
}

/// Outcome of reading one key with one element type.
enum Attempt<T> {
    Ok(Array2<T>),
    WrongType,
    Err(DataError),
}

impl Npz {
    /// Opens an archive (reads the file into memory).
    pub fn open(path: &Path) -> Result<Npz> {
        let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
        let reader = NpzReader::new(Cursor::new(bytes)).map_err(|e| DataError::Npz {
            path: path.to_path_buf(),
            problem: format!("not a valid npz archive: {e}"),
        })?;
        Ok(Npz {
            path: path.to_path_buf(),
            reader,
        })
    }

    /// The array names in the archive.
    pub fn names(&mut self) -> Result<Vec<String>> {
        self.reader.names().map_err(|e| DataError::Npz {
            path: self.path.clone(),
            problem: format!("cannot list arrays: {e}"),
        })
    }

    fn attempt<T: ReadableElement>(&mut self, key: &str) -> Attempt<T> {
        match self
            .reader
            .by_name::<ndarray::OwnedRepr<T>, ndarray::Ix2>(key)
        {
            Ok(a) => Attempt::Ok(a),
            Err(ReadNpzError::Npy(ReadNpyError::WrongDescriptor(_))) => Attempt::WrongType,
            Err(ReadNpzError::Zip(_)) => {
                let present = self.names().map(|n| n.join(", ")).unwrap_or_default();
                Attempt::Err(DataError::NpzKey {
                    path: self.path.clone(),
                    key: key.to_string(),
                    present,
                })
            }
            Err(e) => Attempt::Err(DataError::Npz {
                path: self.path.clone(),
                problem: format!("array `{key}`: {e}"),
            }),
        }
    }

    fn unsupported(&self, key: &str) -> DataError {
        DataError::Npz {
            path: self.path.clone(),
            problem: format!("array `{key}` has an unsupported dtype (expected a 2-D integer, float or bool array)"),
        }
    }

    /// Reads a 2-D array of any integer, float or bool dtype as `i64` (floats must be
    /// whole numbers; NaN is an error naming the array).
    pub fn array_i64(&mut self, key: &str) -> Result<Array2<i64>> {
        macro_rules! try_int {
            ($($t:ty),*) => {$(
                match self.attempt::<$t>(key) {
                    Attempt::Ok(a) => return Ok(a.mapv(|v| v as i64)),
                    Attempt::Err(e) => return Err(e),
                    Attempt::WrongType => {}
                }
            )*};
        }
        try_int!(u8, u16, i32, i64, i16, i8, u32, u64);
        if let Attempt::Ok(a) = self.attempt::<bool>(key) {
            return Ok(a.mapv(i64::from));
        }
        let floats = match self.attempt::<f64>(key) {
            Attempt::Ok(a) => a,
            Attempt::Err(e) => return Err(e),
            Attempt::WrongType => match self.attempt::<f32>(key) {
                Attempt::Ok(a) => a.mapv(f64::from),
                Attempt::Err(e) => return Err(e),
                Attempt::WrongType => return Err(self.unsupported(key)),
            },
        };
        if let Some(bad) = floats.iter().find(|v| !v.is_finite() || v.fract() != 0.0) {
            return Err(DataError::Npz {
                path: self.path.clone(),
                problem: format!("array `{key}` holds {bad}, not an integer id"),
            });
        }
        Ok(floats.mapv(|v| v as i64))
    }

    /// Reads a 2-D array of any numeric dtype as `f32` (NaN is kept).
    pub fn array_f32(&mut self, key: &str) -> Result<Array2<f32>> {
        macro_rules! try_num {
            ($($t:ty),*) => {$(
                match self.attempt::<$t>(key) {
                    Attempt::Ok(a) => return Ok(a.mapv(|v| v as f32)),
                    Attempt::Err(e) => return Err(e),
                    Attempt::WrongType => {}
                }
            )*};
        }
        try_num!(f32, f64, u16, u8, i32, i64, i16, i8, u32, u64);
        Err(self.unsupported(key))
    }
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

    #[test]
    fn garbage_is_not_an_archive() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.npz");
        std::fs::write(&p, b"not a zip").unwrap();
        let err = Npz::open(&p).err().unwrap().to_string();
        assert!(err.contains("bad.npz: not a valid npz archive"), "{err}");
    }
}
