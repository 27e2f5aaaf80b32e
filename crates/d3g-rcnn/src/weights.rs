//! Loading detectron2 weights by name ([`load_detectron2`]).
//!
//! A detectron2 checkpoint (the model-zoo `.pkl`, or a training `.pth`) becomes a safetensors
//! file of the same names with `scripts/convert_detectron2_to_safetensors.py`; this module
//! copies it into a `VarMap` built with detectron2's names ([`crate::backbone`]) through
//! [`d3g_model::weights::load_into`], which checks every key and shape and refuses
//! non-finite values. The defaults ([`Detectron2LoadOptions::detector`]) are those of the
//! relation baselines (baselines spec §5):
//!
//! - strict on the detector: a missing, unexpected or misshapen key is an error naming the
//!   file and the key;
//! - the class-specific predictors ([`CLASS_SPECIFIC_PREFIXES`]) keep their fresh
//!   initialisation when the class count differs (the detector is pretrained on 97 classes,
//!   the relation stage has 98), reported as `reinitialised`;
//! - the relation heads' parameters (given by the caller; the D3G code's are
//!   [`D3G_RELATION_HEAD_PREFIXES`]) may be absent: a detector checkpoint has none;
//! - an RGB stem weight widens into an RGB-D one (the depth plane starts at zero), reported
//!   as `widened`.

use std::path::Path;

use candle_nn::VarMap;
use d3g_model::weights::{load_into, LoadOptions, LoadReport};

use crate::backbone::STEM_WEIGHT_KEY;
use crate::error::Result;

/// detectron2's class-specific layers: the box predictor (`cls_score`: K + 1 outputs,
/// `bbox_pred`: 4K) and the mask predictor (K masks).
pub const CLASS_SPECIFIC_PREFIXES: [&str; 2] =
    ["roi_heads.box_predictor.", "roi_heads.mask_head.predictor."];

/// The parameters of the D3G code's relation heads, all inside its `StandardROIHeads`
/// subclasses: VMRN's `VMN_Head` (`relation_branch`, `relation_head`), GVMRN's `GraphHead`
/// (`conv_obj`, `conv_rel`) and GGNN's `GraphHeadGru` (`init_proj`, `gru_layer`, `cls_head`).
pub const D3G_RELATION_HEAD_PREFIXES: [&str; 7] = [
    "roi_heads.relation_branch.",
    "roi_heads.relation_head.",
    "roi_heads.conv_obj.",
    "roi_heads.conv_rel.",
    "roi_heads.init_proj.",
    "roi_heads.gru_layer.",
    "roi_heads.cls_head.",
];

/// How [`load_detectron2`] matches a converted detectron2 checkpoint against the model.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Detectron2LoadOptions {
    /// Fail on any missing (beyond `allow_missing_prefixes`), unexpected or misshapen key.
    pub strict: bool,
    /// Keys under these prefixes whose shape differs keep their fresh initialisation.
    pub reinit_prefixes: Vec<String>,
    /// Model keys under these prefixes may be absent from the file.
    pub allow_missing_prefixes: Vec<String>,
    /// Load an RGB stem weight into an RGB-D model's first three input planes (the fourth
    /// stays zero).
    pub widen_stem: bool,
}

impl Detectron2LoadOptions {
    /// A detector checkpoint into a detector with relation heads under `relation_prefixes`
    /// (e.g. [`D3G_RELATION_HEAD_PREFIXES`]): strict, class-specific predictors
    /// re-initialised on a class-count change, relation heads allowed missing, stem widened.
    pub fn detector(relation_prefixes: &[&str]) -> Self {
        Self {
            strict: true,
            reinit_prefixes: CLASS_SPECIFIC_PREFIXES.map(String::from).to_vec(),
            allow_missing_prefixes: relation_prefixes.iter().map(|p| p.to_string()).collect(),
            widen_stem: true,
        }
    }

    /// The same as [`d3g_model::weights::LoadOptions`].
    pub fn load_options(&self) -> LoadOptions {
        LoadOptions {
            strict: self.strict,
            reinit_prefixes: self.reinit_prefixes.clone(),
            allow_missing_prefixes: self.allow_missing_prefixes.clone(),
            widen_input_planes: match self.widen_stem {
                true => vec![STEM_WEIGHT_KEY.to_string()],
                false => Vec::new(),
            },
        }
    }
}

/// Copies the converted detectron2 checkpoint `path` (safetensors under detectron2's names)
/// into the matching variables of `varmap`, and reports what was loaded, missing,
/// unexpected, re-initialised and widened. In strict mode any other difference is an error
/// naming the file and every offending key, and no variable changes.
pub fn load_detectron2(
    varmap: &VarMap,
    path: &Path,
    opts: &Detectron2LoadOptions,
) -> Result<LoadReport> {
    Ok(load_into(varmap, path, &opts.load_options())?)
}
