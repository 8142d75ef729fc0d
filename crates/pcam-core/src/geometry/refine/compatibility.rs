//! Poses from spatially compatible matches, after the second-order compatibility of SC²-PCR
//! (Chen et al., CVPR 2022): two right matches keep the distance between their points, so the
//! right matches form a clique of mutually compatible pairs. Each match seeds a hypothesis from
//! the matches that share the most compatible neighbours with it; the hypotheses are ranked by
//! the matches they agree with. Where three-match RANSAC needs about a million samples to draw
//! one all-right sample at 1 % right matches, this tries every seed once.

use nalgebra::Isometry3;
use rayon::prelude::*;

use crate::error::{PcamError, Result};
use crate::geometry::Point3;
use crate::geometry::metrics::{RegistrationQuality, check_max_distance, quality_from_sums};
use crate::geometry::procrustes::weighted_procrustes;
use crate::geometry::refine::ransac::{RansacResult, keep_distinct, refit_distinct};

/// Matches taken at most: the graph holds one bit per pair of matches (32 MiB at this count).
pub const MAX_COMPATIBILITY_MATCHES: usize = 16_384;

/// Settings of [`compatible_poses`], in the clouds' units.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CompatibilityOptions {
    /// Two matches are compatible when their source and target distances differ by less.
    pub tolerance: f64,
    /// A match is an inlier of a pose when `‖T p − m‖ < max_distance`.
    pub max_distance: f64,
    /// Matches (the seed's most second-order-compatible neighbours) fitted per hypothesis.
    pub consensus_size: usize,
    /// Poses returned at most, best first, with rotations pairwise more than `min_angle_deg`
    /// apart.
    pub num_poses: usize,
    /// The least angle between two returned poses' rotations, in degrees.
    pub min_angle_deg: f64,
}

/// Bit rows of the compatibility graph: `rows[i]` has bit `j` set when matches `i` and `j` keep
/// their distance within the tolerance.
struct Compatibility {
    words: usize,
    rows: Vec<u64>,
}

impl Compatibility {
    fn new(pairs: &PairColumns, tolerance: f64) -> Self {
        let n = pairs.len();
        let words = n.div_ceil(64);
        let tolerance = tolerance as f32;
        let mut rows = vec![0u64; n * words];
        rows.par_chunks_mut(words).enumerate().for_each(|(i, row)| {
            let (xi, yi) = (pairs.source(i), pairs.matched(i));
            for (w, word) in row.iter_mut().enumerate() {
                let mut bits = 0u64;
                for j in w * 64..(w * 64 + 64).min(n) {
                    let ds = PairColumns::distance2(&pairs.source, j, &xi).sqrt();
                    let dt = PairColumns::distance2(&pairs.matched, j, &yi).sqrt();
                    bits |= (((ds - dt).abs() < tolerance) as u64) << (j - w * 64);
                }
                *word = bits;
            }
            row[i / 64] &= !(1 << (i % 64));
        });
        Compatibility { words, rows }
    }

    fn row(&self, i: usize) -> &[u64] {
        &self.rows[i * self.words..(i + 1) * self.words]
    }

    /// The neighbours of `i`, each with the count of neighbours it shares with `i`.
    fn second_order(&self, i: usize) -> Vec<(usize, u32)> {
        let row = self.row(i);
        let mut out = Vec::new();
        for (w, &bits) in row.iter().enumerate() {
            let mut b = bits;
            while b != 0 {
                let j = w * 64 + b.trailing_zeros() as usize;
                b &= b - 1;
                let shared: u32 = row
                    .iter()
                    .zip(self.row(j))
                    .map(|(a, c)| (a & c).count_ones())
                    .sum();
                out.push((j, shared));
            }
        }
        out
    }
}

/// The pairs as f32 columns: the graph's distances and the seeds' scores run over every pair
/// for each match, and in this layout eight at a time (AVX2).
struct PairColumns {
    source: [Vec<f32>; 3],
    matched: [Vec<f32>; 3],
}

impl PairColumns {
    fn new(source: &[Point3], matched: &[Point3]) -> Self {
        let column = |points: &[Point3], a: usize| points.iter().map(|p| p[a] as f32).collect();
        PairColumns {
            source: std::array::from_fn(|a| column(source, a)),
            matched: std::array::from_fn(|a| column(matched, a)),
        }
    }

    fn len(&self) -> usize {
        self.source[0].len()
    }

    fn source(&self, i: usize) -> [f32; 3] {
        std::array::from_fn(|a| self.source[a][i])
    }

    fn matched(&self, i: usize) -> [f32; 3] {
        std::array::from_fn(|a| self.matched[a][i])
    }

    /// The squared distance of point `j` of `columns` (the source's or the matched) to `p`.
    fn distance2(columns: &[Vec<f32>; 3], j: usize, p: &[f32; 3]) -> f32 {
        (0..3).map(|a| (columns[a][j] - p[a]).powi(2)).sum()
    }

    /// The pairs that `t` brings within `sqrt(max_d2)`, as [`score_pairs`] counts them, in f32.
    fn score(&self, t: &Isometry3<f64>, max_d2: f64) -> RegistrationQuality {
        const LANES: usize = 8;
        let r = t.rotation.to_rotation_matrix();
        let r: [[f32; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)] as f32));
        let tr: [f32; 3] = std::array::from_fn(|a| t.translation.vector[a] as f32);
        let max_d2 = max_d2 as f32;
        let residual2 = |p: [f32; 3], m: [f32; 3]| -> f32 {
            (0..3)
                .map(|a| (r[a][0] * p[0] + r[a][1] * p[1] + r[a][2] * p[2] + tr[a] - m[a]).powi(2))
                .sum()
        };
        let [sx, sy, sz] = &self.source;
        let [mx, my, mz] = &self.matched;
        let (mut count, mut sum) = ([0u32; LANES], [0f32; LANES]);
        let chunks = sx
            .chunks_exact(LANES)
            .zip(sy.chunks_exact(LANES))
            .zip(sz.chunks_exact(LANES))
            .zip(mx.chunks_exact(LANES).zip(my.chunks_exact(LANES)))
            .zip(mz.chunks_exact(LANES));
        for ((((x, y), z), (u, v)), w) in chunks {
            for l in 0..LANES {
                let d2 = residual2([x[l], y[l], z[l]], [u[l], v[l], w[l]]);
                let inside = d2 < max_d2;
                count[l] += inside as u32;
                sum[l] += if inside { d2 } else { 0.0 };
            }
        }
        let n = self.len();
        let (mut count, mut sum) = (
            count.iter().sum::<u32>() as usize,
            sum.iter().map(|&s| s as f64).sum::<f64>(),
        );
        for i in n / LANES * LANES..n {
            let d2 = residual2(self.source(i), self.matched(i));
            if d2 < max_d2 {
                count += 1;
                sum += d2 as f64;
            }
        }
        quality_from_sums(count, sum, n)
    }
}

/// Poses from the pairs `source[i] ↔ matched[i]`: every match seeds a fit on itself and its
/// `consensus_size` most second-order-compatible neighbours, refitted on its inliers; the
/// hypotheses are ranked by their inliers among all pairs (then RMSE); a result's `iterations`
/// is the number of seeds. Empty when no seed has two compatible neighbours or the lists differ
/// in length; a distance or tolerance that is not positive and finite, or more than
/// [`MAX_COMPATIBILITY_MATCHES`] matches, is an error.
pub fn compatible_poses(
    source: &[Point3],
    matched: &[Point3],
    opts: &CompatibilityOptions,
) -> Result<Vec<RansacResult>> {
    check_max_distance(opts.max_distance)?;
    if !(opts.tolerance.is_finite() && opts.tolerance > 0.0) {
        return Err(PcamError::InvalidOption {
            name: "tolerance",
            reason: format!("must be finite and > 0, got {}", opts.tolerance),
        });
    }
    if source.len() != matched.len() || source.len() < 3 {
        return Ok(Vec::new());
    }
    if source.len() > MAX_COMPATIBILITY_MATCHES {
        return Err(PcamError::InvalidOption {
            name: "matches",
            reason: format!(
                "{} matches; the compatibility graph takes at most {MAX_COMPATIBILITY_MATCHES} (sample them)",
                source.len()
            ),
        });
    }
    let pairs = PairColumns::new(source, matched);
    let graph = Compatibility::new(&pairs, opts.tolerance);
    let max_d2 = opts.max_distance * opts.max_distance;
    let hypotheses: Vec<(Isometry3<f64>, RegistrationQuality)> = (0..source.len())
        .into_par_iter()
        .filter_map(|seed| {
            let mut near = graph.second_order(seed);
            if near.len() < 2 {
                return None;
            }
            // The consensus: the most shared neighbours first, the lower index on ties.
            let order = |a: &(usize, u32), b: &(usize, u32)| b.1.cmp(&a.1).then(a.0.cmp(&b.0));
            if near.len() > opts.consensus_size && opts.consensus_size > 0 {
                near.select_nth_unstable_by(opts.consensus_size - 1, order);
                near.truncate(opts.consensus_size);
            }
            near.sort_unstable_by(order);
            near.truncate(opts.consensus_size);
            let chosen: Vec<usize> = std::iter::once(seed)
                .chain(near.iter().map(|&(j, _)| j))
                .collect();
            let x: Vec<Point3> = chosen.iter().map(|&i| source[i]).collect();
            let y: Vec<Point3> = chosen.iter().map(|&i| matched[i]).collect();
            let pose = weighted_procrustes(&x, &y, &vec![1.0; x.len()])
                .ok()?
                .isometry();
            Some((pose, pairs.score(&pose, max_d2)))
        })
        .collect();
    let mut kept = Vec::new();
    let min_angle = opts.min_angle_deg.to_radians();
    for (pose, quality) in hypotheses {
        keep_distinct(&mut kept, pose, quality, opts.num_poses.max(1), min_angle);
    }
    Ok(refit_distinct(
        source,
        matched,
        kept,
        max_d2,
        min_angle,
        source.len(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::refine::tests::{motion, pose_errors};
    use rand::{Rng, SeedableRng};

    #[test]
    fn the_f32_columns_score_as_the_pairs_do() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        let t = motion(40.0, [1.0, 0.2, -0.4], [0.3, 0.1, -0.2]);
        // 203 pairs: the eight-lane blocks and a remainder; about half within the distance.
        let source: Vec<Point3> = (0..203)
            .map(|_| std::array::from_fn(|_| rng.random_range(-2.0..2.0)))
            .collect();
        let matched: Vec<Point3> = source
            .iter()
            .map(|p| {
                let q = t * nalgebra::Point3::from(*p);
                [q.x + rng.random_range(-0.1..0.1), q.y, q.z]
            })
            .collect();
        let exact =
            crate::geometry::refine::ransac::score_pairs(&source, &matched, &t, 0.05 * 0.05);
        let columns = PairColumns::new(&source, &matched).score(&t, 0.05 * 0.05);
        assert!(exact.num_inliers > 50 && exact.num_inliers < 150);
        assert!(columns.num_inliers.abs_diff(exact.num_inliers) <= 1);
        assert!((columns.inlier_rmse - exact.inlier_rmse).abs() < 1e-4);
    }

    #[test]
    fn five_percent_right_matches_give_the_motion_and_bad_input_is_an_error() {
        let truth = motion(70.0, [0.3, -1.0, 0.5], [0.4, -0.2, 1.0]);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
        let mut source = Vec::new();
        let mut matched = Vec::new();
        for i in 0..1000 {
            let p: Point3 = std::array::from_fn(|_| rng.random_range(-2.0..2.0));
            let m = if i % 20 == 0 {
                let q = truth * nalgebra::Point3::from(p);
                [q.x + 0.005, q.y, q.z]
            } else {
                std::array::from_fn(|_| rng.random_range(-2.0..2.0))
            };
            source.push(p);
            matched.push(m);
        }
        let found = compatible_poses(
            &source,
            &matched,
            &CompatibilityOptions {
                tolerance: 0.03,
                max_distance: 0.03,
                consensus_size: 20,
                num_poses: 3,
                min_angle_deg: 15.0,
            },
        )
        .unwrap();
        let best = found.first().expect("a pose");
        let too_many = vec![[0.0; 3]; MAX_COMPATIBILITY_MATCHES + 1];
        let opts = CompatibilityOptions {
            tolerance: 0.03,
            max_distance: 0.03,
            consensus_size: 20,
            num_poses: 3,
            min_angle_deg: 15.0,
        };
        assert!(compatible_poses(&too_many, &too_many, &opts).is_err());
        let bad = CompatibilityOptions {
            tolerance: f64::NAN,
            ..opts
        };
        assert!(compatible_poses(&source, &matched, &bad).is_err());
        let (re, te) = pose_errors(&best.target_from_source, &truth);
        assert!(re < 0.5 && te < 0.02, "RE {re}° TE {te}");
        assert!(best.num_inliers >= 50, "{} inliers", best.num_inliers);
    }
}
