//! What the search reports in the JSON record: its candidates, the fine stage and the verdict.

use serde::Serialize;

use crate::pipeline::rotations::RotationSearch;
use crate::refine::FineLevel;

/// How one candidate pose scored.
#[derive(Clone, Debug, Serialize)]
pub struct HypothesisScore {
    /// Index of the rotation hypothesis.
    pub hypothesis: usize,
    /// `network` (weighted Procrustes), `ransac` (RANSAC on the confident matches), and each
    /// with `+vote` (its rotation, the translation most matches agree on); `fpfh` (the pose FPFH
    /// descriptor matches vote for); `correlation` (the best candidate's rotation, with a
    /// translation the FFT correlation of the clouds finds best); `inverse` (in the reverse
    /// check's search only: the inverse of the pose being checked).
    pub estimator: &'static str,
    /// Share of the scoring points within the score distance after a short ICP.
    pub score: f64,
    /// Inlier RMSE of the scoring points after the short ICP, input units.
    pub rmse: f64,
    /// Σ of the thresholded confidences of that pass.
    pub confidence_mass: f64,
    /// The candidate after the short ICP (row-major 4×4 `target_from_source`).
    pub target_from_source: [[f64; 4]; 4],
}

/// What the search did (recorded in the JSON record).
#[derive(Clone, Debug, Serialize)]
pub struct SearchReport {
    /// The rotation search that ran.
    pub mode: RotationSearch,
    /// Number of rotation hypotheses tried (that ran a network pass).
    pub hypotheses: usize,
    /// Why each hypothesis was tried, by index (`candidates[].hypothesis`): `cube rotation 3`,
    /// `yaw 45°`, `as given`, `fpfh descriptors` (the rotation FPFH descriptor matches vote for).
    pub hypothesis_labels: Vec<String>,
    /// With `data-then-full`: the descriptors' hypothesis passed the verdict, so the 24 did not
    /// run.
    pub stopped_early: bool,
    /// The winning candidate, an index into `candidates`.
    pub best: usize,
    /// Every candidate pose and its score.
    pub candidates: Vec<HypothesisScore>,
    /// The robust radius of the inputs (scale-free convention), input units.
    pub radius: Option<f64>,
    /// Network coordinates = (input − mean) · scale.
    pub scale: f64,
    /// The voxel in input units (`None`: no voxelisation).
    pub voxel: Option<f64>,
    /// Sampling density of the (voxelised) target, input units: the voxel, else the median
    /// nearest-neighbour spacing. Score, ICP and fitness distances are multiples of it.
    pub spacing: f64,
    /// Score distance, input units ([`super::score::SCORE_SPACINGS`] spacings).
    pub score_distance: f64,
    /// The pair registered the other way round, against this pose (`null`: not asked for, or
    /// the pose was flagged before it ran).
    pub reverse_check: Option<ReverseCheck>,
    /// With the sensors declared: the finalist that fit closest and was passed over because a
    /// sensor saw through it (`null`: none was; the verdict then flags the pose).
    pub passed_over: Option<PassedOver>,
}

/// A closer fit than the chosen pose that put the other cloud into a sensor's free space.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct PassedOver {
    /// Its rotation hypothesis (`candidates[].hypothesis`).
    pub hypothesis: usize,
    /// Its pose after the full ICP (row-major 4×4 `target_from_source`).
    pub target_from_source: [[f64; 4]; 4],
    /// The share of the points a sensor could judge that it put in front of that sensor's
    /// returns (above [`super::verdict::MAX_FREE_SPACE_VIOLATION`]).
    pub free_space_violation: f64,
    /// Its choice score (the close score times the normals' agreement squared).
    pub choice_score: f64,
    /// The chosen pose's choice score.
    pub chosen_choice_score: f64,
}

/// The reverse check: the target registered onto the source by the same search (without the
/// fine stage, the inverse of the pose among its candidates as `inverse`), and how far the pose
/// it chose lies from that inverse.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ReverseCheck {
    /// The reverse search's `target_from_source` (row-major 4×4: it maps the target into the
    /// source's frame); `null` when that search found no pose.
    pub source_from_target: Option<[[f64; 4]; 4]>,
    /// The angle of the rotation that the two poses in turn apply to the source, degrees
    /// (0 when one is the other's inverse).
    pub rotation_difference_deg: Option<f64>,
    /// How far the two poses in turn move the source's centroid, input units.
    pub centroid_shift: Option<f64>,
    /// Whether the two directions agree ([`super::verdict::MAX_REVERSE_ROTATION_DEG`],
    /// [`super::verdict::MAX_REVERSE_SHIFT_RATIO`]).
    pub consistent: bool,
    /// Why the reverse search found no pose, when it did not.
    pub failure: Option<String>,
}

/// The fine stage at the input's own resolution (recorded in the JSON record).
#[derive(Clone, Debug, Serialize)]
pub struct FineReport {
    /// Whether the refined pose was kept (else the coarse pose is, and `warnings` says why).
    pub applied: bool,
    /// The input's point spacing: the larger of the two clouds' [`super::fine::FINE_SPACING_QUANTILE`]
    /// quantiles of the nearest-neighbour distances, input units.
    pub input_spacing: f64,
    /// Source points that took part (a seeded sample of the input).
    pub source_points: usize,
    /// The ICP levels run, coarse to fine.
    pub levels: Vec<FineLevel>,
    /// Open3D's `evaluate_registration` of the input clouds at `fitness_distance`
    /// ([`super::score::FITNESS_SPACINGS`] input spacings).
    pub fitness_distance: f64,
    /// Fitness of the input clouds at `fitness_distance`.
    pub fitness: f64,
    /// Inlier RMSE of the input clouds at `fitness_distance`, input units.
    pub inlier_rmse: f64,
    /// Open3D's `get_information_matrix_from_point_clouds` of the input clouds at
    /// `fitness_distance`: order (ωx, ωy, ωz, tx, ty, tz), rotation first.
    pub information_matrix: [[f64; 6]; 6],
    /// `σ² (JᵀJ)⁻¹` of the last level's point-to-plane residuals, same order (`null`: refused or
    /// singular). It measures the noise of the residuals only; it says nothing of a wrong basin.
    pub covariance: Option<[[f64; 6]; 6]>,
    /// Standard deviations from `covariance`: the rotation about x, y, z (degrees), and the
    /// translation vector of `target_from_source`.
    pub rotation_std_deg: Option<[f64; 3]>,
    /// Standard deviations of the translation along x, y, z, input units.
    pub translation_std: Option<[f64; 3]>,
    /// σ of the last level's point-to-plane residuals, and their number.
    pub residual_std: f64,
    /// Number of point-to-plane residuals behind `residual_std`.
    pub num_residuals: usize,
    /// The smallest over the largest eigenvalue of the normalised point-to-plane Hessian: near 0
    /// when a direction is free (a plane, a corridor).
    pub constraint_ratio: f64,
    /// Why the refined pose was not kept, or what to be careful of.
    pub warnings: Vec<String>,
}

/// Whether the result can be trusted, and why not.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Reliability {
    /// Whether the pose can be trusted.
    pub reliable: bool,
    /// Why not, when `reliable` is false.
    pub reasons: Vec<String>,
    /// Which test gave each of `reasons`, in the same order: what a script filters by.
    pub codes: Vec<ReasonCode>,
}

impl Reliability {
    /// A pose no test has flagged yet.
    pub(crate) fn trusted() -> Reliability {
        Reliability {
            reliable: true,
            reasons: Vec::new(),
            codes: Vec::new(),
        }
    }

    /// Flags the pose: `code` said why, in the words of `reason`.
    pub(crate) fn flag(&mut self, code: ReasonCode, reason: String) {
        self.reliable = false;
        self.codes.push(code);
        self.reasons.push(reason);
    }

    /// Whether `code` is the only flag raised.
    pub(crate) fn flagged_only_by(&self, code: ReasonCode) -> bool {
        !self.codes.is_empty() && self.codes.iter().all(|&c| c == code)
    }

    /// Withdraws the flags `code` raised, when a later test settled what they doubted: the pose
    /// is reliable again when no other flag stands.
    pub(crate) fn withdraw(&mut self, code: ReasonCode) {
        while let Some(k) = self.codes.iter().position(|&c| c == code) {
            self.codes.remove(k);
            self.reasons.remove(k);
        }
        self.reliable = self.codes.is_empty();
    }
}

/// The test of the verdict behind a reason (written as [`ReasonCode::name`] in the record and
/// in Python).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ReasonCode {
    /// The fine stage refused the pose: it ran off, or the geometry leaves a direction free.
    FineRefused,
    /// Fewer than one source point in ten lies on the target.
    LowFitness,
    /// A low fitness whose inliers spread through the distance band.
    LowFitnessNotTight,
    /// The inlier RMSE is a large share of the fitness distance.
    LooseFit,
    /// A rival at a different pose fits almost as well.
    Ambiguous,
    /// One cloud stands where the other's sensor saw through (the sensors declared).
    FreeSpaceCrossed,
    /// A closer fit crossed the free space and was passed over (the sensors declared).
    ChosenOverCloserFit,
    /// The reverse check found another pose the other way round, or none.
    ReverseDisagrees,
}

impl ReasonCode {
    /// The code as the record and Python write it.
    pub fn name(self) -> &'static str {
        match self {
            ReasonCode::FineRefused => "fine_refused",
            ReasonCode::LowFitness => "low_fitness",
            ReasonCode::LowFitnessNotTight => "low_fitness_not_tight",
            ReasonCode::LooseFit => "loose_fit",
            ReasonCode::Ambiguous => "ambiguous",
            ReasonCode::FreeSpaceCrossed => "free_space_crossed",
            ReasonCode::ChosenOverCloserFit => "chosen_over_closer_fit",
            ReasonCode::ReverseDisagrees => "reverse_disagrees",
        }
    }
}

impl Serialize for ReasonCode {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_flag_adds_its_code_beside_its_reason() {
        let mut v = Reliability::trusted();
        assert!(v.reliable && v.reasons.is_empty() && v.codes.is_empty());
        v.flag(ReasonCode::Ambiguous, "ambiguous: a rival".into());
        v.flag(
            ReasonCode::ReverseDisagrees,
            "not the same the other way round".into(),
        );
        assert!(!v.reliable);
        assert_eq!(
            v.codes,
            [ReasonCode::Ambiguous, ReasonCode::ReverseDisagrees]
        );
        assert_eq!(v.reasons[1], "not the same the other way round");
        // The record writes the codes as their names.
        assert_eq!(
            serde_json::to_value(&v.codes).unwrap(),
            serde_json::json!(["ambiguous", "reverse_disagrees"])
        );
    }

    #[test]
    fn a_settled_flag_is_withdrawn_with_its_reason() {
        let mut v = Reliability::trusted();
        assert!(!v.flagged_only_by(ReasonCode::Ambiguous));
        v.flag(ReasonCode::Ambiguous, "ambiguous: a rival".into());
        assert!(v.flagged_only_by(ReasonCode::Ambiguous));
        v.withdraw(ReasonCode::Ambiguous);
        assert_eq!(v, Reliability::trusted());
        // Another flag stands: the pose stays flagged, for that reason alone.
        v.flag(ReasonCode::LooseFit, "loose fit".into());
        v.flag(ReasonCode::Ambiguous, "ambiguous: a rival".into());
        assert!(!v.flagged_only_by(ReasonCode::Ambiguous));
        v.withdraw(ReasonCode::Ambiguous);
        assert!(!v.reliable);
        assert_eq!(
            (v.codes.as_slice(), v.reasons.as_slice()),
            (&[ReasonCode::LooseFit][..], &["loose fit".to_string()][..])
        );
    }
}
