//! The comparison of several models scored the same way on the same data: the paper's
//! Table III (detection and relations per difficulty level), the relation quality on
//! matched detections, and recall by object size; as Markdown, CSV and a chart.
//!
//! [`Comparison::new`] refuses models that were not scored alike: the protocol and every
//! evaluation setting must agree, and each level must hold the same views, GT objects and
//! GT relations (the same split of the same data), so that every row reads the same test.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use d3g_metrics::{GroupReport, Report};
use d3g_plots::{ChartPanel, ComparisonChart};

use crate::error::{ReportError, Result};
use crate::scored::ScoredModel;

/// File name of the chart that [`Comparison::write_plots`] writes.
pub const CHART_FILE: &str = "comparison.png";

/// Several models, checked to be comparable.
#[derive(Debug, Clone)]
pub struct Comparison {
    models: Vec<ScoredModel>,
}

/// A percentage with one decimal, or `–` when undefined.
fn pct(v: Option<f64>) -> String {
    v.map_or_else(|| "–".to_string(), |v| format!("{:.1}", 100.0 * v))
}

/// A CSV cell: the raw value, empty when undefined.
fn raw(v: Option<f64>) -> String {
    v.map_or_else(String::new, |v| v.to_string())
}

/// A CSV field, quoted when it holds a comma, a quote or a line break.
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// A level's display name: `easy` → `Easy`.
fn title(name: &str) -> String {
    let mut c = name.chars();
    match c.next() {
        Some(first) => first.to_uppercase().chain(c).collect(),
        None => String::new(),
    }
}

/// A metric: its column label, its CSV key, and how it reads a group.
type Metric = (&'static str, &'static str, fn(&GroupReport) -> Option<f64>);

/// Every metric of a group the comparison shows (the CSV holds them all, beside the
/// recall by size).
const METRICS: [Metric; 13] = [
    ("mAP@50", "map_50", |g| g.map_50),
    ("mAP", "map", |g| g.map),
    ("AP_rel", "ap_rel", |g| g.ap_rel),
    ("OR", "or", |g| g.or),
    ("OP", "op", |g| g.op),
    ("IA", "ia", |g| g.ia),
    ("phrase AP", "phrase_ap", |g| g.phrase_ap),
    ("edge AP", "edge_ap", |g| g.edge_ap),
    ("edge AUC", "edge_auc", |g| g.edge_auc),
    ("edge P@0.5", "edge_precision", |g| g.edge_precision),
    ("edge R@0.5", "edge_recall", |g| g.edge_recall),
    ("direction", "direction_accuracy", |g| g.direction_accuracy),
    ("oracle AP_rel", "oracle_ap_rel", |g| g.oracle_ap_rel),
];

/// The columns of the per-level table (Table III).
const LEVEL_KEYS: [&str; 4] = ["map_50", "ap_rel", "or", "op"];

/// The columns of the matched-pair relation table.
const PAIR_KEYS: [&str; 6] = [
    "edge_ap",
    "edge_auc",
    "edge_precision",
    "edge_recall",
    "direction_accuracy",
    "oracle_ap_rel",
];

/// The metrics of `keys`, in their order.
fn metrics(keys: &[&str]) -> Vec<Metric> {
    keys.iter()
        .filter_map(|k| METRICS.iter().find(|m| m.1 == *k).copied())
        .collect()
}

/// The groups of a report, levels first, then the whole set.
fn groups(report: &Report) -> impl Iterator<Item = &GroupReport> {
    report
        .subsets
        .iter()
        .chain(std::iter::once(&report.overall))
}

impl Comparison {
    /// Checks that `models` were scored alike, on the same data.
    pub fn new(models: Vec<ScoredModel>) -> Result<Self> {
        let Some(first) = models.first() else {
            return Err(ReportError::Empty);
        };
        for other in &models[1..] {
            let differ = |what: String| ReportError::NotComparable {
                first: first.source.clone(),
                other: other.source.clone(),
                what,
            };
            let (a, b) = (&first.report, &other.report);
            if a.protocol != b.protocol {
                return Err(differ(format!(
                    "protocol {} against {}",
                    a.protocol, b.protocol
                )));
            }
            if a.config != b.config {
                return Err(differ(format!(
                    "evaluation settings {:?} against {:?}",
                    a.config, b.config
                )));
            }
            let names = |r: &Report| r.subsets.iter().map(|g| g.name.clone()).collect::<Vec<_>>();
            if names(a) != names(b) {
                return Err(differ(format!(
                    "levels {:?} against {:?}",
                    names(a),
                    names(b)
                )));
            }
            for (ga, gb) in groups(a).zip(groups(b)) {
                let size = |g: &GroupReport| (g.images, g.gt_objects, g.gt_relations);
                if size(ga) != size(gb) {
                    let (x, y) = (size(ga), size(gb));
                    return Err(differ(format!(
                        "{} holds {} views, {} GT objects and {} GT relations against {}, {} \
                         and {}: not the same data",
                        ga.name, x.0, x.1, x.2, y.0, y.1, y.2
                    )));
                }
            }
        }
        Ok(Self { models })
    }

    /// Renames the rows, in order (one name per model).
    pub fn with_names(mut self, names: &[String]) -> Result<Self> {
        if names.len() != self.models.len() {
            return Err(ReportError::Names {
                given: names.len(),
                models: self.models.len(),
            });
        }
        for (m, n) in self.models.iter_mut().zip(names) {
            m.name = n.clone();
        }
        Ok(self)
    }

    /// The models, in the order given.
    pub fn models(&self) -> &[ScoredModel] {
        &self.models
    }

    /// Every file the models were read from.
    pub fn input_files(&self) -> Vec<PathBuf> {
        self.models.iter().flat_map(|m| m.files.clone()).collect()
    }

    fn reference(&self) -> &Report {
        &self.models[0].report
    }

    /// The names of the groups: every level, then `overall`.
    pub fn group_names(&self) -> Vec<String> {
        groups(self.reference()).map(|g| g.name.clone()).collect()
    }

    fn size_labels(&self) -> Vec<String> {
        self.reference()
            .overall
            .confusion
            .recall_by_size
            .iter()
            .map(|b| match b.max_px {
                Some(max) if b.min_px <= 0.0 => format!("below {max} px"),
                Some(max) => format!("{}–{max} px", b.min_px),
                None => format!("{} px and more", b.min_px),
            })
            .collect()
    }

    /// The three tables in Markdown: per level (Table III), relation quality on matched
    /// detections over all views, and objects found by size per level; % throughout.
    pub fn to_markdown(&self) -> String {
        let mut s = String::new();
        let groups_named = self.group_names();
        let scored = &self.reference().config;
        let _ = writeln!(
            s,
            "Protocol `{}` (score threshold {}, edge threshold {}); %.\n",
            self.reference().protocol,
            scored.score_thresh,
            scored.edge_thresh
        );
        // Table III: detection and relations per level.
        let mut header = vec!["model".to_string(), "detector".into(), "input".into()];
        header.extend(["steps".into(), "train min".into()]);
        for g in &groups_named {
            for (label, _, _) in metrics(&LEVEL_KEYS) {
                header.push(format!("{} {label}", title(g)));
            }
        }
        table_head(&mut s, &header);
        for m in &self.models {
            let mut row = vec![
                m.name.clone(),
                m.detector.clone().unwrap_or_else(|| "–".into()),
                m.input.clone().unwrap_or_else(|| "–".into()),
                m.steps.map_or_else(|| "–".into(), |v| v.to_string()),
                m.train_s
                    .map_or_else(|| "–".into(), |v| format!("{:.1}", v / 60.0)),
            ];
            for g in groups(&m.report) {
                row.extend(metrics(&LEVEL_KEYS).iter().map(|(_, _, f)| pct(f(g))));
            }
            table_row(&mut s, &row);
        }
        // Relations between matched detections, all views.
        s.push_str("\nRelations between matched detections, all views:\n\n");
        let mut header = vec!["model".to_string()];
        header.extend(metrics(&PAIR_KEYS).iter().map(|(l, _, _)| l.to_string()));
        table_head(&mut s, &header);
        for m in &self.models {
            let mut row = vec![m.name.clone()];
            row.extend(
                metrics(&PAIR_KEYS)
                    .iter()
                    .map(|(_, _, f)| pct(f(&m.report.overall))),
            );
            table_row(&mut s, &row);
        }
        // Recall by object size.
        let sizes = self.size_labels();
        if !sizes.is_empty() {
            s.push_str(
                "\nGT objects found (a prediction above the score threshold at IoU > 0.5, \
                 any label), by GT size √(w·h):\n\n",
            );
            let mut header = vec!["model".to_string(), "level".into()];
            header.extend(sizes);
            table_head(&mut s, &header);
            for m in &self.models {
                for g in groups(&m.report) {
                    let mut row = vec![m.name.clone(), title(&g.name)];
                    row.extend(
                        g.confusion
                            .recall_by_size
                            .iter()
                            .map(|b| format!("{} ({})", pct(b.recall()), b.gt)),
                    );
                    table_row(&mut s, &row);
                }
            }
        }
        s
    }

    /// One CSV row per model: name, source, detector, input, steps, training seconds, then
    /// for every group its metrics (raw fractions) and its recall by size.
    pub fn to_csv(&self) -> String {
        let mut header = vec![
            "model".to_string(),
            "source".into(),
            "detector".into(),
            "input".into(),
            "steps".into(),
            "train_s".into(),
        ];
        let reference = self.reference();
        for g in groups(reference) {
            header.push(format!("{}_images", g.name));
            for (_, key, _) in METRICS {
                header.push(format!("{}_{key}", g.name));
            }
            for b in &g.confusion.recall_by_size {
                let max = b
                    .max_px
                    .map_or_else(|| "inf".to_string(), |m| m.to_string());
                header.push(format!("{}_recall_{}_{max}px", g.name, b.min_px));
            }
        }
        let mut s = String::new();
        let line = |s: &mut String, fields: &[String]| {
            let cells: Vec<String> = fields.iter().map(|f| csv_field(f)).collect();
            s.push_str(&cells.join(","));
            s.push('\n');
        };
        line(&mut s, &header);
        for m in &self.models {
            let mut row = vec![
                m.name.clone(),
                m.source.display().to_string(),
                m.detector.clone().unwrap_or_default(),
                m.input.clone().unwrap_or_default(),
                m.steps.map(|v| v.to_string()).unwrap_or_default(),
                raw(m.train_s),
            ];
            for (g, gr) in groups(&m.report).zip(groups(reference)) {
                row.push(g.images.to_string());
                row.extend(METRICS.iter().map(|(_, _, f)| raw(f(g))));
                // A report without size bins leaves those cells empty.
                for i in 0..gr.confusion.recall_by_size.len() {
                    let bin = g.confusion.recall_by_size.get(i);
                    row.push(raw(bin.and_then(|b| b.recall())));
                }
            }
            line(&mut s, &row);
        }
        s
    }

    /// The chart's data: mAP@50 and AP_rel of every model on every group.
    pub fn chart(&self) -> ComparisonChart {
        let panel = |metric: &str, f: fn(&GroupReport) -> Option<f64>| ChartPanel {
            metric: metric.to_string(),
            series: self
                .models
                .iter()
                .map(|m| (m.name.clone(), groups(&m.report).map(f).collect()))
                .collect(),
        };
        ComparisonChart {
            title: "Models compared on the same test".into(),
            groups: self.group_names().iter().map(|g| title(g)).collect(),
            panels: vec![panel("mAP@50", |g| g.map_50), panel("AP_rel", |g| g.ap_rel)],
        }
    }

    /// Writes [`Comparison::to_markdown`] to `path` (atomically).
    pub fn write_markdown(&self, path: &Path) -> Result<()> {
        Ok(d3g_fsio::write_atomic(path, self.to_markdown().as_bytes())?)
    }

    /// Writes [`Comparison::to_csv`] to `path` (atomically).
    pub fn write_csv(&self, path: &Path) -> Result<()> {
        Ok(d3g_fsio::write_atomic(path, self.to_csv().as_bytes())?)
    }

    /// Writes the chart as `dir/comparison.png` (creating `dir`); returns its path.
    pub fn write_plots(&self, dir: &Path) -> Result<PathBuf> {
        d3g_fsio::create_parent(&dir.join(CHART_FILE))?;
        let path = dir.join(CHART_FILE);
        d3g_plots::write_comparison_chart(&self.chart(), &path)?;
        Ok(path)
    }
}

fn table_head(s: &mut String, header: &[String]) {
    table_row(s, header);
    let rule: Vec<&str> = header.iter().map(|_| "---").collect();
    let _ = writeln!(s, "|{}|", rule.join("|"));
}

fn table_row(s: &mut String, cells: &[String]) {
    let cells: Vec<String> = cells.iter().map(|c| c.replace('|', "\\|")).collect();
    let _ = writeln!(s, "| {} |", cells.join(" | "));
}
