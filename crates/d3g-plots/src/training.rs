//! The training curves of a run ([`write_training_curves`]): its `metrics.jsonl` read back
//! and drawn as loss and validation metrics against the optimizer step.

use std::collections::BTreeMap;
use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;
use serde_json::Value;

use crate::error::{PlotError, Result};
use crate::render::{
    centred, msg, new_chart, nice_ticks, pct, side_legend, style_mesh, tick_label, write_png,
    Drawn, Figure, Mark, Ticked, MUTED, NOTE,
};

/// The loss terms drawn next to the total: the final decoder layer's DETR terms and the
/// graph head's (auxiliary `_0`, `_enc` copies and the `*_error` diagnostics are left out).
const TERMS: [&str; 4] = ["loss_ce", "loss_bbox", "loss_giou", "loss_graph"];

/// What a run's `metrics.jsonl` holds, keyed by step (a step logged twice, as after a
/// resume from an earlier checkpoint, keeps its last line).
#[derive(Debug, Default, Clone, PartialEq)]
pub struct TrainingLog {
    /// `"kind": "step"` lines: step → total loss.
    pub loss: BTreeMap<u64, f64>,
    /// Per term of `TERMS` present: step → value.
    pub terms: BTreeMap<String, BTreeMap<u64, f64>>,
    /// The first step of phase 2, if the log reaches it.
    pub phase2_from: Option<u64>,
    /// `"kind": "eval"` lines: step → (mAP@50, AP_rel).
    pub eval: BTreeMap<u64, (f64, f64)>,
    /// Split of the validation ("val", or "test" where the manifest has no val split).
    pub eval_split: Option<String>,
    /// The last `"kind": "test"` line: (step, mAP@50, AP_rel).
    pub test: Option<(u64, f64, f64)>,
}

impl TrainingLog {
    /// Reads a `metrics.jsonl`. Blank lines, lines of another kind and a last line cut
    /// short (a run killed while writing it) are skipped; any other line that is not a
    /// JSON object with a numeric `step` is an error naming the line.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| PlotError::io("reading", path, e))?;
        let lines: Vec<&str> = text.lines().collect();
        let mut log = TrainingLog::default();
        for (i, line) in lines.iter().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let bad = |problem: String| PlotError::Parse {
                path: path.to_path_buf(),
                line: i + 1,
                problem,
            };
            let v: Value = match serde_json::from_str(line) {
                Ok(v) => v,
                Err(_) if i + 1 == lines.len() && !text.ends_with('\n') => continue,
                Err(e) => return Err(bad(format!("not JSON: {e}"))),
            };
            let kind = v.get("kind").and_then(Value::as_str).unwrap_or("");
            if !matches!(kind, "step" | "eval" | "test") {
                continue;
            }
            let step = v
                .get("step")
                .and_then(Value::as_u64)
                .ok_or_else(|| bad(format!("a \"{kind}\" line without a numeric \"step\"")))?;
            let num = |key: &str| v.get(key).and_then(Value::as_f64).filter(|x| x.is_finite());
            match kind {
                "step" => {
                    if let Some(loss) = num("loss") {
                        log.loss.insert(step, loss);
                    }
                    if let Some(terms) = v.get("terms").and_then(Value::as_object) {
                        for name in TERMS {
                            if let Some(x) = terms.get(name).and_then(Value::as_f64) {
                                if x.is_finite() {
                                    log.terms
                                        .entry(name.to_string())
                                        .or_default()
                                        .insert(step, x);
                                }
                            }
                        }
                    }
                    if v.get("phase").and_then(Value::as_u64) == Some(2) {
                        log.phase2_from = Some(log.phase2_from.map_or(step, |s| s.min(step)));
                    }
                }
                "eval" => {
                    log.eval.insert(
                        step,
                        (num("map50").unwrap_or(0.0), num("ap_rel").unwrap_or(0.0)),
                    );
                    if let Some(split) = v.get("split").and_then(Value::as_str) {
                        log.eval_split = Some(split.to_string());
                    }
                }
                _ => {
                    log.test = Some((
                        step,
                        num("map50").unwrap_or(0.0),
                        num("ap_rel").unwrap_or(0.0),
                    ));
                }
            }
        }
        Ok(log)
    }

    fn last_step(&self) -> u64 {
        let last = |m: &BTreeMap<u64, _>| m.keys().next_back().copied().unwrap_or(0);
        last(&self.loss)
            .max(self.eval.keys().next_back().copied().unwrap_or(0))
            .max(self.test.map_or(0, |t| t.0))
    }
}

/// Reads a run's `metrics.jsonl` and writes `out_png` (atomically; its folder is created
/// if missing): one PNG of two panels sharing the step axis.
///
/// * Top, "Training loss": the total loss and the loss terms `loss_ce`, `loss_bbox`,
///   `loss_giou` and `loss_graph` that the log has (a term that is 0 is left out). From
///   200 steps on, the total of every step is drawn thin and light under exponential moving
///   averages (a span of n/40 steps) of the total and the terms. A log scale when the
///   values span more than a factor of 10; a dashed line where phase 2 starts.
/// * Bottom, "Validation": mAP@50 and AP_rel of each validation against its step, and the
///   final test evaluation, when the run got there, as triangles at its step.
///
/// A log without steps or without evaluations (an interrupted run) still gives both
/// panels, the empty one with a note saying so.
pub fn write_training_curves(metrics_jsonl: &Path, out_png: &Path) -> Result<()> {
    let log = TrainingLog::read(metrics_jsonl)?;
    write_png(&Curves { log: &log }, out_png)
}

struct Curves<'a> {
    log: &'a TrainingLog,
}

/// Exponential moving average with a span of about `n / 40` points (at least 1).
fn smooth(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let span = (points.len() as f64 / 40.0).clamp(1.0, 200.0);
    let alpha = 2.0 / (span + 1.0);
    let mut acc = None;
    points
        .iter()
        .map(|&(x, y)| {
            let a = acc.map_or(y, |a: f64| a + alpha * (y - a));
            acc = Some(a);
            (x, a)
        })
        .collect()
}

/// A y axis: linear, or log10 of the values with ticks at 1, 2, 5 × 10^k.
struct YAxis {
    log: bool,
    lo: f64,
    hi: f64,
    ticks: Vec<f64>,
}

impl YAxis {
    fn for_values(values: impl Iterator<Item = f64> + Clone) -> Self {
        let pos = values.clone().filter(|v| *v > 0.0);
        let (min, max) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
        let min_pos = pos.fold(f64::INFINITY, f64::min);
        if !min.is_finite() {
            return Self::linear(0.0, 1.0);
        }
        if min > 0.0 && max / min_pos > 10.0 {
            // Ticks at 1, 2, 5 × 10^k (only 10^k beyond 3 decades); the range runs from the
            // last tick at or below the data to the first at or above it.
            let decades = (max.log10().ceil() - min_pos.log10().floor()) as i32;
            let mults: &[f64] = if decades <= 3 {
                &[1.0, 2.0, 5.0]
            } else {
                &[1.0]
            };
            let all: Vec<f64> = (min_pos.log10().floor() as i32 - 1..=max.log10().ceil() as i32)
                .flat_map(|e| mults.iter().map(move |m| m * 10f64.powi(e)))
                .collect();
            let lo = all
                .iter()
                .rev()
                .find(|t| **t <= min_pos * (1.0 + 1e-9))
                .copied();
            let hi = all.iter().find(|t| **t >= max * (1.0 - 1e-9)).copied();
            let (lo, hi) = (lo.unwrap_or(min_pos).log10(), hi.unwrap_or(max).log10());
            let ticks = all
                .iter()
                .map(|t| t.log10())
                .filter(|t| *t >= lo - 1e-9 && *t <= hi + 1e-9)
                .collect();
            return Self {
                log: true,
                lo,
                hi,
                ticks,
            };
        }
        let lo = if min >= 0.0 { 0.0 } else { min * 1.05 };
        let hi = if max > lo { max * 1.05 } else { lo + 1.0 };
        Self::linear(lo, hi)
    }

    fn linear(lo: f64, hi: f64) -> Self {
        Self {
            log: false,
            lo,
            hi,
            ticks: nice_ticks(lo, hi, 6),
        }
    }

    fn map(&self, v: f64) -> Option<f64> {
        match self.log {
            true if v > 0.0 => Some(v.log10()),
            true => None,
            false => Some(v),
        }
    }

    fn label(&self, v: f64) -> String {
        if self.log {
            tick_label(10f64.powf(v))
        } else {
            tick_label(v)
        }
    }
}

/// Pixels for the tick labels and axis descriptions of each panel (x, y).
const PANEL_LABEL_AREAS: (u32, u32) = (55, 80);
/// Width of the legend column right of each panel.
const LEGEND_WIDTH: u32 = 300;
/// Where a legend's first entry sits: level with the top of the plot.
const LEGEND_TOP: i32 = 80;

const LOSS_COLOUR: RGBColor = RGBColor(31, 119, 180);
const TERM_COLOURS: [RGBColor; 4] = [
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
];
const MAP_COLOUR: RGBColor = RGBColor(31, 119, 180);
const AP_REL_COLOUR: RGBColor = RGBColor(214, 39, 40);

impl Figure for Curves<'_> {
    fn size(&self) -> (u32, u32) {
        (1300, 1000)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Drawn {
        let (w, h) = self.size();
        let (top, bottom) = root.split_vertically(h / 2);
        let last = self.log.last_step().max(1) as f64;
        // Steps are whole numbers: no tick between two of them.
        let xticks: Vec<f64> = nice_ticks(0.0, last, 8)
            .into_iter()
            .filter(|t| t.fract() == 0.0)
            .collect();
        // Room right of the last step for its markers.
        let x_end = last * 1.02;
        let (plot, legend) = top.split_horizontally(w - LEGEND_WIDTH);
        self.loss_panel(&plot, &legend, x_end, &xticks)?;
        let (plot, legend) = bottom.split_horizontally(w - LEGEND_WIDTH);
        self.eval_panel(&plot, &legend, x_end, &xticks)
    }
}

impl Curves<'_> {
    fn loss_panel<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        legend: &DrawingArea<DB, Shift>,
        last: f64,
        xticks: &[f64],
    ) -> Drawn {
        let log = self.log;
        let loss: Vec<(f64, f64)> = log.loss.iter().map(|(s, l)| (*s as f64, *l)).collect();
        let terms: Vec<(&str, Vec<(f64, f64)>)> = TERMS
            .iter()
            .filter_map(|name| {
                let m = log.terms.get(*name)?;
                // A term that stays 0 (the graph loss of phase 1) carries nothing.
                let pts: Vec<(f64, f64)> = m
                    .iter()
                    .filter(|(_, v)| **v != 0.0)
                    .map(|(s, v)| (*s as f64, *v))
                    .collect();
                (!pts.is_empty()).then_some((*name, pts))
            })
            .collect();
        // Below 200 steps every point shows as it is; above, the lines are moving averages
        // (a span of n/40 ≥ 5 steps) over the raw total loss.
        let smoothing = loss.len() >= 200;
        let smoothed_terms: Vec<(&str, Vec<(f64, f64)>)> = terms
            .iter()
            .map(|(n, p)| (*n, if smoothing { smooth(p) } else { p.clone() }))
            .collect();
        let y = YAxis::for_values(
            loss.iter()
                .chain(smoothed_terms.iter().flat_map(|(_, p)| p.iter()))
                .map(|p| p.1),
        );
        let title = if y.log {
            "Training loss (log scale)"
        } else {
            "Training loss"
        };
        let mut chart = new_chart(
            area,
            title,
            PANEL_LABEL_AREAS,
            Ticked::new(0f64..last, xticks.to_vec()),
            Ticked::new(y.lo..y.hi, y.ticks.clone()),
        )?;
        style_mesh(&mut chart.configure_mesh(), "step", "loss")
            .y_label_formatter(&|v| y.label(*v))
            .draw()
            .map_err(msg)?;
        if loss.is_empty() {
            chart
                .draw_series(std::iter::once(Text::new(
                    "no training step logged yet",
                    (last / 2.0, (y.lo + y.hi) / 2.0),
                    centred(NOTE).color(&MUTED),
                )))
                .map_err(msg)?;
            return Ok(());
        }
        let mapped = |pts: &[(f64, f64)]| -> Vec<(f64, f64)> {
            pts.iter()
                .filter_map(|&(x, v)| y.map(v).map(|v| (x, v)))
                .collect()
        };
        let mut entries = Vec::new();
        let raw_colour = if smoothing {
            RGBColor(170, 190, 215)
        } else {
            LOSS_COLOUR
        };
        let raw_width = if smoothing { 1 } else { 2 };
        chart
            .draw_series(LineSeries::new(
                mapped(&loss),
                raw_colour.stroke_width(raw_width),
            ))
            .map_err(msg)?;
        if smoothing {
            entries.push((
                Mark::Line(raw_colour, 3),
                "total loss, every step".to_string(),
            ));
            chart
                .draw_series(LineSeries::new(
                    mapped(&smooth(&loss)),
                    LOSS_COLOUR.stroke_width(3),
                ))
                .map_err(msg)?;
            entries.push((
                Mark::Line(LOSS_COLOUR, 3),
                "total loss, moving average".to_string(),
            ));
        } else {
            entries.push((Mark::Line(LOSS_COLOUR, 3), "total loss".to_string()));
        }
        for (i, (name, pts)) in smoothed_terms.iter().enumerate() {
            let c = TERM_COLOURS[i % TERM_COLOURS.len()];
            chart
                .draw_series(LineSeries::new(mapped(pts), c.stroke_width(2)))
                .map_err(msg)?;
            let what = if smoothing { ", moving average" } else { "" };
            entries.push((Mark::Line(c, 3), format!("{name}{what}")));
        }
        if let Some(p2) = log.phase2_from {
            let x = p2 as f64 - 1.0;
            chart
                .draw_series(DashedLineSeries::new(
                    [(x, y.lo), (x, y.hi)],
                    8,
                    6,
                    MUTED.stroke_width(2),
                ))
                .map_err(msg)?;
            entries.push((Mark::Dashed(MUTED), format!("phase 2 from step {}", p2 - 1)));
        }
        side_legend(legend, LEGEND_TOP, &entries)
    }

    fn eval_panel<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        legend: &DrawingArea<DB, Shift>,
        last: f64,
        xticks: &[f64],
    ) -> Drawn {
        let log = self.log;
        let values = log
            .eval
            .values()
            .flat_map(|(m, a)| [*m, *a])
            .chain(log.test.iter().flat_map(|t| [t.1, t.2]));
        let max = values.fold(0.0f64, f64::max);
        // Room above the highest point for the legend; at most 1.
        let hi = if max > 0.0 {
            (max * 1.35).clamp(0.01, 1.0)
        } else {
            1.0
        };
        let split = log.eval_split.as_deref().unwrap_or("val");
        let mut chart = new_chart(
            area,
            &format!("Validation ({split} split)"),
            PANEL_LABEL_AREAS,
            Ticked::new(0f64..last, xticks.to_vec()),
            Ticked::new(0f64..hi, nice_ticks(0.0, hi, 5)),
        )?;
        style_mesh(&mut chart.configure_mesh(), "step", "mAP@50, AP_rel")
            .draw()
            .map_err(msg)?;
        if log.eval.is_empty() && log.test.is_none() {
            chart
                .draw_series(std::iter::once(Text::new(
                    "no validation logged yet",
                    (last / 2.0, hi / 2.0),
                    centred(NOTE).color(&MUTED),
                )))
                .map_err(msg)?;
            return Ok(());
        }
        let last_eval = log.eval.values().next_back().copied();
        let mut entries = Vec::new();
        for (which, colour, name) in [(0, MAP_COLOUR, "mAP@50"), (1, AP_REL_COLOUR, "AP_rel")] {
            let pick = |v: &(f64, f64)| if which == 0 { v.0 } else { v.1 };
            let pts: Vec<(f64, f64)> = log.eval.iter().map(|(s, v)| (*s as f64, pick(v))).collect();
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), colour.stroke_width(2)))
                .map_err(msg)?;
            chart
                .draw_series(pts.iter().map(|p| Circle::new(*p, 5, colour.filled())))
                .map_err(msg)?;
            if let Some(v) = &last_eval {
                entries.push((
                    Mark::Line(colour, 3),
                    format!("{name} (last {})", pct(pick(v))),
                ));
            }
        }
        if let Some((step, m, a)) = log.test {
            let x = step as f64;
            chart
                .draw_series([
                    TriangleMarker::new((x, m), 9, MAP_COLOUR.filled()),
                    TriangleMarker::new((x, a), 9, AP_REL_COLOUR.filled()),
                ])
                .map_err(msg)?;
            entries.push((
                Mark::Triangle(MAP_COLOUR),
                format!("test mAP@50 {}", pct(m)),
            ));
            entries.push((
                Mark::Triangle(AP_REL_COLOUR),
                format!("test AP_rel {}", pct(a)),
            ));
        }
        side_legend(legend, LEGEND_TOP, &entries)
    }
}
