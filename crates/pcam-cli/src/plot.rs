//! `--plot`: the clouds before and after registration and the most confident matches, in a top
//! and a side view, drawn with plotters' bitmap backend; the text (panel titles, legend, fitness and
//! the reliability verdict) with embedded-graphics' built-in bitmap fonts, so no system font is
//! needed.
//!
//! Layout (3 columns × 2 rows): before, after, matches; top row projects on the two main axes
//! of the target (largest spread), bottom row on the main and the third axis. Target blue, source
//! orange; in the matches panel the source is shifted aside and each of the 256 most confident
//! matches is a line from red (least confident of them) to green (most confident). A footer holds
//! the legend, the fitness and the verdict.

use std::path::Path;

use anyhow::{Result, anyhow};
use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use pcam_core::metrics::transform_points;
use pcam_core::{Point3, Registration};
use plotters::prelude::*;

use crate::output::temp_beside;

const PANEL: u32 = 520;
/// Room above each panel for its title.
const TITLE: u32 = 22;
/// The footer: legend, fitness, verdict.
const FOOTER: u32 = 64;
const MAX_DRAWN: usize = 12_000;
const NUM_MATCHES: usize = 256;
const TARGET_COLOR: RGBColor = RGBColor(40, 90, 200);
const SOURCE_COLOR: RGBColor = RGBColor(240, 130, 20);
const MATCH_TARGET_COLOR: RGBColor = RGBColor(160, 185, 235);
const MATCH_SOURCE_COLOR: RGBColor = RGBColor(245, 195, 150);

/// The principal axes of a cloud, by decreasing spread, and its centroid.
fn principal_axes(points: &[Point3]) -> ([Vector3<f64>; 3], Vector3<f64>) {
    let n = points.len().max(1) as f64;
    let mut mu = Vector3::zeros();
    for p in points {
        mu += Vector3::from(*p);
    }
    mu /= n;
    let mut cov = Matrix3::zeros();
    for p in points {
        let d = Vector3::from(*p) - mu;
        cov += d * d.transpose();
    }
    let eig = SymmetricEigen::new(cov / n);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let axes = order.map(|k| {
        let v: Vector3<f64> = eig.eigenvectors.column(k).into();
        if v.iter().all(|x| x.is_finite()) && v.norm() > 0.0 {
            v
        } else {
            Vector3::from_fn(|i, _| if i == k { 1.0 } else { 0.0 })
        }
    });
    (axes, mu)
}

fn subsample(points: &[Point3]) -> Vec<Point3> {
    let step = points.len().div_ceil(MAX_DRAWN).max(1);
    points.iter().step_by(step).copied().collect()
}

/// Projected points and their colour.
type Layer<'a> = (&'a [(f64, f64)], RGBColor);

struct View {
    u: Vector3<f64>,
    v: Vector3<f64>,
    origin: Vector3<f64>,
}

impl View {
    fn project(&self, p: &Point3) -> (f64, f64) {
        let d = Vector3::from(*p) - self.origin;
        (d.dot(&self.u), d.dot(&self.v))
    }
}

/// A square range holding every point, with a small margin.
fn square_range(points: &[(f64, f64)]) -> (std::ops::Range<f64>, std::ops::Range<f64>) {
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for &(x, y) in points {
        if x.is_finite() && y.is_finite() {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
    }
    if !x0.is_finite() {
        return (-1.0..1.0, -1.0..1.0);
    }
    let half = ((x1 - x0).max(y1 - y0) * 0.5 * 1.05).max(1e-9);
    let (cx, cy) = ((x0 + x1) * 0.5, (y0 + y1) * 0.5);
    (cx - half..cx + half, cy - half..cy + half)
}

fn weight_color(t: f64) -> RGBColor {
    let t = t.clamp(0.0, 1.0);
    RGBColor((220.0 * (1.0 - t)) as u8, (40.0 + 160.0 * t) as u8, 40)
}

/// Draws the figure to `path` (PNG), atomically.
pub fn plot_registration(
    path: &Path,
    source: &[Point3],
    target: &[Point3],
    r: &Registration,
) -> Result<()> {
    let src = subsample(source);
    let tgt = subsample(target);
    let moved = transform_points(&r.target_from_source, &src);
    let (axes, origin) = principal_axes(&tgt);
    let views = [
        View {
            u: axes[0],
            v: axes[1],
            origin,
        },
        View {
            u: axes[0],
            v: axes[2],
            origin,
        },
    ];

    // The most confident matches.
    let mut order: Vec<usize> = (0..r.weights_raw.len()).collect();
    order.sort_by(|&a, &b| r.weights_raw[b].total_cmp(&r.weights_raw[a]));
    order.truncate(NUM_MATCHES);
    let (wmin, wmax) = order
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &i| {
            let w = r.weights_raw[i] as f64;
            (lo.min(w), hi.max(w))
        });
    // Draw the weakest first so that the strongest lie on top.
    order.reverse();
    // Source shown beside the target in the matches panel: shifted along the main axis.
    let extent = |pts: &[Point3]| {
        let (lo, hi) = pts
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                let x = (Vector3::from(*p) - origin).dot(&axes[0]);
                (lo.min(x), hi.max(x))
            });
        if lo.is_finite() { hi - lo } else { 0.0 }
    };
    let shift = axes[0] * (1.15 * extent(&tgt).max(extent(&r.source_points)).max(1e-9));
    let shift_point = |p: &Point3| -> Point3 { (Vector3::from(*p) + shift).into() };

    let (width, height) = (3 * PANEL, 2 * (PANEL + TITLE) + FOOTER);
    let mut pixels = vec![255u8; (width * height * 3) as usize];
    let err = |e: &dyn std::fmt::Display| anyhow!("cannot draw the plot {}: {e}", path.display());
    {
        let root = BitMapBackend::with_buffer(&mut pixels, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let (upper, footer) = root.split_vertically(2 * (PANEL + TITLE));
        let panels = upper.split_evenly((2, 3));
        // Legend swatches (their labels are drawn with the text below).
        let y = 12;
        for (x, color) in [(10, TARGET_COLOR), (130, SOURCE_COLOR)] {
            footer
                .draw(&Rectangle::new([(x, y), (x + 14, y + 10)], color.filled()))
                .map_err(|e| err(&e))?;
        }
        for k in 0..40 {
            footer
                .draw(&Rectangle::new(
                    [(250 + 2 * k, y), (252 + 2 * k, y + 10)],
                    weight_color(k as f64 / 39.0).filled(),
                ))
                .map_err(|e| err(&e))?;
        }
        for (row, view) in views.iter().enumerate() {
            let proj = |pts: &[Point3]| -> Vec<(f64, f64)> {
                pts.iter().map(|p| view.project(p)).collect()
            };
            let t2 = proj(&tgt);
            let s_before = proj(&src);
            let s_after = proj(&moved);
            let m_src: Vec<(f64, f64)> = order
                .iter()
                .map(|&i| view.project(&shift_point(&r.source_points[i])))
                .collect();
            let m_tgt: Vec<(f64, f64)> = order
                .iter()
                .map(|&i| view.project(&r.matched_points[i]))
                .collect();
            let s_shifted: Vec<(f64, f64)> = subsample(&r.source_points)
                .iter()
                .map(|p| view.project(&shift_point(p)))
                .collect();
            let tgt_net = proj(&subsample(&r.target_points));

            let contents: [Vec<Layer<'_>>; 3] = [
                vec![(&t2, TARGET_COLOR), (&s_before, SOURCE_COLOR)],
                vec![(&t2, TARGET_COLOR), (&s_after, SOURCE_COLOR)],
                vec![
                    (&tgt_net, MATCH_TARGET_COLOR),
                    (&s_shifted, MATCH_SOURCE_COLOR),
                ],
            ];
            for (col, layers) in contents.iter().enumerate() {
                let area = &panels[row * 3 + col];
                let mut all: Vec<(f64, f64)> =
                    layers.iter().flat_map(|(p, _)| p.iter().copied()).collect();
                if col == 2 {
                    all.extend(&m_src);
                    all.extend(&m_tgt);
                }
                let (xr, yr) = square_range(&all);
                let mut chart = ChartBuilder::on(area)
                    .margin(6)
                    .margin_top(TITLE as i32 + 4)
                    .build_cartesian_2d(xr.clone(), yr.clone())
                    .map_err(|e| err(&e))?;
                chart
                    .plotting_area()
                    .draw(&Rectangle::new(
                        [(xr.start, yr.start), (xr.end, yr.end)],
                        BLACK.stroke_width(1),
                    ))
                    .map_err(|e| err(&e))?;
                for (pts, color) in layers {
                    chart
                        .draw_series(pts.iter().map(|&p| Circle::new(p, 1, color.filled())))
                        .map_err(|e| err(&e))?;
                }
                if col == 2 {
                    chart
                        .draw_series(order.iter().enumerate().map(|(k, &i)| {
                            let w = r.weights_raw[i] as f64;
                            let t = if wmax > wmin {
                                (w - wmin) / (wmax - wmin)
                            } else {
                                1.0
                            };
                            PathElement::new(
                                vec![m_src[k], m_tgt[k]],
                                weight_color(t).stroke_width(1),
                            )
                        }))
                        .map_err(|e| err(&e))?;
                }
            }
        }
        root.present().map_err(|e| err(&e))?;
    }
    draw_text(&mut pixels, width, height, r, order.len());
    let tmp = temp_beside(path, ".tmp.png")?;
    image::save_buffer_with_format(
        tmp.path(),
        &pixels,
        width,
        height,
        image::ColorType::Rgb8,
        image::ImageFormat::Png,
    )
    .map_err(|e| err(&e))?;
    tmp.persist(path)
        .map_err(|e| anyhow!("cannot write the plot {}: {}", path.display(), e.error))?;
    Ok(())
}

/// The image's text: panel titles, legend labels, fitness and the reliability verdict.
fn draw_text(pixels: &mut [u8], width: u32, height: u32, r: &Registration, num_matches: usize) {
    use embedded_graphics::mono_font::MonoTextStyle;
    use embedded_graphics::mono_font::ascii::{FONT_7X13, FONT_9X15_BOLD};
    use embedded_graphics::pixelcolor::Rgb888;
    use embedded_graphics::prelude::*;
    use embedded_graphics::text::{Baseline, Text};

    let mut canvas = Canvas {
        pixels,
        width,
        height,
    };
    let title = MonoTextStyle::new(&FONT_9X15_BOLD, Rgb888::BLACK);
    let body = MonoTextStyle::new(&FONT_7X13, Rgb888::BLACK);
    let mut put = |text: &str, x: u32, y: u32, style| {
        let _ = Text::with_baseline(text, Point::new(x as i32, y as i32), style, Baseline::Top)
            .draw(&mut canvas);
    };
    let columns = [
        "before registration".to_string(),
        "after registration".to_string(),
        format!("{num_matches} most confident matches"),
    ];
    let rows = ["top view (main axes 1-2)", "side view (axes 1-3)"];
    for (row, view) in rows.iter().enumerate() {
        for (col, name) in columns.iter().enumerate() {
            let x = col as u32 * PANEL + 8;
            let y = row as u32 * (PANEL + TITLE) + 5;
            put(&format!("{name}, {view}"), x, y, title);
        }
    }
    let y0 = 2 * (PANEL + TITLE);
    put("target", 30, y0 + 10, body);
    put("source", 150, y0 + 10, body);
    put(
        "match confidence: lowest to highest of those drawn",
        340,
        y0 + 10,
        body,
    );
    let mut line = format!(
        "fitness {:.3} within {:.4} (inlier RMSE {:.4}); {} map, refinement: {}",
        r.fitness,
        r.fitness_distance,
        r.inlier_rmse,
        r.map,
        refinement_name(r)
    );
    if r.safeguard_fired {
        line.push_str("; safeguard fired");
    }
    put(&line, 10, y0 + 28, body);
    let (verdict, color) = match &r.reliability {
        Some(rel) if rel.reliable => ("reliable".to_string(), Rgb888::new(20, 130, 40)),
        Some(rel) => (
            format!("UNRELIABLE: {}", rel.reasons.join("; ")),
            Rgb888::new(200, 20, 20),
        ),
        None => (
            "no reliability verdict (exact PCAM path: no rotation search)".to_string(),
            Rgb888::new(90, 90, 90),
        ),
    };
    let max_chars = (width as usize - 20) / 9;
    let verdict: String = verdict.chars().take(max_chars).collect();
    put(
        &verdict,
        10,
        y0 + 44,
        MonoTextStyle::new(&FONT_9X15_BOLD, color),
    );
}

fn refinement_name(r: &Registration) -> String {
    match &r.refinement {
        pcam_core::Refinement::None => "none".into(),
        pcam_core::Refinement::Opt => "DGR optimisation".into(),
        pcam_core::Refinement::Icp { method, .. } => format!("ICP ({method:?})"),
    }
}

/// An RGB8 image as an embedded-graphics draw target.
struct Canvas<'a> {
    pixels: &'a mut [u8],
    width: u32,
    height: u32,
}

impl embedded_graphics::geometry::OriginDimensions for Canvas<'_> {
    fn size(&self) -> embedded_graphics::geometry::Size {
        embedded_graphics::geometry::Size::new(self.width, self.height)
    }
}

impl embedded_graphics::draw_target::DrawTarget for Canvas<'_> {
    type Color = embedded_graphics::pixelcolor::Rgb888;
    type Error = std::convert::Infallible;

    fn draw_iter<I>(&mut self, pixels: I) -> std::result::Result<(), Self::Error>
    where
        I: IntoIterator<Item = embedded_graphics::Pixel<Self::Color>>,
    {
        use embedded_graphics::pixelcolor::RgbColor;
        for embedded_graphics::Pixel(p, c) in pixels {
            if p.x >= 0 && p.y >= 0 && (p.x as u32) < self.width && (p.y as u32) < self.height {
                let i = 3 * (p.y as usize * self.width as usize + p.x as usize);
                self.pixels[i..i + 3].copy_from_slice(&[c.r(), c.g(), c.b()]);
            }
        }
        Ok(())
    }
}
