//! The largest runs `d3g-train` accepts. The batch size and the thread and worker counts
//! come from flags or a TOML file, and each sets aside memory (a batch's stacked input) or
//! operating-system threads (one kernel pool per replica) in proportion to it; they are
//! checked in [`TrainConfig::validate`](crate::TrainConfig::validate) before anything is
//! built, and the error names the limit and its value. The values and reasons are repeated
//! in docs/ARCHITECTURE.md ("Limits").

/// Most images per step (`batch_size`) and per evaluation batch (`eval_batch_size`):
/// 1024, far beyond what one step can compute on one machine (the presets use 4 to 16).
pub const MAX_BATCH_SIZE: usize = 1024;

/// Most input values of one batch, `batch_size × input planes × image_size²`: 2²⁸ (1 GiB
/// in f32) for the stacked input alone, before any activation.
pub const MAX_BATCH_VALUES: u64 = 1 << 28;

/// Most matrix-kernel threads (`threads`, `--threads`): 512. Each is an operating-system
/// thread with its own stack; thousands exhaust a process's thread or memory limits, and
/// no single machine d3g runs on has that many cores.
pub const MAX_THREADS: usize = 512;

/// Most data-parallel replicas (`workers`, `--workers`): each runs on at least one thread
/// of its own, so the bound is [`MAX_THREADS`].
pub const MAX_WORKERS: usize = MAX_THREADS;

/// `Err(problem)` when `threads` is 0 or above [`MAX_THREADS`]; the problem names the limit.
pub fn check_threads(threads: usize) -> Result<(), String> {
    match threads {
        0 => Err("threads must be at least 1".into()),
        n if n > MAX_THREADS => Err(format!(
            "threads {n} exceeds the limit of {MAX_THREADS} threads (MAX_THREADS)"
        )),
        _ => Ok(()),
    }
}

/// `Err(problem)` when `batch_size` is 0 or above [`MAX_BATCH_SIZE`].
pub fn check_batch_size(batch_size: usize) -> Result<(), String> {
    match batch_size {
        0 => Err("a batch holds at least one image".into()),
        n if n > MAX_BATCH_SIZE => Err(format!(
            "batch size {n} exceeds the limit of {MAX_BATCH_SIZE} images (MAX_BATCH_SIZE)"
        )),
        _ => Ok(()),
    }
}
