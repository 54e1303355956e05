//! PNG plots: top-down trajectories over a world's obstacles (the paper's trajectory figure).
//!
//! Text is drawn with the DejaVu Sans font shipped in `assets/` (no system fontconfig).

use std::path::Path;

use anyhow::{Context, Result};
use plotters::prelude::*;
use plotters::style::FontStyle;
use sim::episode::EpisodeRecord;
use sim::shapes::ObstacleSpec;
use sim::world::GoalSpec;
use sim::{EpisodeOutcome, World};

static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // Only fails for a malformed font, and the font is compiled in.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// Horizontal outline of an obstacle, as a closed polygon.
fn footprint_polygon(spec: &ObstacleSpec) -> Vec<(f64, f64)> {
    match spec {
        ObstacleSpec::Box { center, half_extents, yaw_deg } => {
            let (s, c) = (yaw_deg.to_radians() as f64).sin_cos();
            [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
                .iter()
                .map(|(sx, sy)| {
                    let (x, y) = (sx * half_extents[0] as f64, sy * half_extents[1] as f64);
                    (center[0] as f64 + c * x - s * y, center[1] as f64 + s * x + c * y)
                })
                .collect()
        }
        ObstacleSpec::Cylinder { center, radius, .. } => circle(center[0] as f64, center[1] as f64, *radius as f64),
        ObstacleSpec::Ball { center, radius } => circle(center[0] as f64, center[1] as f64, *radius as f64),
        ObstacleSpec::Convex { points } => hull_2d(points.iter().map(|p| (p[0] as f64, p[1] as f64)).collect()),
    }
}

fn circle(x: f64, y: f64, r: f64) -> Vec<(f64, f64)> {
    (0..24)
        .map(|i| {
            let a = i as f64 / 24.0 * std::f64::consts::TAU;
            (x + r * a.cos(), y + r * a.sin())
        })
        .collect()
}

/// Andrew's monotone chain.
fn hull_2d(mut pts: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    pts.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    let cross = |o: (f64, f64), a: (f64, f64), b: (f64, f64)| (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0);
    let mut hull: Vec<(f64, f64)> = Vec::new();
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &(f64, f64)>> = if pass == 0 { Box::new(pts.iter()) } else { Box::new(pts.iter().rev()) };
        for &p in iter {
            while hull.len() >= start + 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0 {
                hull.pop();
            }
            hull.push(p);
        }
        hull.pop();
    }
    hull
}

/// The largest font size up to `size` at which `text` fits the drawing area's width with a
/// margin (a long title is shrunk, not cut at both edges).
pub(crate) fn fitted_font_size<DB: DrawingBackend>(area: &DrawingArea<DB, plotters::coord::Shift>, text: &str, size: f64) -> f64 {
    let room = area.dim_in_pixel().0.saturating_sub(24);
    let mut size = size;
    while size > 8.0 {
        match area.estimate_text_size(text, &TextStyle::from(("sans-serif", size).into_font())) {
            Ok((width, _)) if width > room => size -= 1.0,
            _ => break,
        }
    }
    size
}

/// Draws `episodes` over `world` seen from above and writes a PNG to `path`.
/// Obstacles are shaded by height (darker = taller); trajectories are green (success),
/// red (crash) or orange (timeout); goals are blue crosses.
pub(crate) fn trajectories(world: &World, episodes: &[EpisodeRecord], title: &str, path: &Path) -> Result<()> {
    register_font();
    let extent = world.extent() as f64 + 5.0;
    let root = BitMapBackend::new(path, (900, 900)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", fitted_font_size(&root, title, 22.0)))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(44)
        .build_cartesian_2d(-extent..extent, -extent..extent)?;
    chart.configure_mesh().x_desc("x (m)").y_desc("y (m)").disable_mesh().draw()?;

    let mut obstacles: Vec<_> = world.obstacles().iter().collect();
    // Low ones first so tall ones (and roofs over houses) are drawn on top.
    obstacles.sort_by(|a, b| a.z_range().1.total_cmp(&b.z_range().1));
    for o in obstacles {
        let top = o.z_range().1 as f64;
        let shade = (230.0 - (top / 15.0).min(1.5) * 110.0).clamp(40.0, 230.0) as u8;
        chart.draw_series(std::iter::once(Polygon::new(footprint_polygon(o.spec()), RGBColor(shade, shade, shade).filled())))?;
    }
    let goals: Vec<(f64, f64)> = match world.goals() {
        GoalSpec::Circle { radius } => {
            let r = *radius as f64;
            chart.draw_series(LineSeries::new(
                (0..=180).map(|i| {
                    let a = i as f64 / 180.0 * std::f64::consts::TAU;
                    (r * a.cos(), r * a.sin())
                }),
                BLUE.mix(0.25).stroke_width(1),
            ))?;
            episodes.iter().map(|e| (e.goal[0] as f64, e.goal[1] as f64)).collect()
        }
        GoalSpec::Fixed { points } => points.iter().map(|p| (p[0] as f64, p[1] as f64)).collect(),
    };
    chart.draw_series(goals.iter().map(|&(x, y)| Cross::new((x, y), 6, BLUE.stroke_width(2))))?;

    for outcome in [EpisodeOutcome::Success, EpisodeOutcome::Timeout, EpisodeOutcome::Crash] {
        let color = match outcome {
            EpisodeOutcome::Success => RGBColor(20, 150, 40),
            EpisodeOutcome::Crash => RGBColor(210, 30, 30),
            EpisodeOutcome::Timeout => RGBColor(240, 140, 0),
        };
        let mut labelled = false;
        for e in episodes.iter().filter(|e| e.outcome == outcome) {
            let series = chart.draw_series(LineSeries::new(e.trajectory.iter().map(|p| (p.x as f64, p.y as f64)), color.stroke_width(2)))?;
            if !labelled {
                let n = episodes.iter().filter(|x| x.outcome == outcome).count();
                series.label(format!("{outcome} ({n})")).legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], color.stroke_width(3)));
                labelled = true;
            }
            if let Some(end) = e.trajectory.last() {
                chart.draw_series(std::iter::once(Circle::new((end.x as f64, end.y as f64), 3, color.filled())))?;
            }
        }
    }
    chart.draw_series(std::iter::once(TriangleMarker::new((0.0, 0.0), 8, BLACK.filled())))?;
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 16))
        .draw()?;
    root.present().with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// A point of a learning curve: mean and min–max over seeds.
pub(crate) trait CurvePoint {
    /// (mean, min, max).
    fn band(&self) -> (f64, f64, f64);
}

impl CurvePoint for crate::reproduce::Spread {
    fn band(&self) -> (f64, f64, f64) {
        (self.mean, self.min, self.max)
    }
}

/// Learning curves, one panel per entry of `panels` side by side: for each named series (per
/// panel, points of (env steps, spread over seeds)) the mean as a line and min–max as a band.
/// A series with one point at 0 env steps (BC: it never interacts) is drawn as a dashed level
/// line; `reference` (the expert's value per panel) as a dotted one.
pub(crate) fn learning_curves<P: CurvePoint>(
    path: &Path,
    title: &str,
    panels: &[&str],
    series: &[(String, Vec<Vec<(u64, P)>>)],
    reference: Option<(&str, [f64; 2])>,
) -> Result<()> {
    register_font();
    let root = BitMapBackend::new(path, (1400, 560)).into_drawing_area();
    root.fill(&WHITE)?;
    let root = root.titled(title, ("sans-serif", fitted_font_size(&root, title, 24.0)))?;
    let areas = root.split_evenly((1, panels.len()));
    let colors = [RGBColor(31, 119, 180), RGBColor(214, 39, 40), RGBColor(44, 160, 44), RGBColor(148, 103, 189)];
    let x_max = series.iter().flat_map(|(_, p)| p.iter().flatten().map(|(x, _)| *x)).max().unwrap_or(1).max(1) as f64;
    for (k, (area, name)) in areas.iter().zip(panels).enumerate() {
        let values = series
            .iter()
            .flat_map(|(_, p)| {
                p.get(k).into_iter().flatten().flat_map(|(_, s)| {
                    let (m, lo, hi) = s.band();
                    [m, lo, hi]
                })
            })
            .chain(reference.map(|(_, r)| r[k]));
        let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
        let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (0.0, 1.0) };
        let pad = ((hi - lo) * 0.08).max(1.0);
        let mut chart = ChartBuilder::on(area).margin(14).x_label_area_size(40).y_label_area_size(56).build_cartesian_2d(0.0..x_max, (lo - pad)..(hi + pad))?;
        chart
            .configure_mesh()
            .x_desc("env steps")
            .y_desc(*name)
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_label_formatter(&|y| format!("{y:.0}"))
            .label_style(("sans-serif", 15))
            .draw()?;
        for (i, (label, points)) in series.iter().enumerate() {
            let Some(points) = points.get(k).filter(|p| !p.is_empty()) else { continue };
            let color = colors[i % colors.len()];
            if points.len() == 1 && points[0].0 == 0 {
                let (m, _, _) = points[0].1.band();
                chart
                    .draw_series(DashedLineSeries::new([(0.0, m), (x_max, m)], 8, 6, color.stroke_width(2)))?
                    .label(label.as_str())
                    .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], color.stroke_width(3)));
                continue;
            }
            let mut band: Vec<(f64, f64)> = points.iter().map(|(x, s)| (*x as f64, s.band().2)).collect();
            band.extend(points.iter().rev().map(|(x, s)| (*x as f64, s.band().1)));
            chart.draw_series(std::iter::once(Polygon::new(band, color.mix(0.18).filled())))?;
            chart
                .draw_series(LineSeries::new(points.iter().map(|(x, s)| (*x as f64, s.band().0)), color.stroke_width(2)))?
                .label(label.as_str())
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], color.stroke_width(3)));
            chart.draw_series(points.iter().map(|(x, s)| Circle::new((*x as f64, s.band().0), 3, color.filled())))?;
        }
        if let Some((label, r)) = reference {
            chart
                .draw_series(DottedLineSeries::new([(0.0, r[k]), (x_max, r[k])], 0, 6, |c| Circle::new(c, 1, BLACK.filled())))?
                .label(label)
                .legend(|(x, y)| PathElement::new([(x, y), (x + 18, y)], BLACK.stroke_width(1)));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 15))
            .draw()?;
    }
    root.present().with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_long_title_is_shrunk_to_fit() {
        register_font();
        let mut buffer = vec![0u8; 900 * 100 * 3];
        let root = BitMapBackend::with_buffer(&mut buffer, (900, 100)).into_drawing_area();
        let short = "td3fd (final) in world1";
        assert_eq!(fitted_font_size(&root, short, 22.0), 22.0);
        let long = format!("learned ({}) in neighborhood: 76 % success over 50 episodes", "runs/1765809000/policies/best.safetensors");
        let size = fitted_font_size(&root, &long, 22.0);
        assert!(size < 22.0, "{size}");
        let (width, _) = root.estimate_text_size(&long, &TextStyle::from(("sans-serif", size).into_font())).unwrap();
        assert!(width <= 876, "{width} px at {size}");
    }

    #[test]
    fn hull_of_a_square_with_inner_points() {
        let hull = hull_2d(vec![(0.0, 0.0), (1.0, 0.0), (0.5, 0.5), (1.0, 1.0), (0.0, 1.0), (0.2, 0.7)]);
        assert_eq!(hull.len(), 4);
    }
}
