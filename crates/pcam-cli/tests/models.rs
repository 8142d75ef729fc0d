//! `pcam models` through the binary: list, fetch from a server on 127.0.0.1, `--model NAME`, and
//! `models convert`, each pose compared with the one from the same weights loaded directly.

mod common;
#[path = "../../pcam-models/tests/support/mod.rs"]
mod torch_support;

use std::path::Path;
use std::process::{Command, Output};

use common::{BIN, demo, s, stderr};
use pcam_core::weights::Weights;
use torch_support::{Layout, Serve, release_archive, serve, tensors_of, torch_checkpoint};

fn pcam(home: &Path, args: &[&str]) -> Output {
    Command::new(BIN)
        .args(args)
        .env("PCAM_HOME", home)
        .env_remove("PCAM_MODEL")
        .env_remove("PCAM_RELEASE_URL")
        .output()
        .unwrap()
}

/// The transform of `pcam register` on the demo pair with `model`, at a size that runs quickly.
fn pose(home: &Path, model: &str, out: &Path) -> serde_json::Value {
    let o = pcam(
        home,
        &[
            "register",
            s(&demo("bun000.ply")),
            s(&demo("bun045.ply")),
            "--model",
            model,
            "--voxel",
            "0.004",
            "--num-points",
            "384",
            "-o",
            s(out),
            "-q",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(out).unwrap()).unwrap();
    let t = v["target_from_source"].clone();
    assert_eq!(t.as_array().map(Vec::len), Some(4), "{v}");
    t
}

#[test]
fn fetched_and_converted_models_register_like_their_weights() {
    let home = tempfile::tempdir().unwrap();
    let work = tempfile::tempdir().unwrap();
    let o = pcam(home.path(), &["models", "list"]);
    assert!(o.status.success());
    let listing = String::from_utf8_lossy(&o.stdout);
    for name in pcam_models::RELEASED.map(|m| m.name) {
        assert!(listing.contains(name), "{name} not listed: {listing}");
    }

    let weights = Weights::synthetic(31);
    let model = pcam_models::catalog::find("3dmatch-soft").unwrap();
    let ckpt = torch_checkpoint(
        &tensors_of(&weights),
        &Layout {
            released_dict: true,
            ..Layout::default()
        },
    );
    let (url, _) = serve(
        release_archive(&[(model.checkpoint_entry(), ckpt.clone())]),
        Serve::Whole,
    );
    let e = pcam(
        home.path(),
        &[
            "register",
            s(&demo("bun000.ply")),
            s(&demo("bun045.ply")),
            "--model",
            "3dmatch-soft",
        ],
    );
    assert!(!e.status.success());
    assert!(
        stderr(&e).contains("run `pcam models fetch 3dmatch-soft`"),
        "{}",
        stderr(&e)
    );
    let o = pcam(
        home.path(),
        &[
            "models",
            "fetch",
            "3dmatch-soft",
            "--url",
            &format!("{url}/trained_models.zip"),
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let listing =
        String::from_utf8_lossy(&pcam(home.path(), &["models", "list"]).stdout).into_owned();
    assert!(
        listing
            .lines()
            .any(|l| l.starts_with("3dmatch-soft") && l.contains("fetched")),
        "{listing}"
    );

    // The same weights and convention, written by the engine itself.
    let mut direct = weights.clone();
    direct
        .metadata
        .insert("pcam_convention".into(), model.convention().to_json());
    direct.metadata.insert("pcam_map".into(), "soft".into());
    let direct_path = work.path().join("direct.safetensors");
    std::fs::write(&direct_path, direct.to_safetensors().unwrap()).unwrap();

    let by_name = pose(home.path(), "3dmatch-soft", &work.path().join("a.json"));
    let by_file = pose(home.path(), s(&direct_path), &work.path().join("b.json"));
    assert_eq!(by_name, by_file);

    // models convert, with the configuration named and found from the released folders.
    let pth = work.path().join("check_point_last.pth");
    std::fs::write(&pth, &ckpt).unwrap();
    let out = work.path().join("converted.safetensors");
    let o = pcam(
        home.path(),
        &[
            "models",
            "convert",
            s(&pth),
            "-o",
            s(&out),
            "--config",
            "3dmatch-soft",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        pose(home.path(), s(&out), &work.path().join("c.json")),
        by_file
    );
    let o = pcam(
        home.path(),
        &[
            "models",
            "convert",
            s(&pth),
            "-o",
            s(&out),
            "--config",
            "kitti",
        ],
    );
    assert!(!o.status.success());
    assert!(stderr(&o).contains("kitti-soft"), "{}", stderr(&o));

    // Unknown names list the known ones.
    let o = pcam(home.path(), &["models", "fetch", "3dmatch"]);
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(
        err.starts_with("error: unknown model '3dmatch'") && err.trim_end().lines().count() == 1,
        "{err}"
    );
}
