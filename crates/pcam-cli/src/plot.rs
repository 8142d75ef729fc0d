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

const PANEL: u32 = 520;
/// Room above each panel for its title.
const TITLE: u32 = 22;
/// The footer: the legend row, then the fitness and the verdict lines, wrapped to the width.
const FOOTER_LEGEND: u32 = 28;
const FOOTER_MARGIN: u32 = 8;
/// Line heights and glyph widths of the footer's two fonts (embedded-graphics' 7×13 and 9×15).
const BODY_LINE: u32 = 16;
const BODY_CHAR: u32 = 7;
const VERDICT_LINE: u32 = 17;
const VERDICT_CHAR: u32 = 9;
/// Left margin of the footer's text, and as much on the right.
const TEXT_X: u32 = 10;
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

    let (order, wmin, wmax) = strongest_matches(r);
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

    let width = 3 * PANEL;
    let footer_text = FooterText::new(r, width);
    let height = 2 * (PANEL + TITLE) + footer_text.height();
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
                let matches = (col == 2).then_some(MatchLines {
                    from: &m_src,
                    to: &m_tgt,
                    order: &order,
                    range: (wmin, wmax),
                    weights: &r.weights_raw,
                });
                draw_panel(&panels[row * 3 + col], layers, matches).map_err(|e| err(&e))?;
            }
        }
        root.present().map_err(|e| err(&e))?;
    }
    draw_text(&mut pixels, width, height, &footer_text, order.len());
    let png = encode_png(&pixels, width, height).map_err(|e| err(&e))?;
    pcam_core::io::atomic::write_file(path, &png)
        .map_err(|e| anyhow!("cannot write the plot {}: {e}", path.display()))
}

/// The `NUM_MATCHES` most confident matches, weakest first (so that the strongest are drawn on
/// top), and the range of their raw weights.
fn strongest_matches(r: &Registration) -> (Vec<usize>, f64, f64) {
    let mut order: Vec<usize> = (0..r.weights_raw.len()).collect();
    order.sort_by(|&a, &b| r.weights_raw[b].total_cmp(&r.weights_raw[a]));
    order.truncate(NUM_MATCHES);
    let (wmin, wmax) = order
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &i| {
            let w = r.weights_raw[i] as f64;
            (lo.min(w), hi.max(w))
        });
    order.reverse();
    (order, wmin, wmax)
}

/// The match lines of the matches panel: from each shown source point to its match, coloured
/// by its raw weight within `range`.
struct MatchLines<'a> {
    from: &'a [(f64, f64)],
    to: &'a [(f64, f64)],
    order: &'a [usize],
    range: (f64, f64),
    weights: &'a [f32],
}

/// One panel: its frame, its point layers and (the matches panel) its match lines, on axes that
/// fit everything drawn.
fn draw_panel(
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    layers: &[Layer<'_>],
    matches: Option<MatchLines<'_>>,
) -> std::result::Result<(), Box<dyn std::error::Error>> {
    let mut all: Vec<(f64, f64)> = layers.iter().flat_map(|(p, _)| p.iter().copied()).collect();
    if let Some(m) = &matches {
        all.extend(m.from);
        all.extend(m.to);
    }
    let (xr, yr) = square_range(&all);
    let mut chart = ChartBuilder::on(area)
        .margin(6)
        .margin_top(TITLE as i32 + 4)
        .build_cartesian_2d(xr.clone(), yr.clone())?;
    chart.plotting_area().draw(&Rectangle::new(
        [(xr.start, yr.start), (xr.end, yr.end)],
        BLACK.stroke_width(1),
    ))?;
    for (pts, color) in layers {
        chart.draw_series(pts.iter().map(|&p| Circle::new(p, 1, color.filled())))?;
    }
    if let Some(m) = matches {
        let (wmin, wmax) = m.range;
        chart.draw_series(m.order.iter().enumerate().map(|(k, &i)| {
            let w = m.weights[i] as f64;
            let t = if wmax > wmin {
                (w - wmin) / (wmax - wmin)
            } else {
                1.0
            };
            PathElement::new(vec![m.from[k], m.to[k]], weight_color(t).stroke_width(1))
        }))?;
    }
    Ok(())
}

/// The RGB picture as PNG bytes.
fn encode_png(pixels: &[u8], width: u32, height: u32) -> image::ImageResult<Vec<u8>> {
    let mut png = Vec::new();
    image::write_buffer_with_format(
        &mut std::io::Cursor::new(&mut png),
        pixels,
        width,
        height,
        image::ColorType::Rgb8,
        image::ImageFormat::Png,
    )?;
    Ok(png)
}

/// The footer's lines: the fitness, and the verdict with its reasons, each wrapped to the
/// picture's width (a long verdict used to run off the right edge).
struct FooterText {
    fitness: Vec<String>,
    verdict: Vec<String>,
    verdict_color: (u8, u8, u8),
}

impl FooterText {
    fn new(r: &Registration, width: u32) -> Self {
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
        let text_width = width.saturating_sub(2 * TEXT_X);
        let fitness = wrap(&line, (text_width / BODY_CHAR) as usize, "");
        let verdict_chars = (text_width / VERDICT_CHAR) as usize;
        let (verdict, verdict_color) = match &r.reliability {
            Some(rel) if rel.reliable => (vec!["reliable".to_string()], (20, 130, 40)),
            Some(rel) => {
                let mut lines = Vec::new();
                for (k, reason) in rel.reasons.iter().enumerate() {
                    let text = if k == 0 {
                        format!("UNRELIABLE: {reason}")
                    } else {
                        format!("and {reason}")
                    };
                    lines.extend(wrap(&text, verdict_chars, "  "));
                }
                if lines.is_empty() {
                    lines.push("UNRELIABLE".into());
                }
                (lines, (200, 20, 20))
            }
            None => (
                wrap(
                    "no reliability verdict (exact PCAM path: no rotation search)",
                    verdict_chars,
                    "  ",
                ),
                (90, 90, 90),
            ),
        };
        FooterText {
            fitness,
            verdict,
            verdict_color,
        }
    }

    fn height(&self) -> u32 {
        FOOTER_LEGEND
            + BODY_LINE * self.fitness.len() as u32
            + VERDICT_LINE * self.verdict.len() as u32
            + FOOTER_MARGIN
    }
}

/// Greedy word wrap to at most `max_chars` characters a line; continuation lines start with
/// `indent`, and a word longer than a line is cut.
fn wrap(text: &str, max_chars: usize, indent: &str) -> Vec<String> {
    let max_chars = max_chars.max(indent.chars().count() + 8);
    let mut lines = Vec::new();
    let mut line = String::new();
    let mut len = 0;
    for word in text.split_whitespace() {
        let mut word: Vec<char> = word.chars().collect();
        loop {
            let sep = usize::from(len > 0 && !line.trim().is_empty());
            if len + sep + word.len() <= max_chars {
                if sep == 1 {
                    line.push(' ');
                }
                line.extend(&word);
                len += sep + word.len();
                break;
            }
            if !line.trim().is_empty() {
                lines.push(std::mem::take(&mut line));
                line.push_str(indent);
                len = indent.chars().count();
                continue;
            }
            // A word longer than a whole line: cut it.
            let room = max_chars - len;
            line.extend(&word[..room]);
            word.drain(..room);
            lines.push(std::mem::take(&mut line));
            line.push_str(indent);
            len = indent.chars().count();
        }
    }
    if !line.trim().is_empty() || lines.is_empty() {
        lines.push(line);
    }
    lines
}

/// The image's text: panel titles, legend labels, fitness and the reliability verdict.
fn draw_text(pixels: &mut [u8], width: u32, height: u32, footer: &FooterText, num_matches: usize) {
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
    let mut y = y0 + FOOTER_LEGEND;
    for line in &footer.fitness {
        put(line, TEXT_X, y, body);
        y += BODY_LINE;
    }
    let (r, g, b) = footer.verdict_color;
    let verdict = MonoTextStyle::new(&FONT_9X15_BOLD, Rgb888::new(r, g, b));
    for line in &footer.verdict {
        put(line, TEXT_X, y, verdict);
        y += VERDICT_LINE;
    }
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

#[cfg(test)]
mod tests {
    use super::wrap;

    #[test]
    fn wrap_keeps_every_word_within_the_width() {
        let text = "UNRELIABLE: low fitness: 0.21 of the source points lie within 0.004 of the \
                    target (below 0.35); loose fit: the inlier RMSE 0.002 is 0.52 of the fitness distance";
        let lines = wrap(text, 40, "  ");
        assert!(lines.len() > 2, "{lines:?}");
        assert!(lines.iter().all(|l| l.chars().count() <= 40), "{lines:?}");
        assert!(lines[1..].iter().all(|l| l.starts_with("  ")));
        let words: Vec<&str> = lines.iter().flat_map(|l| l.split_whitespace()).collect();
        assert_eq!(words, text.split_whitespace().collect::<Vec<_>>());
        // a word longer than a line is cut, not lost
        let long = "x".repeat(50);
        let cut = wrap(&long, 20, "");
        assert!(cut.iter().all(|l| l.chars().count() <= 20), "{cut:?}");
        assert_eq!(cut.concat(), long);
        assert_eq!(wrap("short", 40, ""), vec!["short".to_string()]);
        assert_eq!(wrap("", 40, ""), vec![String::new()]);
    }
}
