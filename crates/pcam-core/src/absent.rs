//! What a test does when a part of the machine it needs is absent: the Rust side of
//! `training/tests/absent_parts.py`, with the same part names and the same rule.
//!
//! A test that cannot run calls [`absent`] and returns: on a developer's machine that is a skip
//! written to stderr; when `CI` is set (to anything but "", "0", "false", "no") it is a failure
//! unless `PCAM_ABSENT` (names separated by commas or spaces) says the part is absent on purpose.
//! `.ci/run` declares the parts it finds missing, so a CI run means the same on every machine.

/// The parts a machine may lack (`training/tests/absent_parts.py` describes each and has the same
/// list): [`absent`] refuses any other name, which would be a typo that CI could never declare.
pub const PARTS: &[&str] = &[
    "shared-data",
    "onnx",
    "open3d",
    "pcam-bin",
    "ray",
    "bf16",
    "avx512",
    "amx",
    "posix",
    "cpu-only",
];

/// True when `CI` is set to anything but "", "0", "false" or "no".
pub fn in_ci() -> bool {
    let value = std::env::var("CI").unwrap_or_default();
    !matches!(
        value.trim().to_ascii_lowercase().as_str(),
        "" | "0" | "false" | "no"
    )
}

/// True when `PCAM_ABSENT` names `part`.
pub fn declared_absent(part: &str) -> bool {
    std::env::var("PCAM_ABSENT")
        .unwrap_or_default()
        .replace(',', " ")
        .split_whitespace()
        .any(|name| name == part)
}

/// Reports that `part` is absent, so the calling test does not run (the caller returns next).
///
/// # Panics
/// When `part` is not one of [`PARTS`], and when CI is set and `PCAM_ABSENT` does not name
/// `part`: a skip there would hide a missing part.
pub fn absent(part: &str, why: &str) {
    assert!(
        PARTS.contains(&part),
        "unknown part {part:?} (pcam_core::absent::PARTS: {})",
        PARTS.join(", ")
    );
    let message = format!("[absent: {part}] {why}");
    if in_ci() && !declared_absent(part) {
        panic!(
            "{message}; CI is set and PCAM_ABSENT={:?} does not name {part:?}",
            std::env::var("PCAM_ABSENT").unwrap_or_default()
        );
    }
    eprintln!("skipped: {message}");
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The Python suites' list is the same (read from its `PARTS = (...)` line pair).
    #[test]
    fn parts_are_those_of_absent_parts_py() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../training/tests/absent_parts.py");
        let text = std::fs::read_to_string(&path).unwrap();
        let start = text.find("\nPARTS = (").expect("PARTS in absent_parts.py") + 10;
        let end = start + text[start..].find(')').unwrap();
        let python: Vec<&str> = text[start..end]
            .split(',')
            .map(|s| s.trim().trim_matches('"'))
            .filter(|s| !s.is_empty())
            .collect();
        assert_eq!(python, PARTS, "{}", path.display());
    }

    #[test]
    #[should_panic(expected = "unknown part")]
    fn an_unknown_part_is_refused() {
        absent("shared_data", "a typo of shared-data");
    }
}
