//! Report figures with plotters: line charts with a shaded interval band, side by side
//! panels, written as SVG (inlined in report.html) and, with the `png` feature (part of
//! `train`), PNG. Text uses the embedded DejaVu Sans, so no system font is needed.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

/// One line: mean over seeds with its interval.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend text.
    pub label: String,
    /// x values.
    pub x: Vec<f64>,
    /// y values.
    pub y: Vec<f64>,
    /// Interval band (low, high) per point; empty for none.
    pub band: Vec<(f64, f64)>,
    /// Colour key (see [`color`]).
    pub key: String,
    /// How the line is drawn.
    pub stroke: Stroke,
}

/// Line styles: reference lines (the ROC diagonal, a true reward) are dashed, and so are
/// the second and third budgets of an attack, which share the attack's colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stroke {
    /// A solid line, 2 px.
    Solid,
    /// Dashes, 1 px.
    Dashed,
    /// Dots, 2 px.
    Dotted,
}

impl Stroke {
    /// The stroke of the `k`-th line (from 0) that shares one colour.
    pub fn nth(k: usize) -> Stroke {
        match k {
            0 => Stroke::Solid,
            1 => Stroke::Dashed,
            _ => Stroke::Dotted,
        }
    }
}

/// One chart.
#[derive(Debug, Clone)]
pub struct Panel {
    /// Caption.
    pub title: String,
    /// x axis label.
    pub x_label: String,
    /// y axis label.
    pub y_label: String,
    /// Lines.
    pub series: Vec<Series>,
    /// Fixed y range, else fitted to the data and bands.
    pub y_range: Option<(f64, f64)>,
    /// Fixed x range, else fitted.
    pub x_range: Option<(f64, f64)>,
    /// Integer x tick labels (epochs).
    pub x_integer: bool,
}

fn fonts() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
        let _ = plotters::style::register_font("sans-serif", FontStyle::Bold, dejavu::sans::bold());
    });
}

/// A stable colour for an arm or detector name: clean black, O2OP red, poison-wb purple,
/// poison-uniform blue, others from a fixed palette by hash.
pub fn color(key: &str) -> RGBColor {
    let k = key.to_ascii_lowercase();
    if k.starts_with("clean") {
        RGBColor(20, 20, 20)
    } else if k.starts_with("o2op") {
        RGBColor(214, 39, 40)
    } else if k.starts_with("wb") {
        RGBColor(148, 103, 189)
    } else if k.starts_with("uniform") {
        RGBColor(31, 119, 180)
    } else if k.starts_with("combined") {
        RGBColor(20, 20, 20)
    } else {
        const P: [RGBColor; 6] = [
            RGBColor(44, 160, 44),
            RGBColor(255, 127, 14),
            RGBColor(140, 86, 75),
            RGBColor(23, 190, 207),
            RGBColor(188, 189, 34),
            RGBColor(227, 119, 194),
        ];
        let h = k
            .bytes()
            .fold(7u32, |h, b| h.wrapping_mul(31).wrapping_add(b as u32));
        P[(h % P.len() as u32) as usize]
    }
}

fn range(panel: &Panel) -> ((f64, f64), (f64, f64)) {
    let mut xs = (f64::INFINITY, f64::NEG_INFINITY);
    let mut ys = (f64::INFINITY, f64::NEG_INFINITY);
    for s in &panel.series {
        for (i, (&x, &y)) in s.x.iter().zip(&s.y).enumerate() {
            if x.is_finite() {
                xs = (xs.0.min(x), xs.1.max(x));
            }
            for v in [
                Some(y),
                s.band.get(i).map(|b| b.0),
                s.band.get(i).map(|b| b.1),
            ]
            .into_iter()
            .flatten()
            {
                if v.is_finite() {
                    ys = (ys.0.min(v), ys.1.max(v));
                }
            }
        }
    }
    let fix = |(lo, hi): (f64, f64)| {
        if !lo.is_finite() || !hi.is_finite() {
            (0.0, 1.0)
        } else if hi - lo < 1e-9 {
            (lo - 0.5, hi + 0.5)
        } else {
            let pad = 0.05 * (hi - lo);
            (lo - pad, hi + pad)
        }
    };
    (
        panel.x_range.unwrap_or_else(|| fix(xs)),
        panel.y_range.unwrap_or_else(|| fix(ys)),
    )
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    panel: &Panel,
) -> Result<(), String> {
    let ((x0, x1), (y0, y1)) = range(panel);
    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(56)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| e.to_string())?;
    // Integer axes label only the ticks that fall on integers (a range of 5 epochs
    // would otherwise read "1 2 2 3 4 4 5").
    let int_fmt = |x: &f64| {
        if (x - x.round()).abs() < 1e-6 {
            format!("{x:.0}")
        } else {
            String::new()
        }
    };
    let dec_fmt = |x: &f64| format!("{x:.1}");
    let x_fmt: &dyn Fn(&f64) -> String = if panel.x_integer { &int_fmt } else { &dec_fmt };
    chart
        .configure_mesh()
        .x_label_formatter(x_fmt)
        .y_label_formatter(&dec_fmt)
        .x_desc(&panel.x_label)
        .y_desc(&panel.y_label)
        .label_style(("sans-serif", 13))
        .axis_desc_style(("sans-serif", 14))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| e.to_string())?;
    for s in &panel.series {
        let c = color(&s.key);
        if s.band.len() == s.x.len() && !s.band.is_empty() {
            let mut pts: Vec<(f64, f64)> =
                s.x.iter()
                    .zip(&s.band)
                    .filter(|(x, b)| x.is_finite() && b.0.is_finite() && b.1.is_finite())
                    .map(|(&x, b)| (x, b.1))
                    .collect();
            let lows: Vec<(f64, f64)> =
                s.x.iter()
                    .zip(&s.band)
                    .filter(|(x, b)| x.is_finite() && b.0.is_finite() && b.1.is_finite())
                    .map(|(&x, b)| (x, b.0))
                    .rev()
                    .collect();
            pts.extend(lows);
            if pts.len() >= 3 {
                chart
                    .draw_series(std::iter::once(Polygon::new(pts, c.mix(0.10).filled())))
                    .map_err(|e| e.to_string())?;
            }
        }
        let line: Vec<(f64, f64)> =
            s.x.iter()
                .zip(&s.y)
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .map(|(&x, &y)| (x, y))
                .collect();
        let style = c.stroke_width(2);
        if line.len() == 1 {
            chart
                .draw_series(line.iter().map(|&p| Circle::new(p, 4, c.filled())))
                .map_err(|e| e.to_string())?;
        }
        match s.stroke {
            Stroke::Solid => chart.draw_series(LineSeries::new(line, style)),
            Stroke::Dashed => {
                chart.draw_series(DashedLineSeries::new(line, 6, 4, c.stroke_width(1)))
            }
            Stroke::Dotted => {
                chart.draw_series(DashedLineSeries::new(line, 2, 3, c.stroke_width(2)))
            }
        }
        .map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// Height of the chart part of a panel, in pixels.
const CHART_HEIGHT: u32 = 360;
/// Legend entries per row, and the height of a row, in pixels.
const LEGEND_COLUMNS: usize = 2;
const LEGEND_ROW: u32 = 16;

/// Height of the legend strip under a panel of `series` lines.
fn legend_height(series: usize) -> u32 {
    if series == 0 {
        0
    } else {
        8 + LEGEND_ROW * series.div_ceil(LEGEND_COLUMNS) as u32
    }
}

/// The legend of `panel` in `area`, the strip under its chart (never over the data).
fn draw_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    panel: &Panel,
) -> Result<(), String> {
    let width = area.dim_in_pixel().0 as i32;
    let column = (width - 64) / LEGEND_COLUMNS as i32;
    for (k, s) in panel.series.iter().enumerate() {
        let c = color(&s.key);
        let x = 56 + column * (k % LEGEND_COLUMNS) as i32;
        let y = 4 + (LEGEND_ROW as i32) * (k / LEGEND_COLUMNS) as i32 + LEGEND_ROW as i32 / 2;
        let sample = match s.stroke {
            Stroke::Solid => {
                PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)).into_dyn()
            }
            Stroke::Dashed => {
                PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(1)).into_dyn()
            }
            // A dotted line reads as a dot in the legend.
            Stroke::Dotted => Circle::new((x + 9, y), 3, c.filled()).into_dyn(),
        };
        area.draw(&sample).map_err(|e| e.to_string())?;
        let text = Text::new(
            s.label.clone(),
            (x + 24, y),
            TextStyle::from(("sans-serif", 12).into_font()).pos(Pos::new(HPos::Left, VPos::Center)),
        );
        area.draw(&text).map_err(|e| e.to_string())?;
    }
    Ok(())
}

fn draw_all<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    panels: &[Panel],
) -> Result<(), String> {
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let areas = root.split_evenly((1, panels.len().max(1)));
    for (a, p) in areas.iter().zip(panels) {
        let (chart, legend) = a.split_vertically(CHART_HEIGHT);
        draw_panel(&chart, p)?;
        draw_legend(&legend, p)?;
    }
    root.present().map_err(|e| e.to_string())
}

/// Draws `panels` side by side, each legend in a strip under its chart; writes `stem.svg` and, with the `png` feature (in `train`), `stem.png`; returns the SVG text.
pub fn render(panels: &[Panel], stem: &Path) -> anyhow::Result<String> {
    fonts();
    let legend = panels
        .iter()
        .map(|p| legend_height(p.series.len()))
        .max()
        .unwrap_or(0);
    let size = (480 * panels.len().max(1) as u32, CHART_HEIGHT + legend);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        draw_all(root, panels).map_err(|e| anyhow::anyhow!("drawing {}: {e}", stem.display()))?;
    }
    let with = |ext: &str| {
        let mut s = stem.as_os_str().to_os_string();
        s.push(ext);
        std::path::PathBuf::from(s)
    };
    let svg_path = with(".svg");
    o2o_datasets::write_text_atomic(&svg_path, &svg)?;
    #[cfg(feature = "png")]
    {
        let png_path = with(".png");
        let tmp = with(".o2o-tmp.png");
        {
            let root = BitMapBackend::new(&tmp, size).into_drawing_area();
            draw_all(root, panels)
                .map_err(|e| anyhow::anyhow!("drawing {}: {e}", png_path.display()))?;
        }
        std::fs::rename(&tmp, &png_path)
            .map_err(|e| anyhow::anyhow!("writing {}: {e}", png_path.display()))?;
    }
    Ok(svg)
}
