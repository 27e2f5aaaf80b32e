//! The multi-device path on GPUs (builds with `--features cuda`; `scripts/gpu-check.sh` runs
//! these with `--ignored`).

use super::*;

fn cuda(n: usize) -> Option<Device> {
    Device::new_cuda(n).ok()
}

fn close(got: &[f32], want: &[f32], tol: f32, what: &str) {
    for (step, (a, b)) in got.iter().zip(want).enumerate() {
        assert!(
            (a - b).abs() <= tol * b.abs().max(1.0),
            "{what}: step {} loss {a} vs {b}",
            step + 1
        );
    }
}

/// One GPU takes the CPU's steps: the first loss (same weights) to 1e-4, the later ones
/// (after updates computed with other rounding) to 1e-2.
#[test]
#[ignore = "needs a CUDA device"]
fn one_gpu_takes_the_cpu_steps() {
    let gpu = cuda(0).expect("CUDA device 0");
    let (cfg, batches) = tiny(2);
    let (want, _) = with_replicas(&cfg, &batches);
    let (got, _) = with_devices(&cfg, &batches, &[gpu]);
    close(&got[..1], &want[..1], 1e-4, "first step");
    close(&got, &want, 1e-2, "later steps");
}

/// Two GPUs (the all-reduce between them: NCCL with feature `nccl`) take one GPU's steps.
#[test]
#[ignore = "needs two CUDA devices"]
fn two_gpus_take_one_gpus_steps() {
    let (Some(a), Some(b)) = (cuda(0), cuda(1)) else {
        eprintln!("SKIP two_gpus_take_one_gpus_steps: fewer than two CUDA devices");
        return;
    };
    let (cfg, batches) = tiny(2);
    let (one, _) = with_devices(&cfg, &batches, &[a.clone()]);
    let (two, _) = with_devices(&cfg, &batches, &[a, b]);
    close(&two, &one, 1e-4, "two GPUs");
}

/// NCCL's all-reduce with one rank returns the buffer; with two, the sum.
#[cfg(feature = "nccl")]
#[test]
#[ignore = "needs a CUDA device and libnccl"]
fn nccl_all_reduce_sums() {
    use crate::collective::{unique_id, Nccl};
    let gpu = cuda(0).expect("CUDA device 0");
    let id = unique_id().unwrap();
    let mut one = Nccl::join(&gpu, 0, 1, id).unwrap();
    let t = Tensor::new(&[1f32, -2.0, 3.5], &gpu).unwrap();
    let sum = one.sum(&t).unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(sum, vec![1.0, -2.0, 3.5]);
    let Some(second) = cuda(1) else {
        eprintln!("SKIP two-rank NCCL sum: fewer than two CUDA devices");
        return;
    };
    let id = unique_id().unwrap();
    let devices = [gpu, second];
    let sums: Vec<Vec<f32>> = std::thread::scope(|s| {
        let handles: Vec<_> = devices
            .iter()
            .enumerate()
            .map(|(rank, d)| {
                s.spawn(move || {
                    let mut comm = Nccl::join(d, rank, 2, id).unwrap();
                    let t = Tensor::new(&[rank as f32 + 1.0, 10.0], d).unwrap();
                    comm.sum(&t).unwrap().to_vec1::<f32>().unwrap()
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert_eq!(sums, vec![vec![3.0, 20.0], vec![3.0, 20.0]]);
}
