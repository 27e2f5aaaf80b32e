//! A training run that is killed (SIGKILL) again and again, each time continued with
//! `d3g train --resume`, ends with the bytes of an uninterrupted run: weights, optimizer
//! moments, data position, best-validation weights, test report and predictions, and no
//! other file left in its folder.
//!
//! The run is the `tiny` preset on the small synthetic data of the other CLI tests, 40
//! steps (both phases, a validation at the phase switch) with a checkpoint after every step,
//! so that most moments of a run are inside or right next to a checkpoint write. Each
//! process is killed after a pseudo-random delay from a fixed seed, drawn over its startup
//! and the next four steps as measured on the uninterrupted run, so the kills walk through
//! the whole run: startup, steps, checkpoint writes, the validation, the final evaluation.
//! One process in four is killed earlier if a checkpoint folder appears under its temporary
//! name, in the middle of that checkpoint's write. The first process of a run is killed
//! after it wrote `config.json` and before its first checkpoint is complete, so that a
//! resume without a checkpoint is part of every run. A process that ends before its kill is
//! not counted: its run is complete and is compared with the uninterrupted one, and while
//! fewer than [`MIN_KILLS`] kills landed, the next run starts in a new folder.
//!
//! After every kill the folder must be readable: `checkpoints/latest`, where present, names
//! a checkpoint whose state, weights and moments load, at a step no earlier than the one
//! before the kill; every line of `metrics.jsonl` is JSON.

use std::collections::BTreeSet;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant, SystemTime};

use candle_core::Device;

use crate::common;
use common::{d3g, ok};

const STEPS: u64 = 40;
const PHASE1: u64 = 24;
const MIN_KILLS: usize = 20;
/// Processes started in all, killed or not, before the test gives up.
const MAX_ATTEMPTS: usize = 400;

fn train_args(out: &Path) -> Vec<String> {
    let mut args: Vec<String> = [
        "train",
        "--preset",
        "tiny",
        "--steps",
        &STEPS.to_string(),
        "--phase1-steps",
        &PHASE1.to_string(),
        "--eval-every",
        "0",
        "--checkpoint-every",
        "1",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    args.push("--out".into());
    args.push(out.display().to_string());
    args
}

fn resume_args(dir: &Path) -> Vec<String> {
    vec!["train".into(), "--resume".into(), dir.display().to_string()]
}

/// A `d3g` process that is killed when dropped (a failing test leaves nothing running).
struct Proc {
    child: Option<Child>,
    stderr: PathBuf,
}

impl Proc {
    fn spawn(cache: &Path, args: &[String], stderr: &Path) -> Self {
        let child = Command::new(env!("CARGO_BIN_EXE_d3g"))
            .args(args)
            .env("D3G_CACHE", cache)
            .env("RAYON_NUM_THREADS", "1")
            .env("CANDLE_NUM_THREADS", "1")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(File::create(stderr).unwrap())
            .spawn()
            .expect("spawn d3g");
        Self {
            child: Some(child),
            stderr: stderr.to_path_buf(),
        }
    }

    fn child(&mut self) -> &mut Child {
        self.child.as_mut().unwrap()
    }

    /// Its exit status if it has ended.
    fn ended(&mut self) -> Option<ExitStatus> {
        self.child().try_wait().unwrap()
    }

    /// SIGKILL, then the exit status (which shows whether the signal or an exit came first).
    fn kill(mut self) -> ExitStatus {
        let mut child = self.child.take().unwrap();
        // Fails only when the process has been reaped already, which `wait` then reports.
        let _ = child.kill();
        child.wait().unwrap()
    }

    fn stderr(&self) -> String {
        std::fs::read_to_string(&self.stderr).unwrap_or_default()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// SplitMix64: the seeded delays.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn metrics_lines(run: &Path) -> usize {
    std::fs::read_to_string(run.join("metrics.jsonl")).map_or(0, |t| t.lines().count())
}

/// Timings of the uninterrupted run: seconds from `config.json` to the first logged step
/// (startup: model, data, one step), and seconds per step after that (step + checkpoint).
struct Timing {
    startup_s: f64,
    step_s: f64,
}

/// The uninterrupted run (it also generates the synthetic data into `cache`).
fn reference_run(cache: &Path, run: &Path, logs: &Path) -> Timing {
    let started = Instant::now();
    let mut proc = Proc::spawn(cache, &train_args(run), &logs.join("reference.log"));
    let (mut config_at, mut first_step_at) = (None, None);
    let status = loop {
        if let Some(status) = proc.ended() {
            break status;
        }
        if config_at.is_none() && run.join("config.json").is_file() {
            config_at = Some(started.elapsed());
        }
        if first_step_at.is_none() && metrics_lines(run) > 0 {
            first_step_at = Some(started.elapsed());
        }
        assert!(
            started.elapsed() < Duration::from_secs(300),
            "the uninterrupted run did not end"
        );
        std::thread::sleep(Duration::from_millis(2));
    };
    assert!(status.success(), "uninterrupted run:\n{}", proc.stderr());
    let elapsed: Vec<f64> = std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["kind"] == "step")
        .map(|v| v["elapsed_s"].as_f64().unwrap())
        .collect();
    assert_eq!(elapsed.len() as u64, STEPS);
    let step_s = (elapsed[elapsed.len() - 1] - elapsed[0]) / (STEPS - 1) as f64;
    let startup_s = match (config_at, first_step_at) {
        (Some(c), Some(f)) => f.saturating_sub(c).as_secs_f64(),
        _ => step_s,
    };
    Timing {
        startup_s: startup_s.clamp(0.02, 5.0),
        step_s: step_s.clamp(0.002, 2.0),
    }
}

/// Whether a checkpoint folder is being written: one under its temporary name, made at or
/// after `since` (an older one is what an earlier kill left, which the next write of that
/// step replaces).
fn checkpoint_in_progress(run: &Path, since: SystemTime) -> bool {
    std::fs::read_dir(run.join("checkpoints")).is_ok_and(|entries| {
        entries.filter_map(Result::ok).any(|e| {
            e.file_name().to_string_lossy().starts_with(".tmp-")
                && e.metadata()
                    .and_then(|m| m.modified())
                    .is_ok_and(|t| t >= since)
        })
    })
}

fn tensor_bits(path: &Path) -> Vec<(String, Vec<u32>)> {
    let tensors = candle_core::safetensors::load(path, &Device::Cpu)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut all: Vec<(String, Vec<u32>)> = tensors
        .into_iter()
        .map(|(name, t)| {
            let bits = t
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .map(|v| v.to_bits())
                .collect();
            (name, bits)
        })
        .collect();
    all.sort();
    all
}

/// The step of the checkpoint `latest` names, after checking that the checkpoint loads
/// (`None`: no checkpoint yet).
fn readable_checkpoint(run: &Path) -> Option<u64> {
    let ckpts = run.join("checkpoints");
    let name = std::fs::read_to_string(ckpts.join("latest")).ok()?;
    let dir = ckpts.join(name.trim());
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("state.json")).unwrap_or_else(|e| {
            panic!(
                "{}: latest names {name:?} without state.json: {e}",
                run.display()
            )
        }))
        .unwrap_or_else(|e| panic!("{}/state.json: {e}", dir.display()));
    let model = tensor_bits(&dir.join("model.safetensors"));
    assert!(!model.is_empty(), "{}: empty model", dir.display());
    let moments = tensor_bits(&dir.join("optim.safetensors"));
    assert!(!moments.is_empty(), "{}: empty moments", dir.display());
    let step = state["step"].as_u64().unwrap();
    assert_eq!(format!("step-{step:08}"), name.trim(), "{}", dir.display());
    Some(step)
}

fn assert_log_is_json(run: &Path) {
    let Ok(text) = std::fs::read_to_string(run.join("metrics.jsonl")) else {
        return;
    };
    for (i, line) in text.lines().enumerate() {
        if let Err(e) = serde_json::from_str::<serde_json::Value>(line) {
            panic!("{}/metrics.jsonl:{}: {e}: {line}", run.display(), i + 1);
        }
    }
}

/// Every file of `dir` and below, relative to it, except `metrics.jsonl` (a killed
/// process's steps stay logged, so a resumed run's log repeats steps).
fn files(dir: &Path) -> BTreeSet<PathBuf> {
    let mut out = BTreeSet::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.file_name().unwrap() != "metrics.jsonl" {
                out.insert(p.strip_prefix(dir).unwrap().to_path_buf());
            }
        }
    }
    out
}

fn without_elapsed(path: &Path) -> serde_json::Value {
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
    v.as_object_mut().unwrap().remove("elapsed_s");
    v
}

/// The completed run in `run` holds the same files as `reference`, with the same bytes
/// (wall time aside).
fn assert_same_run(reference: &Path, run: &Path) {
    let (want, got) = (files(reference), files(run));
    assert_eq!(
        want,
        got,
        "files of {} and {} differ (a temporary file left behind?)",
        reference.display(),
        run.display()
    );
    for rel in &want {
        let (a, b) = (reference.join(rel), run.join(rel));
        if rel.file_name().unwrap() == "state.json" {
            assert_eq!(without_elapsed(&a), without_elapsed(&b), "{}", b.display());
        } else if std::fs::read(&a).unwrap() != std::fs::read(&b).unwrap() {
            if rel.extension().is_some_and(|e| e == "safetensors") {
                for ((name, x), (_, y)) in tensor_bits(&a).iter().zip(tensor_bits(&b).iter()) {
                    assert_eq!(x, y, "tensor {name} of {} differs", b.display());
                }
            }
            panic!("{} differs from {}", b.display(), a.display());
        }
    }
}

#[cfg(unix)]
#[test]
fn a_run_killed_again_and_again_ends_bit_identical() {
    use std::os::unix::process::ExitStatusExt;

    let began = Instant::now();
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let logs = tmp.path().join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let reference = tmp.path().join("reference");
    let timing = reference_run(&cache, &reference, &logs);
    let reference_s = began.elapsed().as_secs_f64();
    // A process lives through its startup, then a step at a time: kill delays cover the
    // startup and the next four steps, so that many kills come before the process's first
    // step and a run takes a few dozen kills.
    let span_s = timing.startup_s + 4.0 * timing.step_s;

    let mut rng = Rng(0x6b69_6c6c_2d72_6573);
    let (mut kills, mut attempts, mut runs) = (0usize, 0usize, 0usize);
    let (mut in_checkpoint_write, mut before_first_checkpoint) = (0, 0);
    let mut without_progress = 0;
    let mut steps_at_kills = Vec::new();
    let mut last_step: Option<u64> = None;
    let mut run = PathBuf::new();
    let mut next: Option<Vec<String>> = None;
    loop {
        let args = match next.take() {
            Some(args) => args,
            None => {
                runs += 1;
                run = tmp.path().join(format!("run{runs}"));
                last_step = None;
                train_args(&run)
            }
        };
        assert!(
            attempts < MAX_ATTEMPTS,
            "{kills} kills in {attempts} attempts: the kills keep missing the run"
        );
        attempts += 1;
        let log = logs.join(format!("attempt{attempts}.log"));
        let spawned = SystemTime::now();
        let mut proc = Proc::spawn(&cache, &args, &log);
        // The first process of a run dies in its startup, after it wrote config.json and no
        // later than the start of its first checkpoint write, so that the next one resumes a
        // run without a checkpoint.
        let first = last_step.is_none() && !run.join("config.json").is_file();
        let wait_for_write = first || rng.next().is_multiple_of(4);
        let reach_s = if first {
            timing.startup_s / 2.0
        } else {
            span_s
        };
        let delay = Duration::from_secs_f64(rng.unit() * reach_s);
        let poll = Duration::from_micros(if wait_for_write { 200 } else { 1000 });
        while first && !run.join("config.json").is_file() && proc.ended().is_none() {
            std::thread::sleep(Duration::from_micros(200));
        }
        let t0 = Instant::now();
        while t0.elapsed() < delay && proc.ended().is_none() {
            if wait_for_write && checkpoint_in_progress(&run, spawned) {
                break;
            }
            std::thread::sleep(poll);
        }
        let status = proc.kill();
        if status.success() {
            // Ended before its kill: the run is complete.
            assert_same_run(&reference, &run);
            if kills >= MIN_KILLS {
                break;
            }
            continue;
        }
        assert_eq!(
            status.signal(),
            Some(9),
            "{args:?} failed before its kill:\n{}",
            std::fs::read_to_string(&log).unwrap()
        );
        kills += 1;
        in_checkpoint_write += usize::from(checkpoint_in_progress(&run, spawned));
        assert_log_is_json(&run);
        let step = readable_checkpoint(&run);
        assert!(
            step >= last_step,
            "{}: latest checkpoint went back from {last_step:?} to {step:?}",
            run.display()
        );
        before_first_checkpoint += usize::from(step.is_none());
        without_progress += usize::from(step == last_step);
        last_step = step;
        steps_at_kills.push(step.unwrap_or(0));
        next = Some(resume_args(&run));
    }
    println!(
        "{kills} kills in {attempts} processes over {runs} run(s) of {STEPS} steps: \
         {in_checkpoint_write} inside a checkpoint write, {without_progress} with no new \
         checkpoint since the kill before, {before_first_checkpoint} before a run's first \
         checkpoint; startup {:.3} s, {:.3} s per \
         step, uninterrupted run {reference_s:.1} s, whole test {:.1} s; latest checkpoint \
         after each kill: {steps_at_kills:?}",
        timing.startup_s,
        timing.step_s,
        began.elapsed().as_secs_f64()
    );
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        let target = to.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_dir(&p, &target);
        } else {
            std::fs::copy(&p, target).unwrap();
        }
    }
}

/// A run stopped before its first checkpoint (only `config.json` written) resumes from
/// step 0 and ends as the same run made in one go; a resume clears what kills leave in
/// `checkpoints/` (an unfinished checkpoint folder, an unfinished `latest`, more than
/// `keep_checkpoints` checkpoints).
#[test]
fn resume_starts_without_a_checkpoint_and_clears_what_kills_left() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let (one, two) = (tmp.path().join("one"), tmp.path().join("two"));
    let (one_s, two_s) = (one.to_str().unwrap(), two.to_str().unwrap());
    ok(d3g(
        &cache,
        &[
            "train",
            "--preset",
            "tiny",
            "--steps",
            "6",
            "--eval-every",
            "0",
            "--checkpoint-every",
            "3",
            "--out",
            one_s,
        ],
    ));
    std::fs::create_dir_all(&two).unwrap();
    std::fs::copy(one.join("config.json"), two.join("config.json")).unwrap();
    ok(d3g(&cache, &["train", "--resume", two_s]));
    assert_same_run(&one, &two);

    let ckpts = two.join("checkpoints");
    copy_dir(&ckpts.join("step-00000003"), &ckpts.join("step-00000002"));
    copy_dir(
        &ckpts.join("step-00000006"),
        &ckpts.join(".tmp-step-00000009"),
    );
    std::fs::write(ckpts.join("latest.tmp"), "step-0000").unwrap();
    ok(d3g(&cache, &["train", "--resume", two_s]));
    assert_same_run(&one, &two);
}
