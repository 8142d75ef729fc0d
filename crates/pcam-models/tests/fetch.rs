//! `pcam models fetch` and `convert` end to end: checkpoints in torch's format, an archive in the
//! released folder structure, served from 127.0.0.1 (whole, broken once, always broken, 404,
//! nothing listening), converted, compared with the weights they came from.

mod support;

use std::path::Path;

use pcam_core::weights::Weights;
use pcam_models::cache::Cache;
use pcam_models::convert::{self, Config};
use pcam_models::fetch::{self, Silent};
use pcam_models::{ModelsError, catalog};
use support::{Layout, Serve, release_archive, serve, tensors_of, torch_checkpoint};

fn released_layout() -> Layout {
    Layout {
        released_dict: true,
        ..Layout::default()
    }
}

fn convert_bytes(dir: &Path, bytes: &[u8], config: Config) -> pcam_models::Result<Weights> {
    let path = dir.join("check_point_last.pth");
    std::fs::write(&path, bytes).unwrap();
    let c = convert::convert_checkpoint(&path, config, &path.display().to_string(), &[])?;
    Ok(Weights::from_bytes(&c.bytes, "converted").unwrap())
}

fn assert_same_tensors(a: &Weights, b: &Weights) {
    for (k, t) in a.tensors() {
        let u = b.tensor(k);
        assert_eq!(t.shape, u.shape, "{k}");
        assert!(
            t.data
                .iter()
                .zip(&u.data)
                .all(|(x, y)| x.to_bits() == y.to_bits()),
            "{k} differs"
        );
    }
}

fn models_dir_is_clean(cache: &Cache) {
    let entries: Vec<_> = std::fs::read_dir(cache.models_dir())
        .map(|d| d.filter_map(|e| e.ok()).map(|e| e.file_name()).collect())
        .unwrap_or_default();
    assert!(entries.is_empty(), "the cache holds {entries:?}");
}

#[test]
fn every_checkpoint_layout_converts_to_the_same_weights() {
    let dir = tempfile::tempdir().unwrap();
    let w = Weights::synthetic(11);
    let t = tensors_of(&w);
    let model = catalog::find("3dmatch-sparse").unwrap();
    let released = convert_bytes(
        dir.path(),
        &torch_checkpoint(&t, &released_layout()),
        Config::Released(model),
    )
    .unwrap();
    assert_same_tensors(&w, &released);
    let conv =
        pcam_core::InputConvention::from_json(&released.metadata["pcam_convention"]).unwrap();
    assert_eq!(conv, model.convention());
    assert_eq!(released.metadata["pcam_map"], "sparse");
    assert_eq!(released.metadata["pcam_name"], "3dmatch-sparse");
    // A bare state dict, DataParallel prefixes, storages saved on a GPU.
    let bare = Layout {
        prefix: "module.".into(),
        location: Some("cuda:0".into()),
        ..Layout::default()
    };
    let other = convert_bytes(dir.path(), &torch_checkpoint(&t, &bare), Config::None).unwrap();
    assert_same_tensors(&w, &other);
    assert!(!other.metadata.contains_key("pcam_convention"));
    // Half precision: the f16-rounded values.
    let half = Layout {
        f16: true,
        ..released_layout()
    };
    let h = convert_bytes(dir.path(), &torch_checkpoint(&t, &half), Config::None).unwrap();
    for (k, tensor) in w.tensors() {
        let expect: Vec<f32> = tensor
            .data
            .iter()
            .map(|v| half::f16::from_f32(*v).to_f32())
            .collect();
        assert_eq!(h.tensor(k).data, expect, "{k}");
    }
}

#[test]
fn bad_checkpoints_are_one_line_errors() {
    let dir = tempfile::tempdir().unwrap();
    let w = Weights::synthetic(3);
    let mut t = tensors_of(&w);
    let evil = Layout {
        extra_global: Some(("os".into(), "system".into())),
        ..released_layout()
    };
    let e = convert_bytes(dir.path(), &torch_checkpoint(&t, &evil), Config::None).unwrap_err();
    assert!(matches!(e, ModelsError::DisallowedGlobal { ref global, .. } if global == "os.system"));
    let msg = e.to_string();
    assert!(!msg.contains('\n') && msg.contains("'os.system'"), "{msg}");
    let dropped = t.remove(5).0;
    let e = convert_bytes(
        dir.path(),
        &torch_checkpoint(&t, &released_layout()),
        Config::None,
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("1 missing tensor(s)") && e.contains(&dropped),
        "{e}"
    );
    assert!(!e.contains('\n'));
    let e = convert_bytes(dir.path(), b"PK\x03\x04 not really a zip", Config::None)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("check_point_last.pth") && !e.contains('\n'),
        "{e}"
    );
    let e = convert_bytes(dir.path(), b"", Config::None)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("check_point_last.pth") && !e.contains('\n'),
        "{e}"
    );
}

fn archive_with(models: &[(&str, u64)]) -> (Vec<u8>, Vec<Weights>) {
    let mut entries = Vec::new();
    let mut weights = Vec::new();
    for &(name, seed) in models {
        let m = catalog::find(name).unwrap();
        let w = Weights::synthetic(seed);
        entries.push((
            m.checkpoint_entry(),
            torch_checkpoint(&tensors_of(&w), &released_layout()),
        ));
        weights.push(w);
    }
    (release_archive(&entries), weights)
}

#[test]
fn fetch_from_a_local_server_resumes_a_broken_transfer() {
    let (archive, weights) = archive_with(&[("3dmatch-soft", 21), ("kitti-sparse", 22)]);
    let (url, requests) = serve(archive.clone(), Serve::BreakOnce);
    let home = tempfile::tempdir().unwrap();
    let cache = Cache::at(home.path());
    let models = [
        catalog::find("kitti-sparse").unwrap(),
        catalog::find("3dmatch-soft").unwrap(),
    ];
    let got = fetch::fetch(
        &cache,
        &models,
        &format!("{url}/trained_models.zip"),
        false,
        &Silent,
    )
    .unwrap();
    assert_eq!(got.len(), 2);
    assert!(
        requests.load(std::sync::atomic::Ordering::SeqCst) >= 2,
        "no resume happened"
    );
    let archive_sha = convert::sha256_hex(&archive);
    for (f, w) in got.iter().zip([&weights[1], &weights[0]]) {
        assert_eq!(f.archive_sha256, archive_sha, "{}", f.name);
        let path = cache.resolve(f.name).unwrap();
        assert_eq!(path, f.path, "{}", f.name);
        let loaded = Weights::from_file(&path).unwrap();
        assert_same_tensors(w, &loaded);
        assert_eq!(
            loaded.metadata["pcam_archive_sha256"], archive_sha,
            "{}",
            f.name
        );
        let conv =
            pcam_core::InputConvention::from_json(&loaded.metadata["pcam_convention"]).unwrap();
        assert_eq!(
            conv,
            catalog::find(f.name).unwrap().convention(),
            "{}",
            f.name
        );
    }
    // The download is kept: a second model comes from it without the server.
    let kept = cache.downloads_dir().join("trained_models.zip");
    assert!(kept.is_file());
    let again = fetch::fetch(
        &cache,
        &models,
        "http://127.0.0.1:9/trained_models.zip",
        false,
        &Silent,
    )
    .unwrap();
    assert!(again.is_empty(), "already fetched models are skipped");
    // A local path works too, and a model the archive lacks is named.
    let local = home.path().join("copy.zip");
    std::fs::write(&local, &archive).unwrap();
    let e = fetch::fetch(
        &cache,
        &[catalog::find("modelnet-soft").unwrap()],
        local.to_str().unwrap(),
        false,
        &Silent,
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("modelnet/soft_nbEnc_6_DistConf/check_point_last.pth"),
        "{e}"
    );
    // The registration engine loads what was fetched.
    pcam_core::Model::load(&cache.resolve("3dmatch-soft").unwrap()).unwrap();
}

#[test]
fn failed_fetches_leave_no_model_behind() {
    let (archive, _) = archive_with(&[("3dmatch-soft", 5)]);
    let model = [catalog::find("3dmatch-soft").unwrap()];
    // Truncated every time: an error after the retries, no model, the part file kept to resume.
    let (url, requests) = serve(archive.clone(), Serve::BreakAlways);
    let home = tempfile::tempdir().unwrap();
    let cache = Cache::at(home.path());
    let e = fetch::fetch(
        &cache,
        &model,
        &format!("{url}/trained_models.zip"),
        false,
        &Silent,
    )
    .unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("after 4 attempts")
            && msg.contains("resumes from there")
            && !msg.contains('\n'),
        "{msg}"
    );
    assert_eq!(
        requests.load(std::sync::atomic::Ordering::SeqCst),
        fetch::DOWNLOAD_ATTEMPTS
    );
    models_dir_is_clean(&cache);
    assert!(!cache.downloads_dir().join("trained_models.zip").exists());
    // A corrupt archive: refused, and deleted so that the next run downloads afresh.
    let home = tempfile::tempdir().unwrap();
    let cache = Cache::at(home.path());
    let mut corrupt = archive.clone();
    let n = corrupt.len();
    corrupt.truncate(n - 200);
    let (url, _) = serve(corrupt, Serve::Whole);
    let e = fetch::fetch(
        &cache,
        &model,
        &format!("{url}/trained_models.zip"),
        false,
        &Silent,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("not a zip archive"), "{e}");
    models_dir_is_clean(&cache);
    assert!(!cache.downloads_dir().join("trained_models.zip").exists());
    // HTTP 404 and nothing listening: say how to download by hand.
    for url in [
        serve(Vec::new(), Serve::Status(404)).0,
        "http://127.0.0.1:9".to_string(),
    ] {
        let home = tempfile::tempdir().unwrap();
        let cache = Cache::at(home.path());
        let e = fetch::fetch(
            &cache,
            &model,
            &format!("{url}/trained_models.zip"),
            false,
            &Silent,
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("Download the archive by hand") && e.contains("pcam models convert"),
            "{url}: {e}"
        );
        assert!(!e.contains('\n'), "{url}: {e:?}");
        models_dir_is_clean(&cache);
    }
    // A model that was never fetched names the command that fetches it.
    let e = Cache::at(home.path())
        .resolve("kitti-soft")
        .unwrap_err()
        .to_string();
    assert!(e.contains("pcam models fetch kitti-soft"), "{e}");
}
