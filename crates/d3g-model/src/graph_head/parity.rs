//! Run the graph head on tensors from safetensors files, for comparison with PyTorch.
//!
//! The library side of `examples/parity.rs --module graph_head`: the weights file holds the
//! reference's `graph_embed.*` tensors (other keys are ignored, so a whole D3G state dict
//! works), the inputs file holds `hs` `(L, B, N, F0)`, and the output file receives
//! `edge_logits` `(L, B, N, N)` computed in eval mode, in the dtype of `hs` (f64 stays f64,
//! anything else runs in f32). Dimensions, layer count, LayerNorm use and the `concat` edge
//! mode are inferred from the weights; `sum`, `diff` and `mul` have identical shapes, so
//! those need `edge_init`. Files are read and written through [`crate::weights`].

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

use super::{EdgeInit, GraphHead, GraphHeadConfig};
use crate::error::{ModelError, Result};
use crate::weights::{read_tensors, save_tensors};

/// State-dict prefix of the head.
pub const PREFIX: &str = "graph_embed";

/// What to run (the example's command line).
#[derive(Debug, Clone)]
pub struct ParityArgs {
    /// Attention heads S (not recoverable from the weights).
    pub heads: usize,
    /// Safetensors file with the `graph_embed.*` tensors.
    pub weights: PathBuf,
    /// Safetensors file with `hs`.
    pub inputs: PathBuf,
    /// Output safetensors file (`edge_logits`), written atomically.
    pub out: PathBuf,
    /// Edge initialisation; inferred when `None` (only `concat` can be).
    pub edge_init: Option<EdgeInit>,
}

/// What was run.
#[derive(Debug, Clone)]
pub struct ParityReport {
    /// The configuration inferred from the weights.
    pub config: GraphHeadConfig,
    /// Shape of `edge_logits`.
    pub output_shape: Vec<usize>,
}

fn state_dict_error(path: &Path, details: String) -> ModelError {
    ModelError::StateDict {
        path: path.to_path_buf(),
        details,
    }
}

/// Infers the head's configuration from its tensors (keys relative to `graph_embed.`).
pub fn infer_config(
    weights: &HashMap<String, Tensor>,
    heads: usize,
    edge_init: Option<EdgeInit>,
    path: &Path,
) -> Result<GraphHeadConfig> {
    let get = |name: &str| {
        weights
            .get(name)
            .ok_or_else(|| state_dict_error(path, format!(" missing tensor {PREFIX}.{name}")))
    };
    let matrix = |name: &str| -> Result<(usize, usize)> {
        let t = get(name)?;
        match *t.dims() {
            [r, c] => Ok((r, c)),
            ref d => Err(state_dict_error(
                path,
                format!(" tensor {PREFIX}.{name} has shape {d:?}, expected rank 2"),
            )),
        }
    };
    let (hidden_dim, in_dim) = matrix("proj_node_input.weight")?;
    let (fe, _) = matrix("proj_e1.weight")?;
    let edge_init = match edge_init {
        Some(mode) => mode,
        None if 2 * fe == hidden_dim => EdgeInit::Concat,
        None => {
            return Err(state_dict_error(
                path,
                format!(
                    " proj_e1 has {fe} outputs for hidden_dim {hidden_dim}: sum, diff and mul cannot be told apart \
                     from the weights, pass the edge initialisation explicitly"
                ),
            ))
        }
    };
    let layer_key = |l: usize| format!("graph_transformer_layers.{l}.attention.Q.weight");
    let num_layers = (0..)
        .take_while(|&l| weights.contains_key(&layer_key(l)))
        .count();
    let layer_norm =
        num_layers == 0 || weights.contains_key("graph_transformer_layers.0.norm1_h.weight");
    let cfg = GraphHeadConfig {
        in_dim,
        hidden_dim,
        num_heads: heads,
        num_layers,
        edge_init,
        layer_norm,
        dropout: 0.0,
        pair_features: Default::default(),
    };
    cfg.validate()?;
    Ok(cfg)
}

/// Compares the file's tensors with the parameters `cfg` implies; all missing, unexpected
/// and mis-shaped tensors are reported together, by full name.
pub fn check_keys(
    weights: &HashMap<String, Tensor>,
    cfg: &GraphHeadConfig,
    path: &Path,
) -> Result<()> {
    let vm = VarMap::new();
    GraphHead::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
    let expected: HashMap<String, Vec<usize>> = vm
        .data()
        .lock()
        .map_err(|_| state_dict_error(path, " internal: poisoned parameter map".into()))?
        .iter()
        .map(|(k, v)| (k.clone(), v.dims().to_vec()))
        .collect();
    let mut problems = Vec::new();
    let mut names: Vec<&String> = expected.keys().collect();
    names.sort();
    for name in names {
        match weights.get(name) {
            None => problems.push(format!("\n  missing: {PREFIX}.{name}")),
            Some(t) if t.dims() != expected[name].as_slice() => problems.push(format!(
                "\n  shape mismatch: {PREFIX}.{name}: file {:?}, model {:?}",
                t.dims(),
                expected[name]
            )),
            Some(_) => {}
        }
    }
    let mut extra: Vec<&String> = weights
        .keys()
        .filter(|k| !expected.contains_key(*k))
        .collect();
    extra.sort();
    problems.extend(
        extra
            .into_iter()
            .map(|k| format!("\n  unexpected: {PREFIX}.{k}")),
    );
    if problems.is_empty() {
        Ok(())
    } else {
        Err(state_dict_error(path, problems.concat()))
    }
}

/// Loads the weights and `hs`, runs the head in eval mode and writes `edge_logits`.
pub fn run(args: &ParityArgs) -> Result<ParityReport> {
    let all = read_tensors(&args.weights)?;
    let prefix = format!("{PREFIX}.");
    let weights: HashMap<String, Tensor> = all
        .into_iter()
        .filter_map(|(k, v)| k.strip_prefix(&prefix).map(|s| (s.to_string(), v)))
        .collect();
    if weights.is_empty() {
        return Err(state_dict_error(
            &args.weights,
            format!(" no tensor starts with {prefix}"),
        ));
    }
    let cfg = infer_config(&weights, args.heads, args.edge_init, &args.weights)?;
    check_keys(&weights, &cfg, &args.weights)?;

    let inputs = read_tensors(&args.inputs)?;
    let bad_input = |reason: String| ModelError::Safetensors {
        path: args.inputs.clone(),
        reason,
    };
    let hs = inputs
        .get("hs")
        .ok_or_else(|| bad_input("no tensor named hs".into()))?;
    if hs.rank() != 4 {
        return Err(bad_input(format!(
            "tensor hs has shape {:?}, expected rank 4 (L, B, N, F0)",
            hs.dims()
        )));
    }
    if hs.dim(3)? != cfg.in_dim {
        return Err(bad_input(format!(
            "tensor hs has width {} but the weights expect F0 = {}",
            hs.dim(3)?,
            cfg.in_dim
        )));
    }
    if !all_finite(hs)? {
        return Err(bad_input(
            "tensor hs contains NaN or infinite values".into(),
        ));
    }
    let mut names: Vec<&String> = weights.keys().collect();
    names.sort();
    if let Some(name) = names
        .into_iter()
        .find(|k| !all_finite(&weights[*k]).unwrap_or(false))
    {
        return Err(state_dict_error(
            &args.weights,
            format!(" tensor {PREFIX}.{name} contains NaN or infinite values"),
        ));
    }
    let dtype = if hs.dtype() == DType::F64 {
        DType::F64
    } else {
        DType::F32
    };
    let hs = hs.to_dtype(dtype)?;
    let weights = weights
        .into_iter()
        .map(|(k, v)| Ok((k, v.to_dtype(dtype)?)))
        .collect::<Result<HashMap<_, _>>>()?;
    let head = GraphHead::new(&cfg, VarBuilder::from_tensors(weights, dtype, &Device::Cpu))?;
    let logits = head.forward(&hs, false)?;
    let output_shape = logits.dims().to_vec();
    let out = BTreeMap::from([("edge_logits".to_string(), logits)]);
    save_tensors(&out, &args.out)?;
    Ok(ParityReport {
        config: cfg,
        output_shape,
    })
}

fn all_finite(t: &Tensor) -> Result<bool> {
    let v = t.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
    Ok(v.iter().all(|x| x.is_finite()))
}
