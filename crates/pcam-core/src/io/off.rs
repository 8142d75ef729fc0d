//! OFF meshes (`.off`): the reader keeps the vertices and ignores the faces; the vertex count
//! comes from the count line after the `OFF` magic, or from the same line in ModelNet's
//! `OFF<nv> <nf> <ne>` quirk, and `#` comments and blank lines are skipped.

use super::parse::{Parsed, as_text, check_count, clip, content_lines, malformed, parse_coord};

pub(super) fn parse_off(bytes: &[u8], limit: usize) -> Parsed {
    let text = as_text(bytes)?;
    let mut lines = content_lines(text);
    let Some((_, first)) = lines.next() else {
        return malformed("empty file");
    };
    let Some(magic_end) = first
        .find("OFF")
        .filter(|&k| first[..k].chars().all(|c| c.is_ascii_alphabetic()))
    else {
        return malformed(format!(
            "the first line '{}' is not an OFF header",
            clip(first)
        ));
    };
    let after = first[magic_end + 3..].trim();
    let counts_line = if after.is_empty() {
        match lines.next() {
            Some((_, l)) => l.to_string(),
            None => return malformed("no vertex/face count line"),
        }
    } else {
        after.to_string() // ModelNet's "OFF<nv> <nf> <ne>"
    };
    let nv: usize = match counts_line.split_whitespace().next().map(str::parse) {
        Some(Ok(v)) => v,
        _ => return malformed(format!("bad count line '{}'", clip(&counts_line))),
    };
    check_count(nv, limit)?;
    let mut points = Vec::with_capacity(nv.min(1 << 20));
    for (lineno, l) in lines.take(nv) {
        let toks: Vec<&str> = l.split_whitespace().collect();
        if toks.len() < 3 {
            return malformed(format!("line {lineno}: a vertex needs 3 coordinates"));
        }
        points.push([
            parse_coord(toks[0], lineno)?,
            parse_coord(toks[1], lineno)?,
            parse_coord(toks[2], lineno)?,
        ]);
    }
    if points.len() != nv {
        return malformed(format!(
            "truncated data: the header declares {nv} vertices but only {} follow",
            points.len()
        ));
    }
    Ok(points)
}

#[cfg(test)]
mod tests {
    use crate::io::{PointCloudFormat, parse_point_cloud};

    #[test]
    fn off_and_obj() {
        let off = "OFF\n# comment\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n";
        assert_eq!(
            parse_point_cloud(off.as_bytes(), PointCloudFormat::Off)
                .unwrap()
                .len(),
            3
        );
        let modelnet = "OFF3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n";
        assert_eq!(
            parse_point_cloud(modelnet.as_bytes(), PointCloudFormat::Off).unwrap()[1],
            [1.0, 0.0, 0.0]
        );
        let short = "OFF\n4 1 0\n0 0 0\n1 0 0\n";
        assert!(parse_point_cloud(short.as_bytes(), PointCloudFormat::Off).is_err());
        let obj = "# obj\nv 1 2 3\nvn 0 0 1\nv 4 5 6 1.0\nf 1 2 1\n";
        assert_eq!(
            parse_point_cloud(obj.as_bytes(), PointCloudFormat::Obj).unwrap(),
            vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
        );
        assert!(parse_point_cloud(b"v 1 2\n", PointCloudFormat::Obj).is_err());
    }
}
