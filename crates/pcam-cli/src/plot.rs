//! `--plot`: the clouds before and after registration and the most confident matches, in a top
//! and a side view, drawn with plotters' bitmap backend (no fonts: the image has no text).
//!
//! Layout (3 columns × 2 rows): before, after, matches; top row projects on the two main axes
//! of the target (largest spread), bottom row on the main and the third axis. Target blue, source
//! orange; in the matches panel the source is shifted aside and each of the 256 most confident
//! matches is a line from red (least confident of them) to green (most confident).

use std::path::Path;

use anyhow::{Result, anyhow};
use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use pcam_core::metrics::transform_points;
use pcam_core::{Point3, Registration};
use plotters::prelude::*;

use crate::output::temp_beside;

const PANEL: u32 = 520;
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

    let tmp = temp_beside(path, ".tmp.png")?;
    {
        let root = BitMapBackend::new(tmp.path(), (3 * PANEL, 2 * PANEL)).into_drawing_area();
        let err =
            |e: &dyn std::fmt::Display| anyhow!("cannot draw the plot {}: {e}", path.display());
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let panels = root.split_evenly((2, 3));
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
    tmp.persist(path)
        .map_err(|e| anyhow!("cannot write the plot {}: {}", path.display(), e.error))?;
    Ok(())
}
