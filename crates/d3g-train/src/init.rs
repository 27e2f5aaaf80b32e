//! Reproducible weight initialisation: a `VarBuilder` backend that creates the `VarMap`'s
//! variables from a seeded ChaCha stream instead of candle's unseedable CPU generator.
//!
//! Each variable draws from its own stream, seeded by (run seed, parameter name), so the
//! initial weights depend only on the seed and the architecture — two runs with the same
//! seed start bit-identical, which the resume test relies on.
//!
//! [`build_model`] and [`adamw`] make a run's fresh model and optimizer on any device.

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::init::{FanInOut, NormalOrUniform};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use d3g_model::backbone::zero_extra_input_planes;
use d3g_model::d3g::D3g;
use d3g_model::deformable::detector::reset_parameters;

use crate::config::TrainConfig;
use crate::error::Result;
use crate::optim::{AdamW, AdamWConfig};

/// FNV-1a of a name, mixed with the seed: the per-variable stream id.
pub fn stream_seed(seed: u64, name: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ seed.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

struct SeededVarMap {
    varmap: VarMap,
    seed: u64,
}

impl SeededVarMap {
    fn draw(&self, shape: &Shape, name: &str, init: Init) -> Vec<f32> {
        let n = shape.elem_count();
        let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(self.seed, name));
        let uniform = |rng: &mut ChaCha8Rng, lo: f64, up: f64| {
            (0..n).map(|_| rng.random_range(lo..up) as f32).collect()
        };
        let normal = |rng: &mut ChaCha8Rng, mean: f64, std: f64| {
            (0..n)
                .map(|_| {
                    // Box–Muller on two uniforms in (0, 1].
                    let u1: f64 = 1.0 - rng.random::<f64>();
                    let u2: f64 = rng.random::<f64>();
                    (mean + std * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos())
                        as f32
                })
                .collect()
        };
        match init {
            Init::Const(v) => vec![v as f32; n],
            Init::Uniform { lo, up } if up > lo => uniform(&mut rng, lo, up),
            Init::Uniform { lo, .. } => vec![lo as f32; n],
            Init::Randn { mean, stdev } => normal(&mut rng, mean, stdev),
            Init::Kaiming {
                dist,
                fan,
                non_linearity,
            } => {
                let fan = match fan {
                    FanInOut::FanIn => FanInOut::FanIn.for_shape(shape),
                    FanInOut::FanOut => FanInOut::FanOut.for_shape(shape),
                };
                let std = non_linearity.gain() / (fan.max(1) as f64).sqrt();
                match dist {
                    NormalOrUniform::Uniform => {
                        let bound = 3f64.sqrt() * std;
                        uniform(&mut rng, -bound, bound)
                    }
                    NormalOrUniform::Normal => normal(&mut rng, 0.0, std),
                }
            }
        }
    }
}

impl SimpleBackend for SeededVarMap {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut data = self.varmap.data().lock().expect("VarMap lock poisoned");
        if let Some(var) = data.get(name) {
            if var.shape() != &s {
                candle_core::bail!("shape mismatch on {name}: {s:?} <> {:?}", var.shape());
            }
            return Ok(var.as_tensor().clone());
        }
        let values = self.draw(&s, name, h);
        let tensor = Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?;
        let var = Var::from_tensor(&tensor)?;
        let out = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(out)
    }

    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let data = self.varmap.data().lock().expect("VarMap lock poisoned");
        match data.get(name) {
            Some(var) => Ok(var.as_tensor().clone()),
            None => candle_core::bail!(
                "no variable {name} (seeded VarMap cannot create without a shape)"
            ),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap
            .data()
            .lock()
            .expect("VarMap lock poisoned")
            .contains_key(name)
    }
}

/// A `VarBuilder` that fills `varmap` with variables drawn from seeded streams.
pub fn seeded_var_builder(varmap: &VarMap, seed: u64, device: &Device) -> VarBuilder<'static> {
    VarBuilder::from_backend(
        Box::new(SeededVarMap {
            varmap: varmap.clone(),
            seed,
        }),
        DType::F32,
        device.clone(),
    )
}

/// The model of `cfg` on `device` with its seeded initial weights; the depth planes of an
/// RGB-D stem start at zero, so the model starts as its RGB twin, and a Deformable
/// detector's sampling offsets and box head start as the reference initialises them.
pub fn build_model(cfg: &TrainConfig, device: &Device) -> Result<(D3g, VarMap)> {
    let varmap = VarMap::new();
    let vb = seeded_var_builder(&varmap, cfg.seed, device);
    let model = D3g::new(&cfg.model, vb)?;
    if cfg.model.detr.deformable.is_some() {
        reset_parameters(&cfg.model.detr, &varmap)?;
    }
    if cfg.model.input_channels() > 3 {
        let key = cfg.model.stem_weight_key();
        let stem = varmap.data().lock().expect("VarMap lock poisoned")[&key].clone();
        zero_extra_input_planes(&stem)?;
    }
    Ok((model, varmap))
}

/// The run's AdamW over the trainable variables of `varmap` (DETR's settings, the run's
/// weight decay), without moments.
pub fn adamw(cfg: &TrainConfig, varmap: &VarMap) -> AdamW {
    AdamW::new(
        varmap,
        AdamWConfig {
            weight_decay: cfg.weight_decay,
            ..AdamWConfig::detr()
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn build(seed: u64) -> VarMap {
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, seed, &Device::Cpu);
        vb.get_with_hints((4, 3), "a.weight", candle_nn::init::DEFAULT_KAIMING_NORMAL)
            .unwrap();
        vb.get_with_hints(
            (500,),
            "b",
            Init::Randn {
                mean: 1.0,
                stdev: 2.0,
            },
        )
        .unwrap();
        vb.get_with_hints((3,), "c", Init::Const(0.5)).unwrap();
        vm
    }

    fn values(vm: &VarMap, name: &str) -> Vec<f32> {
        vm.data().lock().unwrap()[name]
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    #[test]
    fn same_seed_same_weights_other_seed_differs() {
        let (a, b, c) = (build(3), build(3), build(4));
        assert_eq!(values(&a, "a.weight"), values(&b, "a.weight"));
        assert_eq!(values(&a, "b"), values(&b, "b"));
        assert_ne!(values(&a, "b"), values(&c, "b"));
        assert_eq!(values(&a, "c"), vec![0.5; 3]);
    }

    #[test]
    fn distributions_have_the_requested_moments() {
        let vm = build(9);
        let b = values(&vm, "b");
        let mean = b.iter().sum::<f32>() / b.len() as f32;
        let var = b.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / b.len() as f32;
        assert!((mean - 1.0).abs() < 0.25, "{mean}");
        assert!((var.sqrt() - 2.0).abs() < 0.25, "{}", var.sqrt());
    }
}
