//! All safetensors I/O of the model: atomic saving and checked loading into a `VarMap`.
//!
//! Parameter names are the PyTorch state-dict keys of facebookresearch/detr and
//! paolotron/D3G, so a DETR checkpoint converted with `scripts/convert_pth_to_safetensors.py`
//! loads without a rename table. [`load_into`] compares the file with the model key by key
//! and reports what is missing, unexpected or of the wrong shape; in strict mode any of these
//! is an error listing the keys by name. [`LoadOptions::detector_from_coco`] loads only the
//! detector of a COCO DETR-R50 checkpoint: the graph head stays freshly initialised and
//! `class_embed` (92 COCO outputs vs our `num_classes + 1`) is re-initialised.
//! Files are read into memory (no `unsafe` mmap); they are at most a few hundred MB.
//! Every tensor [`load_into`] copies must be finite: a NaN or an infinity is an error naming
//! the file and the key, before any variable changes, since such a model would answer
//! nothing (or anything) without a word.

use std::collections::{BTreeMap, HashMap};
use std::fs;
use std::path::Path;

use candle_core::{DType, Tensor};
use candle_nn::VarMap;

use crate::{ModelError, Result};

/// How strictly [`load_into`] matches the file against the model.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoadOptions {
    /// Fail when any key is missing, unexpected or mismatched in shape (after
    /// `reinit_prefixes` are applied).
    pub strict: bool,
    /// Keys starting with one of these prefixes that differ in shape keep their fresh
    /// initialisation and are reported as `reinitialised` instead of `shape_mismatches`.
    pub reinit_prefixes: Vec<String>,
    /// Model keys starting with one of these prefixes may be absent from the file even when
    /// `strict` (e.g. `graph_embed.` when loading a detector checkpoint).
    pub allow_missing_prefixes: Vec<String>,
    /// Convolution weights `(Cout, Cin, k, k)` that may have fewer input planes in the file
    /// than in the model (an RGB checkpoint into an RGB-D stem): the file's planes fill the
    /// first ones, the rest start at zero, and the key is reported as `widened`.
    pub widen_input_planes: Vec<String>,
}

impl LoadOptions {
    /// Every key must match exactly (resuming our own checkpoints).
    pub fn strict() -> Self {
        Self {
            strict: true,
            reinit_prefixes: Vec::new(),
            allow_missing_prefixes: Vec::new(),
            widen_input_planes: Vec::new(),
        }
    }

    /// Load what matches, report the rest (never fails on key differences).
    pub fn lenient() -> Self {
        Self {
            strict: false,
            ..Self::strict()
        }
    }

    /// Detector weights from a converted COCO DETR checkpoint: strict on the detector,
    /// the relation heads (`graph_embed.*`, EGTR's [`crate::egtr::PARAMETER_PREFIXES`]: an
    /// EGTR run starts from a detector trained alone) and the denoising label embedding
    /// `label_enc.*` may be missing,
    /// `class_embed.*` and `label_enc.*` are re-initialised when the class count differs, and an RGB stem widens into an RGB-D one (depth weights at zero, see
    /// [`crate::backbone::zero_extra_input_planes`]).
    pub fn detector_from_coco() -> Self {
        Self {
            strict: true,
            reinit_prefixes: vec!["class_embed.".to_string(), "label_enc.".to_string()],
            allow_missing_prefixes: ["graph_embed.", "label_enc."]
                .into_iter()
                .chain(crate::egtr::PARAMETER_PREFIXES)
                .map(String::from)
                .collect(),
            widen_input_planes: ["conv1.weight", "stem.conv.weight"]
                .map(|k| format!("backbone.0.body.{k}"))
                .to_vec(),
        }
    }
}

/// A parameter whose shape in the file differs from the model's.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ShapeMismatch {
    /// The key.
    pub key: String,
    /// Shape in the model.
    pub model: Vec<usize>,
    /// Shape in the file.
    pub file: Vec<usize>,
}

/// What [`load_into`] did, key by key (all lists sorted).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LoadReport {
    /// Keys copied from the file.
    pub loaded: Vec<String>,
    /// Model keys absent from the file (left as initialised).
    pub missing: Vec<String>,
    /// File keys the model does not have (ignored).
    pub unexpected: Vec<String>,
    /// Keys of different shapes, not re-initialised on purpose (left as initialised).
    pub shape_mismatches: Vec<ShapeMismatch>,
    /// Keys of different shapes kept at their fresh initialisation by `reinit_prefixes`.
    pub reinitialised: Vec<String>,
    /// Keys loaded into their first input planes by `widen_input_planes` (the rest zero).
    pub widened: Vec<String>,
}

/// `t` (Cout, c, k, k) padded with zero input planes to `dims` (Cout, C > c, k, k), or
/// `None` when the shapes differ otherwise.
fn widened(t: &Tensor, dims: &[usize]) -> Result<Option<Tensor>> {
    let fits = matches!((t.dims(), dims), (&[o, c, h, w], &[o2, c2, h2, w2])
        if o == o2 && h == h2 && w == w2 && c < c2);
    if !fits {
        return Ok(None);
    }
    let extra = Tensor::zeros(
        (dims[0], dims[1] - t.dim(1)?, dims[2], dims[3]),
        t.dtype(),
        t.device(),
    )?;
    Ok(Some(Tensor::cat(&[t, &extra], 1)?))
}

/// Writes named tensors as safetensors, replacing `path` atomically through a fresh
/// temporary file (`d3g_fsio::write_atomic`): a reader sees the old file or the whole new
/// one, and a link at `path` is replaced, never written through.
pub fn save_tensors(tensors: &BTreeMap<String, Tensor>, path: &Path) -> Result<()> {
    let contiguous = tensors
        .iter()
        .map(|(k, t)| Ok((k.clone(), t.contiguous()?)))
        .collect::<Result<HashMap<String, Tensor>>>()?;
    let bytes = safetensors::serialize(&contiguous, None).map_err(|e| ModelError::Safetensors {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    Ok(d3g_fsio::write_atomic(path, &bytes)?)
}

/// Saves every variable of `varmap` under its name, atomically.
pub fn save(varmap: &VarMap, path: &Path) -> Result<()> {
    let data = varmap.data().lock().map_err(|_| poisoned())?;
    let tensors: BTreeMap<String, Tensor> = data
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    drop(data);
    save_tensors(&tensors, path)
}

fn poisoned() -> ModelError {
    ModelError::Candle(candle_core::Error::Msg("VarMap lock poisoned".to_string()))
}

/// Reads every tensor of a safetensors file (on the CPU).
pub fn read_tensors(path: &Path) -> Result<HashMap<String, Tensor>> {
    let bytes = fs::read(path).map_err(|e| ModelError::io(path, e))?;
    candle_core::safetensors::load_buffer(&bytes, &candle_core::Device::Cpu).map_err(|e| {
        ModelError::Safetensors {
            path: path.to_path_buf(),
            reason: e.to_string(),
        }
    })
}

/// What a safetensors file's header says it holds ([`read_header`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HeaderSummary {
    /// Tensors in the file.
    pub tensors: usize,
    /// Values of all tensors together.
    pub values: u64,
}

/// The largest safetensors header read (the safetensors crate's own limit).
const MAX_HEADER_BYTES: u64 = 100_000_000;

/// Reads only the header of the safetensors file `path` and checks it against the file's
/// length: every tensor's byte range must be its shape × item size and lie inside the
/// data, which must be exactly covered. Cheap (no tensor is read), so a caller can compare
/// [`HeaderSummary::values`] with what a model needs before allocating it.
pub fn read_header(path: &Path) -> Result<HeaderSummary> {
    use std::io::Read;
    let bad = |reason: String| ModelError::Safetensors {
        path: path.to_path_buf(),
        reason,
    };
    let mut file = fs::File::open(path).map_err(|e| ModelError::io(path, e))?;
    let len = file.metadata().map_err(|e| ModelError::io(path, e))?.len();
    let mut prefix = [0u8; 8];
    file.read_exact(&mut prefix)
        .map_err(|_| bad(format!("{len} bytes, too short for a header")))?;
    let n = u64::from_le_bytes(prefix);
    if n > MAX_HEADER_BYTES || n > len.saturating_sub(8) {
        return Err(bad(format!(
            "the header claims {n} bytes, the file is {len} bytes (headers are at most {MAX_HEADER_BYTES})"
        )));
    }
    let mut text = vec![0u8; n as usize];
    file.read_exact(&mut text)
        .map_err(|e| ModelError::io(path, e))?;
    let header: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(&text)
        .map_err(|e| bad(format!("the header is not a JSON object: {e}")))?;
    let data_len = len.saturating_sub(8) - n;
    let mut ranges = Vec::new();
    let mut values = 0u64;
    for (key, info) in header.iter().filter(|(k, _)| k.as_str() != "__metadata__") {
        let field = |name: &str| {
            info.get(name)
                .ok_or_else(|| bad(format!("tensor {key} has no `{name}`")))
        };
        let dtype = field("dtype")?.as_str().unwrap_or_default();
        let item: u64 = match dtype {
            "BOOL" | "U8" | "I8" | "F8_E4M3" | "F8_E5M2" => 1,
            "U16" | "I16" | "F16" | "BF16" => 2,
            "U32" | "I32" | "F32" => 4,
            "U64" | "I64" | "F64" => 8,
            other => return Err(bad(format!("tensor {key} has an unknown dtype {other:?}"))),
        };
        let numbers = |name: &str| -> Result<Vec<u64>> {
            field(name)?
                .as_array()
                .and_then(|a| a.iter().map(|v| v.as_u64()).collect::<Option<Vec<_>>>())
                .ok_or_else(|| bad(format!("tensor {key}: `{name}` is not a list of integers")))
        };
        let count = numbers("shape")?
            .iter()
            .try_fold(1u64, |acc, &d| acc.checked_mul(d));
        let offsets = numbers("data_offsets")?;
        let (start, end) = match offsets[..] {
            [start, end] if start <= end && end <= data_len => (start, end),
            _ => {
                return Err(bad(format!(
                    "tensor {key}: data offsets {offsets:?} do not lie in the {data_len} data bytes"
                )))
            }
        };
        if count.and_then(|c| c.checked_mul(item)) != Some(end - start) {
            return Err(bad(format!(
                "tensor {key}: its shape of {dtype} needs {} bytes, its data offsets give {}",
                count
                    .and_then(|c| c.checked_mul(item))
                    .map_or("more than 2⁶⁴".to_string(), |b| b.to_string()),
                end - start
            )));
        }
        values = values.saturating_add(count.unwrap_or(u64::MAX));
        ranges.push((start, end));
    }
    ranges.sort_unstable();
    let mut covered = 0;
    for (start, end) in ranges.iter().copied() {
        if start != covered {
            return Err(bad(format!(
                "the tensors' data do not tile the {data_len} data bytes (gap or overlap at byte {covered})"
            )));
        }
        covered = end;
    }
    if covered != data_len {
        return Err(bad(format!(
            "the tensors cover {covered} of the {data_len} data bytes"
        )));
    }
    Ok(HeaderSummary {
        tensors: ranges.len(),
        values,
    })
}

/// How many values of `t` are NaN or infinite, and the flat index of the first one
/// (integer tensors have none).
fn non_finite(t: &Tensor) -> Result<Option<(usize, usize)>> {
    fn count<T: Copy>(values: &[T], finite: impl Fn(T) -> bool) -> Option<(usize, usize)> {
        let first = values.iter().position(|&v| !finite(v))?;
        let count = values[first..].iter().filter(|&&v| !finite(v)).count();
        Some((count, first))
    }
    let flat = t.flatten_all()?;
    Ok(match t.dtype() {
        DType::F32 => count(&flat.to_vec1::<f32>()?, f32::is_finite),
        DType::F64 => count(&flat.to_vec1::<f64>()?, f64::is_finite),
        DType::F16 | DType::BF16 => count(
            &flat.to_dtype(DType::F32)?.to_vec1::<f32>()?,
            f32::is_finite,
        ),
        _ if t.dtype().is_float() => count(
            &flat.to_dtype(DType::F32)?.to_vec1::<f32>()?,
            f32::is_finite,
        ),
        _ => None,
    })
}

fn starts_with_any(key: &str, prefixes: &[String]) -> bool {
    prefixes.iter().any(|p| key.starts_with(p.as_str()))
}

/// Copies the tensors of `path` into the matching variables of `varmap` and reports the
/// differences. Values are converted to each variable's dtype and device. A tensor to be
/// copied that holds a NaN or an infinity is an error ([`ModelError::NonFiniteWeights`])
/// and leaves every variable as it was.
pub fn load_into(varmap: &VarMap, path: &Path, opts: &LoadOptions) -> Result<LoadReport> {
    let file = read_tensors(path)?;
    let data = varmap.data().lock().map_err(|_| poisoned())?;
    let mut report = LoadReport::default();
    let mut to_set = Vec::new();
    for (key, var) in data.iter() {
        match file.get(key) {
            None => report.missing.push(key.clone()),
            Some(t) if t.dims() != var.dims() => {
                let wide = match opts.widen_input_planes.iter().any(|k| k == key) {
                    true => widened(t, var.dims())?,
                    false => None,
                };
                if let Some(wide) = wide {
                    report.widened.push(key.clone());
                    to_set.push((key.clone(), var.clone(), wide));
                } else if starts_with_any(key, &opts.reinit_prefixes) {
                    report.reinitialised.push(key.clone());
                } else {
                    report.shape_mismatches.push(ShapeMismatch {
                        key: key.clone(),
                        model: var.dims().to_vec(),
                        file: t.dims().to_vec(),
                    });
                }
            }
            Some(t) => to_set.push((key.clone(), var.clone(), t.clone())),
        }
    }
    report.unexpected = file
        .keys()
        .filter(|k| !data.contains_key(*k))
        .cloned()
        .collect();
    drop(data);
    report.missing.sort();
    report.unexpected.sort();
    report.reinitialised.sort();
    report.widened.sort();
    report.shape_mismatches.sort_by(|a, b| a.key.cmp(&b.key));

    if opts.strict {
        let missing: Vec<&String> = report
            .missing
            .iter()
            .filter(|k| !starts_with_any(k, &opts.allow_missing_prefixes))
            .collect();
        let mut details = String::new();
        if !missing.is_empty() {
            details.push_str(&format!("\n  missing keys: {}", join(&missing)));
        }
        if !report.unexpected.is_empty() {
            details.push_str(&format!(
                "\n  unexpected keys: {}",
                join(&report.unexpected.iter().collect::<Vec<_>>())
            ));
        }
        for m in &report.shape_mismatches {
            details.push_str(&format!(
                "\n  shape mismatch: {} model {:?} file {:?}",
                m.key, m.model, m.file
            ));
        }
        if !details.is_empty() {
            return Err(ModelError::StateDict {
                path: path.to_path_buf(),
                details,
            });
        }
    }
    // Checked as the variables will hold them: an f64 beyond f32's range becomes infinite.
    let mut converted = Vec::with_capacity(to_set.len());
    for (key, var, t) in to_set {
        let t = t.to_dtype(var.dtype())?.to_device(var.device())?;
        if let Some((count, first)) = non_finite(&t)? {
            return Err(ModelError::NonFiniteWeights {
                path: path.to_path_buf(),
                key,
                count,
                first,
            });
        }
        converted.push((key, var, t));
    }
    for (key, var, t) in converted {
        var.set(&t)?;
        report.loaded.push(key);
    }
    report.loaded.sort();
    Ok(report)
}

fn join(keys: &[&String]) -> String {
    keys.iter()
        .map(|k| k.as_str())
        .collect::<Vec<_>>()
        .join(", ")
}
