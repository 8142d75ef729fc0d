//! Neighbour tables: for every point of a cloud, its `num_neighbors` nearest points of the same
//! cloud (itself included, at distance 0), in ascending distance. One table per cloud serves all
//! 55 FKAConv layers (spec §1).

use crate::error::{PcamError, Result};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use std::num::NonZeroUsize;

/// The neighbourhood size of every released PCAM model.
pub const NUM_NEIGHBORS: usize = 32;

/// A row-major `(num_points, num_neighbors)` table of point indices, every one `< num_points`. The
/// fields are private: the unchecked SIMD gathers of [`crate::net::fkaconv`] rely on that range,
/// which only [`NeighborTable::from_indices`] and [`neighbor_table`] establish.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NeighborTable {
    num_points: usize,
    num_neighbors: usize,
    indices: Vec<u32>,
}

impl NeighborTable {
    /// Wrap an existing table (e.g. one exported from the reference implementation), checking
    /// that every index is in range.
    pub fn from_indices(
        num_points: usize,
        num_neighbors: usize,
        indices: Vec<u32>,
    ) -> Result<Self> {
        if indices.len() != num_points * num_neighbors {
            return Err(PcamError::InvalidOption {
                name: "neighbor table",
                reason: format!(
                    "{} indices for {num_points} points × {num_neighbors} neighbours",
                    indices.len()
                ),
            });
        }
        if let Some(bad) = indices.iter().find(|&&i| i as usize >= num_points) {
            return Err(PcamError::InvalidOption {
                name: "neighbor table",
                reason: format!("index {bad} out of range for {num_points} points"),
            });
        }
        Ok(Self {
            num_points,
            num_neighbors,
            indices,
        })
    }

    /// The points of the cloud (rows of the table).
    pub fn num_points(&self) -> usize {
        self.num_points
    }

    /// The neighbours per point (columns of the table).
    pub fn num_neighbors(&self) -> usize {
        self.num_neighbors
    }

    /// Every row, concatenated; each index is `< num_points`.
    pub fn indices(&self) -> &[u32] {
        &self.indices
    }

    /// The neighbours of point `i`.
    #[inline]
    pub fn row(&self, i: usize) -> &[u32] {
        &self.indices[i * self.num_neighbors..(i + 1) * self.num_neighbors]
    }
}

/// Exact k-nearest-neighbour table of `points` within itself, with kiddo's KD-tree, in parallel.
/// The metric is float32 squared L2, like the reference. Ties are ordered arbitrarily.
pub fn neighbor_table(points: &[[f32; 3]], num_neighbors: usize) -> Result<NeighborTable> {
    let n = points.len();
    if n < num_neighbors {
        return Err(PcamError::TooFewPoints {
            which: "input",
            num_points: n,
            num_neighbors,
            before_voxel: None,
        });
    }
    let k = NonZeroUsize::new(num_neighbors).ok_or(PcamError::InvalidOption {
        name: "num_neighbors",
        reason: "must be at least 1".into(),
    })?;
    let tree: ImmutableKdTree<f32, 3> =
        ImmutableKdTree::new_from_slice(points).map_err(|e| PcamError::DegenerateGeometry {
            reason: format!("cannot build a KD-tree: {e:?}"),
        })?;
    let mut indices = vec![0u32; n * num_neighbors];
    indices
        .par_chunks_mut(num_neighbors)
        .enumerate()
        .for_each(|(i, row)| {
            let found = tree
                .query(&points[i])
                .nearest_n::<SquaredEuclidean<f32>>(k)
                .execute();
            for (slot, item) in row.iter_mut().zip(found.iter()) {
                *slot = item.item;
            }
            // With exact duplicates the point itself may be returned after (or instead of) its
            // twin; make sure it is present, as in the reference table.
            let me = i as u32;
            if !row.contains(&me) {
                row[num_neighbors - 1] = me;
                row.rotate_right(1);
            }
        });
    Ok(NeighborTable {
        num_points: n,
        num_neighbors,
        indices,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn brute_force(points: &[[f32; 3]], k: usize) -> Vec<Vec<u32>> {
        points
            .iter()
            .map(|p| {
                let mut d: Vec<(f32, u32)> = points
                    .iter()
                    .enumerate()
                    .map(|(j, q)| {
                        let dx = p[0] - q[0];
                        let dy = p[1] - q[1];
                        let dz = p[2] - q[2];
                        (dx * dx + dy * dy + dz * dz, j as u32)
                    })
                    .collect();
                d.sort_by(|a, b| a.0.total_cmp(&b.0));
                let mut s: Vec<u32> = d[..k].iter().map(|x| x.1).collect();
                s.sort();
                s
            })
            .collect()
    }

    #[test]
    fn equals_brute_force_as_sets_and_starts_with_self() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
        let pts: Vec<[f32; 3]> = (0..600)
            .map(|_| [rng.random(), rng.random(), rng.random()])
            .collect();
        let table = neighbor_table(&pts, 32).unwrap();
        let bf = brute_force(&pts, 32);
        for i in 0..pts.len() {
            assert_eq!(table.row(i)[0], i as u32, "row {i}");
            let mut s = table.row(i).to_vec();
            s.sort();
            assert_eq!(s, bf[i], "row {i}");
        }
    }

    #[test]
    fn too_few_points_is_an_error() {
        let pts = vec![[0.0f32; 3]; 10];
        assert!(matches!(
            neighbor_table(&pts, 32),
            Err(PcamError::TooFewPoints { num_points: 10, .. })
        ));
    }

    #[test]
    fn duplicates_keep_the_point_itself() {
        let mut pts = vec![[0.5f32, 0.5, 0.5]; 40];
        pts.extend((0..40).map(|i| [i as f32, 0.0, 1.0]));
        let table = neighbor_table(&pts, 32).unwrap();
        for i in 0..pts.len() {
            assert!(table.row(i).contains(&(i as u32)), "row {i}");
        }
    }
}
