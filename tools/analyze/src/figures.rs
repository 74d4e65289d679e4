//! PNG figures of the paper report (plotters, bitmap backend).

use std::path::Path;

use anyhow::Context;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Style {
    /// Markers only (one point per subject and condition).
    Points,
    /// A thick line with markers (a mean).
    Line,
    /// A thin dashed-looking line (a reference).
    Reference,
}

/// One named series of an x–y chart.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend text.
    pub name: String,
    /// Colour.
    pub color: RGBColor,
    /// Drawing style.
    pub style: Style,
    /// Points (non-finite ones are left out).
    pub points: Vec<(f64, f64)>,
}

/// A qualitative palette (tab10).
pub const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];
/// Grey of the training references.
pub const GREY: RGBColor = RGBColor(140, 140, 140);

fn bounds(series: &[Series]) -> ((f64, f64), (f64, f64)) {
    let pts = series
        .iter()
        .flat_map(|s| s.points.iter())
        .filter(|(x, y)| x.is_finite() && y.is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if x0 > x1 {
        return ((0.0, 1.0), (0.0, 1.0));
    }
    let px = ((x1 - x0) * 0.08).max(1e-3);
    let py = ((y1 - y0) * 0.12).max(1e-3);
    ((x0 - px, x1 + px), (y0 - py, y1 + py))
}

fn draw_xy<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    series: &[Series],
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    let ((x0, x1), (y0, y1)) = bounds(series);
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .draw()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    for s in series {
        let c = s.color;
        let pts: Vec<(f64, f64)> = s
            .points
            .iter()
            .copied()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .collect();
        let anno = match s.style {
            Style::Points => chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 4, c.filled())))
                .map_err(|e| anyhow::anyhow!("{e}"))?,
            Style::Line => {
                chart
                    .draw_series(pts.iter().map(|&p| Circle::new(p, 3, c.filled())))
                    .map_err(|e| anyhow::anyhow!("{e}"))?;
                chart
                    .draw_series(LineSeries::new(pts.clone(), c.stroke_width(3)))
                    .map_err(|e| anyhow::anyhow!("{e}"))?
            }
            Style::Reference => chart
                .draw_series(LineSeries::new(pts.clone(), c.stroke_width(2)))
                .map_err(|e| anyhow::anyhow!("{e}"))?,
        };
        anno.label(s.name.clone())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], c.stroke_width(3)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(())
}

/// One x–y chart written to `path`.
pub fn xy_png(
    path: &Path,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    series: &[Series],
) -> anyhow::Result<()> {
    let root = BitMapBackend::new(path, (800, 560)).into_drawing_area();
    root.fill(&WHITE)?;
    draw_xy(&root, title, x_desc, y_desc, series)?;
    root.present()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// A grid of x–y charts (`rows` × `cols`, row-major `panels` of (title, x, y, series)).
pub fn grid_png(
    path: &Path,
    rows: usize,
    cols: usize,
    panels: &[(String, &str, &str, Vec<Series>)],
) -> anyhow::Result<()> {
    let root = BitMapBackend::new(path, (560 * cols as u32, 380 * rows as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    for (area, (title, x, y, series)) in root.split_evenly((rows, cols)).iter().zip(panels) {
        draw_xy(area, title, x, y, series)?;
    }
    root.present()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// The label of the category at axis position `x` (categories sit on the integers; the axis
/// also asks for labels between them, which stay empty).
fn category_label(labels: &[String], x: f64) -> String {
    let i = x.round();
    if (x - i).abs() < 1e-6 && i >= 0.0 {
        labels.get(i as usize).cloned().unwrap_or_default()
    } else {
        String::new()
    }
}

/// A chart of categories against values on `area`: the categories sit on the integers
/// `0..labels.len()` (named by `labels`, no vertical mesh), the values span `y`. Bar and mean
/// charts share it so their category axes are drawn the same way; `label_areas` is the room of
/// the (x, y) axis labels in pixels.
fn category_chart<'a, 'b>(
    area: &'a DrawingArea<BitMapBackend<'b>, plotters::coord::Shift>,
    title: &str,
    label_areas: (u32, u32),
    labels: &[String],
    y_desc: &str,
    y: std::ops::Range<f64>,
) -> anyhow::Result<ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>>
{
    let n = labels.len().max(1);
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(label_areas.0)
        .y_label_area_size(label_areas.1)
        .build_cartesian_2d(-0.5f64..n as f64 - 0.5, y)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(n)
        .x_label_formatter(&|x| category_label(labels, *x))
        .y_desc(y_desc)
        .draw()?;
    Ok(chart)
}

/// A bar chart of signed values with their labels (`bars` in display order).
pub fn bars_png(
    path: &Path,
    title: &str,
    y_desc: &str,
    bars: &[(String, f64)],
) -> anyhow::Result<()> {
    let root = BitMapBackend::new(path, (900, 560)).into_drawing_area();
    root.fill(&WHITE)?;
    let lo = bars.iter().map(|b| b.1).fold(0.0, f64::min);
    let hi = bars.iter().map(|b| b.1).fold(0.0, f64::max);
    let pad = ((hi - lo) * 0.1).max(1e-3);
    let labels: Vec<String> = bars.iter().map(|b| b.0.clone()).collect();
    let mut chart = category_chart(
        &root,
        title,
        (60, 60),
        &labels,
        y_desc,
        (lo - pad)..(hi + pad),
    )?;
    chart.draw_series(bars.iter().enumerate().map(|(i, (_, v))| {
        let c = if *v >= 0.0 { PALETTE[0] } else { PALETTE[3] };
        Rectangle::new([(i as f64 - 0.35, 0.0), (i as f64 + 0.35, *v)], c.filled())
    }))?;
    root.present()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// One bar with its interval: (label, mean, lower, upper).
pub type MeanBar = (String, f64, f64, f64);

/// Means with error bars for groups within panels: `panels` of (title, bars).
pub fn means_png(
    path: &Path,
    y_desc: &str,
    panels: &[(String, Vec<MeanBar>)],
) -> anyhow::Result<()> {
    let root =
        BitMapBackend::new(path, (420 * panels.len().max(1) as u32, 520)).into_drawing_area();
    root.fill(&WHITE)?;
    let lo = panels
        .iter()
        .flat_map(|p| p.1.iter().map(|g| g.2))
        .fold(f64::MAX, f64::min)
        .min(0.0);
    let hi = panels
        .iter()
        .flat_map(|p| p.1.iter().map(|g| g.3))
        .fold(f64::MIN, f64::max)
        .max(0.0);
    let pad = ((hi - lo) * 0.1).max(1e-3);
    for (area, (title, groups)) in root
        .split_evenly((1, panels.len().max(1)))
        .iter()
        .zip(panels)
    {
        let labels: Vec<String> = groups.iter().map(|g| g.0.clone()).collect();
        let mut chart = category_chart(
            area,
            title,
            (35, 55),
            &labels,
            y_desc,
            (lo - pad)..(hi + pad),
        )?;
        for (i, (_, m, l, h)) in groups.iter().enumerate() {
            let x = i as f64;
            let c = PALETTE[i % PALETTE.len()];
            chart.draw_series(std::iter::once(Rectangle::new(
                [(x - 0.3, 0.0), (x + 0.3, *m)],
                c.mix(0.6).filled(),
            )))?;
            chart.draw_series(std::iter::once(PathElement::new(
                [(x, *l), (x, *h)],
                BLACK.stroke_width(2),
            )))?;
            for y in [*l, *h] {
                chart.draw_series(std::iter::once(PathElement::new(
                    [(x - 0.1, y), (x + 0.1, y)],
                    BLACK.stroke_width(2),
                )))?;
            }
        }
    }
    root.present()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}
