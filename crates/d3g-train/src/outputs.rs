//! What a training run writes, checked against what it reads before it starts
//! ([`check_outputs`]; the rule is `d3g_fsio`'s, docs/outputs.md), and the two files of
//! `--export-demo NAME` ([`export_demo_paths`]).

use std::path::{Path, PathBuf};

use d3g_fsio::NamedPath;
use d3g_model::model_files::{card_path, latest_checkpoint};

use crate::config::TrainConfig;
use crate::error::{Result, TrainError};
use crate::json::read_json;
use crate::options::{Run, TrainOptions};
use crate::run_dir::RunDir;

/// The weights and the card `--export-demo NAME` writes: `NAME.safetensors` and `NAME.json`
/// (a `.safetensors` extension of `NAME` is taken off first, so `demo` and
/// `demo.safetensors` both give `demo.safetensors` and `demo.json`). A name ending in
/// `.json`, which names the card rather than the weights, and a name without a file name
/// (`out/`, `..`) are refused.
pub fn export_demo_paths(name: &Path) -> Result<(PathBuf, PathBuf)> {
    let refuse = |problem: &str| Err(TrainError::run(name, format!("--export-demo: {problem}")));
    if name.file_name().is_none() || name.as_os_str().to_string_lossy().ends_with('/') {
        return refuse("give a file name NAME, for NAME.safetensors and NAME.json");
    }
    let extension = name
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase());
    let stem = match extension.as_deref() {
        Some("safetensors") => name.with_extension(""),
        Some("json") => {
            return refuse(
                "the export is NAME.safetensors (the weights) and NAME.json (their card); a \
                 name ending in .json names the card, so weights and card would be one file: \
                 give the name without it (demo, or demo.safetensors)",
            )
        }
        _ => name.to_path_buf(),
    };
    let with = |ext: &str| {
        let mut path = stem.clone().into_os_string();
        path.push(ext);
        PathBuf::from(path)
    };
    let weights = with(".safetensors");
    debug_assert_eq!(card_path(&weights), with(".json"));
    Ok((weights.clone(), card_path(&weights)))
}

/// The files of a run folder that a run writes, with their roles.
fn run_outputs(run: &Path, new_run: bool) -> Vec<NamedPath> {
    let mut files = vec![
        ("run metrics log", "metrics.jsonl"),
        ("run's best weights", "best.safetensors"),
        ("run's best weights card", "best.json"),
        ("run's final weights", "model.safetensors"),
        ("run's final weights card", "model.json"),
        ("run's test report", "report.json"),
        ("run's test predictions", "predictions.jsonl"),
        ("run's training curves", "curves.png"),
        ("run's latest-checkpoint pointer", "checkpoints/latest"),
    ];
    if new_run {
        files.push(("run configuration", "config.json"));
    }
    files
        .into_iter()
        .map(|(role, name)| NamedPath::new(role, run.join(name)))
        .collect()
}

/// Refuses a run whose outputs would replace one of its inputs or each other, before it
/// reads or writes anything else. Outputs: the files of the run folder (the new run's
/// `out`, or the resumed folder) and the two files of `opts.export_demo`. Inputs: the
/// manifest (`data`) and the initial weights (`init_weights`, with the card beside them) of
/// the configuration (the new run's, or the resumed run's `config.json`), the resumed run's
/// configuration and latest checkpoint, and `opts.inputs` (the `--config` file). A link at
/// the run's `metrics.jsonl`, the one file a run appends to, is refused as well
/// ([`d3g_fsio::check_append`]).
pub fn check_outputs(run: &Run, opts: &TrainOptions) -> Result<()> {
    match run {
        Run::New { config, out } => check_new(config, out.as_deref(), opts),
        Run::Resume(dir) => check_resumed(dir, opts),
    }
}

/// What a run's configuration reads: its manifest and its initial weights.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct ConfigInputs<'a> {
    /// The `data` manifest.
    pub data: Option<&'a Path>,
    /// The `init_weights` file (its card beside it is an input too).
    pub init_weights: Option<&'a Path>,
}

impl<'a> ConfigInputs<'a> {
    fn of(cfg: &'a TrainConfig) -> Self {
        Self {
            data: cfg.data.as_deref(),
            init_weights: cfg.init_weights.as_deref(),
        }
    }
}

/// [`check_outputs`] of a new run of `cfg` in `out` (`None`: its folder is not chosen yet).
pub(crate) fn check_new(cfg: &TrainConfig, out: Option<&Path>, opts: &TrainOptions) -> Result<()> {
    check_new_run(ConfigInputs::of(cfg), out, opts)
}

/// [`check_new`] for a configuration of any model family, given what it reads.
pub(crate) fn check_new_run(
    cfg: ConfigInputs<'_>,
    out: Option<&Path>,
    opts: &TrainOptions,
) -> Result<()> {
    let outputs = out.map_or_else(Vec::new, |out| run_outputs(out, true));
    check(outputs, opts.inputs.clone(), cfg, out, opts)
}

/// [`check_outputs`] of the resumed run in `dir`.
pub(crate) fn check_resumed(dir: &Path, opts: &TrainOptions) -> Result<()> {
    let saved: Option<TrainConfig> = read_json(&dir.join("config.json")).ok();
    check_resumed_run(
        dir,
        saved.as_ref().map(ConfigInputs::of).unwrap_or_default(),
        opts,
    )
}

/// [`check_resumed`] for a run of any model family, given what its saved configuration
/// reads.
pub(crate) fn check_resumed_run(
    dir: &Path,
    cfg: ConfigInputs<'_>,
    opts: &TrainOptions,
) -> Result<()> {
    let outputs = run_outputs(dir, false);
    let mut inputs = opts.inputs.clone();
    let run = RunDir::open(dir)?;
    inputs.push(NamedPath::new(
        "--resume run configuration",
        run.config_path(),
    ));
    if let Ok(Some(latest)) = latest_checkpoint(&run.checkpoints()) {
        for name in [
            "model.safetensors",
            "model.json",
            "optim.safetensors",
            "state.json",
        ] {
            inputs.push(NamedPath::new("resumed checkpoint", latest.join(name)));
        }
    }
    check(outputs, inputs, cfg, Some(dir), opts)
}

/// The checks both kinds of run share: the run folder's metrics log (`run`), the export
/// and the configuration's inputs.
fn check(
    mut outputs: Vec<NamedPath>,
    mut inputs: Vec<NamedPath>,
    cfg: ConfigInputs<'_>,
    run: Option<&Path>,
    opts: &TrainOptions,
) -> Result<()> {
    // The metrics log is the one file of the run that is appended to where it exists: a
    // link placed at its name is refused now, before anything is written (and again,
    // race-free, when it is opened).
    if let Some(run) = run {
        d3g_fsio::check_append(&run.join("metrics.jsonl"))?;
    }
    if let Some(name) = &opts.export_demo {
        let (weights, card) = export_demo_paths(name)?;
        outputs.push(NamedPath::new("--export-demo weights", weights));
        outputs.push(NamedPath::new("--export-demo card", card));
    }
    if let Some(data) = cfg.data {
        inputs.push(NamedPath::new("--data manifest", data));
    }
    if let Some(init) = cfg.init_weights {
        inputs.push(NamedPath::new("--init-weights weights", init));
        inputs.push(NamedPath::new("card of --init-weights", card_path(init)));
    }
    Ok(d3g_fsio::check_outputs(&outputs, &inputs)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn export_names_give_weights_and_card_side_by_side() {
        for (name, weights, card) in [
            ("demo", "demo.safetensors", "demo.json"),
            (
                "out/demo.safetensors",
                "out/demo.safetensors",
                "out/demo.json",
            ),
            ("d.v2", "d.v2.safetensors", "d.v2.json"),
            ("D.SafeTensors", "D.safetensors", "D.json"),
        ] {
            let (w, c) = export_demo_paths(Path::new(name)).unwrap();
            assert_eq!(
                (w.as_path(), c.as_path()),
                (Path::new(weights), Path::new(card))
            );
        }
        for name in ["demo.json", "out/demo.JSON", "out/", ".."] {
            let err = export_demo_paths(Path::new(name)).unwrap_err().to_string();
            assert!(err.contains("--export-demo"), "{err}");
        }
        let err = export_demo_paths(Path::new("demo.json"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("one file") && err.contains("demo.json"),
            "{err}"
        );
    }

    #[test]
    fn an_export_onto_the_initial_weights_or_the_run_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let init = dir.path().join("init.safetensors");
        std::fs::write(&init, b"weights").unwrap();
        let mut cfg = TrainConfig::preset("tiny").unwrap();
        cfg.init_weights = Some(init.clone());
        let run = Run::New {
            config: cfg,
            out: Some(dir.path().join("run")),
        };
        let opts = |export: &str| TrainOptions {
            export_demo: Some(dir.path().join(export)),
            ..TrainOptions::default()
        };
        for export in ["init", "init.safetensors"] {
            let err = check_outputs(&run, &opts(export)).unwrap_err().to_string();
            assert!(
                err.contains("--export-demo weights") && err.contains("--init-weights"),
                "{err}"
            );
        }
        let err = check_outputs(&run, &opts("run/model"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("run's final weights") && err.contains("--export-demo weights"),
            "{err}"
        );
        check_outputs(&run, &opts("demo")).unwrap();
    }
}
