//! What the format parsers share: the failure they report ([`Fail`], the caller adds the path
//! and format name), the memory guards, and the text and number helpers.

use crate::geometry::Point3;

/// What a format parser reports; the caller adds the path and format name.
#[derive(Debug)]
pub(super) enum Fail {
    Malformed(String),
    Unsupported(String),
    /// The file declares or holds this many points, more than the caller's limit.
    TooMany(usize),
}

pub(super) type Parsed = std::result::Result<Vec<Point3>, Fail>;

pub(super) fn malformed<T>(reason: impl Into<String>) -> std::result::Result<T, Fail> {
    Err(Fail::Malformed(reason.into()))
}

/// The memory guard on a declared point count.
pub(super) fn check_count(declared: usize, limit: usize) -> std::result::Result<(), Fail> {
    if declared > limit {
        return Err(Fail::TooMany(declared));
    }
    Ok(())
}

/// The memory guard for formats without a count: once `kept` points exceed the limit, the
/// remaining data lines are counted (not parsed) for the message.
pub(super) fn too_many_lines<'a>(kept: usize, rest: impl Iterator<Item = &'a str>) -> Fail {
    let more = rest
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .count();
    Fail::TooMany(kept + more)
}

/// Shortens a token or line for an error message.
pub(super) fn clip(s: &str) -> String {
    const MAX: usize = 60;
    if s.chars().count() <= MAX {
        s.to_string()
    } else {
        let mut out: String = s.chars().take(MAX).collect();
        out.push('…');
        out
    }
}

// Helpers shared by the format parsers.

pub(super) fn as_text(bytes: &[u8]) -> std::result::Result<&str, Fail> {
    std::str::from_utf8(bytes).map_err(|e| {
        Fail::Malformed(format!(
            "not UTF-8 text (invalid byte at offset {})",
            e.valid_up_to()
        ))
    })
}

pub(super) fn parse_coord(tok: &str, line: usize) -> std::result::Result<f64, Fail> {
    tok.parse::<f64>().map_err(|_| {
        Fail::Malformed(format!(
            "line {line}: cannot parse '{}' as a number",
            clip(tok)
        ))
    })
}

/// Non-empty lines with `#` comments removed, numbered from 1.
pub(super) fn content_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines().enumerate().filter_map(|(i, l)| {
        let l = l.split('#').next().unwrap_or("").trim();
        (!l.is_empty()).then_some((i + 1, l))
    })
}

pub(super) fn read_f(bytes: &[u8], item: usize, le: bool) -> f64 {
    if item == 4 {
        let b = [bytes[0], bytes[1], bytes[2], bytes[3]];
        (if le {
            f32::from_le_bytes(b)
        } else {
            f32::from_be_bytes(b)
        }) as f64
    } else {
        let b = [
            bytes[0], bytes[1], bytes[2], bytes[3], bytes[4], bytes[5], bytes[6], bytes[7],
        ];
        if le {
            f64::from_le_bytes(b)
        } else {
            f64::from_be_bytes(b)
        }
    }
}
