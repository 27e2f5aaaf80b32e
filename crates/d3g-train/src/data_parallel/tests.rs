use super::*;
use crate::phases::lr_of;
use crate::replicas::Replicas;
use crate::share::tests::sample;
use crate::share::ShareSpec;

fn values(varmap: &VarMap) -> Vec<(String, Vec<u32>)> {
    host_copy(varmap)
        .unwrap()
        .into_iter()
        .map(|(k, t)| {
            let bits = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            (k, bits.into_iter().map(f32::to_bits).collect())
        })
        .collect()
}

/// Three steps (phase 1, 1, 2) of `cfg` with the shared-weight replicas.
fn with_replicas(cfg: &TrainConfig, batches: &[Vec<Sample>]) -> (Vec<f32>, VarMap) {
    let (model, varmap) = build_model(cfg, &Device::Cpu).unwrap();
    let mut optim = adamw(cfg, &varmap);
    let replicas = Replicas::new(cfg.workers).unwrap();
    let mut totals = Vec::new();
    for (step, (batch, phase)) in batches.iter().zip([1u8, 1, 2]).enumerate() {
        let crit = criterion(cfg, phase).unwrap();
        let params = optim.params().to_vec();
        let g = replicas
            .gradients(
                &model,
                &crit,
                batch,
                ShareSpec::new(cfg, step as u64, phase, 1.0),
                &params,
            )
            .unwrap();
        let clip = (cfg.clip_max_norm > 0.0).then_some(cfg.clip_max_norm);
        optim
            .step(&g.grads, |n| lr_of(cfg, step as u64, n), clip)
            .unwrap();
        totals.push(g.loss.total);
    }
    (totals, varmap)
}

/// The same three steps on `devices`.
fn with_devices(
    cfg: &TrainConfig,
    batches: &[Vec<Sample>],
    devices: &[Device],
) -> (Vec<f32>, VarMap) {
    let (model, varmap) = build_model(cfg, &devices[0]).unwrap();
    let mut optim = adamw(cfg, &varmap);
    let mut dp = DataParallel::new(cfg, devices, &varmap, &optim).unwrap();
    let mut totals = Vec::new();
    for (step, (batch, phase)) in batches.iter().zip([1u8, 1, 2]).enumerate() {
        let crit = criterion(cfg, phase).unwrap();
        let (loss, _) = dp
            .step(
                (&model, &varmap),
                &mut optim,
                &crit,
                batch.clone(),
                (step as u64, phase),
                1.0,
            )
            .unwrap();
        totals.push(loss.total);
    }
    (totals, varmap)
}

fn tiny(workers: usize) -> (TrainConfig, Vec<Vec<Sample>>) {
    let mut cfg = TrainConfig::preset("tiny").unwrap();
    cfg.workers = workers;
    let size = cfg.model.detr.image_size;
    let batches = (0..3)
        .map(|b| (0..3).map(|i| sample(10 * b + i, size)).collect())
        .collect();
    (cfg, batches)
}

/// Two CPU workers with their own weights (the stand-in for two GPUs), one CPU worker
/// running both shares in turn, and the shared-weight replicas all take the same steps,
/// bit for bit: the device count does not change the maths.
#[test]
fn one_or_two_devices_take_the_replicas_steps_bit_for_bit() {
    let (cfg, batches) = tiny(2);
    let (want_loss, want) = with_replicas(&cfg, &batches);
    let cpu = Device::Cpu;
    for devices in [vec![cpu.clone(), cpu.clone()], vec![cpu.clone()]] {
        let (loss, got) = with_devices(&cfg, &batches, &devices);
        assert_eq!(loss, want_loss, "{} devices", devices.len());
        assert!(
            values(&got) == values(&want),
            "{} devices: weights differ",
            devices.len()
        );
    }
}

/// Three shares on two devices (two on the first, one on the second) equal the
/// three-replica step up to the order of the final additions.
#[test]
fn uneven_deals_equal_the_replicas_up_to_reduction_order() {
    let (cfg, batches) = tiny(3);
    let (want_loss, want) = with_replicas(&cfg, &batches);
    let (loss, got) = with_devices(&cfg, &batches, &[Device::Cpu, Device::Cpu]);
    for (a, b) in loss.iter().zip(&want_loss) {
        assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "loss {a} vs {b}");
    }
    let (got, want) = (host_copy(&got).unwrap(), host_copy(&want).unwrap());
    for ((name, a), (_, b)) in got.iter().zip(&want) {
        let err = (a - b).unwrap().abs().unwrap().max_all().unwrap();
        let err = err.to_scalar::<f32>().unwrap();
        assert!(err <= 1e-5, "{name}: off by {err}");
    }
}

/// A share that cannot be collated (a 4-plane image in an RGB batch) fails its worker;
/// the step reports that worker's error and nobody hangs; the group is shut down.
#[test]
fn a_failing_worker_fails_the_step_without_hanging() {
    let (cfg, mut batches) = tiny(2);
    let size = cfg.model.detr.image_size;
    let bad = &mut batches[0][2];
    bad.image = vec![0.0; 4 * size * size];
    bad.depth = None;
    let devices = [Device::Cpu, Device::Cpu];
    let (model, varmap) = build_model(&cfg, &Device::Cpu).unwrap();
    let mut optim = adamw(&cfg, &varmap);
    let mut dp = DataParallel::new(&cfg, &devices, &varmap, &optim).unwrap();
    let crit = criterion(&cfg, 1).unwrap();
    // The first share's forward pass may move batch-norm running statistics; the
    // parameters must not move.
    let trainable = |v: Vec<(String, Vec<u32>)>| -> Vec<(String, Vec<u32>)> {
        v.into_iter()
            .filter(|(k, _)| crate::optim::is_trainable(k))
            .collect()
    };
    let before = trainable(values(&varmap));
    let err = dp
        .step(
            (&model, &varmap),
            &mut optim,
            &crit,
            batches[0].clone(),
            (0, 1),
            1.0,
        )
        .expect_err("the bad share fails the step");
    assert!(
        matches!(err, TrainError::Worker { rank: 1, .. }),
        "the failing rank is named: {err}"
    );
    assert!(
        trainable(values(&varmap)) == before,
        "no rank applied a step"
    );
    drop(dp);
}

#[cfg(feature = "cuda")]
mod gpu;
