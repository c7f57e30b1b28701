//! The report's charts, drawn with plotters' SVG backend (text goes out as `<text>`,
//! so no font is needed to draw). A chart is one or more panels stacked over a shared
//! x axis; along the track the curves are shaded. Long signals are decimated per pixel
//! column by min and max, so peaks survive and a figure stays a few tens of kB.

use crate::math;
use plotters::prelude::*;

/// Width of every chart, px; the page scales it down on a narrow window.
pub const WIDTH_PX: u32 = 760;
const Y_LABEL_AREA_PX: u32 = 64;
const X_LABEL_AREA_PX: u32 = 36;
const MARGIN_PX: u32 = 10;

/// Pixel columns of the plotting area of a panel `width_px` wide: what decimation
/// keeps per series.
pub fn plot_columns(width_px: u32) -> usize {
    width_px.saturating_sub(Y_LABEL_AREA_PX + 2 * MARGIN_PX).max(16) as usize
}

/// Colours that stay apart for colour-blind readers (Okabe and Ito), by role.
pub mod colour {
    use plotters::style::RGBColor;
    pub const SIMULATION: RGBColor = RGBColor(0x22, 0x22, 0x22);
    pub const SIMULATION_3D: RGBColor = RGBColor(0xCC, 0x79, 0xA7);
    pub const GAUGES: RGBColor = RGBColor(0x00, 0x72, 0xB2);
    pub const LASERS: RGBColor = RGBColor(0xE6, 0x9F, 0x00);
    pub const MEASURED: RGBColor = RGBColor(0xD5, 0x5E, 0x00);
    pub const TRUTH: RGBColor = RGBColor(0x00, 0x9E, 0x73);
    pub const INITIAL: RGBColor = RGBColor(0x99, 0x99, 0x99);
    pub const EXTRA: [RGBColor; 6] = [
        RGBColor(0x00, 0x72, 0xB2),
        RGBColor(0xD5, 0x5E, 0x00),
        RGBColor(0x00, 0x9E, 0x73),
        RGBColor(0xCC, 0x79, 0xA7),
        RGBColor(0xE6, 0x9F, 0x00),
        RGBColor(0x56, 0xB4, 0xE9),
    ];
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Style {
    Line,
    Dashed,
    Points,
}

/// One line of a panel: (x, y) in data order; a non-finite y breaks the line.
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub colour: RGBColor,
    pub style: Style,
    pub points: Vec<(f64, f64)>,
}

impl Series {
    pub fn new(name: impl Into<String>, colour: RGBColor, style: Style, points: Vec<(f64, f64)>) -> Series {
        Series {
            name: name.into(),
            colour,
            style,
            points,
        }
    }

    /// From parallel columns.
    pub fn of(name: impl Into<String>, colour: RGBColor, style: Style, x: &[f64], y: &[f64]) -> Series {
        Series::new(name, colour, style, x.iter().copied().zip(y.iter().copied()).collect())
    }
}

#[derive(Debug, Clone)]
pub struct Panel {
    pub y_label: String,
    pub series: Vec<Series>,
}

#[derive(Debug, Clone)]
pub struct Chart {
    pub x_label: String,
    pub panels: Vec<Panel>,
    /// x spans shaded in every panel (the curves, along the track): from, to and the
    /// shade's opacity.
    pub shade: Vec<(f64, f64, f64)>,
    pub panel_height_px: u32,
    /// Panels side by side per row (1: stacked); every panel keeps its own x axis.
    pub grid_columns: usize,
    /// One y range for every panel (the same quantity shown apart).
    pub shared_y: bool,
}

/// What was drawn of a series: enough for a reader (and a test) to check a figure
/// against its artifact.
#[derive(Debug, Clone, PartialEq)]
pub struct Drawn {
    pub panel: String,
    pub name: String,
    pub samples: usize,
    pub plotted: usize,
    pub first: Option<(f64, f64)>,
    pub last: Option<(f64, f64)>,
}

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("nothing to draw in panel `{0}`: every series is empty")]
    Empty(String),
    #[error("drawing failed: {0}")]
    Backend(String),
}

fn backend<E: std::fmt::Debug>(e: E) -> PlotError {
    PlotError::Backend(format!("{e:?}"))
}

/// The points kept of a series drawn `columns` pixel columns wide over `x_range`: in
/// each run of consecutive samples that fall in one column, the lowest and the
/// highest (in their order), and always the first and last sample; a non-finite y
/// is kept as a break. Order is preserved, so a line that doubles back stays right.
pub fn decimate(points: &[(f64, f64)], x_range: (f64, f64), columns: usize) -> Vec<(f64, f64)> {
    if points.len() <= 2 * columns {
        return points.to_vec();
    }
    let (x0, x1) = x_range;
    let width = (x1 - x0).abs().max(f64::MIN_POSITIVE);
    let column_of = |x: f64| (((x - x0) / width) * columns as f64).floor() as i64;
    let mut out: Vec<(f64, f64)> = Vec::with_capacity(2 * columns + 2);
    let mut run: Vec<(f64, f64)> = Vec::new();
    let mut run_column = i64::MIN;
    let flush = |run: &mut Vec<(f64, f64)>, out: &mut Vec<(f64, f64)>| {
        if run.is_empty() {
            return;
        }
        let (mut lo, mut hi) = (0, 0);
        for (i, p) in run.iter().enumerate() {
            if p.1 < run[lo].1 {
                lo = i;
            }
            if p.1 > run[hi].1 {
                hi = i;
            }
        }
        let (a, b) = (lo.min(hi), lo.max(hi));
        out.push(run[a]);
        if b != a {
            out.push(run[b]);
        }
        run.clear();
    };
    for &p in points {
        if !p.1.is_finite() || !p.0.is_finite() {
            flush(&mut run, &mut out);
            run_column = i64::MIN;
            out.push((p.0, f64::NAN));
            continue;
        }
        let c = column_of(p.0);
        if c != run_column {
            flush(&mut run, &mut out);
            run_column = c;
        }
        run.push(p);
    }
    flush(&mut run, &mut out);
    // the ends of the signal are its ends, whatever its extremes
    let finite = |p: &&(f64, f64)| p.0.is_finite() && p.1.is_finite();
    if let (Some(&first), Some(at)) = (points.iter().find(finite), out.iter().position(|p| finite(&p))) {
        if out[at] != first {
            out.insert(at, first);
        }
    }
    if let (Some(&last), Some(at)) = (points.iter().rev().find(finite), out.iter().rposition(|p| finite(&p))) {
        if out[at] != last {
            out.insert(at + 1, last);
        }
    }
    out
}

/// Scatter points thinned to one per pixel cell (`columns` x `rows` over the ranges),
/// the first of each in data order: a thousand points on one pixel draw as one.
pub fn thin_points(points: &[(f64, f64)], x_range: (f64, f64), y_range: (f64, f64), columns: usize, rows: usize) -> Vec<(f64, f64)> {
    let cell = |v: f64, (lo, hi): (f64, f64), n: usize| (((v - lo) / (hi - lo).max(f64::MIN_POSITIVE)) * n as f64).floor() as i64;
    let mut seen = std::collections::BTreeSet::new();
    let finite: Vec<(f64, f64)> = points.iter().copied().filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
    let mut kept: Vec<(f64, f64)> = finite
        .iter()
        .copied()
        .filter(|p| seen.insert((cell(p.0, x_range, columns), cell(p.1, y_range, rows))))
        .collect();
    // the last point stays the last, as in a line
    if let (Some(&last), Some(&kept_last)) = (finite.last(), kept.last()) {
        if last != kept_last {
            kept.retain(|p| *p != last);
            kept.push(last);
        }
    }
    kept
}

fn finite_bounds(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    values
        .filter(|v| v.is_finite())
        .fold(None, |acc, v| Some(acc.map_or((v, v), |(a, b): (f64, f64)| (a.min(v), b.max(v)))))
}

/// A range with a margin, never empty.
fn padded((lo, hi): (f64, f64), share: f64) -> (f64, f64) {
    let span = hi - lo;
    if span <= 1e-12 * (lo.abs() + hi.abs()).max(1e-12) {
        let d = if lo.abs() > 0.0 { lo.abs() * 0.05 } else { 1.0 };
        return (lo - d, hi + d);
    }
    (lo - share * span, hi + share * span)
}

/// Splits a series at its breaks into drawable runs.
fn runs(points: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
    let mut out = vec![Vec::new()];
    for &p in points {
        if p.1.is_finite() && p.0.is_finite() {
            out.last_mut().expect("one run").push(p);
        } else if !out.last().expect("one run").is_empty() {
            out.push(Vec::new());
        }
    }
    out.retain(|r| !r.is_empty());
    out
}

/// Axis numbers with as few digits as the span needs.
fn tick(v: f64, span: f64) -> String {
    let digits = if span >= 50.0 {
        0
    } else if span >= 5.0 {
        1
    } else if span >= 0.5 {
        2
    } else {
        ((-math::log10(span)).ceil() as usize + 2).min(8)
    };
    let text = format!("{v:.digits$}");
    // "-0.0" reads as a sign error
    if text.trim_start_matches('-').chars().all(|c| c == '0' || c == '.') {
        text.trim_start_matches('-').to_owned()
    } else {
        text
    }
}

const LEGEND_LINE_PX: u32 = 20;
const LEGEND_FONT_PX: u32 = 13;

/// The legend's entries (each name once, in order of first appearance) laid out in
/// lines across the chart's width: (line, x offset, entry).
fn legend_layout(chart: &Chart) -> Vec<(u32, u32, &Series)> {
    let mut entries: Vec<&Series> = Vec::new();
    for s in chart.panels.iter().flat_map(|p| &p.series) {
        if !s.name.is_empty() && !entries.iter().any(|e| e.name == s.name) {
            entries.push(s);
        }
    }
    let start = Y_LABEL_AREA_PX + MARGIN_PX;
    let (mut line, mut x) = (0, start);
    let mut out = Vec::new();
    for e in entries {
        // the naive width of sans-serif text: 0.6 em a character
        let width = 26 + (0.6 * LEGEND_FONT_PX as f64 * e.name.chars().count() as f64).ceil() as u32 + 18;
        if x + width > WIDTH_PX && x > start {
            line += 1;
            x = start;
        }
        out.push((line, x, e));
        x += width;
    }
    out
}

/// Draws the chart; returns the SVG and what was drawn of every series.
pub fn draw(chart: &Chart) -> Result<(String, Vec<Drawn>), PlotError> {
    let all_x = chart
        .panels
        .iter()
        .flat_map(|p| p.series.iter().flat_map(|s| s.points.iter().map(|q| q.0)));
    let x_range = finite_bounds(all_x).ok_or_else(|| PlotError::Empty(chart.x_label.clone()))?;
    let x_range = if x_range.1 > x_range.0 { x_range } else { padded(x_range, 0.05) };
    let grid = chart.grid_columns.max(1);
    let rows = chart.panels.len().div_ceil(grid);
    let legend = legend_layout(chart);
    let legend_px = legend.last().map_or(0, |(line, _, _)| (line + 1) * LEGEND_LINE_PX + 6);
    let height = chart.panel_height_px * rows as u32 + legend_px;
    let columns = plot_columns(WIDTH_PX / grid as u32);
    let plot_rows = chart.panel_height_px.saturating_sub(X_LABEL_AREA_PX + 2 * MARGIN_PX).max(16) as usize;
    let shared_y = if chart.shared_y {
        finite_bounds(
            chart
                .panels
                .iter()
                .flat_map(|p| p.series.iter().flat_map(|s| s.points.iter().map(|q| q.1))),
        )
    } else {
        None
    };
    let mut svg = String::new();
    let mut drawn = Vec::new();
    {
        let root = SVGBackend::with_string(&mut svg, (WIDTH_PX, height)).into_drawing_area();
        root.fill(&WHITE).map_err(backend)?;
        // the legend above the panels, where it hides no data
        let (legend_area, body) = root.split_vertically(legend_px);
        for (line, x, s) in &legend {
            let y = (line * LEGEND_LINE_PX + LEGEND_LINE_PX / 2 + 4) as i32;
            let x = *x as i32;
            let stroke = s.colour.stroke_width(2);
            match s.style {
                Style::Line => legend_area.draw(&PathElement::new(vec![(x, y), (x + 20, y)], stroke)),
                Style::Dashed => {
                    legend_area
                        .draw(&PathElement::new(vec![(x, y), (x + 7, y)], stroke))
                        .map_err(backend)?;
                    legend_area.draw(&PathElement::new(vec![(x + 13, y), (x + 20, y)], stroke))
                }
                Style::Points => legend_area.draw(&Circle::new((x + 10, y), 3, s.colour.filled())),
            }
            .map_err(backend)?;
            legend_area
                .draw(&Text::new(
                    s.name.clone(),
                    (x + 26, y - (LEGEND_FONT_PX as i32) / 2),
                    ("sans-serif", LEGEND_FONT_PX).into_font(),
                ))
                .map_err(backend)?;
        }
        let areas = body.split_evenly((rows, grid));
        for (panel, area) in chart.panels.iter().zip(&areas) {
            let decimated: Vec<Vec<(f64, f64)>> = panel.series.iter().map(|s| decimate(&s.points, x_range, columns)).collect();
            let own = finite_bounds(decimated.iter().flatten().map(|p| p.1)).ok_or_else(|| PlotError::Empty(panel.y_label.clone()))?;
            let y_range = padded(shared_y.unwrap_or(own), 0.06);
            let kept: Vec<Vec<(f64, f64)>> = panel
                .series
                .iter()
                .zip(decimated)
                .map(|(s, d)| match s.style {
                    Style::Points => thin_points(&s.points, x_range, y_range, columns, plot_rows),
                    _ => d,
                })
                .collect();
            let x_span = x_range.1 - x_range.0;
            let y_span = y_range.1 - y_range.0;
            let mut ctx = ChartBuilder::on(area)
                .margin(MARGIN_PX)
                .x_label_area_size(X_LABEL_AREA_PX)
                .y_label_area_size(Y_LABEL_AREA_PX)
                .build_cartesian_2d(x_range.0..x_range.1, y_range.0..y_range.1)
                .map_err(backend)?;
            ctx.configure_mesh()
                .x_desc(chart.x_label.as_str())
                .y_desc(panel.y_label.as_str())
                .x_labels(10 / grid)
                .y_labels(6)
                .max_light_lines(0)
                .x_label_formatter(&|v| tick(*v, x_span))
                .y_label_formatter(&|v| tick(*v, y_span))
                .light_line_style(RGBColor(0xEE, 0xEE, 0xEE))
                .bold_line_style(RGBColor(0xDD, 0xDD, 0xDD))
                .label_style(("sans-serif", 13))
                .axis_desc_style(("sans-serif", 14))
                .draw()
                .map_err(backend)?;
            for &(a, b, opacity) in &chart.shade {
                let (a, b) = (a.max(x_range.0), b.min(x_range.1));
                if b > a {
                    ctx.draw_series(std::iter::once(Rectangle::new(
                        [(a, y_range.0), (b, y_range.1)],
                        RGBColor(0x80, 0x80, 0x80).mix(opacity).filled(),
                    )))
                    .map_err(backend)?;
                }
            }
            for (s, points) in panel.series.iter().zip(&kept) {
                // a little transparency, so that lines drawn over one another still show
                let style = ShapeStyle {
                    color: if s.style == Style::Points {
                        s.colour.to_rgba()
                    } else {
                        s.colour.mix(0.85)
                    },
                    filled: s.style == Style::Points,
                    stroke_width: 1,
                };
                for run in runs(points) {
                    match s.style {
                        Style::Line => ctx.draw_series(LineSeries::new(run, style)).map_err(backend)?,
                        Style::Dashed => ctx.draw_series(DashedLineSeries::new(run, 6, 4, style)).map_err(backend)?,
                        Style::Points => ctx
                            .draw_series(run.into_iter().map(|p| Circle::new(p, 2, style)))
                            .map_err(backend)?,
                    };
                }
                let finite: Vec<&(f64, f64)> = points.iter().filter(|p| p.1.is_finite()).collect();
                drawn.push(Drawn {
                    panel: panel.y_label.clone(),
                    name: s.name.clone(),
                    samples: s.points.len(),
                    plotted: finite.len(),
                    first: finite.first().map(|p| **p),
                    last: finite.last().map(|p| **p),
                });
            }
        }
        root.present().map_err(backend)?;
    }
    Ok((svg, drawn))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimation_keeps_the_ends_and_every_columns_extremes() {
        // a 1 Hz sine sampled densely, with one narrow spike
        let mut points: Vec<(f64, f64)> = (0..20_000).map(|i| (i as f64 * 1e-3, math::sin(i as f64 * 1e-3))).collect();
        points[12_345].1 = 9.0;
        let kept = decimate(&points, (0.0, 20.0), 500);
        assert!(plot_columns(WIDTH_PX) > 600);
        assert!(kept.len() <= 2 * 500 + 2, "{}", kept.len());
        assert_eq!(kept.first(), points.first());
        assert_eq!(kept.last(), points.last());
        assert!(kept.contains(&points[12_345]), "the spike survives");
        let lowest = points.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
        assert!(kept.iter().any(|p| p.1 == lowest));
        // order is kept
        assert!(kept.windows(2).all(|w| w[0].0 <= w[1].0));
    }

    #[test]
    fn decimation_keeps_breaks_and_short_series_whole() {
        let short: Vec<(f64, f64)> = (0..10).map(|i| (i as f64, i as f64)).collect();
        assert_eq!(decimate(&short, (0.0, 9.0), 100), short);
        let mut long: Vec<(f64, f64)> = (0..5000).map(|i| (i as f64, (i % 7) as f64)).collect();
        long[2500].1 = f64::NAN;
        // a signal that starts and ends without a value: its first and last values
        // are still drawn, where they are
        long[0].1 = f64::NAN;
        long[4999].1 = f64::NAN;
        let kept = decimate(&long, (0.0, 4999.0), 100);
        assert_eq!(runs(&kept).len(), 2, "a null stays a break in the line");
        let drawn: Vec<&(f64, f64)> = kept.iter().filter(|p| p.1.is_finite()).collect();
        assert_eq!(*drawn[0], long[1]);
        assert_eq!(**drawn.last().unwrap(), long[4998]);
    }

    #[test]
    fn a_chart_is_deterministic_svg_with_its_legend_and_an_empty_one_is_an_error() {
        let chart = Chart {
            x_label: "s (m)".into(),
            panels: vec![Panel {
                y_label: "force (N)".into(),
                series: vec![
                    Series::of("measured", colour::MEASURED, Style::Line, &[0.0, 1.0, 2.0], &[1.0, f64::NAN, 3.0]),
                    Series::of("simulated", colour::SIMULATION, Style::Dashed, &[0.0, 2.0], &[2.0, 2.5]),
                ],
            }],
            shade: vec![(0.5, 1.5, 0.1)],
            panel_height_px: 240,
            grid_columns: 1,
            shared_y: false,
        };
        let (a, drawn) = draw(&chart).unwrap();
        let (b, _) = draw(&chart).unwrap();
        assert_eq!(a, b);
        assert!(a.starts_with("<svg") && a.contains("measured") && a.contains("simulated"));
        assert_eq!(drawn[0].first, Some((0.0, 1.0)));
        assert_eq!(drawn[0].last, Some((2.0, 3.0)));
        assert_eq!(drawn[0].plotted, 2);
        let empty = Chart {
            panels: vec![Panel {
                y_label: "force (N)".into(),
                series: vec![Series::of("x", colour::MEASURED, Style::Line, &[], &[])],
            }],
            ..chart
        };
        assert!(draw(&empty).is_err());
    }
}
