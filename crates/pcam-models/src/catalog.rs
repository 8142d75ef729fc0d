//! The ten models of the authors' release (`trained_models.zip`, PCAM release v0.1), by the short
//! names users type, with the folder each sits in and the input convention it was trained for.

use pcam_core::MatchMap;
use pcam_core::convention::{self, InputConvention};

use crate::error::{ModelsError, Result};

/// Where the authors publish the archive; `PCAM_RELEASE_URL` or `--url` override it.
pub const RELEASE_URL: &str =
    "https://github.com/valeoai/PCAM/releases/download/v0.1/trained_models.zip";

/// The file name of the checkpoint in every model folder of the archive.
pub const CHECKPOINT_FILE: &str = "check_point_last.pth";

/// One released model.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Released {
    /// Short name: `3dmatch-soft`, `kitti-sparse`, `modelnet-noise-soft`, …
    pub name: &'static str,
    /// Data set folder of the archive (`3dmatch`, `kitti`, `modelnet`, `modelnet_unseen`,
    /// `modelnet_noise`).
    pub folder: &'static str,
    pub map: MatchMap,
    pub description: &'static str,
}

const fn released(
    name: &'static str,
    folder: &'static str,
    map: MatchMap,
    description: &'static str,
) -> Released {
    Released {
        name,
        folder,
        map,
        description,
    }
}

/// Every released model, in the order `pcam models list` shows them.
pub const RELEASED: [Released; 10] = [
    released(
        "3dmatch-soft",
        "3dmatch",
        MatchMap::Soft,
        "3DMatch indoor RGB-D fragments, soft map",
    ),
    released(
        "3dmatch-sparse",
        "3dmatch",
        MatchMap::Sparse,
        "3DMatch indoor RGB-D fragments, sparse map",
    ),
    released(
        "kitti-soft",
        "kitti",
        MatchMap::Soft,
        "KITTI LiDAR sweeps, soft map",
    ),
    released(
        "kitti-sparse",
        "kitti",
        MatchMap::Sparse,
        "KITTI LiDAR sweeps, sparse map",
    ),
    released(
        "modelnet-soft",
        "modelnet",
        MatchMap::Soft,
        "ModelNet40 objects, soft map",
    ),
    released(
        "modelnet-sparse",
        "modelnet",
        MatchMap::Sparse,
        "ModelNet40 objects, sparse map",
    ),
    released(
        "modelnet-unseen-soft",
        "modelnet_unseen",
        MatchMap::Soft,
        "ModelNet40, trained on half of the categories, soft map",
    ),
    released(
        "modelnet-unseen-sparse",
        "modelnet_unseen",
        MatchMap::Sparse,
        "ModelNet40, trained on half of the categories, sparse map",
    ),
    released(
        "modelnet-noise-soft",
        "modelnet_noise",
        MatchMap::Soft,
        "ModelNet40 with Gaussian noise, soft map",
    ),
    released(
        "modelnet-noise-sparse",
        "modelnet_noise",
        MatchMap::Sparse,
        "ModelNet40 with Gaussian noise, sparse map",
    ),
];

impl Released {
    /// The data set whose protocol the model follows: `3dmatch`, `kitti` or `modelnet`.
    pub fn dataset(&self) -> &'static str {
        match self.folder {
            "3dmatch" => "3dmatch",
            "kitti" => "kitti",
            _ => "modelnet",
        }
    }

    /// The folder of the model inside its data set folder (the authors' names).
    pub fn variant_folder(&self) -> &'static str {
        match (self.map, self.folder) {
            (MatchMap::Soft, "3dmatch") => "soft_nbEnc_6_DistConf_4096",
            (MatchMap::Sparse, "3dmatch") => "sparse_nbEnc_6_noBackprop_DistConf_4096",
            (MatchMap::Soft, _) => "soft_nbEnc_6_DistConf",
            (MatchMap::Sparse, _) => "sparse_nbEnc_6_noBackprop_DistConf",
        }
    }

    /// `<folder>/<variant>/check_point_last.pth`, the end of its path inside the archive.
    pub fn checkpoint_entry(&self) -> String {
        format!(
            "{}/{}/{CHECKPOINT_FILE}",
            self.folder,
            self.variant_folder()
        )
    }

    /// The released configuration: the data set's input protocol and the post-processing of the
    /// paper's best row for it.
    pub fn convention(&self) -> InputConvention {
        convention::released(self.dataset(), self.map).expect("every released data set has one")
    }

    /// The file name in the cache.
    pub fn file_name(&self) -> String {
        format!("{}.safetensors", self.name)
    }
}

/// The released model of that short name (case-insensitive; `_` for `-` accepted).
pub fn find(name: &str) -> Result<&'static Released> {
    let wanted = name.trim().to_ascii_lowercase().replace('_', "-");
    RELEASED
        .iter()
        .find(|r| r.name == wanted)
        .ok_or_else(|| ModelsError::UnknownModel {
            name: name.to_string(),
            known: RELEASED.map(|r| r.name).join(", "),
        })
}

/// The released model whose folders a checkpoint path names (`…/3dmatch/soft_nbEnc_6_…/…`).
pub fn guess_from_path(path: &str) -> Option<&'static Released> {
    let p = path.replace('\\', "/").to_ascii_lowercase();
    RELEASED.iter().find(|r| {
        p.contains(&format!(
            "/{}/{}/",
            r.folder,
            r.variant_folder().to_ascii_lowercase()
        )) || p.starts_with(&format!(
            "{}/{}/",
            r.folder,
            r.variant_folder().to_ascii_lowercase()
        ))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_folders_and_conventions() {
        assert_eq!(find("3DMatch_Soft").unwrap().name, "3dmatch-soft");
        assert!(
            find("3dmatch")
                .unwrap_err()
                .to_string()
                .contains("kitti-sparse")
        );
        let k = find("kitti-sparse").unwrap();
        assert_eq!(
            k.checkpoint_entry(),
            "kitti/sparse_nbEnc_6_noBackprop_DistConf/check_point_last.pth"
        );
        let c = k.convention();
        assert_eq!((c.voxel, c.num_points, c.center), (Some(0.3), 2048, false));
        assert_eq!(c.icp_distance, Some(0.6));
        let m = find("modelnet-noise-soft").unwrap();
        assert_eq!(
            m.checkpoint_entry(),
            "modelnet_noise/soft_nbEnc_6_DistConf/check_point_last.pth"
        );
        assert_eq!(m.convention().num_points, 0);
        let d = find("3dmatch-sparse").unwrap().convention();
        assert_eq!(
            (d.voxel, d.num_points, d.center, d.threshold),
            (Some(0.05), 4096, true, Some(0.5))
        );
        assert_eq!(d.safeguard, Some(930.0));
        // Names and entries are distinct.
        for (i, a) in RELEASED.iter().enumerate() {
            for b in &RELEASED[i + 1..] {
                assert_ne!(a.name, b.name, "{} and {}", a.name, b.name);
                assert_ne!(
                    a.checkpoint_entry(),
                    b.checkpoint_entry(),
                    "{} and {}",
                    a.name,
                    b.name
                );
            }
        }
        assert_eq!(
            guess_from_path("/x/trained_models/modelnet_unseen/sparse_nbEnc_6_noBackprop_DistConf/check_point_last.pth")
                .unwrap()
                .name,
            "modelnet-unseen-sparse"
        );
        assert!(guess_from_path("/tmp/model.pth").is_none());
    }
}
