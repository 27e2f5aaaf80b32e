//! The all-reduce that keeps data-parallel workers in step: each worker hands in one flat
//! f32 tensor (its part of the gradient sum) and gets back the element-wise sum over all
//! workers, identical on every worker.
//!
//! Two implementations:
//! - [`ThreadGroup`]: workers are threads of this process; the buffers meet in host memory
//!   and every member sums them in rank order, so the result does not depend on thread
//!   timing. It serves CPU workers (the stand-in for GPUs that the tests use) and GPUs of a
//!   build without NCCL (one device-to-host copy and back per step).
//! - `Nccl` (feature `nccl`): one NCCL communicator per GPU, created with
//!   `ncclCommInitRank` on the worker's own thread, all-reducing on the device's stream.
//!
//! A worker that fails still takes part in the step's all-reduce (with a buffer that says
//! so), so no other worker is left waiting; [`ThreadGroup`] members also release the others
//! when they are dropped mid-step (a panicking worker).

use std::sync::{Arc, Condvar, Mutex};

use candle_core::{Device, Tensor};

use crate::error::{Result, TrainError};

/// One worker's end of an all-reduce among `world_size` workers.
pub trait AllReduce: Send {
    /// This worker's rank, `0..world_size`.
    fn rank(&self) -> usize;
    /// Number of workers.
    fn world_size(&self) -> usize;
    /// The element-wise sum over all workers of `flat` (1-D, f32, the same length on every
    /// worker), on `flat`'s device. Blocks until every worker has handed in its buffer.
    fn sum(&mut self, flat: &Tensor) -> Result<Tensor>;
}

#[derive(Default)]
struct Round {
    /// Buffers handed in this round, by rank.
    slots: Vec<Option<Arc<Vec<f32>>>>,
    /// Members that have read the sum of this round.
    done: usize,
    /// Incremented when a round completes.
    generation: u64,
    /// The sum of the current round once every slot is filled.
    sum: Option<Arc<Vec<f32>>>,
    /// A member went away mid-run; every waiting and later call fails.
    aborted: bool,
    /// Members that have been dropped.
    left: Vec<bool>,
}

struct Shared {
    world: usize,
    round: Mutex<Round>,
    changed: Condvar,
}

/// A group of in-process workers that all-reduce through host memory (see the module
/// documentation). [`ThreadGroup::new`] returns one member per rank; move each to its
/// worker's thread.
pub struct ThreadGroup {
    rank: usize,
    shared: Arc<Shared>,
}

impl ThreadGroup {
    /// The `world` members of a new group, rank 0 first.
    pub fn new(world: usize) -> Vec<ThreadGroup> {
        let world = world.max(1);
        let shared = Arc::new(Shared {
            world,
            round: Mutex::new(Round {
                slots: vec![None; world],
                left: vec![false; world],
                ..Round::default()
            }),
            changed: Condvar::new(),
        });
        (0..world)
            .map(|rank| ThreadGroup {
                rank,
                shared: shared.clone(),
            })
            .collect()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Round> {
        // A member that panicked while holding the lock left nothing half-written that
        // matters: the group is aborted below in its Drop.
        self.shared
            .round
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Element-wise sum of the host buffers of all members, in rank order.
    pub fn sum_host(&self, values: Vec<f32>) -> Result<Arc<Vec<f32>>> {
        let stopped = || TrainError::WorkerStopped;
        let mut round = self.lock();
        // Wait until the previous round has been read by everyone.
        while round.slots[self.rank].is_some() && !round.aborted {
            round = self
                .shared
                .changed
                .wait(round)
                .unwrap_or_else(|p| p.into_inner());
        }
        if round.aborted || round.left.iter().any(|&l| l) {
            return Err(stopped());
        }
        let generation = round.generation;
        round.slots[self.rank] = Some(Arc::new(values));
        if round.slots.iter().all(Option::is_some) {
            let summed = {
                let mut slots = round.slots.iter().flatten();
                let mut acc = slots.next().expect("world is at least 1").as_ref().clone();
                let mut mismatch = None;
                for other in slots {
                    if other.len() != acc.len() {
                        mismatch = Some((acc.len(), other.len()));
                        break;
                    }
                    for (a, b) in acc.iter_mut().zip(other.iter()) {
                        *a += *b;
                    }
                }
                match mismatch {
                    None => Ok(acc),
                    Some(lens) => Err(lens),
                }
            };
            match summed {
                Ok(acc) => {
                    round.sum = Some(Arc::new(acc));
                    round.generation += 1;
                    self.shared.changed.notify_all();
                }
                Err((a, b)) => {
                    round.aborted = true;
                    self.shared.changed.notify_all();
                    return Err(TrainError::Batch(format!(
                        "all-reduce buffers differ in length ({a} and {b})"
                    )));
                }
            }
        }
        while round.generation == generation && !round.aborted {
            round = self
                .shared
                .changed
                .wait(round)
                .unwrap_or_else(|p| p.into_inner());
        }
        // A round that completed is read even if a member has left since.
        if round.generation == generation {
            return Err(stopped());
        }
        let sum = round.sum.clone().expect("set when the round completed");
        round.done += 1;
        if round.done == self.shared.world {
            round.done = 0;
            round.sum = None;
            round.slots.iter_mut().for_each(|s| *s = None);
            self.shared.changed.notify_all();
        }
        Ok(sum)
    }

    /// Releases every member waiting now or later with [`TrainError::WorkerStopped`].
    pub fn abort(&self) {
        let mut round = self.lock();
        round.aborted = true;
        self.shared.changed.notify_all();
    }
}

impl Drop for ThreadGroup {
    /// A member that goes away without a buffer in the current round (a worker that
    /// panicked or stopped early) will never hand one in: the group is aborted, so nobody
    /// waits for it. After the last round nobody waits, and this is harmless.
    fn drop(&mut self) {
        let mut round = self.lock();
        round.left[self.rank] = true;
        if round.slots[self.rank].is_none() {
            round.aborted = true;
            self.shared.changed.notify_all();
        }
    }
}

impl AllReduce for ThreadGroup {
    fn rank(&self) -> usize {
        self.rank
    }

    fn world_size(&self) -> usize {
        self.shared.world
    }

    fn sum(&mut self, flat: &Tensor) -> Result<Tensor> {
        if self.shared.world == 1 {
            return Ok(flat.clone());
        }
        let device: Device = flat.device().clone();
        let sum = self.sum_host(flat.to_vec1::<f32>()?)?;
        Ok(Tensor::from_slice(sum.as_slice(), sum.len(), &device)?)
    }
}

#[cfg(feature = "nccl")]
pub use nccl::Nccl;

#[cfg(feature = "nccl")]
mod nccl {
    //! NCCL all-reduce on the device's stream (cudarc's safe bindings).

    use candle_core::backend::BackendStorage;
    use candle_core::cuda_backend::cudarc::nccl::safe::{Comm, Id, ReduceOp};
    use candle_core::{CudaStorage, Device, Storage, Tensor};

    use super::AllReduce;
    use crate::error::{Result, TrainError};

    /// One GPU's member of an NCCL communicator.
    pub struct Nccl {
        comm: Comm,
        device: candle_core::CudaDevice,
    }

    // SAFETY: a communicator is used by one thread at a time (the worker that owns it);
    // NCCL allows a communicator to move between threads as long as calls on it do not
    // overlap, which `&mut self` guarantees.
    unsafe impl Send for Nccl {}

    /// A fresh NCCL unique id (rank 0 makes it; every member joins with it).
    pub fn unique_id() -> Result<Id> {
        Id::new().map_err(|e| TrainError::Collective(format!("ncclGetUniqueId: {e:?}")))
    }

    impl Nccl {
        /// Joins the communicator `id` as `rank` of `world` on `device` (blocks until all
        /// members have joined). Call it on the worker's own thread.
        pub fn join(device: &Device, rank: usize, world: usize, id: Id) -> Result<Self> {
            let device = device.as_cuda_device()?.clone();
            let comm = Comm::from_rank(device.cuda_stream(), rank, world, id)
                .map_err(|e| TrainError::Collective(format!("ncclCommInitRank: {e:?}")))?;
            Ok(Self { comm, device })
        }
    }

    impl AllReduce for Nccl {
        fn rank(&self) -> usize {
            self.comm.rank()
        }

        fn world_size(&self) -> usize {
            self.comm.world_size()
        }

        fn sum(&mut self, flat: &Tensor) -> Result<Tensor> {
            let flat = flat.contiguous()?;
            let n = flat.elem_count();
            let (storage, layout) = flat.storage_and_layout();
            let Storage::Cuda(cuda) = &*storage else {
                return Err(TrainError::Collective(
                    "NCCL all-reduce of a tensor that is not on a CUDA device".into(),
                ));
            };
            let src = cuda.as_cuda_slice::<f32>()?;
            let src = src.slice(layout.start_offset()..layout.start_offset() + n);
            let stream = self.device.cuda_stream();
            let mut dst = stream
                .alloc_zeros::<f32>(n)
                .map_err(|e| TrainError::Collective(format!("allocating {n} floats: {e:?}")))?;
            self.comm
                .all_reduce(&src, &mut dst, &ReduceOp::Sum)
                .map_err(|e| TrainError::Collective(format!("ncclAllReduce: {e:?}")))?;
            drop(storage);
            let out = CudaStorage::wrap_cuda_slice(dst, self.device.clone());
            debug_assert_eq!(out.dtype(), candle_core::DType::F32);
            Ok(Tensor::from_storage(
                Storage::Cuda(out),
                n,
                candle_core::op::BackpropOp::none(),
                false,
            ))
        }
    }
}

#[cfg(feature = "nccl")]
pub use nccl::unique_id;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_member_gets_the_rank_order_sum_every_round() {
        let members = ThreadGroup::new(3);
        let results: Vec<Vec<Vec<f32>>> = std::thread::scope(|scope| {
            let handles: Vec<_> = members
                .into_iter()
                .map(|mut m| {
                    scope.spawn(move || {
                        (0..5)
                            .map(|round| {
                                let r = m.rank() as f32;
                                let t = Tensor::new(&[r, 10.0 * r + round as f32], &Device::Cpu)
                                    .unwrap();
                                m.sum(&t).unwrap().to_vec1::<f32>().unwrap()
                            })
                            .collect()
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for per_rank in &results {
            for (round, v) in per_rank.iter().enumerate() {
                assert_eq!(v, &vec![3.0, 30.0 + 3.0 * round as f32]);
            }
        }
    }

    #[test]
    fn a_member_that_goes_away_releases_the_others() {
        let mut members = ThreadGroup::new(2);
        let quitter = members.pop().unwrap();
        let mut waiter = members.pop().unwrap();
        let got = std::thread::scope(|scope| {
            let h = scope.spawn(move || waiter.sum(&Tensor::new(&[1f32], &Device::Cpu).unwrap()));
            // The waiter's buffer is in; dropping the other member mid-round aborts it.
            while quitter.lock().slots[0].is_none() {
                std::thread::yield_now();
            }
            drop(quitter);
            h.join().unwrap()
        });
        assert!(matches!(got, Err(TrainError::WorkerStopped)), "{got:?}");
    }

    #[test]
    fn one_member_returns_its_own_buffer() {
        let mut only = ThreadGroup::new(1).pop().unwrap();
        let t = Tensor::new(&[1f32, -2.0], &Device::Cpu).unwrap();
        assert_eq!(
            only.sum(&t).unwrap().to_vec1::<f32>().unwrap(),
            vec![1.0, -2.0]
        );
    }
}
