//! A chart comparing models ([`write_comparison_chart`]): for each metric a panel of
//! grouped bars, one group per difficulty level (and overall), one bar per model.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::error::Result;
use crate::render::{
    centred, draw_series_legend, msg, new_chart, nice_ticks, style_mesh, write_png, Drawn, Figure,
    Ticked, TICK,
};

/// One metric of the chart: each model's value on every group (`None`: undefined, no
/// bar).
#[derive(Debug, Clone, PartialEq)]
pub struct ChartPanel {
    /// The metric, as the panel's title (`mAP@50`).
    pub metric: String,
    /// `(model, value per group)`, in the order of [`ComparisonChart::groups`], values
    /// as fractions in `[0, 1]`.
    pub series: Vec<(String, Vec<Option<f64>>)>,
}

/// Models compared metric by metric.
#[derive(Debug, Clone, PartialEq)]
pub struct ComparisonChart {
    /// The figure's title.
    pub title: String,
    /// The x groups (`Easy`, `Medium`, `Hard`, `Overall`).
    pub groups: Vec<String>,
    /// One panel per metric, side by side.
    pub panels: Vec<ChartPanel>,
}

/// Colours of the models' bars, in order.
const MODEL_COLOURS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// Writes `chart` to `path` as PNG (atomically).
pub fn write_comparison_chart(chart: &ComparisonChart, path: &Path) -> Result<()> {
    write_png(chart, path)
}

impl Figure for ComparisonChart {
    fn size(&self) -> (u32, u32) {
        let panels = self.panels.len().max(1) as u32;
        let models = self.panels.first().map_or(1, |p| p.series.len()) as u32;
        let groups = self.groups.len().max(1) as u32;
        let panel_width = (140 + groups * (40 + 26 * models)).clamp(520, 1600);
        (panel_width * panels, 640)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Drawn {
        let areas = root.split_evenly((1, self.panels.len().max(1)));
        for (panel, area) in self.panels.iter().zip(&areas) {
            self.draw_panel(panel, area)?;
        }
        Ok(())
    }
}

impl ComparisonChart {
    fn draw_panel<DB: DrawingBackend>(
        &self,
        panel: &ChartPanel,
        area: &DrawingArea<DB, Shift>,
    ) -> Drawn {
        let n = self.groups.len();
        let top = panel
            .series
            .iter()
            .flat_map(|(_, v)| v.iter().flatten())
            .fold(0.0f64, |a, &b| a.max(b));
        let hi = (top * 1.25).clamp(0.05, 1.2);
        let mut chart = new_chart(
            area,
            &format!("{}: {}", self.title, panel.metric),
            (60, 75),
            Ticked::new(
                -0.5..(n.max(1) as f64 - 0.5),
                (0..n).map(|i| i as f64).collect(),
            ),
            Ticked::new(0.0..hi, nice_ticks(0.0, hi, 5)),
        )?;
        let groups = self.groups.clone();
        let label_of = move |v: &f64| {
            let i = v.round();
            if i >= 0.0 && (i as usize) < groups.len() {
                groups[i as usize].clone()
            } else {
                String::new()
            }
        };
        style_mesh(&mut chart.configure_mesh(), "", &panel.metric)
            .x_label_formatter(&label_of)
            .disable_x_mesh()
            .draw()
            .map_err(msg)?;
        let models = panel.series.len().max(1);
        let width = 0.8 / models as f64;
        for (m, (name, values)) in panel.series.iter().enumerate() {
            let colour = MODEL_COLOURS[m % MODEL_COLOURS.len()];
            let x_of = |g: usize| g as f64 - 0.4 + width * m as f64;
            let bars = values.iter().enumerate().filter_map(|(g, v)| {
                let v = (*v)?;
                Some(Rectangle::new(
                    [(x_of(g) + 0.01, 0.0), (x_of(g) + width - 0.01, v)],
                    colour.filled(),
                ))
            });
            chart
                .draw_series(bars)
                .map_err(msg)?
                .label(name.as_str())
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 7), (x + 18, y + 7)], colour.filled())
                });
            let labels = values.iter().enumerate().filter_map(|(g, v)| {
                let v = (*v)?;
                Some(Text::new(
                    format!("{:.1}", 100.0 * v),
                    (x_of(g) + width / 2.0, v + hi * 0.03),
                    centred(TICK - 4),
                ))
            });
            chart.draw_series(labels).map_err(msg)?;
        }
        draw_series_legend(&mut chart, SeriesLabelPosition::UpperRight)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_chart_of_two_models_is_written_as_png() {
        let chart = ComparisonChart {
            title: "t".into(),
            groups: vec!["Easy".into(), "Overall".into()],
            panels: vec![ChartPanel {
                metric: "AP_rel".into(),
                series: vec![
                    ("a".into(), vec![Some(0.3), None]),
                    ("b".into(), vec![Some(0.1), Some(0.2)]),
                ],
            }],
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.png");
        write_comparison_chart(&chart, &path).unwrap();
        let img = image::open(&path).unwrap();
        assert_eq!((img.width(), img.height()), chart.size());
    }
}
