//! PLY (`.ply`): the reader for ascii, binary_little_endian and binary_big_endian files, keeping
//! the x, y, z of the `vertex` element (any scalar type) and reading past any element before it,
//! with the declared sizes checked against the file before anything is read; and the binary
//! little-endian writer (`float x y z`, optionally `uchar red green blue`).

use std::io::{self, Cursor};
use std::path::Path;

use ply_rs_bw::parser::{ParseError, Parser, Reader};
use ply_rs_bw::ply::{
    ElementDef, Encoding, PropertyAccess, PropertyAccessResult, PropertyType, ScalarType,
};

use super::parse::{Fail, Parsed, check_count, clip, malformed};
use super::write::{check_finite_output, write_atomically};
use crate::error::{PcamError, Result};
use crate::geometry::{Point3, bounds};

/// A vertex that keeps x, y, z (any scalar type) and ignores every other property.
struct PlyXyz([f64; 3]);

impl PlyXyz {
    fn set(&mut self, name: &str, v: f64) -> PropertyAccessResult {
        let k = match name {
            "x" => 0,
            "y" => 1,
            "z" => 2,
            _ => return PropertyAccessResult::Ignored,
        };
        self.0[k] = v;
        PropertyAccessResult::Set
    }
}

impl PropertyAccess for PlyXyz {
    fn new() -> Self {
        PlyXyz([0.0; 3])
    }
    fn set_char(&mut self, name: &str, v: i8) -> PropertyAccessResult {
        self.set(name, v as f64)
    }
    fn set_uchar(&mut self, name: &str, v: u8) -> PropertyAccessResult {
        self.set(name, v as f64)
    }
    fn set_short(&mut self, name: &str, v: i16) -> PropertyAccessResult {
        self.set(name, v as f64)
    }
    fn set_ushort(&mut self, name: &str, v: u16) -> PropertyAccessResult {
        self.set(name, v as f64)
    }
    fn set_int(&mut self, name: &str, v: i32) -> PropertyAccessResult {
        self.set(name, v as f64)
    }
    fn set_uint(&mut self, name: &str, v: u32) -> PropertyAccessResult {
        self.set(name, v as f64)
    }
    fn set_float(&mut self, name: &str, v: f32) -> PropertyAccessResult {
        self.set(name, v as f64)
    }
    fn set_double(&mut self, name: &str, v: f64) -> PropertyAccessResult {
        self.set(name, v)
    }
}

/// An element that is read past and dropped (faces and the like before the vertices).
struct PlySkip;

impl PropertyAccess for PlySkip {
    fn new() -> Self {
        PlySkip
    }
}

fn scalar_size(t: &ScalarType) -> usize {
    match t {
        ScalarType::Char | ScalarType::UChar => 1,
        ScalarType::Short | ScalarType::UShort => 2,
        ScalarType::Int | ScalarType::UInt | ScalarType::Float => 4,
        ScalarType::Double => 8,
    }
}

/// Bytes per binary record, when the element has no list property.
fn ply_record_size(e: &ElementDef) -> Option<usize> {
    e.properties
        .values()
        .map(|p| match &p.data_type {
            PropertyType::Scalar(t) => Some(scalar_size(t)),
            PropertyType::List(..) => None,
        })
        .sum()
}

fn ply_error(stage: &str, e: &ParseError) -> Fail {
    let msg: String = e
        .to_string()
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ");
    let prefix = if e.kind() == io::ErrorKind::UnexpectedEof {
        "truncated data: "
    } else {
        ""
    };
    Fail::Malformed(format!("{prefix}{stage}: {}", clip_long(&msg)))
}

/// For an ASCII payload line the parser rejected: name the line and quote it.
fn ply_ascii_error(stage: &str, e: &ParseError, bytes: &[u8]) -> Fail {
    if e.kind() == io::ErrorKind::UnexpectedEof {
        return ply_error(stage, e);
    }
    let Some(line) = e.line() else {
        return ply_error(stage, e);
    };
    let text = bytes
        .split(|&b| b == b'\n')
        .nth(line.saturating_sub(1))
        .map(|l| String::from_utf8_lossy(l).trim().to_string())
        .unwrap_or_default();
    let hint =
        if text.to_ascii_lowercase().contains("nan") || text.to_ascii_lowercase().contains("inf") {
            " (NaN and infinity are not valid coordinates)"
        } else {
            ""
        };
    Fail::Malformed(format!(
        "{stage}: line {line}: cannot parse '{}' as the declared properties{hint}",
        clip(&text)
    ))
}

fn clip_long(s: &str) -> String {
    if s.chars().count() <= 300 {
        s.to_string()
    } else {
        let mut out: String = s.chars().take(300).collect();
        out.push('…');
        out
    }
}

pub(super) fn parse_ply(bytes: &[u8], limit: usize) -> Parsed {
    if !bytes.starts_with(b"ply") {
        return malformed("the file does not start with the 'ply' magic line");
    }
    // ply-rs-bw is fuzzed upstream; this is a last line of defence, not an expected path.
    match std::panic::catch_unwind(|| parse_ply_unguarded(bytes, limit)) {
        Ok(r) => r,
        Err(_) => malformed("the PLY parser failed on this file (internal panic)"),
    }
}

fn parse_ply_unguarded(bytes: &[u8], limit: usize) -> Parsed {
    let mut reader = Reader::new(Cursor::new(bytes));
    let header = Parser::<PlyXyz>::new()
        .read_header(&mut reader)
        .map_err(|e| ply_error("bad header", &e))?;
    let Some(vertex) = header.elements.get("vertex") else {
        return malformed("the header has no 'vertex' element");
    };
    for name in ["x", "y", "z"] {
        match vertex.properties.get(name).map(|p| &p.data_type) {
            None => return malformed(format!("the vertex element has no property '{name}'")),
            Some(PropertyType::List(..)) => {
                return malformed(format!("vertex property '{name}' is a list, not a scalar"));
            }
            Some(PropertyType::Scalar(_)) => {}
        }
    }
    check_count(vertex.count, limit)?;
    let binary = header.encoding != Encoding::Ascii;
    let header_end = reader.get_ref().position() as usize;
    if binary {
        // Check the declared sizes against the file before reading anything.
        let available = bytes.len().saturating_sub(header_end) as u128;
        let mut needed: u128 = 0;
        for (name, e) in &header.elements {
            let Some(rec) = ply_record_size(e) else { break };
            needed += rec as u128 * e.count as u128;
            if name == "vertex" {
                if needed > available {
                    return malformed(format!(
                        "truncated data: the header declares {} vertices ({} bytes of element data up to the end of 'vertex') but only {} bytes follow the header",
                        vertex.count, needed, available
                    ));
                }
                break;
            }
        }
    }
    let payload_error = |stage: &str, err: &ParseError| {
        if binary {
            ply_error(stage, err)
        } else {
            ply_ascii_error(stage, err, bytes)
        }
    };
    let mut points = Vec::new();
    let mut vertex_is_last = false;
    let n_elements = header.elements.len();
    for (k, (name, e)) in header.elements.iter().enumerate() {
        if name == "vertex" {
            let verts = Parser::<PlyXyz>::new()
                .read_payload_for_element(&mut reader, e, &header)
                .map_err(|err| payload_error("reading the vertices", &err))?;
            points = verts.into_iter().map(|v| v.0).collect();
            vertex_is_last = k + 1 == n_elements;
            break;
        }
        if binary && e.properties.is_empty() {
            continue; // zero bytes per element
        }
        Parser::<PlySkip>::new()
            .read_payload_for_element(&mut reader, e, &header)
            .map_err(|err| payload_error(&format!("reading element '{name}'"), &err))?;
    }
    if binary && vertex_is_last {
        let rest = bytes
            .len()
            .saturating_sub(reader.get_ref().position() as usize);
        if let Some(rec) = ply_record_size(vertex)
            && rest >= rec.max(2)
        {
            return malformed(format!(
                "the header declares {} vertices of {rec} bytes but {rest} more bytes follow them: the vertex count or the property types are wrong",
                vertex.count
            ));
        }
    }
    Ok(points)
}

/// Writes a binary little-endian PLY with `float x y z` (coordinates rounded to f32, the layout of
/// the project's data files), or `double x y z` where the cloud lies so far from its origin
/// that f32 would round its points by more than a millionth of its extent (georeferenced scans).
/// Atomic: a temporary file is renamed into place.
pub fn write_ply(path: &Path, points: &[Point3]) -> Result<()> {
    write_ply_impl(path, points, None)
}

/// [`write_ply`] plus `uchar red green blue` per vertex; `colors` must match `points` in length.
pub fn write_ply_with_colors(path: &Path, points: &[Point3], colors: &[[u8; 3]]) -> Result<()> {
    if colors.len() != points.len() {
        return Err(PcamError::InvalidOption {
            name: "colors",
            reason: format!("{} colours for {} points", colors.len(), points.len()),
        });
    }
    write_ply_impl(path, points, Some(colors))
}

/// Whether f32 would round `points` by more than a millionth of their bounding box's diagonal.
fn needs_double(points: &[Point3]) -> bool {
    let (lo, hi) = bounds(points);
    let largest = (0..3)
        .map(|a| lo[a].abs().max(hi[a].abs()))
        .fold(0.0, f64::max);
    let extent = (0..3).map(|a| (hi[a] - lo[a]).powi(2)).sum::<f64>().sqrt();
    largest * f64::from(f32::EPSILON) > 1e-6 * extent
}

fn write_ply_impl(path: &Path, points: &[Point3], colors: Option<&[[u8; 3]]>) -> Result<()> {
    check_finite_output(points)?;
    let double = needs_double(points);
    let ty = if double { "double" } else { "float" };
    write_atomically(path, |w| {
        write!(
            w,
            "ply\nformat binary_little_endian 1.0\ncomment written by pcam\nelement vertex {}\nproperty {ty} x\nproperty {ty} y\nproperty {ty} z\n",
            points.len()
        )?;
        if colors.is_some() {
            w.write_all(b"property uchar red\nproperty uchar green\nproperty uchar blue\n")?;
        }
        w.write_all(b"end_header\n")?;
        for (i, p) in points.iter().enumerate() {
            for v in p {
                if double {
                    w.write_all(&v.to_le_bytes())?;
                } else {
                    w.write_all(&(*v as f32).to_le_bytes())?;
                }
            }
            if let Some(c) = colors {
                w.write_all(&c[i])?;
            }
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::tests::{assert_close, malformed_reason, replace_bytes, sample_points, write};
    use crate::io::{PointCloudFormat, parse_point_cloud, read_point_cloud};

    #[derive(Clone, Copy, PartialEq)]
    enum PlyEnc {
        Ascii,
        Le,
        Be,
    }

    /// A PLY with an extra leading property, xyz of type `ty` ("float", "double", "float32",
    /// "float64"), an extra trailing uchar, and a face element after the vertices.
    fn ply_bytes(points: &[Point3], enc: PlyEnc, ty: &str) -> Vec<u8> {
        let fmt = match enc {
            PlyEnc::Ascii => "ascii",
            PlyEnc::Le => "binary_little_endian",
            PlyEnc::Be => "binary_big_endian",
        };
        let mut out = format!(
            "ply\nformat {fmt} 1.0\ncomment test\nelement vertex {}\nproperty int label\nproperty {ty} x\nproperty {ty} y\nproperty {ty} z\nproperty uchar red\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n",
            points.len()
        )
        .into_bytes();
        let double = ty == "double" || ty == "float64";
        for (i, p) in points.iter().enumerate() {
            match enc {
                PlyEnc::Ascii => {
                    out.extend(format!("{} {} {} {} 7\n", i, p[0], p[1], p[2]).bytes());
                }
                PlyEnc::Le | PlyEnc::Be => {
                    let le = enc == PlyEnc::Le;
                    let label = i as i32;
                    out.extend(if le {
                        label.to_le_bytes()
                    } else {
                        label.to_be_bytes()
                    });
                    for v in p {
                        if double {
                            out.extend(if le { v.to_le_bytes() } else { v.to_be_bytes() });
                        } else {
                            let f = *v as f32;
                            out.extend(if le { f.to_le_bytes() } else { f.to_be_bytes() });
                        }
                    }
                    out.push(7);
                }
            }
        }
        match enc {
            PlyEnc::Ascii => out.extend(b"3 0 1 2\n"),
            PlyEnc::Le => {
                out.push(3);
                for k in 0..3i32 {
                    out.extend(k.to_le_bytes());
                }
            }
            PlyEnc::Be => {
                out.push(3);
                for k in 0..3i32 {
                    out.extend(k.to_be_bytes());
                }
            }
        }
        out
    }

    #[test]
    fn ply_variants_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let pts = sample_points();
        for enc in [PlyEnc::Ascii, PlyEnc::Le, PlyEnc::Be] {
            for ty in ["float", "double", "float32", "float64"] {
                let p = write(dir.path(), "a.PLY", &ply_bytes(&pts, enc, ty));
                let got = read_point_cloud(&p).unwrap();
                let tol = if ty.contains("64") || ty == "double" {
                    1e-15
                } else {
                    1e-6
                };
                assert_close(&got, &pts, tol);
            }
        }
        // Our own writer, with and without colours.
        let p = dir.path().join("w.ply");
        write_ply(&p, &pts).unwrap();
        assert_close(&read_point_cloud(&p).unwrap(), &pts, 1e-6);
        let colors: Vec<[u8; 3]> = (0..pts.len()).map(|i| [i as u8, 2, 3]).collect();
        write_ply_with_colors(&p, &pts, &colors).unwrap();
        assert_close(&read_point_cloud(&p).unwrap(), &pts, 1e-6);
        assert!(write_ply_with_colors(&p, &pts, &colors[1..]).is_err());
    }

    #[test]
    fn ply_integer_coordinates_and_leading_elements() {
        let bytes = b"ply\nformat ascii 1.0\nelement camera 1\nproperty float fx\nelement vertex 2\nproperty short x\nproperty short y\nproperty short z\nend_header\n1.5\n1 2 3\n-4 5 6\n";
        assert_eq!(
            parse_point_cloud(bytes, PointCloudFormat::Ply).unwrap(),
            vec![[1.0, 2.0, 3.0], [-4.0, 5.0, 6.0]]
        );
    }

    #[test]
    fn ply_malformed_variants() {
        let dir = tempfile::tempdir().unwrap();
        let pts = sample_points();
        // Truncated binary.
        let full = ply_bytes(&pts, PlyEnc::Le, "float");
        let p = write(dir.path(), "t.ply", &full[..full.len() - 40]);
        let r = malformed_reason(read_point_cloud(&p));
        assert!(r.contains("truncated"), "{r}");
        // Header lies about the count (too many).
        let lied = replace_bytes(&full, b"element vertex 37\n", b"element vertex 3700\n");
        let p = write(dir.path(), "lie.ply", &lied);
        let r = malformed_reason(read_point_cloud(&p));
        assert!(r.contains("3700"), "{r}");
        // Header lies about the type (float declared, double written), vertex-only file.
        let mut bytes = b"ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nend_header\n".to_vec();
        for i in 0..4 {
            for k in 0..3 {
                bytes.extend((i as f64 + k as f64).to_le_bytes());
            }
        }
        let r = malformed_reason(parse_point_cloud(&bytes, PointCloudFormat::Ply));
        assert!(r.contains("more bytes follow"), "{r}");
        // Ascii garbage.
        let bad = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n4 five 6\n";
        let r = malformed_reason(parse_point_cloud(bad, PointCloudFormat::Ply));
        assert!(
            r.contains("reading the vertices: line 9: cannot parse '4 five 6'"),
            "{r}"
        );
        let nan = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n4 nan 6\n";
        let r = malformed_reason(parse_point_cloud(nan, PointCloudFormat::Ply));
        assert!(r.contains("line 9") && r.contains("NaN"), "{r}");
        // Missing property, missing vertex element, not a PLY, bad header line.
        let noz = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n";
        assert!(malformed_reason(parse_point_cloud(noz, PointCloudFormat::Ply)).contains("'z'"));
        let nov = b"ply\nformat ascii 1.0\nelement face 0\nend_header\n";
        assert!(malformed_reason(parse_point_cloud(nov, PointCloudFormat::Ply)).contains("vertex"));
        assert!(parse_point_cloud(b"\x00\x01garbage", PointCloudFormat::Ply).is_err());
        let badhdr = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nwhat is this\nend_header\n";
        assert!(
            malformed_reason(parse_point_cloud(badhdr, PointCloudFormat::Ply))
                .contains("bad header")
        );
        let nohdr_end = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n";
        assert!(parse_point_cloud(nohdr_end, PointCloudFormat::Ply).is_err());
        // Zero vertices, NaN.
        let zero = b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n";
        assert_eq!(
            malformed_reason(parse_point_cloud(zero, PointCloudFormat::Ply)),
            "no points"
        );
        let mut nan = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n".to_vec();
        for v in [1.0f32, 2.0, 3.0, 4.0, f32::NAN, 6.0] {
            nan.extend(v.to_le_bytes());
        }
        let r = malformed_reason(parse_point_cloud(&nan, PointCloudFormat::Ply));
        assert!(r.contains("point 1"), "{r}");
        // Huge declared count with a list element before the vertices: errors, no hang or OOM.
        let huge = b"ply\nformat binary_little_endian 1.0\nelement face 18446744073709551615\nproperty list uchar int vertex_indices\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n\x01\x00\x00\x00\x00";
        assert!(parse_point_cloud(huge, PointCloudFormat::Ply).is_err());
        let huge = b"ply\nformat binary_little_endian 1.0\nelement empty 18446744073709551615\nelement vertex 99999999999\nproperty float x\nproperty float y\nproperty float z\nend_header\n";
        assert!(
            malformed_reason(parse_point_cloud(huge, PointCloudFormat::Ply)).contains("truncated")
        );
    }

    #[test]
    fn clouds_far_from_their_origin_are_written_in_double() {
        let dir = tempfile::tempdir().unwrap();
        let near = sample_points();
        let far: Vec<Point3> = near
            .iter()
            .map(|p| [p[0] + 4.5e5, p[1] + 5.3e6, p[2] + 0.123456789])
            .collect();
        for (name, points, ty) in [("near.ply", &near, "float"), ("far.ply", &far, "double")] {
            let path = dir.path().join(name);
            write_ply(&path, points).unwrap();
            let bytes = std::fs::read(&path).unwrap();
            let header = String::from_utf8_lossy(&bytes[..120]);
            assert!(header.contains(&format!("property {ty} x")), "{header}");
            let back = read_point_cloud(&path).unwrap();
            if ty == "double" {
                assert_eq!(&back, points);
            } else {
                assert_close(&back, points, 1e-6);
            }
        }
    }
}
