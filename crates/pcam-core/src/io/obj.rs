//! Wavefront OBJ meshes (`.obj`): the reader keeps the `v` (vertex) lines, with any fourth `w`
//! coordinate dropped, and ignores every other line (normals, texture coordinates, faces); `#`
//! comments and blank lines are skipped. Its test is `off_and_obj`, in `off.rs`.

use super::parse::{Fail, Parsed, as_text, content_lines, malformed, parse_coord};

pub(super) fn parse_obj(bytes: &[u8], limit: usize) -> Parsed {
    let text = as_text(bytes)?;
    let mut points = Vec::new();
    let mut lines = content_lines(text);
    while let Some((lineno, l)) = lines.next() {
        let mut toks = l.split_whitespace();
        if toks.next() != Some("v") {
            continue;
        }
        if points.len() == limit {
            let more = lines
                .filter(|(_, l)| l.split_whitespace().next() == Some("v"))
                .count();
            return Err(Fail::TooMany(limit + 1 + more));
        }
        let c: Vec<&str> = toks.take(3).collect();
        if c.len() < 3 {
            return malformed(format!("line {lineno}: a 'v' line needs 3 coordinates"));
        }
        points.push([
            parse_coord(c[0], lineno)?,
            parse_coord(c[1], lineno)?,
            parse_coord(c[2], lineno)?,
        ]);
    }
    Ok(points)
}
