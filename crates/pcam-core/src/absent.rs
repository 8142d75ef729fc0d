//! What a test does when a part of the machine it needs is absent: the Rust side of
//! `training/tests/absent_parts.py`, with the same part names and the same rule.
//!
//! A test that cannot run calls [`absent`] and returns: on a developer's machine that is a skip
//! written to stderr; when `CI` is set (to anything but "", "0", "false", "no") it is a failure
//! unless `PCAM_ABSENT` (names separated by commas or spaces) says the part is absent on purpose.
//! `.ci/run` declares the parts it finds missing, so a CI run means the same on every machine.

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
/// When CI is set and `PCAM_ABSENT` does not name `part`: a skip there would hide a missing part.
pub fn absent(part: &str, why: &str) {
    let message = format!("[absent: {part}] {why}");
    if in_ci() && !declared_absent(part) {
        panic!(
            "{message}; CI is set and PCAM_ABSENT={:?} does not name {part:?}",
            std::env::var("PCAM_ABSENT").unwrap_or_default()
        );
    }
    eprintln!("skipped: {message}");
}
