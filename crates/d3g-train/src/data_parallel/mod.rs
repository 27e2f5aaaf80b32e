//! Data-parallel training over devices (`d3g train --devices cuda:0,cuda:1,…`): one worker
//! per device, each with its own copy of the weights and of the AdamW state. Every step the
//! batch is cut into the configuration's `workers` shares (as [`Replicas`] cuts it), the
//! shares are dealt to the devices in contiguous runs, each device sums the share-weighted
//! gradients of its shares, one [`AllReduce`] adds the devices' sums, and every worker
//! applies the same AdamW step to its copy, so the copies stay identical.
//!
//! The shares, not the devices, define the maths: each share normalises its loss by its own
//! boxes and its batch norm by its own images (as unsynchronised multi-GPU DETR), and only
//! the first share moves the running statistics. The same configuration therefore gives
//! the same step on 1 device (its shares one after the other) as on N, up to the order of
//! the final additions; with one share per device, or every share on one device, it equals
//! [`Replicas`] bit for bit.
//!
//! Rank 0 is the caller's own model and optimizer (the trainer's, which it validates and
//! checkpoints); ranks 1.. run on their own threads. A worker that fails still joins the
//! step's all-reduce with a buffer that says so, so no device waits forever.
//!
//! [`Replicas`]: crate::replicas::Replicas

use std::sync::mpsc;
use std::thread::JoinHandle;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use d3g_data::dataset::Sample;
use d3g_loss::SetCriterion;
use d3g_model::batch_norm::without_running_stats;
use d3g_model::d3g::D3g;

use crate::collective::{AllReduce, ThreadGroup};
use crate::config::TrainConfig;
use crate::error::{Result, TrainError};
use crate::init::{adamw, build_model};
use crate::optim::{AdamW, StepStats};
use crate::phases::criterion;
use crate::precision::compute_model;
use crate::share::{combine_losses, share_gradients, split, ShareSpec, StepLoss};
use crate::update::optimizer_step;

/// One share of a step's batch as a worker receives it.
#[derive(Clone)]
struct Share {
    samples: Vec<Sample>,
    /// Share size over batch size.
    weight: f64,
    /// The batch's first share moves the batch-norm running statistics.
    first: bool,
}

/// Loss values of one share.
type ShareLoss = (f32, Vec<(String, f32)>);

struct Job {
    step: u64,
    phase: u8,
    loss_scale: f64,
    shares: Vec<Share>,
}

struct Worker {
    device: String,
    jobs: Option<mpsc::Sender<Job>>,
    results: mpsc::Receiver<Result<Vec<ShareLoss>>>,
    handle: Option<JoinHandle<()>>,
}

/// Workers on devices 1.. of a data-parallel run, and rank 0's end of the all-reduce.
pub struct DataParallel {
    cfg: TrainConfig,
    devices: Vec<String>,
    comm0: Box<dyn AllReduce>,
    pool0: Option<rayon::ThreadPool>,
    workers: Vec<Worker>,
}

/// The name of `device` as `--devices` spells it.
pub fn device_name(device: &Device) -> String {
    match device.location() {
        candle_core::DeviceLocation::Cpu => "cpu".to_string(),
        candle_core::DeviceLocation::Cuda { gpu_id } => format!("cuda:{gpu_id}"),
        candle_core::DeviceLocation::Metal { gpu_id } => format!("metal:{gpu_id}"),
    }
}

/// A thread pool for a CPU worker (the matrix-kernel threads divided among `cpu_workers`),
/// none for a GPU.
fn pool_for(device: &Device, rank: usize, cpu_workers: usize) -> Result<Option<rayon::ThreadPool>> {
    if !device.is_cpu() || cpu_workers <= 1 {
        return Ok(None);
    }
    let threads = (candle_core::utils::get_num_threads() / cpu_workers).max(1);
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(move |t| format!("d3g-rank{rank}-{t}"))
        .build()
        .map(Some)
        .map_err(TrainError::ThreadPool)
}

impl DataParallel {
    /// Starts one worker per device after the first (`devices[0]` is `model`'s). Each
    /// builds the model of `cfg` on its device and copies `varmap`'s values and `optim`'s
    /// state, so all copies start equal (a fresh run or a resumed one).
    pub fn new(
        cfg: &TrainConfig,
        devices: &[Device],
        varmap: &VarMap,
        optim: &AdamW,
    ) -> Result<Self> {
        if devices.is_empty() {
            return Err(TrainError::Config("no device to train on".into()));
        }
        let world = devices.len();
        if cfg.workers < world {
            return Err(TrainError::Config(format!(
                "{world} devices but {} shares per step (workers): every device needs at least one",
                cfg.workers
            )));
        }
        let names: Vec<String> = devices.iter().map(device_name).collect();
        let cpu_workers = devices.iter().filter(|d| d.is_cpu()).count();
        let mut comms = collectives(devices)?;
        let weights = host_copy(varmap)?;
        let state = optim.host_state()?;
        let comm0 = comms.remove(0);
        let mut workers = Vec::with_capacity(world - 1);
        for (i, comm) in comms.into_iter().enumerate() {
            let rank = i + 1;
            let device = devices[rank].clone();
            let (job_tx, job_rx) = mpsc::channel::<Job>();
            let (res_tx, res_rx) = mpsc::channel();
            let (cfg, weights, state) = (cfg.clone(), weights.clone(), state.clone());
            let pool = pool_for(&device, rank, cpu_workers)?;
            let handle = std::thread::Builder::new()
                .name(format!("d3g-rank{rank}"))
                .spawn(move || {
                    let run = move || {
                        // Join the all-reduce first (NCCL blocks until every rank has),
                        // then build the copy; the first answer says whether it is ready.
                        let ready = comm.open(&device, rank, world).and_then(|comm| {
                            let (model, varmap) = build_model(&cfg, &device)?;
                            set_from_host(&varmap, &weights)?;
                            let mut optim = adamw(&cfg, &varmap);
                            optim.set_host_state(&state)?;
                            let criteria = [criterion(&cfg, 1)?, criterion(&cfg, 2)?];
                            Ok((comm, (model, varmap), optim, criteria))
                        });
                        let (mut comm, model, mut optim, criteria) = match ready {
                            Ok(r) => r,
                            Err(e) => {
                                let _ = res_tx.send(Err(e));
                                return;
                            }
                        };
                        if res_tx.send(Ok(Vec::new())).is_err() {
                            return;
                        }
                        while let Ok(job) = job_rx.recv() {
                            let shares: Vec<_> = job.shares.iter().collect();
                            let out = rank_step(
                                (&model.0, &model.1),
                                &mut optim,
                                &criteria[job.phase as usize - 1],
                                comm.as_mut(),
                                &shares,
                                &cfg,
                                (job.step, job.phase),
                                job.loss_scale,
                            )
                            .map(|(losses, _)| losses);
                            if res_tx.send(out).is_err() {
                                return;
                            }
                        }
                    };
                    match pool {
                        Some(pool) => pool.install(run),
                        None => run(),
                    }
                })
                .map_err(|e| TrainError::io("starting a worker thread for", &names[rank], e))?;
            workers.push(Worker {
                device: names[rank].clone(),
                jobs: Some(job_tx),
                results: res_rx,
                handle: Some(handle),
            });
        }
        let comm0 = comm0
            .open(&devices[0], 0, world)
            .map_err(|e| worker_error(0, &names[0], e))?;
        for (i, w) in workers.iter().enumerate() {
            match w.results.recv() {
                Ok(Ok(_)) => {}
                Ok(Err(e)) => return Err(worker_error(i + 1, &w.device, e)),
                Err(_) => return Err(TrainError::ReplicaPanicked),
            }
        }
        Ok(Self {
            cfg: cfg.clone(),
            devices: names,
            comm0,
            pool0: pool_for(&devices[0], 0, cpu_workers)?,
            workers,
        })
    }

    /// Number of devices.
    pub fn world_size(&self) -> usize {
        self.devices.len()
    }

    /// One optimizer step on the batch `samples` (step `step`, 0-based, of phase `phase`): rank 0's
    /// part on `model` / `optim`, the other ranks' on theirs. Returns the batch's loss
    /// (share-weighted, as [`Replicas`](crate::replicas::Replicas)) and rank 0's step
    /// statistics.
    pub fn step(
        &mut self,
        model: (&D3g, &VarMap),
        optim: &mut AdamW,
        criterion: &SetCriterion,
        samples: Vec<Sample>,
        (step, phase): (u64, u8),
        loss_scale: f64,
    ) -> Result<(StepLoss, StepStats)> {
        let n = samples.len() as f64;
        let mut lens: Vec<usize> = split(&samples, self.cfg.workers)
            .iter()
            .map(|s| s.len())
            .collect();
        // The shares own their samples: cut from the back of the batch, then put in order.
        let mut rest = samples;
        let mut shares: Vec<Share> = Vec::with_capacity(lens.len());
        while let Some(len) = lens.pop() {
            let samples = rest.split_off(rest.len() - len);
            shares.push(Share {
                weight: len as f64 / n,
                first: lens.is_empty(),
                samples,
            });
        }
        shares.reverse();
        let weights: Vec<f64> = shares.iter().map(|s| s.weight).collect();
        let mut dealt = deal(shares, self.world_size()).into_iter();
        let own = dealt.next().unwrap_or_default();
        let mut sent = vec![false; self.workers.len()];
        for ((worker, shares), sent) in self.workers.iter().zip(dealt).zip(&mut sent) {
            if let Some(jobs) = &worker.jobs {
                *sent = jobs
                    .send(Job {
                        step,
                        phase,
                        loss_scale,
                        shares,
                    })
                    .is_ok();
            }
        }
        let own_refs: Vec<&Share> = own.iter().collect();
        let (cfg, comm0) = (&self.cfg, self.comm0.as_mut());
        let mut run = || {
            let at = (step, phase);
            rank_step(
                model, optim, criterion, comm0, &own_refs, cfg, at, loss_scale,
            )
        };
        let mine = match &self.pool0 {
            Some(pool) => pool.install(run),
            None => run(),
        };
        // Every worker's answer is collected before returning, so none is left mid-step. The
        // error reported is the first that is not "another worker stopped".
        let mut losses = Vec::new();
        let mut first_error: Option<(TrainError, bool)> = None;
        let mut note = |rank: usize, device: &str, e: TrainError| {
            let stopped = matches!(e, TrainError::WorkerStopped);
            if first_error
                .as_ref()
                .is_none_or(|(_, was_stopped)| *was_stopped && !stopped)
            {
                first_error = Some((worker_error(rank, device, e), stopped));
            }
        };
        let stats = match mine {
            Ok((l, stats)) => {
                losses.extend(l);
                Some(stats)
            }
            Err(e) => {
                note(0, &self.devices[0], e);
                None
            }
        };
        for (i, (worker, sent)) in self.workers.iter().zip(&sent).enumerate() {
            let answer = match sent {
                true => worker
                    .results
                    .recv()
                    .unwrap_or(Err(TrainError::ReplicaPanicked)),
                false => Err(TrainError::ReplicaPanicked),
            };
            match answer {
                Ok(l) => losses.extend(l),
                Err(e) => note(i + 1, &worker.device, e),
            }
        }
        match (first_error, stats) {
            (Some((e, _)), _) => Err(e),
            (None, Some(stats)) => {
                let (total, terms) = combine_losses(&losses, &weights);
                Ok((StepLoss { total, terms }, stats))
            }
            (None, None) => unreachable!("rank 0's error was noted"),
        }
    }
}

impl Drop for DataParallel {
    fn drop(&mut self) {
        for w in &mut self.workers {
            w.jobs = None;
        }
        for w in &mut self.workers {
            if let Some(h) = w.handle.take() {
                let _ = h.join();
            }
        }
    }
}

fn worker_error(rank: usize, device: &str, e: TrainError) -> TrainError {
    match e {
        TrainError::WorkerStopped => e,
        e => TrainError::Worker {
            rank,
            device: device.to_string(),
            source: Box::new(e),
        },
    }
}

/// `shares` in `world` contiguous runs of nearly equal length (possibly empty).
fn deal(shares: Vec<Share>, world: usize) -> Vec<Vec<Share>> {
    let (base, extra) = (shares.len() / world, shares.len() % world);
    let mut rest = shares.into_iter();
    (0..world)
        .map(|r| rest.by_ref().take(base + usize::from(r < extra)).collect())
        .collect()
}

/// How a rank's end of the all-reduce is made: a [`ThreadGroup`] member is made up front;
/// an NCCL communicator is joined on the worker's own thread.
enum Collective {
    Threads(ThreadGroup),
    #[cfg(feature = "nccl")]
    Nccl(candle_core::cuda_backend::cudarc::nccl::safe::Id),
}

impl Collective {
    fn open(self, _device: &Device, _rank: usize, _world: usize) -> Result<Box<dyn AllReduce>> {
        match self {
            Self::Threads(member) => Ok(Box::new(member)),
            #[cfg(feature = "nccl")]
            Self::Nccl(id) => Ok(Box::new(crate::collective::Nccl::join(
                _device, _rank, _world, id,
            )?)),
        }
    }
}

/// NCCL when every device is a GPU and the build has it; otherwise host memory.
fn collectives(devices: &[Device]) -> Result<Vec<Collective>> {
    #[cfg(feature = "nccl")]
    if devices.iter().all(Device::is_cuda) {
        let id = crate::collective::unique_id()?;
        return Ok(devices.iter().map(|_| Collective::Nccl(id)).collect());
    }
    Ok(ThreadGroup::new(devices.len())
        .into_iter()
        .map(Collective::Threads)
        .collect())
}

/// Every variable of `varmap`, copied to the host.
fn host_copy(varmap: &VarMap) -> Result<Vec<(String, Tensor)>> {
    let data = varmap.data().lock().expect("VarMap lock poisoned");
    let mut out: Vec<(String, Tensor)> = data
        .iter()
        .map(|(k, v)| Ok((k.clone(), v.as_tensor().to_device(&Device::Cpu)?)))
        .collect::<Result<_>>()?;
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

/// Sets every variable of `varmap` from `weights` (which must name each of them).
fn set_from_host(varmap: &VarMap, weights: &[(String, Tensor)]) -> Result<()> {
    let data = varmap.data().lock().expect("VarMap lock poisoned");
    if data.len() != weights.len() {
        return Err(TrainError::Batch(format!(
            "a worker's model has {} variables, rank 0's has {}",
            data.len(),
            weights.len()
        )));
    }
    for (name, value) in weights {
        let var = data
            .get(name)
            .ok_or_else(|| TrainError::Batch(format!("a worker's model has no variable {name}")))?;
        var.set(&value.to_device(var.device())?)?;
    }
    Ok(())
}

/// One rank's part of a step: the share-weighted gradient sum of `shares`, the all-reduce,
/// and the AdamW step on the summed gradients. Returns each share's loss.
#[allow(clippy::too_many_arguments)]
fn rank_step(
    (model, varmap): (&D3g, &VarMap),
    optim: &mut AdamW,
    criterion: &SetCriterion,
    comm: &mut dyn AllReduce,
    shares: &[&Share],
    cfg: &TrainConfig,
    (step, phase): (u64, u8),
    loss_scale: f64,
) -> Result<(Vec<ShareLoss>, StepStats)> {
    let spec = ShareSpec::new(cfg, step, phase, loss_scale);
    let compute = compute_model(cfg.dtype, model, varmap)?;
    let model = compute.as_ref().unwrap_or(model);
    let local = (|| {
        let mut losses = Vec::with_capacity(shares.len());
        let mut sum: Vec<Option<Tensor>> = vec![None; optim.params().len()];
        for share in shares {
            let run = || share_gradients(model, criterion, &share.samples, spec);
            let g = if share.first {
                run()?
            } else {
                without_running_stats(run)?
            };
            for ((_, var), acc) in optim.params().iter().zip(&mut sum) {
                if let Some(grad) = g.grads.get(var.as_tensor()) {
                    let grad = grad.affine(share.weight, 0.0)?;
                    *acc = Some(match acc.take() {
                        None => grad,
                        Some(s) => (s + grad)?,
                    });
                }
            }
            losses.push((g.loss.total, g.loss.terms));
        }
        Ok::<_, TrainError>((losses, sum))
    })();
    let device = model.device();
    // [failed, has-gradient flag per parameter, gradients…], the same length on every rank.
    let params = optim.params();
    let (flat, local) = match local {
        Ok((losses, sum)) => {
            let mut parts = Vec::with_capacity(params.len() + 1);
            let mut head = vec![0f32; 1 + params.len()];
            for (i, ((_, var), g)) in params.iter().zip(&sum).enumerate() {
                match g {
                    Some(g) => {
                        head[1 + i] = 1.0;
                        parts.push(g.to_dtype(DType::F32)?.flatten_all()?);
                    }
                    None => parts.push(Tensor::zeros(var.elem_count(), DType::F32, device)?),
                }
            }
            parts.insert(0, Tensor::from_vec(head, 1 + params.len(), device)?);
            (Tensor::cat(&parts, 0)?, Ok(losses))
        }
        Err(e) => {
            let len = 1 + params.len() + params.iter().map(|(_, v)| v.elem_count()).sum::<usize>();
            let mut flat = vec![0f32; len];
            flat[0] = 1.0;
            (Tensor::from_vec(flat, len, device)?, Err(e))
        }
    };
    let total = comm.sum(&flat)?;
    let head = total.narrow(0, 0, 1 + params.len())?.to_vec1::<f32>()?;
    let losses = local?;
    if head[0] > 0.0 {
        return Err(TrainError::WorkerStopped);
    }
    let mut grads = GradStore::default();
    let mut offset = 1 + params.len();
    for (i, (_, var)) in params.iter().enumerate() {
        let n = var.elem_count();
        if head[1 + i] > 0.0 {
            let g = total.narrow(0, offset, n)?.reshape(var.shape())?;
            grads.insert(var.as_tensor(), g.to_dtype(var.dtype())?);
        }
        offset += n;
    }
    // Every rank sees the same sums, so every rank skips the same steps.
    let stats = optimizer_step(cfg, optim, &mut grads, step, loss_scale)?;
    Ok((losses, stats))
}

#[cfg(test)]
mod tests;
