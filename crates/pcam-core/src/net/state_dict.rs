//! The state-dict layout of the released PCAM network: the names and shapes of its 741 tensors.
//!
//! [`state_dict_spec`] lists every key of `PoseEstimator(nb_encoders=6)` in state_dict order,
//! built from the channel lists ([`MATCHER_CHANNELS`], [`CONFIDENCE_CHANNELS`]) and the FKAConv
//! kernel size ([`KERNEL_SIZE`]). A leaf module: [`crate::net::weights`] validates files against it and
//! [`crate::net::fkaconv`] and [`crate::net::network`] read the same constants, so none of them depends on
//! another for the layout. The items stay reachable under their old paths
//! (`pcam_core::network::{state_dict_spec, MATCHER_CHANNELS, CONFIDENCE_CHANNELS}`,
//! `pcam_core::fkaconv::KERNEL_SIZE`).

/// Kernel elements of every FKAConv in PCAM.
pub const KERNEL_SIZE: usize = 16;

/// Channel lists of the six matcher encoders (spec §6).
pub const MATCHER_CHANNELS: [[usize; 4]; 6] = [
    [3, 32, 32, 32],
    [64, 32, 32, 32],
    [64, 64, 64, 64],
    [128, 64, 64, 64],
    [128, 128, 128, 128],
    [256, 128, 128, 128],
];

/// Channel list of the confidence estimator's encoder (spec §7).
pub const CONFIDENCE_CHANNELS: [usize; 10] = [6, 16, 16, 16, 32, 32, 32, 64, 64, 64];

/// Every state_dict key of `PoseEstimator(nb_encoders=6)` with its shape, in state_dict order.
pub fn state_dict_spec() -> Vec<(String, Vec<usize>)> {
    let mut spec = Vec::with_capacity(741);
    for (l, ch) in MATCHER_CHANNELS.iter().enumerate() {
        for b in 0..3 {
            push_block(
                &mut spec,
                &format!("matcher.encoders.{l}.layers.{b}"),
                ch[b],
                ch[b + 1],
            );
        }
    }
    for b in 0..9 {
        push_block(
            &mut spec,
            &format!("confid.encoder1.layers.{b}"),
            CONFIDENCE_CHANNELS[b],
            CONFIDENCE_CHANNELS[b + 1],
        );
    }
    push_fka(&mut spec, "confid.cv4.network", 64, 1);
    spec
}

fn push_fka(spec: &mut Vec<(String, Vec<usize>)>, p: &str, c_in: usize, c_out: usize) {
    let j = KERNEL_SIZE;
    for (name, shape) in [
        ("norm_radius", vec![1]),
        ("alpha", vec![1]),
        ("beta", vec![1]),
        ("cv.weight", vec![c_out, c_in, 1, j]),
        ("fc1.weight", vec![j, 3, 1, 1]),
        ("fc2.weight", vec![j, 2 * j, 1, 1]),
        ("fc3.weight", vec![j, 2 * j, 1, 1]),
        ("bn1.weight", vec![j]),
        ("bn1.bias", vec![j]),
        ("bn2.weight", vec![j]),
        ("bn2.bias", vec![j]),
    ] {
        spec.push((format!("{p}.{name}"), shape));
    }
}

fn push_block(spec: &mut Vec<(String, Vec<usize>)>, p: &str, c_in: usize, c: usize) {
    for e in ["enc1", "enc2"] {
        push_fka(spec, &format!("{p}.{e}.network"), c, c);
        spec.push((format!("{p}.{e}.norm.weight"), vec![c]));
        spec.push((format!("{p}.{e}.norm.bias"), vec![c]));
    }
    if c_in != c {
        spec.push((format!("{p}.conv.weight"), vec![c, c_in, 1]));
        spec.push((format!("{p}.conv.bias"), vec![c]));
        spec.push((format!("{p}.norm.weight"), vec![c]));
        spec.push((format!("{p}.norm.bias"), vec![c]));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn state_dict_has_741_tensors_and_4762117_scalars() {
        let spec = state_dict_spec();
        assert_eq!(spec.len(), 741);
        let scalars: usize = spec.iter().map(|(_, s)| s.iter().product::<usize>()).sum();
        assert_eq!(scalars, 4_762_117);
        let radii = spec
            .iter()
            .filter(|(k, _)| k.ends_with("norm_radius"))
            .count();
        assert_eq!(radii, 55);
    }
}
