//! Poses from spatially compatible matches, after the second-order compatibility of SC²-PCR
//! (Chen et al., CVPR 2022): two right matches keep the distance between their points, so the
//! right matches form a clique of mutually compatible pairs. Each match seeds a hypothesis from
//! the matches that share the most compatible neighbours with it; the hypotheses are ranked by
//! the matches they agree with. Where three-match RANSAC needs about a million samples to draw
//! one all-right sample at 1 % right matches, this tries every seed once.

use nalgebra::{Isometry3, Vector3};
use rayon::prelude::*;

use crate::error::{PcamError, Result};
use crate::geometry::Point3;
use crate::geometry::metrics::{RegistrationQuality, check_max_distance};
use crate::geometry::procrustes::weighted_procrustes;
use crate::geometry::refine::ransac::{RansacResult, keep_distinct, refit_distinct, score_pairs};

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
    fn new(source: &[Point3], matched: &[Point3], tolerance: f64) -> Self {
        let n = source.len();
        let words = n.div_ceil(64);
        let mut rows = vec![0u64; n * words];
        rows.par_chunks_mut(words).enumerate().for_each(|(i, row)| {
            let (xi, yi) = (Vector3::from(source[i]), Vector3::from(matched[i]));
            for j in 0..n {
                if j == i {
                    continue;
                }
                let ds = (xi - Vector3::from(source[j])).norm();
                let dt = (yi - Vector3::from(matched[j])).norm();
                if (ds - dt).abs() < tolerance {
                    row[j / 64] |= 1 << (j % 64);
                }
            }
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
    let graph = Compatibility::new(source, matched, opts.tolerance);
    let max_d2 = opts.max_distance * opts.max_distance;
    let hypotheses: Vec<(Isometry3<f64>, RegistrationQuality)> = (0..source.len())
        .into_par_iter()
        .filter_map(|seed| {
            let mut near = graph.second_order(seed);
            if near.len() < 2 {
                return None;
            }
            near.sort_unstable_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
            near.truncate(opts.consensus_size);
            let chosen: Vec<usize> = std::iter::once(seed)
                .chain(near.iter().map(|&(j, _)| j))
                .collect();
            let x: Vec<Point3> = chosen.iter().map(|&i| source[i]).collect();
            let y: Vec<Point3> = chosen.iter().map(|&i| matched[i]).collect();
            let pose = weighted_procrustes(&x, &y, &vec![1.0; x.len()])
                .ok()?
                .isometry();
            Some((pose, score_pairs(source, matched, &pose, max_d2)))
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
