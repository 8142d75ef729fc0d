//! The Rust architecture matches the released state_dict layout, and the synthetic weights are
//! bit-identical to those of `training/pcam_train/synthetic.py`.

use pcam_core::network::state_dict_spec;
use pcam_core::weights::Weights;

#[test]
fn keys_and_shapes_equal_the_released_state_dict() {
    let text = std::fs::read_to_string(
        pcam_suite::repo_root().join("training/pcam_train/state_dict_keys.txt"),
    )
    .unwrap();
    let listed: Vec<(String, Vec<usize>)> = text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let (k, s) = l.split_once('\t').unwrap();
            let shape = s
                .trim_matches(|c| c == '(' || c == ')')
                .split(',')
                .filter(|v| !v.trim().is_empty())
                .map(|v| v.trim().parse().unwrap())
                .collect();
            (k.to_string(), shape)
        })
        .collect();
    assert_eq!(listed.len(), 741);
    assert_eq!(state_dict_spec(), listed);
}

#[test]
fn synthetic_weights_are_bit_identical_to_python() {
    let probe: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            pcam_suite::repo_root().join("tests/data/synthetic_weights_probe.json"),
        )
        .unwrap(),
    )
    .unwrap();
    let seed = probe["seed"].as_u64().unwrap();
    let w = Weights::synthetic(seed);
    let tensors = probe["tensors"].as_array().unwrap();
    assert_eq!(tensors.len(), 741);
    for t in tensors {
        let key = t["key"].as_str().unwrap();
        let ours = w.tensor(key);
        for (i, bits) in t["first_bits"].as_array().unwrap().iter().enumerate() {
            let bits =
                u32::from_str_radix(bits.as_str().unwrap().trim_start_matches("0x"), 16).unwrap();
            assert_eq!(ours.data[i].to_bits(), bits, "{key}[{i}]");
        }
        let sum: f64 = ours.data.iter().map(|&v| v as f64).sum();
        let expected = t["sum"].as_f64().unwrap();
        assert!(
            (sum - expected).abs() <= 1e-9 * expected.abs().max(1.0),
            "{key}: sum {sum} vs {expected}"
        );
    }
}

#[test]
fn half_precision_files_are_upcast() {
    let w = Weights::synthetic(3);
    // Write an f16 copy by hand and load it back.
    let spec = state_dict_spec();
    let data: Vec<(String, Vec<usize>, Vec<u8>)> = spec
        .iter()
        .map(|(k, s)| {
            let b = w
                .tensor(k)
                .data
                .iter()
                .flat_map(|&v| half::f16::from_f32(v).to_le_bytes())
                .collect();
            (k.clone(), s.clone(), b)
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = data
        .iter()
        .map(|(k, s, b)| {
            (
                k.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F16, s.clone(), b)
                    .unwrap(),
            )
        })
        .collect();
    let bytes = safetensors::tensor::serialize(views, None).unwrap();
    let back = Weights::from_bytes(&bytes, "f16").unwrap();
    for (k, _) in &spec {
        for (a, b) in back.tensor(k).data.iter().zip(&w.tensor(k).data) {
            assert!((a - b).abs() <= 1e-3 * b.abs().max(1e-2), "{k}");
        }
    }
}
