//! Terminal output of long jobs: an indicatif bar when stderr is a terminal, otherwise a log
//! line every 5 % of the job or every minute (with rate and ETA), as a job under nohup,
//! slurm or CI needs.

use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use d3g_data::Progress;
use indicatif::{ProgressBar, ProgressStyle};

/// A log line is written when the job advanced this fraction of its length…
const LOG_FRACTION: f64 = 0.05;
/// …or this much time passed since the last line.
const LOG_INTERVAL: Duration = Duration::from_secs(60);

/// [`Progress`] on stderr: a bar on a terminal, log lines elsewhere.
pub struct Terminal {
    tty: bool,
    job: Mutex<Option<Job>>,
}

struct Job {
    name: String,
    total: u64,
    first: u64,
    done: u64,
    started: Instant,
    logged: (Instant, u64),
    status: String,
    bar: Option<ProgressBar>,
}

impl Terminal {
    /// Draws a bar when stderr is a terminal, and writes log lines otherwise.
    pub fn stderr() -> Self {
        Self {
            tty: std::io::stderr().is_terminal(),
            job: Mutex::new(None),
        }
    }

    fn with_job(&self, f: impl FnOnce(&mut Job)) {
        if let Some(job) = self.job.lock().unwrap_or_else(|e| e.into_inner()).as_mut() {
            f(job);
        }
    }
}

impl Job {
    /// `train 420/4200 (10 %) 6.9 it/s ETA 9m07s p1 loss …`.
    fn line(&self) -> String {
        let secs = self.started.elapsed().as_secs_f64();
        let rate = (self.done - self.first) as f64 / secs.max(1e-9);
        let eta = if rate > 0.0 {
            format_duration((self.total - self.done.min(self.total)) as f64 / rate)
        } else {
            "?".to_string()
        };
        let pct = 100.0 * self.done as f64 / self.total.max(1) as f64;
        format!(
            "{} {}/{} ({pct:.0} %) {rate:.2} it/s ETA {eta} {}",
            self.name, self.done, self.total, self.status
        )
        .trim_end()
        .to_string()
    }

    fn log_due(&self) -> bool {
        let (at, done) = self.logged;
        let step = (LOG_FRACTION * self.total as f64).ceil().max(1.0) as u64;
        self.done >= done + step || at.elapsed() >= LOG_INTERVAL
    }
}

/// `1h02m`, `9m07s`, `42s`.
fn format_duration(secs: f64) -> String {
    let s = secs.round() as u64;
    match (s / 3600, s / 60 % 60, s % 60) {
        (0, 0, sec) => format!("{sec}s"),
        (0, min, sec) => format!("{min}m{sec:02}s"),
        (h, min, _) => format!("{h}h{min:02}m"),
    }
}

impl Progress for Terminal {
    fn start(&self, job: &str, total: u64, done: u64) {
        let bar = self.tty.then(|| {
            let style = ProgressStyle::with_template(
                "{prefix:>6} [{bar:30}] {pos}/{len} {per_sec} ETA {eta} {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> ");
            let bar = ProgressBar::new(total).with_style(style);
            bar.set_prefix(job.to_string());
            bar.set_position(done);
            bar
        });
        let now = Instant::now();
        *self.job.lock().unwrap_or_else(|e| e.into_inner()) = Some(Job {
            name: job.to_string(),
            total,
            first: done,
            done,
            started: now,
            logged: (now, done),
            status: String::new(),
            bar,
        });
    }

    fn update(&self, done: u64) {
        self.with_job(|job| {
            job.done = done;
            match &job.bar {
                Some(bar) => bar.set_position(done),
                None if job.log_due() => {
                    eprintln!("d3g: {}", job.line());
                    job.logged = (Instant::now(), done);
                }
                None => {}
            }
        });
    }

    fn status(&self, line: &str) {
        self.with_job(|job| {
            job.status = line.to_string();
            if let Some(bar) = &job.bar {
                bar.set_message(line.to_string());
            }
        });
    }

    fn finish(&self) {
        if let Some(job) = self.job.lock().unwrap_or_else(|e| e.into_inner()).take() {
            match &job.bar {
                Some(bar) => bar.finish_and_clear(),
                None if job.done > job.logged.1 => eprintln!("d3g: {}", job.line()),
                None => {}
            }
        }
    }

    fn note(&self, text: &str) {
        let job = self.job.lock().unwrap_or_else(|e| e.into_inner());
        match job.as_ref().and_then(|j| j.bar.as_ref()) {
            Some(bar) => bar.suspend(|| eprintln!("d3g: {text}")),
            None => eprintln!("d3g: {text}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(total: u64, first: u64, done: u64) -> Job {
        let now = Instant::now();
        Job {
            name: "train".into(),
            total,
            first,
            done,
            started: now - Duration::from_secs(10),
            logged: (now, first),
            status: "p1 loss 1.000".into(),
            bar: None,
        }
    }

    #[test]
    fn log_lines_give_position_rate_and_eta() {
        // 100 of 1,000 steps in 10 s: 10 it/s, 90 s to go.
        let line = job(1000, 0, 100).line();
        assert!(line.starts_with("train 100/1000 (10 %) "), "{line}");
        assert!(
            line.contains("ETA 1m30s") && line.ends_with("p1 loss 1.000"),
            "{line}"
        );
        // A resumed job's rate counts only the steps done since it started.
        let line = job(1000, 900, 950).line();
        assert!(line.contains("ETA 10s"), "{line}");
    }

    #[test]
    fn a_line_is_due_every_five_percent() {
        assert!(!job(1000, 0, 49).log_due());
        assert!(job(1000, 0, 50).log_due());
        assert!(job(3, 0, 1).log_due());
        assert_eq!(format_duration(3725.0), "1h02m");
        assert_eq!(format_duration(42.4), "42s");
    }
}
