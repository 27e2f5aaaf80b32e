//! CUDA against the CPU kernels, and CUDA timings (`--features cuda` builds only; every test
//! is `#[ignore]`d and needs a GPU). Run through `scripts/gpu-check.sh`, or
//! `cargo test --release -p d3g-model --features cuda --test gpu -- --ignored --nocapture`.
//!
//! On the GPU every custom op takes its candle-op path (`kernels::runs_fused` is false off
//! the CPU), so these tests compare the two implementations of each layer end to end.
#![cfg(feature = "cuda")]

use std::time::Instant;

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::config::D3gConfig;
use d3g_model::d3g::{D3g, D3gOutput, ForwardOptions};
use d3g_model::pool::{max_pool2d, MaxPool2dConfig};
use d3g_testkit::tensor::max_abs_diff;

fn cuda() -> Device {
    Device::new_cuda(0).expect("a CUDA device")
}

/// The model of `cfg` on `dev`, its variables by name.
fn build(cfg: &D3gConfig, dev: &Device) -> Result<(D3g, VarMap)> {
    let vm = VarMap::new();
    let model = D3g::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, dev))
        .map_err(candle_core::Error::wrap)?;
    Ok((model, vm))
}

/// Random weights (running variances positive), the same on both maps.
fn randomise(cpu: &VarMap, gpu: &VarMap) -> Result<()> {
    let (c, g) = (cpu.data().lock().unwrap(), gpu.data().lock().unwrap());
    for (name, var) in c.iter() {
        let t = if name.contains("running_var") {
            Tensor::rand(0.5f32, 1.5, var.dims(), &Device::Cpu)?
        } else {
            (Tensor::randn(0f32, 1.0, var.dims(), &Device::Cpu)? * 0.05)?
        };
        var.set(&t)?;
        g[name].set(&t.to_device(g[name].device())?)?;
    }
    Ok(())
}

/// Touches every output so that backward reaches every parameter.
fn surrogate_loss(out: &D3gOutput) -> Result<Tensor> {
    let mut terms = vec![
        out.detr.pred_logits.sqr()?.mean_all()?,
        out.detr.pred_boxes.mean_all()?,
    ];
    if let Some(g) = &out.graph_logits {
        terms.push(g.sqr()?.mean_all()?);
    }
    for (l, b) in &out.detr.aux_outputs {
        terms.push(l.sqr()?.mean_all()?);
        terms.push(b.mean_all()?);
    }
    Tensor::stack(&terms, 0)?.sum_all()
}

/// max |a − b| / max |b|.
fn rel_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    let a = a.to_device(&Device::Cpu)?.to_dtype(DType::F32)?;
    let b = b.to_device(&Device::Cpu)?.to_dtype(DType::F32)?;
    let diff = max_abs_diff(&a, &b) as f32;
    let scale = b.abs()?.max_all()?.to_scalar::<f32>()?;
    Ok(diff / scale.max(1e-6))
}

#[test]
#[ignore = "needs a CUDA device"]
fn gpu_padded_max_pool_matches_cpu() -> Result<()> {
    let x = Tensor::randn(0f32, 1.0, (2, 8, 33, 40), &Device::Cpu)?;
    let (xc, xg) = (
        Var::from_tensor(&x)?,
        Var::from_tensor(&x.to_device(&cuda())?)?,
    );
    let r = Tensor::rand(0.5f32, 1.0, (2, 8, 17, 20), &Device::Cpu)?;
    let cfg = MaxPool2dConfig::resnet_stem();
    let (yc, yg) = (max_pool2d(&xc, cfg)?, max_pool2d(&xg, cfg)?);
    assert_eq!(rel_diff(&yg, &yc)?, 0.0, "max pool values");
    let gc = (&yc * &r)?.sum_all()?.backward()?;
    let gg = (&yg * r.to_device(&cuda())?)?.sum_all()?.backward()?;
    let d = rel_diff(gg.get(&xg).unwrap(), gc.get(&xc).unwrap())?;
    assert!(d < 1e-6, "max pool gradient differs by {d}");
    Ok(())
}

/// The small model (every custom op: conv, batch norm, pool, fused linear / layer norm /
/// pair features / edge stream), train mode: outputs and every parameter's gradient.
#[test]
#[ignore = "needs a CUDA device"]
fn gpu_model_matches_cpu() -> Result<()> {
    model_matches_cpu(&D3gConfig::cpu_small())
}

/// The small D3G-Deformable with depth (the deformable sampling core's custom op and the
/// group norms too), the same check.
#[test]
#[ignore = "needs a CUDA device"]
fn gpu_deformable_model_matches_cpu() -> Result<()> {
    model_matches_cpu(&D3gConfig::cpu_small_deformable_rgbd())
}

/// `cfg` on the CPU and on the GPU with the same random weights, in train mode: outputs and
/// every parameter's gradient agree to 2e-3 (relative).
fn model_matches_cpu(cfg: &D3gConfig) -> Result<()> {
    let cfg = cfg.clone();
    let ((mc, vc), (mg, vg)) = (build(&cfg, &Device::Cpu)?, build(&cfg, &cuda())?);
    randomise(&vc, &vg)?;
    let s = cfg.detr.image_size;
    let x = Tensor::randn(0f32, 1.0, (2, cfg.input_channels(), s, s), &Device::Cpu)?;
    let (oc, og) = (
        mc.forward(&x, ForwardOptions::training())
            .map_err(candle_core::Error::wrap)?,
        mg.forward(&x.to_device(&cuda())?, ForwardOptions::training())
            .map_err(candle_core::Error::wrap)?,
    );
    let mut worst = vec![
        (
            "pred_logits".to_string(),
            rel_diff(&og.detr.pred_logits, &oc.detr.pred_logits)?,
        ),
        (
            "pred_boxes".to_string(),
            rel_diff(&og.detr.pred_boxes, &oc.detr.pred_boxes)?,
        ),
    ];
    if let (Some(a), Some(b)) = (&og.graph_logits, &oc.graph_logits) {
        worst.push(("graph_logits".to_string(), rel_diff(a, b)?));
    }
    let (gc, gg) = (
        surrogate_loss(&oc)?.backward()?,
        surrogate_loss(&og)?.backward()?,
    );
    let (c, g) = (vc.data().lock().unwrap(), vg.data().lock().unwrap());
    for (name, var) in c.iter() {
        if let (Some(a), Some(b)) = (gg.get(&g[name]), gc.get(var)) {
            worst.push((format!("grad {name}"), rel_diff(a, b)?));
        }
    }
    worst.sort_by(|a, b| b.1.total_cmp(&a.1));
    for (name, d) in worst.iter().take(8) {
        println!("CHECK {name} rel_diff {d:.2e}");
    }
    assert!(
        worst[0].1 < 2e-3,
        "{} differs from the CPU by {}",
        worst[0].0,
        worst[0].1
    );
    Ok(())
}

/// Median milliseconds of `f` over `n` runs after two warm-up runs.
fn time_ms(dev: &Device, n: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    for _ in 0..2 {
        f()?;
    }
    dev.synchronize()?;
    let mut ms = Vec::with_capacity(n);
    for _ in 0..n {
        let t0 = Instant::now();
        f()?;
        dev.synchronize()?;
        ms.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(f64::total_cmp);
    Ok(ms[n / 2])
}

/// `detr_r50` + graph head at 512²: inference at batch 1 and 8, and a training step (forward
/// + surrogate loss + backward, train mode) at batch 8. Lines `TIMING <what> <ms>`.
#[test]
#[ignore = "needs a CUDA device"]
fn gpu_detr_r50_timings() -> Result<()> {
    let dev = cuda();
    let cfg = D3gConfig::detr_r50();
    let (model, _vm) = build(&cfg, &dev)?;
    let s = cfg.detr.image_size;
    for b in [1, 8] {
        let x = Tensor::randn(0f32, 1.0, (b, 3, s, s), &dev)?;
        let ms = time_ms(&dev, 10, || {
            let out = model
                .forward(&x, ForwardOptions::inference())
                .map_err(candle_core::Error::wrap)?;
            out.detr.pred_boxes.to_device(&Device::Cpu)?;
            Ok(())
        })?;
        println!("TIMING detr_r50+graph_forward_B{b}_{s} {ms:.1}");
    }
    let x = Tensor::randn(0f32, 1.0, (8, 3, s, s), &dev)?;
    let ms = time_ms(&dev, 5, || {
        let out = model
            .forward(&x, ForwardOptions::training())
            .map_err(candle_core::Error::wrap)?;
        surrogate_loss(&out)?.backward()?;
        Ok(())
    })?;
    println!("TIMING detr_r50+graph_train_step_B8_{s} {ms:.1}");
    Ok(())
}
