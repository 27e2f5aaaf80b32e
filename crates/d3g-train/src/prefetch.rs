//! The next step's batch is read and augmented on a thread of its own while the current
//! step computes, so the model (a GPU above all) does not wait for the data.
//!
//! The data stream is pure (`Dataset::get(index, aug_seed)` and a cloneable
//! [`DataOrder`](crate::data::DataOrder)), so a batch loaded ahead is exactly the batch the
//! step would have loaded itself; [`Prefetcher::get`] checks that it is the one asked for
//! and otherwise loads on the spot.

use std::sync::mpsc;
use std::sync::Arc;
use std::thread::JoinHandle;

use d3g_data::dataset::{Dataset, Sample};

use crate::data::aug_seed;
use crate::error::{Result, TrainError};

#[derive(Debug, Clone, PartialEq)]
struct Request {
    indices: Vec<usize>,
    step: u64,
}

/// A background loader of one batch at a time.
pub struct Prefetcher {
    dataset: Arc<Dataset>,
    seed: u64,
    requests: Option<mpsc::Sender<Request>>,
    loaded: mpsc::Receiver<(Request, Result<Vec<Sample>>)>,
    pending: Option<Request>,
    handle: Option<JoinHandle<()>>,
}

/// The samples at `indices` of `dataset`, augmented as for `step` of a run seeded `seed`.
pub fn load(dataset: &Dataset, seed: u64, indices: &[usize], step: u64) -> Result<Vec<Sample>> {
    indices
        .iter()
        .enumerate()
        .map(|(slot, &i)| Ok(dataset.get(i, aug_seed(seed, step, slot))?))
        .collect()
}

impl Prefetcher {
    /// A loader of `dataset` for a run seeded `seed` (starts its thread).
    pub fn new(dataset: Arc<Dataset>, seed: u64) -> Result<Self> {
        let (req_tx, req_rx) = mpsc::channel::<Request>();
        let (out_tx, out_rx) = mpsc::channel();
        let data = dataset.clone();
        let handle = std::thread::Builder::new()
            .name("d3g-prefetch".into())
            .spawn(move || {
                while let Ok(req) = req_rx.recv() {
                    let samples = load(&data, seed, &req.indices, req.step);
                    if out_tx.send((req, samples)).is_err() {
                        return;
                    }
                }
            })
            .map_err(|e| {
                TrainError::io("starting the data loader thread for", "the train split", e)
            })?;
        Ok(Self {
            dataset,
            seed,
            requests: Some(req_tx),
            loaded: out_rx,
            pending: None,
            handle: Some(handle),
        })
    }

    /// Starts loading `indices` for `step` in the background (replacing an earlier request
    /// that was never collected).
    pub fn request(&mut self, indices: Vec<usize>, step: u64) {
        self.collect_pending();
        let req = Request { indices, step };
        if let Some(tx) = &self.requests {
            if tx.send(req.clone()).is_ok() {
                self.pending = Some(req);
            }
        }
    }

    /// The samples at `indices` for `step`: the prefetched ones when they are what was
    /// requested, else loaded now.
    pub fn get(&mut self, indices: &[usize], step: u64) -> Result<Vec<Sample>> {
        let wanted = self
            .pending
            .as_ref()
            .is_some_and(|p| p.indices == indices && p.step == step);
        if wanted {
            self.pending = None;
            if let Ok((req, samples)) = self.loaded.recv() {
                if req.indices == indices && req.step == step {
                    return samples;
                }
            }
        } else {
            self.collect_pending();
        }
        load(&self.dataset, self.seed, indices, step)
    }

    /// Waits for and drops an outstanding request's result.
    fn collect_pending(&mut self) {
        if self.pending.take().is_some() {
            let _ = self.loaded.recv();
        }
    }
}

impl Drop for Prefetcher {
    fn drop(&mut self) {
        self.requests = None;
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}
