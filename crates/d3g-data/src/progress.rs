//! How long jobs (data generation, training, evaluation) report how far they are. The
//! libraries only call this trait; the `d3g` binary draws a bar on a terminal and writes log
//! lines otherwise, and a program embedding the libraries passes [`Silent`] or its own
//! reporter.

/// Receives the progress of one job at a time.
pub trait Progress: Send + Sync {
    /// A job named `job` (`"train"`, `"eval"`) of `total` units starts with `done` of them
    /// already done (a resumed run).
    fn start(&self, job: &str, total: u64, done: u64) {
        let _ = (job, total, done);
    }

    /// `done` units of the current job are done.
    fn update(&self, done: u64) {
        let _ = done;
    }

    /// A short status line of the current job (losses, learning rate).
    fn status(&self, line: &str) {
        let _ = line;
    }

    /// The current job ended (done or stopped).
    fn finish(&self) {}

    /// A note the user should read (weights that were widened or re-initialised, data
    /// being generated): printed by the binary, not part of any result.
    fn note(&self, text: &str) {
        let _ = text;
    }
}

/// Reports nothing.
#[derive(Debug, Clone, Copy, Default)]
pub struct Silent;

impl Progress for Silent {}
