//! NumPy `.npy` (format versions 1 to 3): the reader takes a 2-D float32/float64 array of either
//! byte order and either memory order with at least 3 columns (extra columns ignored), checking the
//! data size against the shape; the writer produces an N×3 little-endian float64 C-order array
//! (format 1.0) with the header padded to a multiple of 64 bytes, and [`write_npy_header`] that
//! header for any `rows × cols` float64 array (the command's N×8 match tables).

use std::io::Write;
use std::path::Path;

use super::parse::{Fail, Parsed, check_count, clip, malformed, read_f};
use super::write::{check_finite_output, write_atomically};
use crate::error::Result;
use crate::geometry::Point3;

/// The value text after `'key':` in a numpy header dict.
fn npy_value<'a>(header: &'a str, key: &str) -> std::result::Result<&'a str, Fail> {
    for q in ['\'', '"'] {
        let pat = format!("{q}{key}{q}");
        if let Some(at) = header.find(&pat) {
            let rest = header[at + pat.len()..].trim_start();
            if let Some(rest) = rest.strip_prefix(':') {
                return Ok(rest.trim_start());
            }
        }
    }
    malformed(format!("the header has no '{key}' entry"))
}

fn npy_string(header: &str, key: &str) -> std::result::Result<String, Fail> {
    let v = npy_value(header, key)?;
    let mut chars = v.chars();
    let Some(q @ ('\'' | '"')) = chars.next() else {
        return Err(Fail::Unsupported(format!(
            "'{key}' is not a plain string (structured dtypes are not supported): {}",
            clip(v)
        )));
    };
    let body: String = chars.take_while(|c| *c != q).collect();
    Ok(body)
}

struct NpyHeader {
    little_endian: bool,
    item: usize,
    fortran: bool,
    rows: usize,
    cols: usize,
    data_start: usize,
}

fn parse_npy_header(bytes: &[u8]) -> std::result::Result<NpyHeader, Fail> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return malformed("missing the \\x93NUMPY magic");
    }
    let (major, minor) = (bytes[6], bytes[7]);
    let (len, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return malformed("truncated header");
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        _ => return Err(Fail::Unsupported(format!("format version {major}.{minor}"))),
    };
    let end = start + len;
    if end > bytes.len() {
        return malformed(format!(
            "truncated header: it declares {len} bytes but the file ends after {}",
            bytes.len() - start
        ));
    }
    let header = std::str::from_utf8(&bytes[start..end])
        .map_err(|_| Fail::Malformed("the header is not text".into()))?;
    let descr = npy_string(header, "descr")?;
    let (order, kind) = match descr.chars().next() {
        Some(c @ ('<' | '>' | '=' | '|')) => (c, &descr[1..]),
        _ => ('=', descr.as_str()),
    };
    let item = match kind {
        "f4" => 4,
        "f8" => 8,
        _ => {
            return Err(Fail::Unsupported(format!(
                "dtype '{descr}' (float32 or float64 needed)"
            )));
        }
    };
    let little_endian = match order {
        '>' => false,
        '<' => true,
        _ => cfg!(target_endian = "little"),
    };
    let fortran_text = npy_value(header, "fortran_order")?;
    let fortran = if fortran_text.starts_with("True") {
        true
    } else if fortran_text.starts_with("False") {
        false
    } else {
        return malformed(format!("bad 'fortran_order' value: {}", clip(fortran_text)));
    };
    let shape_text = npy_value(header, "shape")?;
    let Some(inner) = shape_text
        .strip_prefix('(')
        .and_then(|s| s.split(')').next())
    else {
        return malformed(format!("bad 'shape' value: {}", clip(shape_text)));
    };
    let dims: Vec<usize> = inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| Fail::Malformed(format!("bad 'shape' value: ({})", clip(inner))))?;
    let [rows, cols] = dims[..] else {
        return malformed(format!(
            "shape ({inner}) is not 2-D; an N×3 (or wider) array is needed"
        ));
    };
    if cols < 3 {
        return malformed(format!("shape ({rows}, {cols}) has fewer than 3 columns"));
    }
    Ok(NpyHeader {
        little_endian,
        item,
        fortran,
        rows,
        cols,
        data_start: end,
    })
}

pub(super) fn parse_npy(bytes: &[u8], limit: usize) -> Parsed {
    let h = parse_npy_header(bytes)?;
    check_count(h.rows, limit)?;
    let data = &bytes[h.data_start..];
    let needed = (h.rows as u128) * (h.cols as u128) * (h.item as u128);
    if (data.len() as u128) < needed {
        return malformed(format!(
            "truncated data: shape ({}, {}) of {}-byte floats needs {needed} bytes, the file has {}",
            h.rows,
            h.cols,
            h.item,
            data.len()
        ));
    }
    let needed = needed as usize;
    if data.len() - needed >= h.cols * h.item {
        return malformed(format!(
            "the file holds {} bytes of data, more than shape ({}, {}) declares",
            data.len(),
            h.rows,
            h.cols
        ));
    }
    let at = |i: usize, j: usize| {
        let idx = if h.fortran {
            j * h.rows + i
        } else {
            i * h.cols + j
        };
        read_f(&data[idx * h.item..], h.item, h.little_endian)
    };
    Ok((0..h.rows)
        .map(|i| [at(i, 0), at(i, 1), at(i, 2)])
        .collect())
}

/// Writes the NPY 1.0 header of a C-order little-endian float64 (`<f8`) array of
/// `rows × cols`, padded so that the data starts at a multiple of 64 bytes; the `rows · cols`
/// values follow it, row after row.
pub fn write_npy_header(w: &mut dyn Write, rows: usize, cols: usize) -> std::io::Result<()> {
    let dict = format!("{{'descr': '<f8', 'fortran_order': False, 'shape': ({rows}, {cols}), }}");
    // magic (6) + version (2) + length (2) + dict + padding + '\n', a multiple of 64.
    let unpadded = 10 + dict.len() + 1;
    let pad = (64 - unpadded % 64) % 64;
    let len = (dict.len() + pad + 1) as u16;
    w.write_all(b"\x93NUMPY\x01\x00")?;
    w.write_all(&len.to_le_bytes())?;
    w.write_all(dict.as_bytes())?;
    w.write_all(&vec![b' '; pad])?;
    w.write_all(b"\n")
}

/// Writes an N×3 little-endian float64 C-order `.npy` (format 1.0).
pub fn write_npy(path: &Path, points: &[Point3]) -> Result<()> {
    check_finite_output(points)?;
    write_atomically(path, |w| {
        write_npy_header(w, points.len(), 3)?;
        for p in points {
            for v in p {
                w.write_all(&v.to_le_bytes())?;
            }
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use std::fs;

    use super::*;
    use crate::error::PcamError;
    use crate::io::tests::{assert_close, malformed_reason, replace_bytes, sample_points, write};
    use crate::io::{PointCloudFormat, parse_point_cloud, read_point_cloud};

    fn npy_bytes(
        points: &[Point3],
        cols: usize,
        f64_: bool,
        le: bool,
        fortran: bool,
        version: u8,
    ) -> Vec<u8> {
        let descr = format!(
            "{}{}",
            if le { '<' } else { '>' },
            if f64_ { "f8" } else { "f4" }
        );
        let dict = format!(
            "{{'descr': '{descr}', 'fortran_order': {}, 'shape': ({}, {cols}), }}\n",
            if fortran { "True" } else { "False" },
            points.len()
        );
        let mut out = b"\x93NUMPY".to_vec();
        out.extend([version, 0]);
        if version == 1 {
            out.extend((dict.len() as u16).to_le_bytes());
        } else {
            out.extend((dict.len() as u32).to_le_bytes());
        }
        out.extend(dict.bytes());
        let n = points.len();
        let val = |i: usize, j: usize| {
            if j < 3 {
                points[i][j]
            } else {
                100.0 + j as f64
            }
        };
        let mut push = |v: f64| {
            if f64_ {
                out.extend(if le { v.to_le_bytes() } else { v.to_be_bytes() });
            } else {
                let f = v as f32;
                out.extend(if le { f.to_le_bytes() } else { f.to_be_bytes() });
            }
        };
        if fortran {
            for j in 0..cols {
                for i in 0..n {
                    push(val(i, j));
                }
            }
        } else {
            for i in 0..n {
                for j in 0..cols {
                    push(val(i, j));
                }
            }
        }
        out
    }

    #[test]
    fn npy_variants_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let pts = sample_points();
        for f64_ in [false, true] {
            for le in [false, true] {
                for fortran in [false, true] {
                    for (cols, version) in [(3, 1), (4, 2), (6, 3)] {
                        let b = npy_bytes(&pts, cols, f64_, le, fortran, version);
                        let p = write(dir.path(), "a.npy", &b);
                        let got = read_point_cloud(&p).unwrap();
                        assert_close(&got, &pts, if f64_ { 0.0 } else { 1e-6 });
                    }
                }
            }
        }
        let p = dir.path().join("w.npy");
        write_npy(&p, &pts).unwrap();
        let bytes = fs::read(&p).unwrap();
        let hlen = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0);
        assert_eq!(read_point_cloud(&p).unwrap(), pts);
    }

    #[test]
    fn npy_header_is_aligned_and_readable() {
        for (rows, cols) in [(0, 3), (1234, 8), (usize::MAX / 16, 3)] {
            let mut b = Vec::new();
            write_npy_header(&mut b, rows, cols).unwrap();
            assert_eq!(b.len() % 64, 0, "({rows}, {cols})");
            let Ok(h) = parse_npy_header(&b) else {
                panic!("unreadable header for ({rows}, {cols})")
            };
            assert_eq!(
                (h.rows, h.cols, h.item),
                (rows, cols, 8),
                "({rows}, {cols})"
            );
            assert!(
                h.little_endian && !h.fortran && h.data_start == b.len(),
                "({rows}, {cols})"
            );
            assert!(
                String::from_utf8_lossy(&b).contains(&format!("({rows}, {cols})")),
                "({rows}, {cols})"
            );
        }
    }

    #[test]
    fn npy_malformed() {
        let pts = sample_points();
        let good = npy_bytes(&pts, 3, true, true, false, 1);
        let r = malformed_reason(parse_point_cloud(
            &good[..good.len() - 9],
            PointCloudFormat::Npy,
        ));
        assert!(r.contains("truncated"), "{r}");
        let mut long = good.clone();
        long.extend([0u8; 24]);
        assert!(
            malformed_reason(parse_point_cloud(&long, PointCloudFormat::Npy))
                .contains("more than shape")
        );
        let two = replace_bytes(&good, b"37, 3)", b"37, 2)");
        assert!(
            malformed_reason(parse_point_cloud(&two, PointCloudFormat::Npy))
                .contains("fewer than 3")
        );
        let one_d = replace_bytes(&good, b"(37, 3)", b"(111,)");
        assert!(malformed_reason(parse_point_cloud(&one_d, PointCloudFormat::Npy)).contains("2-D"));
        let lie = replace_bytes(&good, b"(37, 3)", b"(38, 3)");
        assert!(
            malformed_reason(parse_point_cloud(&lie, PointCloudFormat::Npy)).contains("truncated")
        );
        assert!(
            malformed_reason(parse_point_cloud(b"NUMPY", PointCloudFormat::Npy)).contains("magic")
        );
        let int = replace_bytes(&good, b"<f8", b"<i8");
        assert!(matches!(
            parse_point_cloud(&int, PointCloudFormat::Npy),
            Err(PcamError::UnsupportedFormat { .. })
        ));
        let mut hdr = good[..10].to_vec();
        hdr[8] = 0xff;
        assert!(
            malformed_reason(parse_point_cloud(&hdr, PointCloudFormat::Npy))
                .contains("truncated header")
        );
        let empty = npy_bytes(&[], 3, true, true, false, 1);
        assert_eq!(
            malformed_reason(parse_point_cloud(&empty, PointCloudFormat::Npy)),
            "no points"
        );
    }
}
