//! Shared drawing machinery: the embedded font, the colours, tick placement, and rendering
//! one figure to PNG bytes or SVG text.

use std::path::Path;
use std::sync::OnceLock;

use ab_glyph::FontRef;
use image::ImageEncoder;
use std::ops::Range;

use plotters::chart::MeshStyle;
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{register_font, FontStyle, RGBColor};

use crate::error::{PlotError, Result};
use crate::fsio::write_atomic;
use crate::text::GlyphText;

/// DejaVu Sans cut to Latin-1 and a few symbols (fonts/README.md); its license is
/// fonts/LICENSE-DejaVu.txt.
const FONT: &[u8] = include_bytes!("../fonts/DejaVuSans-subset.ttf");

/// The family every text of the crate uses; the embedded font is registered under it.
pub(crate) const FAMILY: &str = "sans-serif";

/// Text sizes in pixels.
pub(crate) const TITLE: u32 = 24;
pub(crate) const AXIS: u32 = 19;
pub(crate) const TICK: u32 = 16;
pub(crate) const LEGEND: u32 = 16;
pub(crate) const NOTE: u32 = 19;

/// What a drawing step returns: the chart library's message on failure.
pub(crate) type Drawn = std::result::Result<(), String>;

/// Turns any drawing error into its message.
pub(crate) fn msg<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

/// One picture, drawable on any backend.
pub(crate) trait Figure {
    /// Width and height in pixels.
    fn size(&self) -> (u32, u32);
    /// Draws onto a white `root` of [`Figure::size`].
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Drawn;
}

/// The embedded font, registered with plotters (which keeps it in a global table) on the
/// first call.
fn font() -> std::result::Result<&'static FontRef<'static>, String> {
    static FONT_REF: OnceLock<Option<FontRef<'static>>> = OnceLock::new();
    FONT_REF
        .get_or_init(|| {
            let font = FontRef::try_from_slice(FONT).ok()?;
            register_font(FAMILY, FontStyle::Normal, FONT).ok()?;
            Some(font)
        })
        .as_ref()
        .ok_or_else(|| "the embedded font does not parse".to_string())
}

/// The figure as an RGB8 PNG.
fn png_bytes(fig: &impl Figure, path: &Path) -> Result<Vec<u8>> {
    let draw_err = |message| PlotError::Draw {
        path: path.to_path_buf(),
        message,
    };
    let font = font().map_err(draw_err)?;
    let (w, h) = fig.size();
    let mut pixels = vec![0u8; w as usize * h as usize * 3];
    {
        let backend = BitMapBackend::with_buffer(&mut pixels, (w, h));
        let root = GlyphText::new(backend, font.clone()).into_drawing_area();
        root.fill(&WHITE).map_err(|e| draw_err(msg(e)))?;
        fig.draw(&root).map_err(draw_err)?;
        root.present().map_err(|e| draw_err(msg(e)))?;
    }
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new(&mut png)
        .write_image(&pixels, w, h, image::ExtendedColorType::Rgb8)
        .map_err(|source| PlotError::Encode {
            path: path.to_path_buf(),
            source,
        })?;
    Ok(png)
}

/// The figure as SVG text.
fn svg_string(fig: &impl Figure, path: &Path) -> Result<String> {
    let draw_err = |message| PlotError::Draw {
        path: path.to_path_buf(),
        message,
    };
    font().map_err(draw_err)?;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, fig.size()).into_drawing_area();
        root.fill(&WHITE).map_err(|e| draw_err(msg(e)))?;
        fig.draw(&root).map_err(draw_err)?;
        root.present().map_err(|e| draw_err(msg(e)))?;
    }
    Ok(svg)
}

/// Draws the figure and writes it to `path` as PNG.
pub(crate) fn write_png(fig: &impl Figure, path: &Path) -> Result<()> {
    write_atomic(path, &png_bytes(fig, path)?)
}

/// Draws the figure and writes it to `path` as SVG.
pub(crate) fn write_svg(fig: &impl Figure, path: &Path) -> Result<()> {
    write_atomic(path, svg_string(fig, path)?.as_bytes())
}

/// A text style of the crate's font.
pub(crate) fn text(size: u32) -> TextStyle<'static> {
    (FAMILY, size).into_font().color(&TEXT)
}

/// The same, anchored at its centre.
pub(crate) fn centred(size: u32) -> TextStyle<'static> {
    text(size).pos(Pos::new(HPos::Center, VPos::Center))
}

/// How a legend entry is marked.
#[derive(Clone, Copy)]
pub(crate) enum Mark {
    /// A line of this colour and width.
    Line(RGBColor, u32),
    /// A dashed line.
    Dashed(RGBColor),
    /// A filled triangle.
    Triangle(RGBColor),
}

/// A legend drawn as a column at the left of `area` (beside a chart, not over it), its
/// first entry `top` pixels down.
pub(crate) fn side_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    top: i32,
    entries: &[(Mark, String)],
) -> Drawn {
    let x = 12;
    for (i, (mark, label)) in entries.iter().enumerate() {
        let y = top + 28 * i as i32;
        match *mark {
            Mark::Line(c, w) => area
                .draw(&PathElement::new(
                    vec![(x, y), (x + 28, y)],
                    c.stroke_width(w),
                ))
                .map_err(msg)?,
            Mark::Dashed(c) => {
                for x0 in [x, x + 11, x + 22] {
                    area.draw(&PathElement::new(
                        vec![(x0, y), (x0 + 6, y)],
                        c.stroke_width(2),
                    ))
                    .map_err(msg)?;
                }
            }
            Mark::Triangle(c) => area
                .draw(&TriangleMarker::new((x + 14, y), 8, c.filled()))
                .map_err(msg)?,
        }
        area.draw(&Text::new(
            label.as_str(),
            (x + 38, y),
            text(LEGEND).pos(Pos::new(HPos::Left, VPos::Center)),
        ))
        .map_err(msg)?;
    }
    Ok(())
}

/// A chart on two [`Ticked`] axes.
pub(crate) type Chart<'a, DB> = ChartContext<'a, DB, Cartesian2d<Ticked, Ticked>>;

/// A chart on `area` in the crate's style: `title` above it, `label_areas` (x, y) pixels
/// for the tick labels and axis descriptions, axes `x` and `y`.
pub(crate) fn new_chart<'a, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, Shift>,
    title: &str,
    label_areas: (u32, u32),
    x: Ticked,
    y: Ticked,
) -> std::result::Result<Chart<'a, DB>, String> {
    ChartBuilder::on(area)
        .caption(title, text(TITLE))
        .margin(20)
        .x_label_area_size(label_areas.0)
        .y_label_area_size(label_areas.1)
        .build_cartesian_2d(x, y)
        .map_err(msg)
}

/// [`tick_label`] as a label formatter.
fn tick_text(v: &f64) -> String {
    tick_label(*v)
}

/// The crate's grid on a chart's `mesh`: the axis descriptions, tick labels by
/// [`tick_label`] (a caller may set other formatters after), light grey lines at the ticks
/// only and near-black axes.
pub(crate) fn style_mesh<'m, 'a, 'b, DB: DrawingBackend>(
    mesh: &'m mut MeshStyle<'a, 'b, Ticked, Ticked, DB>,
    x_desc: &str,
    y_desc: &str,
) -> &'m mut MeshStyle<'a, 'b, Ticked, Ticked, DB> {
    mesh.x_desc(x_desc)
        .y_desc(y_desc)
        .axis_desc_style(text(AXIS))
        .label_style(text(TICK))
        .x_label_formatter(&tick_text)
        .y_label_formatter(&tick_text)
        .light_line_style(WHITE)
        .bold_line_style(RGBColor(225, 225, 225))
        .axis_style(TEXT)
}

/// Draws the legend of a chart's labelled series at `position`, in a framed white box.
pub(crate) fn draw_series_legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    position: SeriesLabelPosition,
) -> Drawn {
    chart
        .configure_series_labels()
        .position(position)
        .margin(12)
        .label_font(text(LEGEND))
        .background_style(WHITE.mix(0.9))
        .border_style(RGBColor(190, 190, 190))
        .draw()
        .map_err(msg)
}

/// Near-black for text and axes.
pub(crate) const TEXT: RGBColor = RGBColor(34, 34, 34);
/// Grey for notes and raw data under a smoothed line.
pub(crate) const MUTED: RGBColor = RGBColor(120, 120, 120);

/// The colour of a group: the difficulty levels keep theirs across charts (easy green,
/// medium orange, hard red, real purple), other subsets take the rest in order, and
/// "overall" is near-black.
pub(crate) fn group_colour(name: &str, other_index: usize) -> RGBColor {
    const OTHERS: [RGBColor; 5] = [
        RGBColor(31, 119, 180),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(188, 189, 34),
        RGBColor(23, 190, 207),
    ];
    match name.to_ascii_lowercase().as_str() {
        "overall" => TEXT,
        "easy" => RGBColor(44, 160, 44),
        "medium" => RGBColor(255, 127, 14),
        "hard" => RGBColor(214, 39, 40),
        "real" => RGBColor(148, 103, 189),
        _ => OTHERS[other_index % OTHERS.len()],
    }
}

/// A linear f64 axis with the given tick values (plotters' own `with_key_points` loses
/// the label formatter of an f64 axis).
pub(crate) struct Ticked {
    inner: RangedCoordf64,
    ticks: Vec<f64>,
}

impl Ticked {
    /// The axis `lo..hi` with ticks at `ticks`.
    pub(crate) fn new(range: Range<f64>, ticks: Vec<f64>) -> Self {
        Self {
            inner: range.into(),
            ticks,
        }
    }
}

impl Ranged for Ticked {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        self.inner.map(value, limit)
    }

    fn key_points<Hint: KeyPointHint>(&self, hint: Hint) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            Vec::new()
        } else {
            self.ticks.clone()
        }
    }

    fn range(&self) -> Range<f64> {
        self.inner.range()
    }
}

/// About `target` round tick values covering `lo..=hi` (steps of 1, 2 or 5 × 10^k).
pub(crate) fn nice_ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    if hi <= lo || !lo.is_finite() || !hi.is_finite() {
        return vec![lo];
    }
    let raw = (hi - lo) / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let m = [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .find(|m| m * mag >= raw)
        .unwrap_or(10.0);
    let step = m * mag;
    // i·m / 10^k rather than i·(m·10^−k), so that 0.6 prints as 0.6.
    let tick = |i: i64| {
        if mag >= 1.0 {
            i as f64 * step
        } else {
            i as f64 * m / (1.0 / mag).round()
        }
    };
    let first = (lo / step).ceil() as i64;
    let last = (hi / step + 1e-9).floor() as i64;
    (first..=last).map(tick).collect()
}

/// A tick label without trailing zeros ("0.25", "3", "1200", "0.001").
pub(crate) fn tick_label(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let decimals = (-(v.abs().log10().floor()) as i32).clamp(0, 6) as usize + 1;
    let s = format!("{v:.decimals$}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    s.to_string()
}

/// A fraction as a percentage with one decimal ("45.3%").
pub(crate) fn pct(v: f64) -> String {
    format!("{:.1}%", 100.0 * v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        assert_eq!(nice_ticks(0.0, 1.0, 5), vec![0.0, 0.2, 0.4, 0.6, 0.8, 1.0]);
        assert_eq!(
            nice_ticks(0.0, 1200.0, 6),
            vec![0.0, 200.0, 400.0, 600.0, 800.0, 1000.0, 1200.0]
        );
        assert_eq!(nice_ticks(3.0, 3.0, 5), vec![3.0]);
        let t = nice_ticks(0.0, 7.0, 8);
        assert_eq!(t.first(), Some(&0.0));
        assert_eq!(t.last(), Some(&7.0));
    }

    #[test]
    fn tick_labels_drop_trailing_zeros() {
        assert_eq!(tick_label(0.0), "0");
        assert_eq!(tick_label(0.2), "0.2");
        assert_eq!(tick_label(0.25), "0.25");
        assert_eq!(tick_label(1200.0), "1200");
        assert_eq!(tick_label(0.001), "0.001");
        assert_eq!(tick_label(0.6000000000000001), "0.6");
        assert_eq!(tick_label(20.0), "20");
    }
}
