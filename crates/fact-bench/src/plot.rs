//! Line plots to PNG (with the embedded DejaVu Sans font) or SVG, chosen by the extension.

use std::path::Path;
use std::sync::Once;

use crate::{BenchError, Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;

static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
static REGISTER: Once = Once::new();

fn register_font() {
    REGISTER.call_once(|| {
        // The font is embedded and valid; a failure here would be a build problem.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// One curve.
pub struct Series {
    /// Legend label.
    pub label: String,
    /// Points.
    pub points: Vec<(f64, f64)>,
}

/// One panel of a figure.
pub struct Panel {
    /// Title above the panel.
    pub title: String,
    /// X axis label.
    pub x_label: String,
    /// Y axis label.
    pub y_label: String,
    /// Curves.
    pub series: Vec<Series>,
    /// Vertical reference lines (x positions), drawn grey and dashed.
    pub vlines: Vec<f64>,
    /// Logarithmic y axis.
    pub log_y: bool,
}

const COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// The extension of a plot file (png or svg), its folder created and the font registered.
fn backend_for(path: &Path) -> Result<String> {
    register_font();
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    if ext != "png" && ext != "svg" {
        bail!("{}: plot files end in .png or .svg", path.display());
    }
    Ok(ext)
}

fn err<E: std::fmt::Debug>(e: E) -> BenchError {
    BenchError::Plot(format!("{e:?}"))
}

/// Draw into `path` with the PNG or SVG backend, chosen by its extension.
macro_rules! render {
    ($path:expr, $size:expr, |$root:ident| $body:expr) => {{
        let path: &Path = $path;
        let what = || format!("writing {}", path.display());
        if backend_for(path)? == "png" {
            let $root = BitMapBackend::new(path, $size).into_drawing_area();
            $body?;
            $root.present().map_err(err).with_context(what)
        } else {
            let $root = SVGBackend::new(path, $size).into_drawing_area();
            $body?;
            $root.present().map_err(err).with_context(what)
        }
    }};
}

/// Draw `panels` stacked vertically into `path` (`.png` or `.svg`).
pub fn draw(path: &Path, panels: &[Panel]) -> Result<()> {
    render!(path, (900, 420 * panels.len() as u32), |root| draw_on(
        &root, panels
    ))
}

fn draw_on<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, panels: &[Panel]) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(err)?;
    let areas = root.split_evenly((panels.len(), 1));
    for (area, p) in areas.iter().zip(panels) {
        let xs = p.series.iter().flat_map(|s| s.points.iter().map(|q| q.0));
        let ys = p
            .series
            .iter()
            .flat_map(|s| s.points.iter().map(|q| q.1))
            .filter(|y| y.is_finite());
        let (x0, x1) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(x), b.max(x))
        });
        let (mut y0, mut y1) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| {
            (a.min(y), b.max(y))
        });
        if !x0.is_finite() {
            continue;
        }
        let x1 = if x1 > x0 { x1 } else { x0 + 1.0 };
        if p.log_y {
            y0 = y0.max(1e-8);
            y1 = y1.max(y0 * 10.0);
        } else {
            y0 = y0.min(0.0);
            y1 = if y1 > y0 { y1 * 1.05 } else { y0 + 1.0 };
        }
        let mut builder = ChartBuilder::on(area);
        builder
            .caption(&p.title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60);
        macro_rules! body {
            ($chart:expr) => {{
                let mut chart = $chart;
                chart
                    .configure_mesh()
                    .x_desc(p.x_label.as_str())
                    .y_desc(p.y_label.as_str())
                    .draw()
                    .map_err(err)?;
                for &v in &p.vlines {
                    chart
                        .draw_series(DashedLineSeries::new(
                            vec![(v, y0.max(if p.log_y { 1e-8 } else { y0 })), (v, y1)],
                            6,
                            4,
                            RGBColor(128, 128, 128).stroke_width(2),
                        ))
                        .map_err(err)?;
                }
                for (i, s) in p.series.iter().enumerate() {
                    let color = COLORS[i % COLORS.len()];
                    let pts: Vec<(f64, f64)> = s
                        .points
                        .iter()
                        .copied()
                        .filter(|q| q.1.is_finite() && (!p.log_y || q.1 > 0.0))
                        .collect();
                    chart
                        .draw_series(LineSeries::new(pts, color.stroke_width(2)))
                        .map_err(err)?
                        .label(s.label.clone())
                        .legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                        });
                }
                chart
                    .configure_series_labels()
                    .background_style(WHITE.mix(0.8))
                    .border_style(BLACK)
                    .draw()
                    .map_err(err)?;
            }};
        }
        if p.log_y {
            body!(
                builder
                    .build_cartesian_2d(x0..x1, (y0..y1).log_scale())
                    .map_err(err)?
            );
        } else {
            body!(builder.build_cartesian_2d(x0..x1, y0..y1).map_err(err)?);
        }
    }
    Ok(())
}

/// A measured value with its interval: `(value, low, high)`.
pub type Interval = (f64, f64, f64);

/// A panel of success rates with intervals: categories on x (tasks), one marker per group
/// (method) and category, with a vertical interval bar.
pub struct IntervalPanel {
    /// Title.
    pub title: String,
    /// Y axis label.
    pub y_label: String,
    /// Category names along x.
    pub categories: Vec<String>,
    /// Per group: its label and, per category, `(value, low, high)` if measured.
    pub groups: Vec<(String, Vec<Option<Interval>>)>,
}

/// A stacked-bar panel: one bar per category, split into parts that add up to its height.
pub struct StackPanel {
    /// Title.
    pub title: String,
    /// Y axis label.
    pub y_label: String,
    /// Bar names.
    pub categories: Vec<String>,
    /// Parts: label, colour index (so a label keeps its colour across plots) and the value
    /// per bar.
    pub parts: Vec<(String, usize, Vec<f64>)>,
}

/// The legend of a category chart, in its upper right corner.
fn upper_right_legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut ChartContext<
        'a,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)
}

/// Draw interval panels stacked vertically.
pub fn draw_intervals(path: &Path, panels: &[IntervalPanel]) -> Result<()> {
    render!(path, (1000, 420 * panels.len().max(1) as u32), |root| {
        intervals_on(&root, panels)
    })
}

/// A chart with categories along x at 0, 1, 2, ... and `y` along y, its mesh drawn.
fn category_chart<'a, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, Shift>,
    title: &str,
    categories: &[String],
    y_label: &str,
    y: std::ops::Range<f64>,
) -> Result<
    ChartContext<
        'a,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
>
where
    DB::ErrorType: 'static,
{
    let nc = categories.len().max(1);
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(-0.5..(nc as f64 - 0.5), y)
        .map_err(err)?;
    let cats = categories.to_vec();
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(nc)
        .x_label_formatter(&move |x| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 {
                cats.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .y_desc(y_label)
        .draw()
        .map_err(err)?;
    Ok(chart)
}

fn intervals_on<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    panels: &[IntervalPanel],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(err)?;
    for (area, p) in root
        .split_evenly((panels.len().max(1), 1))
        .iter()
        .zip(panels)
    {
        let ng = p.groups.len().max(1);
        // Headroom above 1 for the legend (a line per group), so it covers no interval.
        let top = 1.1 + 0.085 * ng as f64;
        let mut chart = category_chart(area, &p.title, &p.categories, &p.y_label, 0.0..top)?;
        let width = 0.7;
        for (g, (label, values)) in p.groups.iter().enumerate() {
            let color = COLORS[g % COLORS.len()];
            let dx = -width / 2.0 + width * (g as f64 + 0.5) / ng as f64;
            let pts: Vec<(f64, f64, f64, f64)> = values
                .iter()
                .enumerate()
                .filter_map(|(c, v)| v.map(|(m, lo, hi)| (c as f64 + dx, m, lo, hi)))
                .collect();
            chart
                .draw_series(pts.iter().map(|&(x, _, lo, hi)| {
                    PathElement::new(vec![(x, lo), (x, hi)], color.stroke_width(2))
                }))
                .map_err(err)?;
            chart
                .draw_series(
                    pts.iter()
                        .map(|&(x, m, _, _)| Circle::new((x, m), 5, color.filled())),
                )
                .map_err(err)?
                .label(label.clone())
                .legend(move |(x, y)| Circle::new((x + 10, y), 5, color.filled()));
        }
        upper_right_legend(&mut chart)?;
    }
    Ok(())
}

/// Draw one stacked-bar panel.
pub fn draw_stacked(path: &Path, p: &StackPanel) -> Result<()> {
    render!(path, (1000, 480), |root| stacked_on(&root, p))
}

fn stacked_on<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, p: &StackPanel) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(err)?;
    let nc = p.categories.len().max(1);
    let top = (0..nc)
        .map(|c| {
            p.parts
                .iter()
                .map(|(_, _, v)| v.get(c).copied().unwrap_or(0.0))
                .sum::<f64>()
        })
        .fold(0.0f64, f64::max)
        .max(1e-9);
    let mut chart = category_chart(root, &p.title, &p.categories, &p.y_label, 0.0..top * 1.25)?;
    let mut base = vec![0.0; nc];
    for (label, k, values) in &p.parts {
        let color = COLORS[k % COLORS.len()];
        let rects: Vec<Rectangle<(f64, f64)>> = (0..nc)
            .map(|c| {
                let v = values.get(c).copied().unwrap_or(0.0);
                let r = Rectangle::new(
                    [(c as f64 - 0.3, base[c]), (c as f64 + 0.3, base[c] + v)],
                    color.filled(),
                );
                base[c] += v;
                r
            })
            .collect();
        chart
            .draw_series(rects)
            .map_err(err)?
            .label(label.clone())
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 15, y + 5)], color.filled()));
    }
    upper_right_legend(&mut chart)?;
    Ok(())
}

/// One rollout on a localisation map: where its object stood and how it ended.
pub struct PlacedRollout {
    /// The object's entry point (m, world x and y).
    pub xy: [f64; 2],
    /// Whether it succeeded.
    pub success: bool,
    /// Its closest horizontal approach to the entry point (mm), if recorded.
    pub closest_mm: Option<f64>,
}

/// A localisation panel: the workspace seen from above, one marker per rollout at its
/// object's place.
pub struct LocalisationPanel {
    /// Title.
    pub title: String,
    /// The area objects were placed over: centre and sides (m, x and y).
    pub center: [f64; 2],
    /// Side lengths (m, x and y).
    pub size: [f64; 2],
    /// The rollouts.
    pub rollouts: Vec<PlacedRollout>,
}

/// Draw localisation panels side by side: per rollout, a green dot where the object stood
/// when it succeeded, a red one labelled with its closest approach (mm) when it failed, over
/// the workspace (the robot's y across, x up; cm from the area's centre). Failures that stay
/// centimetres away are failures to localise; those at the object are precision or force
/// failures.
pub fn draw_localisation(path: &Path, panels: &[LocalisationPanel]) -> Result<()> {
    let n = panels.len().max(1) as u32;
    render!(path, (480 * n, 460), |root| localisation_on(&root, panels))
}

fn localisation_on<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    panels: &[LocalisationPanel],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(err)?;
    let (ok, bad) = (RGBColor(44, 160, 44), RGBColor(214, 39, 40));
    for (area, p) in root
        .split_evenly((1, panels.len().max(1)))
        .iter()
        .zip(panels)
    {
        // Half-sides in cm, with a margin; a zero side still gets an axis.
        let hy = (50.0 * p.size[1]).max(1.0) * 1.1;
        let hx = (50.0 * p.size[0]).max(1.0) * 1.1;
        let wins = p.rollouts.iter().filter(|r| r.success).count();
        // The legend goes under the axis, so a long title (an evaluation's label) still fits.
        let caption = format!("{}: {wins}/{} succeeded (green)", p.title, p.rollouts.len());
        let mut chart = ChartBuilder::on(area)
            .caption(caption, ("sans-serif", 15))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(-hy..hy, -hx..hx)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("object y from the centre (cm); red: failed, closest approach in mm")
            .y_desc("object x (cm)")
            .draw()
            .map_err(err)?;
        let (ry, rx) = (50.0 * p.size[1], 50.0 * p.size[0]);
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(-ry, -rx), (ry, -rx), (ry, rx), (-ry, rx), (-ry, -rx)],
                RGBColor(128, 128, 128).stroke_width(1),
            )))
            .map_err(err)?;
        let at = |r: &PlacedRollout| {
            (
                100.0 * (r.xy[1] - p.center[1]),
                100.0 * (r.xy[0] - p.center[0]),
            )
        };
        chart
            .draw_series(
                p.rollouts
                    .iter()
                    .filter(|r| r.success)
                    .map(|r| Circle::new(at(r), 5, ok.filled())),
            )
            .map_err(err)?;
        chart
            .draw_series(p.rollouts.iter().filter(|r| !r.success).map(|r| {
                let label = r.closest_mm.map_or(String::new(), |mm| format!("{mm:.0}"));
                EmptyElement::at(at(r))
                    + Circle::new((0, 0), 5, bad.filled())
                    + Text::new(label, (7, -6), ("sans-serif", 12).into_font())
            }))
            .map_err(err)?;
    }
    Ok(())
}
