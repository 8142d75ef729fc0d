//! The translations that fit a turned source best, over every translation at once: the source's
//! occupancy grid correlated by FFT with a score field of the target, whose cells hold the
//! truncated quadratic `max(0, 1 − r²/d²)` of the nearest target point. The correlation's value
//! at a shift is then the score of the source moved by that shift, at the grid's resolution.
//!
//! With the rotation right, ICP finds the translation only from inside its basin; on
//! low-overlap scans the matches can put a candidate a wall's length off, where the fit is
//! almost as good. The correlation looks at every shift.

use std::sync::Arc;

use nalgebra::Vector3;
use rayon::prelude::*;
use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};

use super::{Point3, bounds};
use crate::error::{PcamError, Result};

/// The correlation grid holds at most this many cells; a larger extent coarsens the cell.
pub const MAX_GRID_CELLS: usize = 1 << 21;

/// Local maxima below this share of the best are not peaks.
const PEAK_FLOOR: f32 = 0.25;

/// How the translations are searched.
#[derive(Clone, Debug)]
pub struct TranslationSearchOptions {
    /// Grid cell, input units (coarsened, and the distance widened alike, when the grid would
    /// exceed [`MAX_GRID_CELLS`]).
    pub cell: f64,
    /// Distance of the truncated quadratic score, input units.
    pub distance: f64,
    /// Translations returned, best first.
    pub num_peaks: usize,
    /// Least distance between two returned translations, input units.
    pub min_separation: f64,
}

/// One translation and its score: the share of the source points, weighted by the truncated
/// quadratic, at the grid's resolution.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TranslationPeak {
    /// The shift that moves `source` onto `target`.
    pub translation: Vector3<f64>,
    /// Its score in `[0, 1]`.
    pub score: f64,
}

/// An axis-aligned grid: its lower corner, cell and size.
struct Grid {
    origin: Vector3<f64>,
    dims: [usize; 3],
}

impl Grid {
    fn around(points: &[Point3], margin: f64, cell: f64) -> Grid {
        let (lo, hi) = bounds(points);
        let (mut lo, mut hi) = (Vector3::from(lo), Vector3::from(hi));
        lo -= Vector3::repeat(margin);
        hi += Vector3::repeat(margin);
        let dims = [0, 1, 2].map(|a| (((hi[a] - lo[a]) / cell).floor() as usize).saturating_add(1));
        Grid { origin: lo, dims }
    }

    fn cell_of(&self, p: &Vector3<f64>, cell: f64) -> [i64; 3] {
        [0, 1, 2].map(|a| ((p[a] - self.origin[a]) / cell).floor() as i64)
    }
}

/// A complex 3-D array in row-major order (`z` fastest).
struct Volume {
    dims: [usize; 3],
    data: Vec<Complex<f32>>,
}

impl Volume {
    fn zeros(dims: [usize; 3]) -> Volume {
        Volume {
            dims,
            data: vec![Complex::new(0.0, 0.0); dims[0] * dims[1] * dims[2]],
        }
    }

    fn at(&self, i: [usize; 3]) -> usize {
        (i[0] * self.dims[1] + i[1]) * self.dims[2] + i[2]
    }

    /// The FFT along every axis (forward or inverse, unnormalised).
    fn fft(&mut self, planner: &mut FftPlanner<f32>, inverse: bool) {
        let [nx, ny, nz] = self.dims;
        let plan = |n: usize, planner: &mut FftPlanner<f32>| -> Arc<dyn Fft<f32>> {
            if inverse {
                planner.plan_fft_inverse(n)
            } else {
                planner.plan_fft_forward(n)
            }
        };
        // z: contiguous rows.
        let fz = plan(nz, planner);
        self.data
            .par_chunks_mut(nz * 64)
            .for_each(|rows| fz.process(rows));
        // y and x: gather each line, transform, scatter.
        let fy = plan(ny, planner);
        self.data.par_chunks_mut(ny * nz).for_each(|slab| {
            let mut line = vec![Complex::new(0.0, 0.0); ny];
            for z in 0..nz {
                for y in 0..ny {
                    line[y] = slab[y * nz + z];
                }
                fy.process(&mut line);
                for y in 0..ny {
                    slab[y * nz + z] = line[y];
                }
            }
        });
        let fx = plan(nx, planner);
        let stride = ny * nz;
        let columns: Vec<Vec<Complex<f32>>> = (0..stride)
            .into_par_iter()
            .map(|c| {
                let mut line: Vec<Complex<f32>> =
                    (0..nx).map(|x| self.data[x * stride + c]).collect();
                fx.process(&mut line);
                line
            })
            .collect();
        for (c, line) in columns.into_iter().enumerate() {
            for (x, v) in line.into_iter().enumerate() {
                self.data[x * stride + c] = v;
            }
        }
    }
}

/// The smallest length at least `n` whose prime factors are 2, 3 and 5 (fast FFT sizes).
fn fast_length(n: usize) -> usize {
    let mut m = n.max(1);
    loop {
        let mut r = m;
        for p in [2, 3, 5] {
            while r.is_multiple_of(p) {
                r /= p;
            }
        }
        if r == 1 {
            return m;
        }
        m += 1;
    }
}

/// The `num_peaks` best translations of `source` onto `target` (both in one frame, the source
/// already turned), each at least `min_separation` from those before it, best first.
pub fn best_translations(
    source: &[Point3],
    target: &[Point3],
    opts: &TranslationSearchOptions,
) -> Result<Vec<TranslationPeak>> {
    for (which, cloud) in [("source", source), ("target", target)] {
        if cloud.is_empty() {
            return Err(PcamError::EmptyCloud { which });
        }
    }
    if !(opts.cell > 0.0 && opts.distance > 0.0 && opts.cell.is_finite()) {
        return Err(PcamError::InvalidOption {
            name: "translation_search",
            reason: format!(
                "the cell {} and the distance {} must be positive",
                opts.cell, opts.distance
            ),
        });
    }
    if opts.num_peaks == 0 {
        return Ok(Vec::new());
    }
    // The cell: as asked, or coarser until the padded grid fits.
    let mut cell = opts.cell;
    let (grid_t, grid_s, dims) = loop {
        let grid_t = Grid::around(target, opts.distance, cell);
        let grid_s = Grid::around(source, 0.0, cell);
        // Counted in f64 first: a tiny cell (a user's `--voxel 1e-12`) would overflow the
        // product, and `fast_length` would crawl towards a huge length.
        let cells: f64 = (0..3)
            .map(|a| grid_t.dims[a] as f64 + grid_s.dims[a] as f64)
            .product();
        if cells <= MAX_GRID_CELLS as f64 {
            let dims = [0, 1, 2].map(|a| fast_length(grid_t.dims[a] + grid_s.dims[a]));
            if dims.iter().product::<usize>() <= MAX_GRID_CELLS {
                break (grid_t, grid_s, dims);
            }
        }
        cell *= 1.25;
    };
    // A coarser cell widens the score's distance alike.
    let distance = opts.distance * cell / opts.cell;
    let mut field = score_field(target, &grid_t, cell, distance, dims);
    let mut occupancy = occupancy(source, &grid_s, cell, dims);
    let mut planner = FftPlanner::new();
    field.fft(&mut planner, false);
    occupancy.fft(&mut planner, false);
    // C[u] = Σ_x S[x] F[x + u]: the field's transform times the occupancy's conjugate.
    field
        .data
        .par_iter_mut()
        .zip(&occupancy.data)
        .for_each(|(f, s)| *f *= s.conj());
    drop(occupancy);
    field.fft(&mut planner, true);
    let norm = (dims.iter().product::<usize>() * source.len()) as f32;
    let scores: Vec<f32> = field.data.iter().map(|c| c.re / norm).collect();
    drop(field);
    // Shifts beyond the target's side wrap round to negative ones.
    let shift = |k: usize| -> [i64; 3] {
        let i = [
            k / (dims[1] * dims[2]),
            (k / dims[2]) % dims[1],
            k % dims[2],
        ];
        [0, 1, 2].map(|a| {
            if i[a] + grid_s.dims[a] > dims[a] {
                i[a] as i64 - dims[a] as i64
            } else {
                i[a] as i64
            }
        })
    };
    let suppress = (opts.min_separation / cell).ceil().max(1.0) as i64;
    let mut taken: Vec<[i64; 3]> = Vec::new();
    let mut peaks = Vec::new();
    for k in local_maxima(&scores, dims) {
        let u = shift(k);
        if taken
            .iter()
            .any(|t| (0..3).all(|a| (t[a] - u[a]).abs() <= suppress))
        {
            continue;
        }
        taken.push(u);
        let offset = Vector3::new(u[0] as f64, u[1] as f64, u[2] as f64) * cell;
        peaks.push(TranslationPeak {
            translation: grid_t.origin - grid_s.origin + offset,
            score: scores[k].max(0.0) as f64,
        });
        if peaks.len() == opts.num_peaks {
            break;
        }
    }
    Ok(peaks)
}

/// The target's score field on `grid` (padded to `dims`): each point writes its quadratic
/// `1 − r²/d²` into the cells around it, a cell keeping the largest.
fn score_field(
    target: &[Point3],
    grid: &Grid,
    cell: f64,
    distance: f64,
    dims: [usize; 3],
) -> Volume {
    let mut field = Volume::zeros(dims);
    let reach = (distance / cell).ceil() as i64;
    let d2 = distance * distance;
    for q in target {
        let q = Vector3::from(*q);
        let c = grid.cell_of(&q, cell);
        for dx in -reach..=reach {
            for dy in -reach..=reach {
                for dz in -reach..=reach {
                    let i = [c[0] + dx, c[1] + dy, c[2] + dz];
                    if (0..3).any(|a| i[a] < 0 || i[a] as usize >= grid.dims[a]) {
                        continue;
                    }
                    let centre = grid.origin
                        + Vector3::new(i[0] as f64 + 0.5, i[1] as f64 + 0.5, i[2] as f64 + 0.5)
                            * cell;
                    let v = (1.0 - (centre - q).norm_squared() / d2) as f32;
                    let k = field.at(i.map(|x| x as usize));
                    if v > field.data[k].re {
                        field.data[k].re = v;
                    }
                }
            }
        }
    }
    field
}

/// The source's occupancy on `grid` (padded to `dims`), each point one count.
fn occupancy(source: &[Point3], grid: &Grid, cell: f64, dims: [usize; 3]) -> Volume {
    let mut volume = Volume::zeros(dims);
    for p in source {
        let c = grid.cell_of(&Vector3::from(*p), cell);
        let k = volume.at(c.map(|x| x.clamp(0, i64::MAX) as usize));
        volume.data[k].re += 1.0;
    }
    volume
}

/// The cells of `scores` (a `dims` volume, periodic) at least as high as their 26 neighbours
/// and above [`PEAK_FLOOR`] of the highest, best first (the lower index on ties).
fn local_maxima(scores: &[f32], dims: [usize; 3]) -> Vec<usize> {
    let [nx, ny, nz] = dims;
    let top = scores.par_iter().copied().reduce(|| 0.0, f32::max);
    let floor = (PEAK_FLOOR * top).max(f32::MIN_POSITIVE);
    let mut maxima: Vec<usize> = (0..scores.len())
        .into_par_iter()
        .filter(|&k| {
            let v = scores[k];
            if !(v >= floor) {
                return false;
            }
            let (x, y, z) = (k / (ny * nz), (k / nz) % ny, k % nz);
            for dx in [nx - 1, 0, 1] {
                for dy in [ny - 1, 0, 1] {
                    for dz in [nz - 1, 0, 1] {
                        let j = (((x + dx) % nx) * ny + (y + dy) % ny) * nz + (z + dz) % nz;
                        if scores[j] > v {
                            return false;
                        }
                    }
                }
            }
            true
        })
        .collect();
    maxima.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    maxima
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// An L-shaped room corner with a box on the floor: 6000 seeded points, 4 units across.
    fn corner() -> Vec<Point3> {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        (0..6000)
            .map(|i| {
                let (a, b): (f64, f64) = (rng.random_range(0.0..4.0), rng.random_range(0.0..2.0));
                match i % 4 {
                    0 => [a, b * 2.0, 0.0],
                    1 => [a, 0.0, b],
                    2 => [0.0, a, b],
                    _ => [1.0 + 0.5 * (a / 4.0), 1.0 + 0.25 * b, 0.5 * (a / 4.0) * b],
                }
            })
            .collect()
    }

    /// The points of `cloud` with `x` below `max_x`, moved back by `t`: a source that `t` moves
    /// onto `cloud`.
    fn moved_back(cloud: &[Point3], t: Vector3<f64>, max_x: f64) -> Vec<Point3> {
        cloud
            .iter()
            .filter(|p| p[0] < max_x)
            .map(|p| (Vector3::from(*p) - t).into())
            .collect()
    }

    #[test]
    fn the_best_shift_of_a_moved_copy_is_the_move() {
        let target = corner();
        let t = Vector3::new(0.73, -1.21, 0.38);
        let source = moved_back(&target, t, 3.0);
        let opts = TranslationSearchOptions {
            cell: 0.08,
            distance: 0.08,
            num_peaks: 3,
            min_separation: 0.4,
        };
        let peaks = best_translations(&source, &target, &opts).unwrap();
        assert_eq!(peaks.len(), 3);
        assert!(
            (peaks[0].translation - t).norm() < 0.1,
            "best shift {:?}, truth {t:?}",
            peaks[0].translation
        );
        assert!(
            peaks[0].score > 0.3 && peaks[0].score <= 1.0 + 1e-6,
            "{:?}",
            peaks[0]
        );
        assert!(peaks[1].score <= peaks[0].score && peaks[2].score <= peaks[1].score);
        for (i, a) in peaks.iter().enumerate() {
            for b in &peaks[..i] {
                assert!(
                    (a.translation - b.translation).norm() >= 0.4 - 1e-9,
                    "peaks {a:?} and {b:?} closer than the separation"
                );
            }
        }
    }

    #[test]
    fn negative_and_positive_shifts_are_found() {
        let target = corner();
        for t in [Vector3::new(-2.5, 0.4, -0.6), Vector3::new(3.0, 2.0, 1.0)] {
            let source = moved_back(&target, t, f64::INFINITY);
            let opts = TranslationSearchOptions {
                cell: 0.1,
                distance: 0.12,
                num_peaks: 1,
                min_separation: 0.5,
            };
            let best = best_translations(&source, &target, &opts).unwrap()[0];
            assert!(
                (best.translation - t).norm() < 0.12,
                "{best:?} against {t:?}"
            );
            assert!(best.score > 0.6, "{best:?}");
        }
    }

    #[test]
    fn a_huge_extent_coarsens_the_cell_and_bad_input_is_an_error() {
        let target = vec![[0.0, 0.0, 0.0], [1000.0, 1000.0, 1000.0], [1.0, 0.0, 0.0]];
        let source = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let opts = TranslationSearchOptions {
            cell: 0.01,
            distance: 0.02,
            num_peaks: 2,
            min_separation: 0.1,
        };
        let peaks = best_translations(&source, &target, &opts).unwrap();
        assert!(!peaks.is_empty());
        assert!(best_translations(&[], &target, &opts).is_err());
        let none = TranslationSearchOptions {
            num_peaks: 0,
            ..opts.clone()
        };
        assert!(
            best_translations(&source, &target, &none)
                .unwrap()
                .is_empty()
        );
        let bad = TranslationSearchOptions { cell: 0.0, ..opts };
        assert!(best_translations(&source, &target, &bad).is_err());
    }

    #[test]
    fn a_tiny_cell_is_coarsened_without_overflow() {
        let target = corner();
        let t = Vector3::new(0.1, -0.05, 0.02);
        let source = moved_back(&target, t, f64::INFINITY);
        let opts = TranslationSearchOptions {
            cell: 1e-12,
            distance: 2e-12,
            num_peaks: 1,
            min_separation: 0.1,
        };
        let peaks = best_translations(&source, &target, &opts).unwrap();
        assert_eq!(peaks.len(), 1);
        assert!(peaks[0].translation.iter().all(|x| x.is_finite()));
    }
}
