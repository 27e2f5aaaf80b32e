//! Run the D3G graph head on tensors from safetensors files, to compare with PyTorch.
//!
//! ```text
//! cargo run --release -p d3g-model --example parity -- --module graph_head --heads 2 \
//!     --weights W.safetensors --inputs I.safetensors --out O.safetensors
//! ```
//!
//! `W` holds the reference's `graph_embed.*` tensors (a whole D3G state dict works too;
//! other keys are ignored), `I` holds `hs` `(L, B, N, F0)`, and `O` receives `edge_logits`
//! `(L, B, N, N)` (reference orientation, eval mode). Widths, layer count and LayerNorm are
//! inferred from `W`; `concat` edges are recognised from the `proj_e1` width, the `sum`,
//! `diff` and `mul` ablations need `--edge-init`. Missing, unexpected or mis-shaped tensors
//! are reported by name. An `f64` `hs` runs in f64.
//!
//! Producing `W` / `I` from the PyTorch reference (paolotron/D3G, in its environment) and
//! comparing `O`:
//!
//! ```python
//! import torch
//! from safetensors.torch import save_file, load_file
//! from models.detr_gheads import DenseGraphTransformerHead
//!
//! head = DenseGraphTransformerHead(num_layers=2, in_dim=256, hidden_dim=256,
//!                                  num_heads=2, edge_features="concat").eval()
//! save_file({f"graph_embed.{k}": v.contiguous() for k, v in head.state_dict().items()},
//!           "W.safetensors")
//! hs = torch.randn(6, 2, 100, 256)                    # L, B, N, F0
//! save_file({"hs": hs}, "I.safetensors")
//! # cargo run --release -p d3g-model --example parity -- --module graph_head --heads 2 \
//! #     --weights W.safetensors --inputs I.safetensors --out O.safetensors
//! with torch.no_grad():
//!     ref = head(hs)[..., 0]                          # L, B, N, N
//! ours = load_file("O.safetensors")["edge_logits"]
//! print("max |diff|:", (ref - ours).abs().max().item())  # ~1e-5 in f32
//! ```

use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::Parser;
use d3g_model::graph_head::parity::{self, ParityArgs};
use d3g_model::graph_head::EdgeInit;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Run one module of the model on safetensors inputs and write its outputs.
#[derive(Debug, Parser)]
struct Args {
    /// Module to run (only `graph_head` for now).
    #[arg(long)]
    module: String,
    /// Number of attention heads S of the graph transformer.
    #[arg(long)]
    heads: usize,
    /// Safetensors file with the `graph_embed.*` weights.
    #[arg(long)]
    weights: PathBuf,
    /// Safetensors file with `hs` (L, B, N, F0).
    #[arg(long)]
    inputs: PathBuf,
    /// Output safetensors file; receives `edge_logits` (L, B, N, N).
    #[arg(long)]
    out: PathBuf,
    /// Edge initialisation (concat, sum, diff, mul); inferred from the weights if omitted.
    #[arg(long)]
    edge_init: Option<String>,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    if args.module != "graph_head" {
        bail!(
            "unsupported --module {:?} (supported: graph_head)",
            args.module
        );
    }
    let edge_init = args
        .edge_init
        .as_deref()
        .map(str::parse::<EdgeInit>)
        .transpose()?;
    let report = parity::run(&ParityArgs {
        heads: args.heads,
        weights: args.weights,
        inputs: args.inputs,
        out: args.out.clone(),
        edge_init,
    })
    .context("graph head parity run failed")?;
    let c = &report.config;
    println!(
        "graph_head: F0={} F={} S={} layers={} edge_init={} layer_norm={} -> edge_logits {:?} in {}",
        c.in_dim,
        c.hidden_dim,
        c.num_heads,
        c.num_layers,
        c.edge_init.as_str(),
        c.layer_norm,
        report.output_shape,
        args.out.display()
    );
    Ok(())
}
