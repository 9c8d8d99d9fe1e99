//! Line plots to PNG (with the embedded DejaVu Sans font) or SVG, chosen by the extension.

use std::path::Path;
use std::sync::Once;

use anyhow::{Context, Result, bail};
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

const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

/// Draw `panels` stacked vertically into `path` (`.png` or `.svg`).
pub fn draw(path: &Path, panels: &[Panel]) -> Result<()> {
    register_font();
    let h = 420 * panels.len() as u32;
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    match ext.as_str() {
        "png" => {
            let root = BitMapBackend::new(path, (900, h)).into_drawing_area();
            draw_on(&root, panels)?;
            root.present()
                .with_context(|| format!("writing {}", path.display()))?;
        }
        "svg" => {
            let root = SVGBackend::new(path, (900, h)).into_drawing_area();
            draw_on(&root, panels)?;
            root.present()
                .with_context(|| format!("writing {}", path.display()))?;
        }
        _ => bail!("{}: plot files end in .png or .svg", path.display()),
    }
    Ok(())
}

fn draw_on<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, panels: &[Panel]) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e:?}"))?;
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
                    .map_err(|e| anyhow::anyhow!("{e:?}"))?;
                for &v in &p.vlines {
                    chart
                        .draw_series(DashedLineSeries::new(
                            vec![(v, y0.max(if p.log_y { 1e-8 } else { y0 })), (v, y1)],
                            6,
                            4,
                            RGBColor(128, 128, 128).stroke_width(2),
                        ))
                        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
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
                        .map_err(|e| anyhow::anyhow!("{e:?}"))?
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
                    .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            }};
        }
        if p.log_y {
            body!(
                builder
                    .build_cartesian_2d(x0..x1, (y0..y1).log_scale())
                    .map_err(|e| anyhow::anyhow!("{e:?}"))?
            );
        } else {
            body!(
                builder
                    .build_cartesian_2d(x0..x1, y0..y1)
                    .map_err(|e| anyhow::anyhow!("{e:?}"))?
            );
        }
    }
    Ok(())
}
