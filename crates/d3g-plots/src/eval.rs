//! The pictures of one evaluation report ([`write_eval_plots`]): the AP_rel and mAP@50
//! precision–recall curves of every group, and the per-class AP of the overall group.

use std::path::{Path, PathBuf};

use d3g_metrics::{ClassReport, GroupReport, PrPoint, Report};
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::error::Result;
use crate::render::{
    centred, draw_series_legend, group_colour, msg, new_chart, nice_ticks, pct, style_mesh,
    write_png, write_svg, Drawn, Figure, Ticked, MUTED, NOTE, TICK,
};

/// File stem of the AP_rel precision–recall chart.
pub const AP_REL_PR: &str = "pr_ap_rel";
/// File stem of the mAP@50 precision–recall chart.
pub const MAP50_PR: &str = "pr_map50";
/// File stem of the per-class AP chart.
pub const PER_CLASS_AP: &str = "per_class_ap";

/// The files [`write_eval_plots`] writes into `dir`, in its order: each chart's stem as
/// `.png` and `.svg`. A caller checks them against its inputs before writing.
pub fn eval_plot_paths(dir: &Path) -> Vec<PathBuf> {
    [AP_REL_PR, MAP50_PR, PER_CLASS_AP]
        .iter()
        .flat_map(|stem| ["png", "svg"].map(|ext| dir.join(format!("{stem}.{ext}"))))
        .collect()
}

/// Writes the pictures of `report` into `dir` (created if missing), each as PNG and SVG,
/// and returns the paths written, in this order:
///
/// * `pr_ap_rel.{png,svg}`: the AP_rel precision–recall curve of every group ("overall"
///   in near-black, under each subset's), one line per group: the all-point
///   interpolated envelope of the ranked candidates' points, whose area is AP_rel. The
///   legend gives each group's AP_rel.
/// * `pr_map50.{png,svg}`: the COCO mAP@50 precision–recall curve of every group (the 101
///   interpolated points of [`GroupReport::map_50_curve`], averaged over classes), whose
///   mean is mAP@50.
/// * `per_class_ap.{png,svg}`: bars of each class's COCO AP@50 and AP@[.50:.95] in the
///   overall group, by ascending label, with its GT box count under the label.
///
/// A group without curve (no GT relation, no GT object, or a report written without the
/// curves) draws no line; its legend entry says why. When no group has one, the chart is
/// still written, with that reason across the plot; likewise a report without classes.
pub fn write_eval_plots(report: &Report, dir: &Path) -> Result<Vec<PathBuf>> {
    // "overall" first: drawn under the subsets, so that a subset on the same points shows.
    let groups: Vec<&GroupReport> = std::iter::once(&report.overall)
        .chain(report.subsets.iter())
        .collect();
    let styles = group_styles(&groups);
    let protocol = report.protocol.as_str();
    let ap_rel = PrChart {
        title: format!("AP_rel precision–recall (protocol {protocol})"),
        lines: groups
            .iter()
            .zip(&styles)
            .map(|(g, s)| ap_rel_line(g, *s))
            .collect(),
        empty_note: "no GT relation in any group: AP_rel is undefined",
    };
    let map50 = PrChart {
        title: format!("mAP@50 precision–recall, COCO 101-point (protocol {protocol})"),
        lines: groups
            .iter()
            .zip(&styles)
            .map(|(g, s)| map50_line(g, *s))
            .collect(),
        empty_note: "no GT object in any group: mAP@50 is undefined",
    };
    let classes = ClassChart {
        title: format!("Per-class detection AP, all images (protocol {protocol})"),
        classes: report.overall.per_class.clone(),
    };
    let mut written = Vec::with_capacity(6);
    let mut both = |stem: &str, fig: &dyn Fn(&Path, bool) -> Result<()>| -> Result<()> {
        for (ext, svg) in [("png", false), ("svg", true)] {
            let path = dir.join(format!("{stem}.{ext}"));
            fig(&path, svg)?;
            written.push(path);
        }
        Ok(())
    };
    both(AP_REL_PR, &|p, svg| emit(&ap_rel, p, svg))?;
    both(MAP50_PR, &|p, svg| emit(&map50, p, svg))?;
    both(PER_CLASS_AP, &|p, svg| emit(&classes, p, svg))?;
    Ok(written)
}

fn emit(fig: &impl Figure, path: &Path, svg: bool) -> Result<()> {
    if svg {
        write_svg(fig, path)
    } else {
        write_png(fig, path)
    }
}

/// One group's line of a precision–recall chart.
struct PrLine {
    label: String,
    colour: RGBColor,
    width: u32,
    points: Vec<(f64, f64)>,
}

/// The colour and line width of each group, in `groups` order: subsets outside the
/// difficulty levels take the spare colours in their order.
fn group_styles(groups: &[&GroupReport]) -> Vec<(RGBColor, u32)> {
    let mut others = 0;
    groups
        .iter()
        .map(|g| {
            let known = ["overall", "easy", "medium", "hard", "real"]
                .iter()
                .any(|k| g.name.eq_ignore_ascii_case(k));
            let colour = group_colour(&g.name, others);
            if !known {
                others += 1;
            }
            (colour, if g.name == "overall" { 3 } else { 2 })
        })
        .collect()
}

/// What the legend entry of a group's line says of its metric.
struct Summary<'a> {
    /// The metric's name (`AP_rel`).
    metric: &'a str,
    /// Its value; `None` where it is undefined.
    value: Option<f64>,
    /// What it is taken over (`12 GT relations`).
    over: String,
    /// Why it is undefined (`no GT relation`).
    undefined: &'a str,
}

/// The line of group `name` through `points`, its legend entry giving the metric's value
/// and what it is taken over, or why there is no curve.
fn pr_line(
    name: &str,
    (colour, width): (RGBColor, u32),
    s: Summary,
    points: Vec<(f64, f64)>,
) -> PrLine {
    let label = match s.value {
        Some(v) if !points.is_empty() => format!("{name}: {} {} ({})", s.metric, pct(v), s.over),
        Some(v) => format!("{name}: {} {} (no curve in the report)", s.metric, pct(v)),
        None => format!("{name}: {}, no curve", s.undefined),
    };
    PrLine {
        label,
        colour,
        width,
        points,
    }
}

fn ap_rel_line(g: &GroupReport, style: (RGBColor, u32)) -> PrLine {
    let summary = Summary {
        metric: "AP_rel",
        value: g.ap_rel,
        over: format!("{} GT relations", g.gt_relations),
        undefined: "no GT relation",
    };
    pr_line(&g.name, style, summary, envelope_steps(&g.ap_rel_curve))
}

fn map50_line(g: &GroupReport, style: (RGBColor, u32)) -> PrLine {
    let summary = Summary {
        metric: "mAP@50",
        value: g.map_50,
        over: format!("{} GT objects", g.gt_objects),
        undefined: "no GT object",
    };
    let points = g.map_50_curve.iter().map(|p| (p.recall, p.precision));
    pr_line(&g.name, style, summary, points.collect())
}

/// The all-point interpolated envelope of ranked (recall, precision) points as a step line:
/// precision at recall r is the best precision at any recall ≥ r, so that the area under
/// the line up to the last recall is the all-point AP.
fn envelope_steps(points: &[PrPoint]) -> Vec<(f64, f64)> {
    let mut env: Vec<f64> = points.iter().map(|p| p.precision).collect();
    for i in (0..env.len().saturating_sub(1)).rev() {
        env[i] = env[i].max(env[i + 1]);
    }
    let mut out = Vec::with_capacity(2 * points.len());
    let mut prev_recall = 0.0;
    for (p, e) in points.iter().zip(env) {
        if p.recall > prev_recall || out.is_empty() {
            out.push((prev_recall, e));
            out.push((p.recall, e));
            prev_recall = p.recall;
        }
    }
    out
}

/// A precision–recall chart with one line per group.
struct PrChart {
    title: String,
    lines: Vec<PrLine>,
    empty_note: &'static str,
}

impl Figure for PrChart {
    fn size(&self) -> (u32, u32) {
        (1000, 760)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Drawn {
        let ticks = nice_ticks(0.0, 1.0, 5);
        let mut chart = new_chart(
            root,
            &self.title,
            (60, 75),
            Ticked::new(0f64..1.0, ticks.clone()),
            Ticked::new(0f64..1.02, ticks),
        )?;
        style_mesh(&mut chart.configure_mesh(), "recall", "precision")
            .draw()
            .map_err(msg)?;
        for line in &self.lines {
            let style = line.colour.stroke_width(line.width);
            let legend = line.colour.stroke_width(3);
            chart
                .draw_series(LineSeries::new(line.points.iter().copied(), style))
                .map_err(msg)?
                .label(&line.label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], legend));
        }
        if self.lines.iter().all(|l| l.points.is_empty()) {
            chart
                .draw_series(std::iter::once(Text::new(
                    self.empty_note,
                    (0.5, 0.5),
                    centred(NOTE).color(&MUTED),
                )))
                .map_err(msg)?;
        }
        draw_series_legend(&mut chart, SeriesLabelPosition::LowerLeft)
    }
}

/// Bars of the per-class AP of one group.
struct ClassChart {
    title: String,
    classes: Vec<ClassReport>,
}

/// Colours of the two bars of a class.
const AP50_COLOUR: RGBColor = RGBColor(31, 119, 180);
const AP_COLOUR: RGBColor = RGBColor(255, 127, 14);

impl Figure for ClassChart {
    fn size(&self) -> (u32, u32) {
        let n = self.classes.len() as u32;
        ((160 + 34 * n).clamp(1000, 4000), 700)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Drawn {
        let n = self.classes.len();
        // Label every class while they fit (about 30 px each), else every k-th.
        let (w, _) = self.size();
        let every = (n * 30).div_ceil(w as usize - 160).max(1);
        let keys: Vec<f64> = (0..n).step_by(every).map(|i| i as f64).collect();
        let labels: Vec<String> = self.classes.iter().map(|c| c.label.to_string()).collect();
        let yticks = nice_ticks(0.0, 1.0, 5);
        let mut chart = new_chart(
            root,
            &self.title,
            (80, 75),
            Ticked::new(-0.5f64..(n.max(1) as f64 - 0.5), keys),
            Ticked::new(0f64..1.2, yticks),
        )?;
        let label_of = |v: &f64| {
            let i = v.round();
            if i >= 0.0 && (i as usize) < labels.len() {
                labels[i as usize].clone()
            } else {
                String::new()
            }
        };
        style_mesh(
            &mut chart.configure_mesh(),
            "class label (and its GT boxes)",
            "AP",
        )
        .x_label_formatter(&label_of)
        .disable_x_mesh()
        .draw()
        .map_err(msg)?;
        if n == 0 {
            chart
                .draw_series(std::iter::once(Text::new(
                    "no class: no GT object and no detection",
                    (0.0, 0.5),
                    centred(NOTE).color(&MUTED),
                )))
                .map_err(msg)?;
            return Ok(());
        }
        let half = 0.38;
        for (series, colour, name, offset) in [
            (0, AP50_COLOUR, "AP@50", -half),
            (1, AP_COLOUR, "AP@[.50:.95]", 0.0),
        ] {
            let bars = self.classes.iter().enumerate().filter_map(|(i, c)| {
                let v = if series == 0 { c.map_50 } else { c.map }?;
                let x0 = i as f64 + offset;
                Some(Rectangle::new(
                    [(x0 + 0.02, 0.0), (x0 + half - 0.02, v)],
                    colour.filled(),
                ))
            });
            chart
                .draw_series(bars)
                .map_err(msg)?
                .label(name)
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 7), (x + 18, y + 7)], colour.filled())
                });
        }
        // The values over the bars, while they fit.
        if n <= 24 {
            let values = self.classes.iter().enumerate().flat_map(|(i, c)| {
                [(c.map_50, -half / 2.0), (c.map, half / 2.0)]
                    .into_iter()
                    .filter_map(move |(v, dx)| {
                        let v = v?;
                        Some(Text::new(
                            format!("{v:.2}"),
                            (i as f64 + dx, v + 0.035),
                            centred(TICK - 3),
                        ))
                    })
            });
            chart.draw_series(values).map_err(msg)?;
        }
        // Classes with detections but no GT have no AP.
        let no_gt = self
            .classes
            .iter()
            .enumerate()
            .filter(|(_, c)| c.map_50.is_none())
            .map(|(i, _)| Text::new("no GT", (i as f64, 0.04), centred(TICK - 2).color(&MUTED)));
        chart.draw_series(no_gt).map_err(msg)?;
        // GT box counts under the class labels, where the labels are.
        let counts: Vec<(f64, u64)> = self
            .classes
            .iter()
            .enumerate()
            .step_by(every)
            .map(|(i, c)| (i as f64, c.gt_objects))
            .collect();
        for (x, count) in counts {
            let (px, py) = chart.backend_coord(&(x, 0.0));
            root.draw(&Text::new(
                format!("{count} GT"),
                (px, py + 34),
                centred(TICK - 2).color(&MUTED),
            ))
            .map_err(msg)?;
        }
        draw_series_legend(&mut chart, SeriesLabelPosition::UpperRight)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn envelope_is_the_best_precision_at_or_after_each_recall() {
        let p = |recall, precision| PrPoint { recall, precision };
        // TP, FP, TP of 2 GT: (0.5, 1), (0.5, 0.5), (1, 2/3).
        let steps = envelope_steps(&[p(0.5, 1.0), p(0.5, 0.5), p(1.0, 2.0 / 3.0)]);
        assert_eq!(
            steps,
            vec![(0.0, 1.0), (0.5, 1.0), (0.5, 2.0 / 3.0), (1.0, 2.0 / 3.0)]
        );
        // The area under the steps is the all-point AP.
        let area: f64 = steps.chunks(2).map(|s| (s[1].0 - s[0].0) * s[0].1).sum();
        assert!((area - (0.5 + 0.5 * 2.0 / 3.0)).abs() < 1e-12);
        assert!(envelope_steps(&[]).is_empty());
    }
}
