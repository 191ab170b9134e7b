//! Figures as PNG files: line charts over time or episodes, and outcome bars with 95 %
//! intervals. Drawn by `plotters` on an RGB buffer and encoded by the png crate, with
//! DejaVu Sans embedded in the binary (`font/`, its licence beside it), so no system font
//! or image library is needed.
//!
//! Owns: drawing. Must not touch: where the numbers come from. Every function takes plain
//! data ([`Panel`], [`OutcomeGroup`], [`PursuitTrace`]), so the trainer, the validator,
//! campaigns, `export` and any later command draw with the same code.
//!
//! Any data is accepted: a non-finite point leaves a gap in its line, empty series and
//! empty panels are drawn as empty axes, and a range of one value is padded.

use std::fs::File;
use std::io::BufWriter;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::prelude::*;
use plotters::style::{register_font, FontStyle};

/// DejaVu Sans, registered as plotters' `sans-serif`.
static FONT: &[u8] = include_bytes!("font/DejaVuSans.ttf");

/// The largest width or height drawn (a bigger one is refused, not allocated).
pub const MAX_SIDE: u32 = 8192;

/// Why a figure was not written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("plot {path}: size {width}x{height}: each side must be 1 to {MAX_SIDE} pixels")]
    Size {
        path: PathBuf,
        width: u32,
        height: u32,
    },
    #[error("plot {path}: the embedded font does not load")]
    Font { path: PathBuf },
    #[error("plot {path}: drawing: {message}")]
    Draw { path: PathBuf, message: String },
    #[error("plot {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("plot {path}: PNG: {source}")]
    Png {
        path: PathBuf,
        source: png::EncodingError,
    },
}

/// One line: a label for the legend (empty: left out of it) and its points.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub label: String,
    /// `(x, y)` in drawing order; a point with a non-finite coordinate breaks the line.
    pub points: Vec<(f64, f64)>,
}

/// One chart of a figure: its lines over the figure's shared x axis.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    /// Drawn above the chart.
    pub title: String,
    pub y_label: String,
    /// The y range; None: the data's, with 5 % headroom.
    pub y_range: Option<(f64, f64)>,
    pub series: Vec<Series>,
}

/// A rate and its 95 % interval, all in [0, 1].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateCi {
    pub rate: f64,
    pub low: f64,
    pub high: f64,
}

impl RateCi {
    /// From a rate and its `[low, high]` interval, as the reports hold them.
    pub fn new(rate: f64, ci95: [f64; 2]) -> RateCi {
        RateCi {
            rate,
            low: ci95[0],
            high: ci95[1],
        }
    }
}

/// One set of outcomes (a validation seed, a campaign's flown trials, a prediction).
#[derive(Debug, Clone, PartialEq)]
pub struct OutcomeGroup {
    /// The legend's text, e.g. `flown (n = 20)`.
    pub label: String,
    pub success: RateCi,
    pub collision: RateCi,
    pub timeout: RateCi,
}

/// What a pursuit did over time, per pursuer: a mission recording's, a replay's.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PursuitTrace {
    /// The evader's name (for titles).
    pub evader: String,
    pub pursuers: Vec<PursuerTrace>,
}

/// One pursuer's series; every `Vec` has one value per tick, NaN where it is unknown.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PursuerTrace {
    pub name: String,
    /// `(t_s, distance to the evader in m)`.
    pub distance_m: Vec<(f64, f64)>,
    /// Its attention on each teammate: the teammate's name, `(t_s, score)`.
    pub attention: Vec<(String, Vec<(f64, f64)>)>,
}

/// Tableau's ten colours: distinct, and readable on white.
const COLOURS: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// The colour of the i-th series (cycling).
pub fn colour(i: usize) -> RGBColor {
    COLOURS[i % COLOURS.len()]
}

/// Line charts stacked vertically over one x axis (`x_label`; from the data's first x to
/// its last),
/// `width`×`height` pixels, written to `path`.
pub fn lines(
    path: &Path,
    x_label: &str,
    panels: &[Panel],
    width: u32,
    height: u32,
) -> Result<(), PlotError> {
    let x = x_range(
        panels
            .iter()
            .flat_map(|p| &p.series)
            .flat_map(|s| &s.points),
    );
    write(path, width, height, |root| {
        let areas = root.split_evenly((panels.len().max(1), 1));
        for (panel, area) in panels.iter().zip(&areas) {
            let y = match panel.y_range {
                Some((lo, hi)) => padded(lo, hi, 0.0),
                None => data_range(panel.series.iter().flat_map(|s| &s.points).map(|p| p.1)),
            };
            let mut chart = xy_chart(area, &panel.title, x.clone(), y, x_label, &panel.y_label)?;
            let mut labelled = false;
            for (i, s) in panel.series.iter().enumerate() {
                let style = ShapeStyle::from(colour(i)).stroke_width(2);
                for run in finite_runs(&s.points) {
                    if run.len() == 1 {
                        chart
                            .draw_series(std::iter::once(Circle::new(run[0], 2, style.filled())))
                            .map_err(|e| e.to_string())?;
                    } else {
                        chart
                            .draw_series(LineSeries::new(run, style))
                            .map_err(|e| e.to_string())?;
                    }
                }
                if !s.label.is_empty() {
                    labelled = true;
                    // An empty series carries the legend entry, whatever the gaps.
                    chart
                        .draw_series(LineSeries::new(std::iter::empty(), style))
                        .map_err(|e| e.to_string())?
                        .label(&s.label)
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], style));
                }
            }
            if labelled {
                chart
                    .configure_series_labels()
                    .position(SeriesLabelPosition::UpperRight)
                    .background_style(WHITE.mix(0.85))
                    .border_style(RGBColor(150, 150, 150))
                    .label_font(("sans-serif", 13))
                    .draw()
                    .map_err(|e| e.to_string())?;
            }
        }
        Ok(())
    })
}

/// A line with a shaded band around it: `(x, y, low, high)` per point.
#[derive(Debug, Clone, PartialEq)]
pub struct Band {
    pub label: String,
    pub points: Vec<(f64, f64, f64, f64)>,
}

/// Lines with shaded bands (a mean and its interval), one colour each, on one chart
/// with y from 0 to 1.
pub fn bands(
    path: &Path,
    x_label: &str,
    y_label: &str,
    title: &str,
    series: &[Band],
    width: u32,
    height: u32,
) -> Result<(), PlotError> {
    let xs: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|b| b.points.iter().map(|p| (p.0, p.1)))
        .collect();
    let x = x_range(xs.iter());
    write(path, width, height, |root| {
        let mut chart = xy_chart(
            root,
            title,
            x.clone(),
            padded(0.0, 1.0, 0.0),
            x_label,
            y_label,
        )?;
        for (i, b) in series.iter().enumerate() {
            let c = colour(i);
            let pts: Vec<_> = b
                .points
                .iter()
                .filter(|p| p.0.is_finite() && p.1.is_finite())
                .collect();
            if pts.len() > 1 {
                let mut outline: Vec<(f64, f64)> =
                    pts.iter().map(|p| (p.0, p.3.min(1.0))).collect();
                outline.extend(pts.iter().rev().map(|p| (p.0, p.2.max(0.0))));
                chart
                    .draw_series(std::iter::once(Polygon::new(outline, c.mix(0.18).filled())))
                    .map_err(|e| e.to_string())?;
            }
            let style = ShapeStyle::from(c).stroke_width(2);
            chart
                .draw_series(LineSeries::new(pts.iter().map(|p| (p.0, p.1)), style))
                .map_err(|e| e.to_string())?
                .label(&b.label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], style));
            chart
                .draw_series(
                    pts.iter()
                        .map(|p| Circle::new((p.0, p.1), 3, style.filled())),
                )
                .map_err(|e| e.to_string())?;
        }
        if !series.is_empty() {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::LowerRight)
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(150, 150, 150))
                .label_font(("sans-serif", 13))
                .draw()
                .map_err(|e| e.to_string())?;
        }
        Ok(())
    })
}

/// A chart over `x` × `y` on `area` with the house style: a caption, light grid lines,
/// axis descriptions and tick labels.
type XyChart<'a, 'b> = ChartContext<
    'a,
    BitMapBackend<'b>,
    plotters::coord::cartesian::Cartesian2d<
        plotters::coord::types::RangedCoordf64,
        plotters::coord::types::RangedCoordf64,
    >,
>;

fn xy_chart<'a, 'b>(
    area: &'a Root<'b>,
    title: &str,
    x: Range<f64>,
    y: Range<f64>,
    x_label: &str,
    y_label: &str,
) -> Result<XyChart<'a, 'b>, String> {
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 18))
        .margin(8)
        .x_label_area_size(36)
        .y_label_area_size(56)
        .build_cartesian_2d(x, y)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .x_label_formatter(&tick_label)
        .y_label_formatter(&tick_label)
        .max_light_lines(2)
        .light_line_style(RGBColor(238, 238, 238))
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(|e| e.to_string())?;
    Ok(chart)
}

/// The outcome names along the x axis of [`outcomes`].
const OUTCOMES: [&str; 3] = ["success", "collision", "timeout"];

/// Bars of success, collision and timeout rates, one per group side by side under each
/// outcome, each with its 95 % interval as an error bar; y from 0 to 1.
pub fn outcomes(
    path: &Path,
    title: &str,
    groups: &[OutcomeGroup],
    width: u32,
    height: u32,
) -> Result<(), PlotError> {
    write(path, width, height, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..3.0, 0.0..1.0)
            .map_err(|e| e.to_string())?;
        let name = |x: &f64| {
            let k = x.floor();
            if (x - k - 0.5).abs() < 1e-6 && (0.0..3.0).contains(&k) {
                OUTCOMES[k as usize].to_string()
            } else {
                String::new()
            }
        };
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(7)
            .x_label_formatter(&name)
            .y_label_formatter(&tick_label)
            .max_light_lines(2)
            .y_desc("rate (95 % interval)")
            .light_line_style(RGBColor(238, 238, 238))
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(|e| e.to_string())?;
        let n = groups.len().max(1) as f64;
        let slot = 0.8 / n;
        for (g, group) in groups.iter().enumerate() {
            let c = colour(g);
            let rates = [group.success, group.collision, group.timeout];
            let left = |k: usize| k as f64 + 0.1 + g as f64 * slot;
            let bars = rates.iter().enumerate().map(|(k, r)| {
                let x0 = left(k) + slot * 0.08;
                let x1 = left(k) + slot * 0.92;
                Rectangle::new([(x0, 0.0), (x1, unit(r.rate))], c.filled())
            });
            chart
                .draw_series(bars)
                .map_err(|e| e.to_string())?
                .label(&group.label)
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 14, y + 5)], c.filled()));
            let black = ShapeStyle::from(BLACK).stroke_width(2);
            for (k, r) in rates.iter().enumerate() {
                let mid = left(k) + slot / 2.0;
                let (lo, hi) = (unit(r.low), unit(r.high));
                let cap = slot * 0.2;
                chart
                    .draw_series([
                        PathElement::new(vec![(mid, lo), (mid, hi)], black),
                        PathElement::new(vec![(mid - cap, lo), (mid + cap, lo)], black),
                        PathElement::new(vec![(mid - cap, hi), (mid + cap, hi)], black),
                    ])
                    .map_err(|e| e.to_string())?;
            }
        }
        if !groups.is_empty() {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(150, 150, 150))
                .label_font(("sans-serif", 14))
                .draw()
                .map_err(|e| e.to_string())?;
        }
        Ok(())
    })
}

/// Each pursuer's distance to the evader over time, one line each.
pub fn distance(
    path: &Path,
    trace: &PursuitTrace,
    width: u32,
    height: u32,
) -> Result<(), PlotError> {
    let panel = Panel {
        title: format!("each pursuer's distance to the evader ({})", trace.evader),
        y_label: "distance (m)".into(),
        y_range: None,
        series: trace
            .pursuers
            .iter()
            .map(|p| Series {
                label: p.name.clone(),
                points: p.distance_m.clone(),
            })
            .collect(),
    };
    let y = data_range(panel.series.iter().flat_map(|s| &s.points).map(|p| p.1));
    let panel = Panel {
        y_range: Some((0.0_f64.min(y.start), y.end)),
        ..panel
    };
    lines(path, "time (s)", &[panel], width, height)
}

/// Each pursuer's attention scores on its teammates over time, one chart per pursuer.
pub fn attention(
    path: &Path,
    trace: &PursuitTrace,
    width: u32,
    height: u32,
) -> Result<(), PlotError> {
    let panels: Vec<Panel> = trace
        .pursuers
        .iter()
        .map(|p| Panel {
            title: format!("attention of {}", p.name),
            y_label: "score".into(),
            y_range: Some((0.0, 1.0)),
            series: p
                .attention
                .iter()
                .map(|(to, points)| Series {
                    label: format!("on {to}"),
                    points: points.clone(),
                })
                .collect(),
        })
        .collect();
    lines(path, "time (s)", &panels, width, height)
}

/// A tick value without trailing zeros: `200`, `0.25`, `1.5e6`.
fn tick_label(v: &f64) -> String {
    let v = *v;
    if v != 0.0 && !(1e-3..1e5).contains(&v.abs()) {
        return format!("{v:.1e}");
    }
    let s = format!("{v:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".into()
    } else {
        s.into()
    }
}

fn unit(v: f64) -> f64 {
    if v.is_finite() {
        v.clamp(0.0, 1.0)
    } else {
        0.0
    }
}

/// The maximal runs of points with finite coordinates.
fn finite_runs(points: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
    let mut runs = Vec::new();
    let mut run = Vec::new();
    for &p in points {
        if p.0.is_finite() && p.1.is_finite() {
            run.push(p);
        } else if !run.is_empty() {
            runs.push(std::mem::take(&mut run));
        }
    }
    if !run.is_empty() {
        runs.push(run);
    }
    runs
}

/// The finite x values' range.
fn x_range<'a>(points: impl Iterator<Item = &'a (f64, f64)>) -> Range<f64> {
    let (lo, hi) = extent(points.map(|p| p.0));
    match (lo, hi) {
        (Some(lo), Some(hi)) => padded(lo, hi, 0.0),
        _ => 0.0..1.0,
    }
}

/// The finite values' range with 5 % headroom.
fn data_range(values: impl Iterator<Item = f64>) -> Range<f64> {
    match extent(values) {
        (Some(lo), Some(hi)) => padded(lo, hi, 0.05),
        _ => 0.0..1.0,
    }
}

fn extent(values: impl Iterator<Item = f64>) -> (Option<f64>, Option<f64>) {
    values
        .filter(|v| v.is_finite())
        .fold((None, None), |(lo, hi), v| {
            (
                Some(lo.map_or(v, |l: f64| l.min(v))),
                Some(hi.map_or(v, |h: f64| h.max(v))),
            )
        })
}

/// `lo..hi` in order, finite, widened by `frac` of its span; a single value is padded.
fn padded(lo: f64, hi: f64, frac: f64) -> Range<f64> {
    let limit = 1e300;
    let (lo, hi) = match (lo.is_finite(), hi.is_finite()) {
        (true, true) => (lo.min(hi).max(-limit), lo.max(hi).min(limit)),
        (true, false) => (lo.max(-limit), lo.max(-limit) + 1.0),
        (false, true) => (hi.min(limit) - 1.0, hi.min(limit)),
        (false, false) => (0.0, 1.0),
    };
    let span = hi - lo;
    if span <= f64::EPSILON * lo.abs().max(1.0) {
        let pad = (lo.abs() * 0.05).max(0.5);
        return (lo - pad)..(hi + pad);
    }
    (lo - frac * span)..(hi + frac * span)
}

/// Registers the embedded font once; false if it does not load.
fn font_ready() -> bool {
    static READY: OnceLock<bool> = OnceLock::new();
    *READY.get_or_init(|| register_font("sans-serif", FontStyle::Normal, FONT).is_ok())
}

type Root<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// Draws on a white `width`×`height` RGB buffer and writes it to `path` as a PNG.
fn write(
    path: &Path,
    width: u32,
    height: u32,
    draw: impl FnOnce(&Root<'_>) -> Result<(), String>,
) -> Result<(), PlotError> {
    if !(1..=MAX_SIDE).contains(&width) || !(1..=MAX_SIDE).contains(&height) {
        return Err(PlotError::Size {
            path: path.into(),
            width,
            height,
        });
    }
    if !font_ready() {
        return Err(PlotError::Font { path: path.into() });
    }
    let drawing = |message: String| PlotError::Draw {
        path: path.into(),
        message,
    };
    let mut buf = vec![255u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| drawing(e.to_string()))?;
        draw(&root).map_err(drawing)?;
        root.present().map_err(|e| drawing(e.to_string()))?;
    }
    let io = |source| PlotError::Io {
        path: path.into(),
        source,
    };
    let png_err = |source| PlotError::Png {
        path: path.into(),
        source,
    };
    let file = BufWriter::new(File::create(path).map_err(io)?);
    let mut enc = png::Encoder::new(file, width, height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().map_err(png_err)?;
    w.write_image_data(&buf).map_err(png_err)?;
    w.finish().map_err(png_err)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Decodes a PNG: its size and RGB pixels.
    fn decode(path: &Path) -> (u32, u32, Vec<u8>) {
        let d = png::Decoder::new(std::io::BufReader::new(File::open(path).unwrap()));
        let mut r = d.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!(info.color_type, png::ColorType::Rgb);
        buf.truncate(info.buffer_size());
        (info.width, info.height, buf)
    }

    fn count(pixels: &[u8], c: RGBColor) -> usize {
        pixels
            .chunks(3)
            .filter(|p| p[0] == c.0 && p[1] == c.1 && p[2] == c.2)
            .count()
    }

    fn dark(pixels: &[u8]) -> usize {
        pixels
            .chunks(3)
            .filter(|p| p.iter().all(|&v| v < 80))
            .count()
    }

    #[test]
    fn a_line_chart_is_a_png_of_the_size_asked_with_its_series_colours() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("lines.png");
        let sine: Vec<(f64, f64)> = (0..100)
            .map(|i| (i as f64, (i as f64 / 10.0).sin()))
            .collect();
        let panels = [Panel {
            title: "a sine".into(),
            y_label: "y".into(),
            y_range: None,
            series: vec![
                Series {
                    label: "sin".into(),
                    points: sine.clone(),
                },
                Series {
                    label: "".into(),
                    points: sine.iter().map(|&(x, y)| (x, -y)).collect(),
                },
            ],
        }];
        lines(&p, "x", &panels, 640, 360).unwrap();
        let (w, h, px) = decode(&p);
        assert_eq!((w, h), (640, 360));
        assert!(count(&px, colour(0)) > 200, "the first series is drawn");
        assert!(count(&px, colour(1)) > 200, "the second series is drawn");
        assert!(dark(&px) > 300, "axes and text are drawn");
    }

    #[test]
    fn text_is_drawn_with_the_embedded_font() {
        let tmp = tempfile::tempdir().unwrap();
        let (a, b) = (tmp.path().join("a.png"), tmp.path().join("b.png"));
        let panel = |title: &str| Panel {
            title: title.into(),
            y_label: String::new(),
            y_range: Some((0.0, 1.0)),
            series: vec![],
        };
        lines(&a, "", &[panel("")], 400, 200).unwrap();
        lines(&b, "", &[panel("WWWWWWWW MMMMMMMM")], 400, 200).unwrap();
        let (da, db) = (dark(&decode(&a).2), dark(&decode(&b).2));
        assert!(db > da + 100, "a title adds dark pixels: {da} -> {db}");
    }

    #[test]
    fn outcome_bars_are_drawn_per_group_with_interval_bars() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("outcomes.png");
        let g = |label: &str, s: f64| OutcomeGroup {
            label: label.into(),
            success: RateCi::new(s, [s - 0.05, s + 0.05]),
            collision: RateCi::new(0.1, [0.05, 0.2]),
            timeout: RateCi::new(1.0 - s - 0.1, [0.0, 0.2]),
        };
        outcomes(
            &p,
            "outcomes",
            &[g("flown", 0.8), g("ideal", 0.6)],
            700,
            400,
        )
        .unwrap();
        let (w, h, px) = decode(&p);
        assert_eq!((w, h), (700, 400));
        let (first, second) = (count(&px, colour(0)), count(&px, colour(1)));
        assert!(first > 2000 && second > 2000, "{first} {second}");
        // Bar areas follow the rates: 0.8 + 0.1 + 0.1 against 0.6 + 0.1 + 0.3, the same
        // total, so the areas are near equal; a bar of 0.8 against 0.6 shows in the
        // success column alone, checked by the pixel rows below.
        let col_height = |c: RGBColor| {
            (0..h)
                .filter(|&y| {
                    let row = &px[(y * w * 3) as usize..((y + 1) * w * 3) as usize];
                    count(&row[..(w as usize / 3) * 3], c) > 0
                })
                .count()
        };
        let (h0, h1) = (col_height(colour(0)), col_height(colour(1)));
        let ratio = h0 as f64 / h1 as f64;
        assert!(
            (ratio - 0.8 / 0.6).abs() < 0.1,
            "success bars {h0} and {h1} px high"
        );
    }

    #[test]
    fn a_recording_trace_draws_distance_and_attention() {
        let tmp = tempfile::tempdir().unwrap();
        let t: Vec<f64> = (0..50).map(|i| i as f64 * 0.1).collect();
        let trace = PursuitTrace {
            evader: "e".into(),
            pursuers: ["p1", "p2"]
                .iter()
                .enumerate()
                .map(|(i, n)| PursuerTrace {
                    name: n.to_string(),
                    distance_m: t.iter().map(|&t| (t, 3.0 - t * 0.5 + i as f64)).collect(),
                    attention: vec![(
                        if i == 0 { "p2" } else { "p1" }.to_string(),
                        t.iter().map(|&t| (t, 0.5 + 0.1 * t.sin())).collect(),
                    )],
                })
                .collect(),
        };
        let (d, a) = (tmp.path().join("d.png"), tmp.path().join("a.png"));
        distance(&d, &trace, 800, 400).unwrap();
        attention(&a, &trace, 800, 600).unwrap();
        let (dw, dh, dpx) = decode(&d);
        let (aw, ah, apx) = decode(&a);
        assert_eq!((dw, dh, aw, ah), (800, 400, 800, 600));
        assert!(count(&dpx, colour(0)) > 100 && count(&dpx, colour(1)) > 100);
        assert!(count(&apx, colour(0)) > 200, "one attention line per chart");
    }

    #[test]
    fn degenerate_data_draws_and_bad_sizes_are_errors() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("odd.png");
        let nan = f64::NAN;
        let series = |points: Vec<(f64, f64)>| Series {
            label: "s".into(),
            points,
        };
        let panels = [
            Panel {
                title: "gaps".into(),
                y_label: "".into(),
                y_range: Some((f64::INFINITY, nan)),
                series: vec![
                    series(vec![(0.0, 1.0), (1.0, nan), (2.0, 2.0), (3.0, 2.5)]),
                    series(vec![]),
                    series(vec![(nan, nan)]),
                ],
            },
            Panel {
                title: "one point".into(),
                y_label: "".into(),
                y_range: None,
                series: vec![series(vec![(5.0, 5.0)]), series(vec![(1e308, -1e308)])],
            },
            Panel {
                title: "empty".into(),
                y_label: "".into(),
                y_range: Some((1.0, 1.0)),
                series: vec![],
            },
        ];
        lines(&p, "x", &panels, 300, 300).unwrap();
        assert_eq!(decode(&p).0, 300);
        lines(&p, "x", &[], 10, 10).unwrap();
        outcomes(&p, "none", &[], 200, 100).unwrap();
        distance(&p, &PursuitTrace::default(), 200, 100).unwrap();
        for (w, h) in [(0, 10), (10, 0), (MAX_SIDE + 1, 10)] {
            let e = lines(&p, "x", &panels, w, h).unwrap_err();
            assert!(matches!(e, PlotError::Size { .. }), "{e}");
        }
        let e = lines(&tmp.path().join("no/such/dir.png"), "x", &[], 10, 10).unwrap_err();
        assert!(e.to_string().contains("no/such/dir.png"), "{e}");
    }

    #[test]
    fn tick_labels_drop_trailing_zeros() {
        let l = |v: f64| tick_label(&v);
        assert_eq!(
            [l(200.0), l(0.25), l(-0.0), l(0.0), l(-1.5), l(2.5e6)],
            ["200", "0.25", "0", "0", "-1.5", "2.5e6"]
        );
    }

    #[test]
    fn ranges_are_ordered_finite_and_padded() {
        assert_eq!(padded(2.0, 1.0, 0.0), 1.0..2.0);
        let r = padded(3.0, 3.0, 0.05);
        assert!(r.start < 3.0 && r.end > 3.0);
        let r = padded(f64::NAN, f64::NEG_INFINITY, 0.05);
        assert!(r.start.is_finite() && r.end > r.start);
        assert_eq!(data_range([f64::NAN].into_iter()), 0.0..1.0);
        // A mission's clock starts before the pursuit: the x axis starts with the data.
        assert_eq!(
            x_range([(54.0, 1.0), (f64::NAN, 0.0), (78.0, 2.0)].iter()),
            54.0..78.0
        );
        assert_eq!(
            finite_runs(&[(0.0, 0.0), (1.0, f64::NAN), (2.0, 1.0), (3.0, 1.0)]).len(),
            2
        );
    }
}
