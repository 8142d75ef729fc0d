//! PCD (`.pcd`, the Point Cloud Library format): the reader parses the header (FIELDS, SIZE,
//! TYPE, COUNT, WIDTH, HEIGHT, POINTS, DATA), requires fields x, y, z of TYPE F and SIZE 4 or 8,
//! skips every other field, and reads ascii or binary data; `binary_compressed` is reported as
//! unsupported.

use super::parse::{Fail, Parsed, as_text, check_count, clip, malformed, parse_coord, read_f};

pub(super) fn parse_pcd(bytes: &[u8], limit: usize) -> Parsed {
    let (raw, end) = read_header(bytes)?;
    let header = check_header(raw)?;
    check_count(header.points, limit)?;
    let xyz = header.xyz_fields()?;
    let data = &bytes[end.data_start..];
    match end.data_kind.as_str() {
        "ascii" => parse_ascii(data, end.lineno, &header, xyz),
        "binary" => parse_binary(data, &header, xyz),
        "binary_compressed" => Err(Fail::Unsupported(
            "DATA binary_compressed is not supported; save the cloud as binary or ascii PCD".into(),
        )),
        other => malformed(format!("unknown DATA kind '{}'", clip(other))),
    }
}

/// The header entries as written (`None`: no such line).
#[derive(Default)]
struct RawHeader {
    fields: Option<Vec<String>>,
    sizes: Option<Vec<usize>>,
    types: Option<Vec<String>>,
    counts: Option<Vec<usize>>,
    width: Option<usize>,
    height: Option<usize>,
    npoints: Option<usize>,
}

/// Where the header ends: its DATA kind (lower case), the offset of the data, and the number of
/// the DATA line.
struct HeaderEnd {
    data_kind: String,
    data_start: usize,
    lineno: usize,
}

/// The checked header: SIZE, TYPE and COUNT for each of the FIELDS, and the point count.
struct Header {
    fields: Vec<String>,
    sizes: Vec<usize>,
    types: Vec<String>,
    counts: Vec<usize>,
    points: usize,
}

/// Reads the header lines up to DATA.
fn read_header(bytes: &[u8]) -> std::result::Result<(RawHeader, HeaderEnd), Fail> {
    let mut h = RawHeader::default();
    let mut pos = 0usize;
    let mut lineno = 0usize;
    loop {
        if pos >= bytes.len() {
            return malformed("the header ends without a DATA line");
        }
        lineno += 1;
        let eol = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map_or(bytes.len(), |k| pos + k);
        let raw = &bytes[pos..eol];
        pos = (eol + 1).min(bytes.len());
        let Ok(line) = std::str::from_utf8(raw) else {
            return malformed(format!("header line {lineno} is not text"));
        };
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut toks = line.split_whitespace();
        let key = toks.next().unwrap_or_default().to_ascii_uppercase();
        let rest: Vec<&str> = toks.collect();
        let nums = |what: &str| -> std::result::Result<Vec<usize>, Fail> {
            rest.iter()
                .map(|t| t.parse::<usize>())
                .collect::<std::result::Result<Vec<_>, _>>()
                .map_err(|_| {
                    Fail::Malformed(format!(
                        "header line {lineno}: bad {what} values '{}'",
                        clip(line)
                    ))
                })
        };
        let one = |what: &str| -> std::result::Result<usize, Fail> {
            match nums(what)?[..] {
                [v] => Ok(v),
                _ => malformed(format!(
                    "header line {lineno}: {what} needs one value ('{}')",
                    clip(line)
                )),
            }
        };
        match key.as_str() {
            "VERSION" | "VIEWPOINT" => {}
            "FIELDS" | "COLUMNS" => h.fields = Some(rest.iter().map(|s| s.to_string()).collect()),
            "SIZE" => h.sizes = Some(nums("SIZE")?),
            "TYPE" => h.types = Some(rest.iter().map(|s| s.to_ascii_uppercase()).collect()),
            "COUNT" => h.counts = Some(nums("COUNT")?),
            "WIDTH" => h.width = Some(one("WIDTH")?),
            "HEIGHT" => h.height = Some(one("HEIGHT")?),
            "POINTS" => h.npoints = Some(one("POINTS")?),
            "DATA" => {
                let data_kind = rest
                    .first()
                    .map(|s| s.to_ascii_lowercase())
                    .unwrap_or_default();
                let end = HeaderEnd {
                    data_kind,
                    data_start: pos,
                    lineno,
                };
                return Ok((h, end));
            }
            _ => {
                return malformed(format!(
                    "header line {lineno}: unknown entry '{}'",
                    clip(line)
                ));
            }
        }
    }
}

/// The header's entries present, of one length, each field of a known SIZE and TYPE, and the
/// point count from POINTS or WIDTH × HEIGHT (which must agree).
fn check_header(raw: RawHeader) -> std::result::Result<Header, Fail> {
    let Some(fields) = raw.fields.filter(|f| !f.is_empty()) else {
        return malformed("the header has no FIELDS line");
    };
    let nf = fields.len();
    let Some(sizes) = raw.sizes else {
        return malformed("the header has no SIZE line");
    };
    let Some(types) = raw.types else {
        return malformed("the header has no TYPE line");
    };
    let counts = raw.counts.unwrap_or_else(|| vec![1; nf]);
    for (what, n) in [
        ("SIZE", sizes.len()),
        ("TYPE", types.len()),
        ("COUNT", counts.len()),
    ] {
        if n != nf {
            return malformed(format!(
                "FIELDS lists {nf} fields but {what} has {n} entries"
            ));
        }
    }
    for k in 0..nf {
        if !matches!(sizes[k], 1 | 2 | 4 | 8)
            || !matches!(types[k].as_str(), "F" | "I" | "U")
            || counts[k] == 0
        {
            return malformed(format!(
                "field '{}' has SIZE {} TYPE {} COUNT {}",
                fields[k], sizes[k], types[k], counts[k]
            ));
        }
    }
    let points = match (raw.npoints, raw.width, raw.height) {
        (Some(p), Some(w), Some(h)) if w.checked_mul(h) != Some(p) => {
            return malformed(format!(
                "POINTS {p} disagrees with WIDTH × HEIGHT = {w} × {h}"
            ));
        }
        (Some(p), _, _) => p,
        (None, Some(w), h) => match w.checked_mul(h.unwrap_or(1)) {
            Some(v) => v,
            None => return malformed("WIDTH × HEIGHT overflows"),
        },
        (None, None, _) => return malformed("the header has neither POINTS nor WIDTH"),
    };
    Ok(Header {
        fields,
        sizes,
        types,
        counts,
        points,
    })
}

impl Header {
    /// The indices of fields x, y and z, each of TYPE F, SIZE 4 or 8, COUNT 1.
    fn xyz_fields(&self) -> std::result::Result<[usize; 3], Fail> {
        let mut xyz = [0usize; 3];
        for (slot, name) in xyz.iter_mut().zip(["x", "y", "z"]) {
            let Some(k) = self.fields.iter().position(|f| f == name) else {
                return malformed(format!("no field '{name}'"));
            };
            let (size, ty, count) = (self.sizes[k], &self.types[k], self.counts[k]);
            if ty != "F" || !matches!(size, 4 | 8) || count != 1 {
                return Err(Fail::Unsupported(format!(
                    "field '{name}' is TYPE {ty} SIZE {size} COUNT {count}; TYPE F, SIZE 4 or 8, COUNT 1 is needed"
                )));
            }
            *slot = k;
        }
        Ok(xyz)
    }
}

/// `DATA ascii`: one line of values per point (`lineno`: the DATA line, for the messages).
fn parse_ascii(data: &[u8], lineno: usize, header: &Header, xyz: [usize; 3]) -> Parsed {
    let n = header.points;
    let mut col = vec![0usize; header.fields.len()];
    let mut total = 0;
    for (k, c) in col.iter_mut().enumerate() {
        *c = total;
        total += header.counts[k];
    }
    let text = as_text(data)?;
    let mut points = Vec::with_capacity(n.min(1 << 20));
    for (i, line) in text.lines().enumerate() {
        let l = line.trim();
        if l.is_empty() {
            continue;
        }
        let dl = lineno + i + 1;
        if points.len() == n {
            return malformed(format!(
                "the header declares {n} points but more data lines follow (line {dl})"
            ));
        }
        let toks: Vec<&str> = l.split_whitespace().collect();
        if toks.len() < total {
            return malformed(format!(
                "line {dl}: expected {total} values, found {}",
                toks.len()
            ));
        }
        points.push([
            parse_coord(toks[col[xyz[0]]], dl)?,
            parse_coord(toks[col[xyz[1]]], dl)?,
            parse_coord(toks[col[xyz[2]]], dl)?,
        ]);
    }
    if points.len() != n {
        return malformed(format!(
            "truncated data: the header declares {n} points but only {} data lines follow",
            points.len()
        ));
    }
    Ok(points)
}

/// `DATA binary`: fixed-size little-endian records, exactly as many as declared.
fn parse_binary(data: &[u8], header: &Header, xyz: [usize; 3]) -> Parsed {
    let n = header.points;
    let mut off = vec![0usize; header.fields.len()];
    let mut rec = 0;
    for (k, o) in off.iter_mut().enumerate() {
        *o = rec;
        rec += header.sizes[k] * header.counts[k];
    }
    let needed = n as u128 * rec as u128;
    if (data.len() as u128) < needed {
        return malformed(format!(
            "truncated data: {n} points of {rec} bytes need {needed} bytes, {} follow the header",
            data.len()
        ));
    }
    if data.len() - needed as usize >= rec {
        return malformed(format!(
            "the header declares {n} points of {rec} bytes but {} bytes follow the header",
            data.len()
        ));
    }
    let sizes = &header.sizes;
    Ok((0..n)
        .map(|i| {
            let r = &data[i * rec..];
            let get = |k: usize| read_f(&r[off[k]..], sizes[k], true);
            [get(xyz[0]), get(xyz[1]), get(xyz[2])]
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use crate::error::PcamError;
    use crate::geometry::Point3;
    use crate::io::tests::{assert_close, malformed_reason, replace_bytes, sample_points, write};
    use crate::io::{PointCloudFormat, parse_point_cloud, read_point_cloud};

    /// A PCD with fields `rgb x _ y z normal` (normal COUNT 3, `_` 2 padding bytes).
    fn pcd_bytes(points: &[Point3], binary: bool, double: bool) -> Vec<u8> {
        let s = if double { 8 } else { 4 };
        let mut out = format!(
            "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS rgb x _ y z normal\nSIZE 4 {s} 1 {s} {s} 4\nTYPE U F U F F F\nCOUNT 1 1 2 1 1 3\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {}\n",
            if binary { "binary" } else { "ascii" },
            n = points.len()
        )
        .into_bytes();
        for p in points {
            if binary {
                out.extend(0x00ff00ffu32.to_le_bytes());
                let mut put = |v: f64| {
                    if double {
                        out.extend(v.to_le_bytes())
                    } else {
                        out.extend((v as f32).to_le_bytes())
                    }
                };
                put(p[0]);
                out.extend([9u8, 9]);
                let mut put = |v: f64| {
                    if double {
                        out.extend(v.to_le_bytes())
                    } else {
                        out.extend((v as f32).to_le_bytes())
                    }
                };
                put(p[1]);
                put(p[2]);
                for _ in 0..3 {
                    out.extend(0.5f32.to_le_bytes());
                }
            } else {
                out.extend(
                    format!("4278190335 {} 9 9 {} {} nan nan nan\n", p[0], p[1], p[2]).bytes(),
                );
            }
        }
        out
    }

    #[test]
    fn pcd_variants_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let pts = sample_points();
        for binary in [false, true] {
            for double in [false, true] {
                let p = write(dir.path(), "a.pcd", &pcd_bytes(&pts, binary, double));
                let got = read_point_cloud(&p).unwrap();
                let tol = if double || !binary { 1e-15 } else { 1e-6 };
                assert_close(&got, &pts, tol);
            }
        }
    }

    #[test]
    fn pcd_malformed() {
        let pts = sample_points();
        let good = pcd_bytes(&pts, true, false);
        let r = malformed_reason(parse_point_cloud(
            &good[..good.len() - 5],
            PointCloudFormat::Pcd,
        ));
        assert!(r.contains("truncated"), "{r}");
        let ascii = pcd_bytes(&pts, false, false);
        let cut = String::from_utf8(ascii.clone()).unwrap();
        let cut: String = cut.lines().take(15).map(|l| format!("{l}\n")).collect();
        let r = malformed_reason(parse_point_cloud(cut.as_bytes(), PointCloudFormat::Pcd));
        assert!(r.contains("declares 37 points"), "{r}");
        let lie = String::from_utf8(ascii)
            .unwrap()
            .replace("POINTS 37", "POINTS 36");
        assert!(
            malformed_reason(parse_point_cloud(lie.as_bytes(), PointCloudFormat::Pcd))
                .contains("disagrees")
        );
        let compressed = replace_bytes(&good, b"DATA binary", b"DATA binary_compressed");
        assert!(matches!(
            parse_point_cloud(&compressed, PointCloudFormat::Pcd),
            Err(PcamError::UnsupportedFormat { .. })
        ));
        let hdr = "VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2\n";
        assert!(
            malformed_reason(parse_point_cloud(hdr.as_bytes(), PointCloudFormat::Pcd))
                .contains("'z'")
        );
        let mism = "FIELDS x y z\nSIZE 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n";
        assert!(
            malformed_reason(parse_point_cloud(mism.as_bytes(), PointCloudFormat::Pcd))
                .contains("SIZE has 2")
        );
        let ints = "FIELDS x y z\nSIZE 4 4 4\nTYPE I F F\nPOINTS 1\nDATA ascii\n1 2 3\n";
        assert!(matches!(
            parse_point_cloud(ints.as_bytes(), PointCloudFormat::Pcd),
            Err(PcamError::UnsupportedFormat { .. })
        ));
        let nodata = "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\n";
        assert!(
            malformed_reason(parse_point_cloud(nodata.as_bytes(), PointCloudFormat::Pcd))
                .contains("DATA")
        );
        let nan =
            "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 2\nDATA ascii\n1 2 3\nnan nan nan\n";
        assert!(
            malformed_reason(parse_point_cloud(nan.as_bytes(), PointCloudFormat::Pcd))
                .contains("point 1")
        );
    }
}
