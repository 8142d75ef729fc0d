//! The search's first stage: the model's convention (one robust radius, outlier clip, voxel,
//! sample), each sample centred on its mean and both scaled by one factor, the target's index
//! and the data's spacing, and the points that score the candidates.

use nalgebra::{Isometry3, Rotation3, Vector3};

use super::score::{isometry, median_spacing};
use crate::Point3;
use crate::error::{PcamError, Result};
use crate::pipeline::checks::check_sample_size;
use crate::pipeline::convention::{clip_outliers, shared_radius};
use crate::pipeline::prepare::{downsample, to_f32};
use crate::pipeline::types::{PointCounts, RegisterOptions, Units};
use crate::sampling::{self, PointIndex};

/// At most this many source points score a candidate.
pub(crate) const SCORE_POINTS: usize = 1000;

/// The clouds as the search's stages take them: input-frame clouds for ICP and scores, the
/// network's normalised samples, and the frames between the two.
pub(crate) struct SearchInput {
    /// The robust radius of the inputs (scale-free convention), input units.
    pub radius: Option<f64>,
    /// The voxel in input units (`None`: no voxelisation).
    pub voxel: Option<f64>,
    /// The voxelised (clipped) clouds, input frame.
    pub full_s: Vec<Point3>,
    /// The voxelised (clipped) target, input frame.
    pub full_t: Vec<Point3>,
    /// The target's sample, input frame.
    pub sample_t: Vec<Point3>,
    /// Point counts of the source.
    pub source_counts: PointCounts,
    /// Point counts of the target.
    pub target_counts: PointCounts,
    /// The source sample's mean, input frame.
    pub mu_s: Vector3<f64>,
    /// The target sample's mean, input frame.
    pub mu_t: Vector3<f64>,
    /// Network coordinates = (input − mean) · scale.
    pub scale: f64,
    /// The source sample in network coordinates, float64 (the passes rotate it).
    pub net_s: Vec<Point3>,
    /// The source sample in network coordinates, float32.
    pub src32: Vec<[f32; 3]>,
    /// The target sample in network coordinates, float32.
    pub tgt32: Vec<[f32; 3]>,
    /// Index of `full_t`.
    pub index_t: PointIndex,
    /// Sampling density of the (voxelised) target, input units: the voxel, else the median
    /// nearest-neighbour spacing.
    pub spacing: f64,
    /// The seeded source points that score every candidate.
    pub score_s: Vec<Point3>,
}

/// Stage 1, prepare: the convention (scale-free: one radius, outlier clip, voxel as a fraction
/// of the radius), voxel and sample, centring and one scale, the spacing.
pub(crate) fn prepare(
    source: &[Point3],
    target: &[Point3],
    opts: &RegisterOptions,
) -> Result<SearchInput> {
    let (radius, voxel, clipped_s, clipped_t) = match opts.units {
        Units::ScaleFree => {
            let r = shared_radius(source, target);
            if !(r > 0.0 && r.is_finite()) {
                return Err(PcamError::DegenerateGeometry {
                    reason: "the clouds have no extent (robust radius 0)".into(),
                });
            }
            (
                Some(r),
                opts.voxel.map(|v| v * r),
                clip_outliers(source, r),
                clip_outliers(target, r),
            )
        }
        Units::Metric => (None, opts.voxel, source.to_vec(), target.to_vec()),
    };
    let n = opts.num_points;
    let s = downsample(clipped_s, source.len(), voxel, n, opts.seed)?;
    let t = downsample(clipped_t, target.len(), voxel, n, opts.seed.wrapping_add(1))?;
    check_sample_size("source", &s.counts, source)?;
    check_sample_size("target", &t.counts, target)?;
    let mu_s = Vector3::from(sampling::centroid(&s.sample));
    let mu_t = Vector3::from(sampling::centroid(&t.sample));
    let max_radius = |pts: &[Point3], mu: &Vector3<f64>| {
        pts.iter()
            .map(|p| (Vector3::from(*p) - mu).norm())
            .fold(0.0f64, f64::max)
    };
    let scale = match opts.units {
        Units::ScaleFree => 1.0 / max_radius(&s.sample, &mu_s).max(max_radius(&t.sample, &mu_t)),
        Units::Metric => 1.0,
    };
    if !(scale.is_finite() && scale > 0.0) {
        return Err(PcamError::DegenerateGeometry {
            reason: "the sampled clouds have no extent".into(),
        });
    }
    let normalise = |pts: &[Point3], mu: &Vector3<f64>| -> Vec<Point3> {
        pts.iter()
            .map(|p| ((Vector3::from(*p) - mu) * scale).into())
            .collect()
    };
    let net_s = normalise(&s.sample, &mu_s);
    let src32 = to_f32(&net_s);
    let tgt32 = to_f32(&normalise(&t.sample, &mu_t));
    let index_t = PointIndex::new(&t.full)?;
    let spacing = match voxel {
        Some(v) => v,
        None => median_spacing(&t.full, &index_t, opts.seed),
    };
    if !(spacing > 0.0 && spacing.is_finite()) {
        return Err(PcamError::DegenerateGeometry {
            reason: "the target's points have no spacing (duplicates only)".into(),
        });
    }
    let score_s = sampling::random_sample(&s.full, SCORE_POINTS, opts.seed.wrapping_add(2));
    Ok(SearchInput {
        radius,
        voxel,
        full_s: s.full,
        full_t: t.full,
        sample_t: t.sample,
        source_counts: s.counts,
        target_counts: t.counts,
        mu_s,
        mu_t,
        scale,
        net_s,
        src32,
        tgt32,
        index_t,
        spacing,
        score_s,
    })
}

impl SearchInput {
    /// A pose found in network coordinates on the source turned by `rh`, in input frames:
    /// q = R' (Rh (p − μs) s) + t' over s + μt  ⇒  R = R' Rh, t = t'/s + μt − R μs.
    pub fn to_input(&self, net: &Isometry3<f64>, rh: &Rotation3<f64>) -> Isometry3<f64> {
        let r = net.rotation.to_rotation_matrix() * rh;
        let t = net.translation.vector / self.scale + self.mu_t - r * self.mu_s;
        isometry(&r, t)
    }

    /// The inverse of [`SearchInput::to_input`]: an input-frame pose in the network
    /// coordinates of the source turned by `rh`.
    pub fn to_network(&self, pose: &Isometry3<f64>, rh: &Rotation3<f64>) -> Isometry3<f64> {
        let r = pose.rotation.to_rotation_matrix() * rh.inverse();
        let t = (pose.translation.vector - self.mu_t + pose.rotation * self.mu_s) * self.scale;
        isometry(&r, t)
    }

    /// Network points back in the input frame of the cloud of mean `mu`, unturned by `rot`.
    pub fn unnormalise(
        &self,
        pts: &[[f32; 3]],
        mu: &Vector3<f64>,
        rot: Option<&Rotation3<f64>>,
    ) -> Vec<Point3> {
        pts.iter()
            .map(|p| {
                let mut v = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                if let Some(r) = rot {
                    v = r.inverse() * v;
                }
                (v / self.scale + mu).into()
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points on a sphere of radius 10 about (100, 0, 0), plus one far outlier.
    fn ball(n: usize) -> Vec<Point3> {
        let mut pts: Vec<Point3> = (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let a = i as f64 * 2.399_963;
                let r = (1.0 - z * z).sqrt();
                [100.0 + 10.0 * r * a.cos(), 10.0 * r * a.sin(), 10.0 * z]
            })
            .collect();
        pts.push([1000.0, 0.0, 0.0]);
        pts
    }

    fn options(units: Units, voxel: Option<f64>) -> RegisterOptions {
        RegisterOptions {
            units,
            voxel,
            num_points: 256,
            ..RegisterOptions::default()
        }
    }

    #[test]
    fn scale_free_input_fits_the_unit_sphere_and_drops_outliers() {
        let (s, t) = (ball(2000), ball(1500));
        let p = prepare(&s, &t, &options(Units::ScaleFree, Some(0.05))).unwrap();
        let r = p.radius.unwrap();
        assert!((r - 10.0).abs() < 1.0, "{r}");
        assert_eq!(p.voxel, Some(0.05 * r));
        assert_eq!(p.spacing, 0.05 * r);
        assert!(
            !p.full_s.contains(&[1000.0, 0.0, 0.0]),
            "the outlier is clipped"
        );
        assert_eq!(p.source_counts.input, 2001);
        assert_eq!((p.src32.len(), p.tgt32.len()), (256, 256));
        let largest = p
            .net_s
            .iter()
            .chain(&crate::pipeline::prepare::to_f64(&p.tgt32))
            .map(|q| Vector3::from(*q).norm())
            .fold(0.0f64, f64::max);
        assert!((largest - 1.0).abs() < 1e-6, "{largest}");
        assert_eq!(p.score_s.len(), SCORE_POINTS.min(p.full_s.len()));
    }

    #[test]
    fn frames_round_trip() {
        let (s, t) = (ball(800), ball(700));
        let p = prepare(&s, &t, &options(Units::ScaleFree, None)).unwrap();
        assert!(p.spacing > 0.0 && p.voxel.is_none());
        let rh = Rotation3::from_euler_angles(0.3, -0.2, 1.1);
        let net = isometry(
            &Rotation3::from_euler_angles(0.1, 0.0, 0.2),
            Vector3::new(0.1, 0.2, 0.3),
        );
        let back = p.to_network(&p.to_input(&net, &rh), &rh);
        assert!((back.to_homogeneous() - net.to_homogeneous()).norm() < 1e-9);
        let target_back = p.unnormalise(&p.tgt32, &p.mu_t, None);
        for (i, (a, b)) in target_back.iter().zip(&p.sample_t).enumerate() {
            assert!(
                (Vector3::from(*a) - Vector3::from(*b)).norm() < 1e-4,
                "point {i}"
            );
        }
        // Metric units keep the scale at 1.
        let m = prepare(&s, &t, &options(Units::Metric, Some(0.5))).unwrap();
        assert_eq!((m.scale, m.radius, m.spacing), (1.0, None, 0.5));
    }

    #[test]
    fn clouds_without_extent_are_refused() {
        let flat = vec![[1.0, 2.0, 3.0]; 100];
        assert!(matches!(
            prepare(&flat, &flat, &options(Units::ScaleFree, None)),
            Err(PcamError::DegenerateGeometry { .. })
        ));
    }
}
