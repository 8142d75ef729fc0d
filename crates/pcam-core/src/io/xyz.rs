//! XYZ-style text (`.xyz`, `.txt`, `.pts`, `.csv`): the reader takes the first three columns of
//! each line (whitespace- or comma-separated), skipping `#` comments, blank lines and a first line
//! of column names, and checks a `.pts` leading point count; the writer prints one `x y z` line per
//! point in the shortest decimal form that reads back exactly.

use std::path::Path;

use super::parse::{Parsed, as_text, check_count, clip, malformed, parse_coord, too_many_lines};
use super::write::{check_finite_output, write_atomically};
use crate::error::Result;
use crate::geometry::Point3;

pub(super) fn parse_text(bytes: &[u8], limit: usize) -> Parsed {
    let text = as_text(bytes)?;
    let mut points = Vec::new();
    let mut declared: Option<usize> = None;
    let mut first = true;
    let mut lines = text.lines().enumerate();
    while let Some((i, line)) = lines.next() {
        let lineno = i + 1;
        let l = line.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let toks: Vec<&str> = l
            .split(|c: char| c.is_whitespace() || c == ',')
            .filter(|t| !t.is_empty())
            .collect();
        if first {
            first = false;
            if toks.len() == 1
                && let Ok(n) = toks[0].parse::<usize>()
            {
                check_count(n, limit)?;
                declared = Some(n); // .pts point count
                continue;
            }
            if toks.iter().all(|t| t.parse::<f64>().is_err()) {
                continue; // a line of column names
            }
        }
        if toks.len() < 3 {
            return malformed(format!(
                "line {lineno}: expected at least 3 numeric columns, found {} ('{}')",
                toks.len(),
                clip(l)
            ));
        }
        if points.len() == limit {
            return Err(too_many_lines(limit + 1, lines.map(|(_, l)| l)));
        }
        points.push([
            parse_coord(toks[0], lineno)?,
            parse_coord(toks[1], lineno)?,
            parse_coord(toks[2], lineno)?,
        ]);
    }
    if let Some(n) = declared
        && n != points.len()
    {
        return malformed(format!(
            "the first line declares {n} points but the file holds {}",
            points.len()
        ));
    }
    Ok(points)
}

/// Writes one `x y z` line per point with the shortest decimal form that reads back exactly.
pub fn write_xyz(path: &Path, points: &[Point3]) -> Result<()> {
    check_finite_output(points)?;
    write_atomically(path, |w| {
        for p in points {
            writeln!(w, "{} {} {}", p[0], p[1], p[2])?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::read_point_cloud;
    use crate::io::tests::{malformed_reason, sample_points, write};

    #[test]
    fn text_round_trip_and_variants() {
        let dir = tempfile::tempdir().unwrap();
        let pts = sample_points();
        let p = dir.path().join("a.xyz");
        write_xyz(&p, &pts).unwrap();
        assert_eq!(read_point_cloud(&p).unwrap(), pts, "exact round trip");
        let csv = "x,y,z,intensity\n# comment\n\n1,2,3,9\n 4.5 , -5e-1 ,6,0\n";
        let p = write(dir.path(), "a.csv", csv.as_bytes());
        assert_eq!(
            read_point_cloud(&p).unwrap(),
            vec![[1.0, 2.0, 3.0], [4.5, -0.5, 6.0]]
        );
        let pts_file = "2\n1 2 3 10 255 0 0\n4 5 6 11 0 255 0\n";
        let p = write(dir.path(), "a.PTS", pts_file.as_bytes());
        assert_eq!(read_point_cloud(&p).unwrap().len(), 2);
        let p = write(dir.path(), "b.pts", b"3\n1 2 3\n4 5 6\n");
        assert!(malformed_reason(read_point_cloud(&p)).contains("declares 3"));
        let p = write(dir.path(), "b.txt", b"1 2 3\n4 5\n");
        assert!(malformed_reason(read_point_cloud(&p)).contains("line 2"));
        let p = write(dir.path(), "c.txt", b"1 2 3\n4 5 x6\n");
        assert!(malformed_reason(read_point_cloud(&p)).contains("'x6'"));
        let p = write(dir.path(), "d.txt", b"1 2 3\n4 nan 6\n");
        assert!(malformed_reason(read_point_cloud(&p)).contains("point 1"));
        let p = write(dir.path(), "e.txt", b"\xff\xfe\x00\x01");
        assert!(malformed_reason(read_point_cloud(&p)).contains("UTF-8"));
        let p = write(dir.path(), "f.xyz", b"# only a comment\n\n");
        assert_eq!(malformed_reason(read_point_cloud(&p)), "no points");
    }
}
