//! TEMPORARY timing probe (deleted before hand-off).
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use d3g_model::graph_head::{EdgeInit, GraphHeadConfig, GraphTransformerLayer};
use std::time::Instant;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn stat() -> (f64, u64) {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap();
    let f: Vec<&str> = s.rsplit(')').next().unwrap().split_whitespace().collect();
    let minflt: u64 = f[7].parse().unwrap();
    let ut: f64 = f[11].parse().unwrap();
    let st: f64 = f[12].parse().unwrap();
    ((ut + st) / 100.0, minflt)
}

#[test]
#[ignore]
fn probe() {
    let dev = Device::Cpu;
    let cfg = GraphHeadConfig {
        in_dim: 256,
        hidden_dim: 256,
        num_heads: 2,
        num_layers: 1,
        edge_init: EdgeInit::Concat,
        layer_norm: true,
        dropout: 0.0,
    };
    let vm = VarMap::new();
    let layer =
        GraphTransformerLayer::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    let h = Tensor::rand(0f32, 1.0, (8, 100, 256), &dev).unwrap();
    let e = Tensor::rand(0f32, 1.0, (8, 100, 100, 256), &dev).unwrap();
    for it in 0..4 {
        let (c0, f0) = stat();
        let t0 = Instant::now();
        let (ho, eo) = layer.forward(&h, &e, true).unwrap();
        let t1 = t0.elapsed().as_secs_f64();
        let (c1, f1) = stat();
        let loss = (ho.sum_all().unwrap() + eo.sum_all().unwrap()).unwrap();
        let g = loss.backward().unwrap();
        drop((g, loss, ho, eo));
        let t2 = t0.elapsed().as_secs_f64();
        let (c2, f2) = stat();
        let hwm = std::fs::read_to_string("/proc/self/status")
            .unwrap()
            .lines()
            .find(|l| l.starts_with("VmHWM"))
            .unwrap()
            .to_string();
        eprintln!("it {it}: fwd wall {t1:.3}s cpu {:.2}s faults {} | fwd+bwd wall {t2:.3}s cpu {:.2}s faults {} | {hwm}", c1 - c0, f1 - f0, c2 - c0, f2 - f0);
    }
}
