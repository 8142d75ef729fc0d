//! Point-cloud files: readers for PLY, XYZ-style text, NPY, PCD, KITTI `.bin`, OFF and OBJ
//! vertices, and atomic writers for PLY, XYZ and NPY.
//!
//! Readers load the whole file, then parse it from memory: an error while opening or reading is
//! [`PcamError::Io`]; anything wrong with the content is [`PcamError::MalformedFile`] (with the
//! reason), or [`PcamError::UnsupportedFormat`] for valid files of a variant pcam does not read.
//! A cloud with no points, or with a NaN/infinite coordinate, is rejected as malformed.

use std::fs::{self, File, OpenOptions};
use std::io::{self, BufWriter, Cursor, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use ply_rs_bw::parser::{ParseError, Parser, Reader};
use ply_rs_bw::ply::{
    ElementDef, Encoding, PropertyAccess, PropertyAccessResult, PropertyType, ScalarType,
};

use crate::Point3;
use crate::error::{PcamError, Result};

/// The point-cloud formats pcam reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PointCloudFormat {
    /// `.ply`: ascii, binary_little_endian or binary_big_endian; `vertex` x, y, z of any scalar type.
    Ply,
    /// `.xyz`, `.txt`, `.pts`, `.csv`: the first three columns of each line, separated by
    /// whitespace or commas; `#` comment lines and blank lines are skipped, as is a first line of
    /// column names or (`.pts`) a first line holding only the point count (which is checked).
    Text,
    /// `.npy`: a 2-D float32/float64 array with at least 3 columns (extra columns ignored).
    Npy,
    /// `.pcd`: ascii or binary, fields x, y, z of TYPE F and SIZE 4 or 8 (other fields skipped).
    Pcd,
    /// `.bin`: KITTI velodyne scans, little-endian float32 × 4 (x, y, z, reflectance) per point.
    KittiBin,
    /// `.off`: the vertices of an OFF mesh (also the ModelNet `OFF<nv> <nf> <ne>` header quirk).
    Off,
    /// `.obj`: the `v` lines of a Wavefront OBJ mesh.
    Obj,
}

impl PointCloudFormat {
    /// The format implied by the file extension (case-insensitive), if any.
    pub fn from_path(path: &Path) -> Option<Self> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        Some(match ext.as_str() {
            "ply" => Self::Ply,
            "xyz" | "txt" | "pts" | "csv" => Self::Text,
            "npy" => Self::Npy,
            "pcd" => Self::Pcd,
            "bin" => Self::KittiBin,
            "off" => Self::Off,
            "obj" => Self::Obj,
            _ => return None,
        })
    }

    /// Short name used in error messages.
    pub fn name(self) -> &'static str {
        match self {
            Self::Ply => "PLY",
            Self::Text => "XYZ text",
            Self::Npy => "NPY",
            Self::Pcd => "PCD",
            Self::KittiBin => "KITTI bin",
            Self::Off => "OFF",
            Self::Obj => "OBJ",
        }
    }
}

const SUPPORTED_EXTENSIONS: &str =
    ".ply, .xyz, .txt, .pts, .csv, .npy, .pcd, .bin (KITTI), .off, .obj";

/// Reads the points of a cloud file, choosing the format from the extension (case-insensitive).
pub fn read_point_cloud(path: &Path) -> Result<Vec<Point3>> {
    read_point_cloud_limited(path, usize::MAX)
}

/// [`read_point_cloud`] with a memory guard: a file that declares (or holds) more than
/// `max_points` points is refused with [`PcamError::TooManyPoints`] before its points are
/// parsed (formats with a count in the header: PLY, PCD, NPY, OFF, `.pts`, KITTI by file size).
pub fn read_point_cloud_limited(path: &Path, max_points: usize) -> Result<Vec<Point3>> {
    check_readable(path)?;
    let Some(format) = PointCloudFormat::from_path(path) else {
        let reason = match path.extension() {
            Some(e) => format!(
                "unknown extension '.{}'; supported: {SUPPORTED_EXTENSIONS}",
                e.to_string_lossy()
            ),
            None => format!("no file extension; supported: {SUPPORTED_EXTENSIONS}"),
        };
        return Err(PcamError::UnsupportedFormat {
            path: path.to_path_buf(),
            reason,
        });
    };
    read_limited_as(path, format, max_points)
}

/// Reads the points of a cloud file in the given format, whatever its extension.
pub fn read_point_cloud_as(path: &Path, format: PointCloudFormat) -> Result<Vec<Point3>> {
    read_limited_as(path, format, usize::MAX)
}

fn read_limited_as(
    path: &Path,
    format: PointCloudFormat,
    max_points: usize,
) -> Result<Vec<Point3>> {
    check_readable(path)?;
    let bytes = fs::read(path).map_err(|e| PcamError::io(path, e))?;
    parse_with_path(&bytes, format, path, max_points)
}

/// Parses an in-memory file (errors name the path `<memory>`).
pub fn parse_point_cloud(bytes: &[u8], format: PointCloudFormat) -> Result<Vec<Point3>> {
    parse_with_path(bytes, format, Path::new("<memory>"), usize::MAX)
}

/// [`parse_point_cloud`] with the memory guard of [`read_point_cloud_limited`].
pub fn parse_point_cloud_limited(
    bytes: &[u8],
    format: PointCloudFormat,
    max_points: usize,
) -> Result<Vec<Point3>> {
    parse_with_path(bytes, format, Path::new("<memory>"), max_points)
}

fn check_readable(path: &Path) -> Result<()> {
    let meta = fs::metadata(path).map_err(|e| PcamError::io(path, e))?;
    if meta.is_dir() {
        return Err(PcamError::io(
            path,
            io::Error::new(
                io::ErrorKind::IsADirectory,
                "is a directory, not a point-cloud file",
            ),
        ));
    }
    Ok(())
}

/// What a format parser reports; the caller adds the path and format name.
#[derive(Debug)]
enum Fail {
    Malformed(String),
    Unsupported(String),
    /// The file declares or holds this many points, more than the caller's limit.
    TooMany(usize),
}

type Parsed = std::result::Result<Vec<Point3>, Fail>;

fn malformed<T>(reason: impl Into<String>) -> std::result::Result<T, Fail> {
    Err(Fail::Malformed(reason.into()))
}

/// The memory guard on a declared point count.
fn check_count(declared: usize, limit: usize) -> std::result::Result<(), Fail> {
    if declared > limit {
        return Err(Fail::TooMany(declared));
    }
    Ok(())
}

/// The memory guard for formats without a count: once `kept` points exceed the limit, the
/// remaining data lines are counted (not parsed) for the message.
fn too_many_lines<'a>(kept: usize, rest: impl Iterator<Item = &'a str>) -> Fail {
    let more = rest
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .count();
    Fail::TooMany(kept + more)
}

fn parse_with_path(
    bytes: &[u8],
    format: PointCloudFormat,
    path: &Path,
    limit: usize,
) -> Result<Vec<Point3>> {
    let parsed = match format {
        PointCloudFormat::Ply => parse_ply(bytes, limit),
        PointCloudFormat::Text => parse_text(bytes, limit),
        PointCloudFormat::Npy => parse_npy(bytes, limit),
        PointCloudFormat::Pcd => parse_pcd(bytes, limit),
        PointCloudFormat::KittiBin => parse_kitti_bin(bytes, limit),
        PointCloudFormat::Off => parse_off(bytes, limit),
        PointCloudFormat::Obj => parse_obj(bytes, limit),
    };
    let points = match parsed {
        Ok(p) => p,
        Err(Fail::Malformed(reason)) => {
            return Err(PcamError::malformed(path, format.name(), reason));
        }
        Err(Fail::Unsupported(reason)) => {
            return Err(PcamError::UnsupportedFormat {
                path: path.to_path_buf(),
                reason: format!("{}: {reason}", format.name()),
            });
        }
        Err(Fail::TooMany(num_points)) => {
            return Err(PcamError::TooManyPoints {
                which: "input",
                num_points,
                limit,
            });
        }
    };
    if points.is_empty() {
        return Err(PcamError::malformed(path, format.name(), "no points"));
    }
    if let Some(i) = points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        let p = points[i];
        return Err(PcamError::malformed(
            path,
            format.name(),
            format!(
                "point {i} has a non-finite coordinate ({}, {}, {})",
                p[0], p[1], p[2]
            ),
        ));
    }
    Ok(points)
}

/// Shortens a token or line for an error message.
fn clip(s: &str) -> String {
    const MAX: usize = 60;
    if s.chars().count() <= MAX {
        s.to_string()
    } else {
        let mut out: String = s.chars().take(MAX).collect();
        out.push('…');
        out
    }
}

// ------------------------------------------------------------------------------------------------
// PLY
// ------------------------------------------------------------------------------------------------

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

fn parse_ply(bytes: &[u8], limit: usize) -> Parsed {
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

// ------------------------------------------------------------------------------------------------
// Text (xyz / txt / pts / csv)
// ------------------------------------------------------------------------------------------------

fn as_text(bytes: &[u8]) -> std::result::Result<&str, Fail> {
    std::str::from_utf8(bytes).map_err(|e| {
        Fail::Malformed(format!(
            "not UTF-8 text (invalid byte at offset {})",
            e.valid_up_to()
        ))
    })
}

fn parse_coord(tok: &str, line: usize) -> std::result::Result<f64, Fail> {
    tok.parse::<f64>().map_err(|_| {
        Fail::Malformed(format!(
            "line {line}: cannot parse '{}' as a number",
            clip(tok)
        ))
    })
}

fn parse_text(bytes: &[u8], limit: usize) -> Parsed {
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

// ------------------------------------------------------------------------------------------------
// NPY
// ------------------------------------------------------------------------------------------------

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

fn read_f(bytes: &[u8], item: usize, le: bool) -> f64 {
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

fn parse_npy(bytes: &[u8], limit: usize) -> Parsed {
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

// ------------------------------------------------------------------------------------------------
// PCD
// ------------------------------------------------------------------------------------------------

fn parse_pcd(bytes: &[u8], limit: usize) -> Parsed {
    let mut fields: Option<Vec<String>> = None;
    let mut sizes: Option<Vec<usize>> = None;
    let mut types: Option<Vec<String>> = None;
    let mut counts: Option<Vec<usize>> = None;
    let mut width: Option<usize> = None;
    let mut height: Option<usize> = None;
    let mut npoints: Option<usize> = None;
    let mut pos = 0usize;
    let mut lineno = 0usize;
    let data_kind = loop {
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
            "FIELDS" | "COLUMNS" => fields = Some(rest.iter().map(|s| s.to_string()).collect()),
            "SIZE" => sizes = Some(nums("SIZE")?),
            "TYPE" => types = Some(rest.iter().map(|s| s.to_ascii_uppercase()).collect()),
            "COUNT" => counts = Some(nums("COUNT")?),
            "WIDTH" => width = Some(one("WIDTH")?),
            "HEIGHT" => height = Some(one("HEIGHT")?),
            "POINTS" => npoints = Some(one("POINTS")?),
            "DATA" => {
                break rest
                    .first()
                    .map(|s| s.to_ascii_lowercase())
                    .unwrap_or_default();
            }
            _ => {
                return malformed(format!(
                    "header line {lineno}: unknown entry '{}'",
                    clip(line)
                ));
            }
        }
    };
    let Some(fields) = fields.filter(|f| !f.is_empty()) else {
        return malformed("the header has no FIELDS line");
    };
    let nf = fields.len();
    let Some(sizes) = sizes else {
        return malformed("the header has no SIZE line");
    };
    let Some(types) = types else {
        return malformed("the header has no TYPE line");
    };
    let counts = counts.unwrap_or_else(|| vec![1; nf]);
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
    let n = match (npoints, width, height) {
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
    check_count(n, limit)?;
    let mut xyz = [0usize; 3];
    for (slot, name) in xyz.iter_mut().zip(["x", "y", "z"]) {
        let Some(k) = fields.iter().position(|f| f == name) else {
            return malformed(format!("no field '{name}'"));
        };
        if types[k] != "F" || !matches!(sizes[k], 4 | 8) || counts[k] != 1 {
            return Err(Fail::Unsupported(format!(
                "field '{name}' is TYPE {} SIZE {} COUNT {}; TYPE F, SIZE 4 or 8, COUNT 1 is needed",
                types[k], sizes[k], counts[k]
            )));
        }
        *slot = k;
    }
    match data_kind.as_str() {
        "ascii" => {
            let mut col = vec![0usize; nf];
            let mut total = 0;
            for k in 0..nf {
                col[k] = total;
                total += counts[k];
            }
            let text = as_text(&bytes[pos..])?;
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
        "binary" => {
            let mut off = vec![0usize; nf];
            let mut rec = 0;
            for k in 0..nf {
                off[k] = rec;
                rec += sizes[k] * counts[k];
            }
            let data = &bytes[pos..];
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
            Ok((0..n)
                .map(|i| {
                    let r = &data[i * rec..];
                    let get = |k: usize| read_f(&r[off[k]..], sizes[k], true);
                    [get(xyz[0]), get(xyz[1]), get(xyz[2])]
                })
                .collect())
        }
        "binary_compressed" => Err(Fail::Unsupported(
            "DATA binary_compressed is not supported; save the cloud as binary or ascii PCD".into(),
        )),
        other => malformed(format!("unknown DATA kind '{}'", clip(other))),
    }
}

// ------------------------------------------------------------------------------------------------
// KITTI .bin, OFF, OBJ
// ------------------------------------------------------------------------------------------------

fn parse_kitti_bin(bytes: &[u8], limit: usize) -> Parsed {
    if !bytes.len().is_multiple_of(16) {
        return malformed(format!(
            "{} bytes is not a multiple of 16 (4 float32 per point: x, y, z, reflectance)",
            bytes.len()
        ));
    }
    check_count(bytes.len() / 16, limit)?;
    Ok(bytes
        .chunks_exact(16)
        .map(|c| {
            let f = |k: usize| f32::from_le_bytes([c[k], c[k + 1], c[k + 2], c[k + 3]]) as f64;
            [f(0), f(4), f(8)]
        })
        .collect())
}

/// Non-empty lines with `#` comments removed, numbered from 1.
fn content_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines().enumerate().filter_map(|(i, l)| {
        let l = l.split('#').next().unwrap_or("").trim();
        (!l.is_empty()).then_some((i + 1, l))
    })
}

fn parse_off(bytes: &[u8], limit: usize) -> Parsed {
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

fn parse_obj(bytes: &[u8], limit: usize) -> Parsed {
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

// ------------------------------------------------------------------------------------------------
// Writers
// ------------------------------------------------------------------------------------------------

static TMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Writes through a temporary file in the destination's directory, then renames it into place,
/// so the destination is either the old file or the complete new one.
fn write_atomically(
    path: &Path,
    write: impl FnOnce(&mut BufWriter<File>) -> io::Result<()>,
) -> Result<()> {
    let Some(name) = path.file_name() else {
        return Err(PcamError::io(
            path,
            io::Error::new(io::ErrorKind::InvalidInput, "the path has no file name"),
        ));
    };
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let (tmp, file) = loop {
        let tmp = dir.join(format!(
            ".{}.{}-{}.tmp",
            name.to_string_lossy(),
            std::process::id(),
            TMP_COUNTER.fetch_add(1, Ordering::Relaxed)
        ));
        match OpenOptions::new().write(true).create_new(true).open(&tmp) {
            Ok(f) => break (tmp, f),
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(PcamError::io(path, e)),
        }
    };
    let result = (|| {
        let mut w = BufWriter::new(file);
        write(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        drop(file);
        fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = fs::remove_file(&tmp);
        return Err(PcamError::io(path, e));
    }
    Ok(())
}

fn check_finite_output(points: &[Point3]) -> Result<()> {
    match points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        Some(index) => Err(PcamError::NonFiniteCoordinate {
            which: "output",
            index,
        }),
        None => Ok(()),
    }
}

/// Writes a binary little-endian PLY with `float x y z` (coordinates rounded to f32, the layout of
/// the project's data files). Atomic: a temporary file is renamed into place.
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

fn write_ply_impl(path: &Path, points: &[Point3], colors: Option<&[[u8; 3]]>) -> Result<()> {
    check_finite_output(points)?;
    write_atomically(path, |w| {
        write!(
            w,
            "ply\nformat binary_little_endian 1.0\ncomment written by pcam\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\n",
            points.len()
        )?;
        if colors.is_some() {
            w.write_all(b"property uchar red\nproperty uchar green\nproperty uchar blue\n")?;
        }
        w.write_all(b"end_header\n")?;
        for (i, p) in points.iter().enumerate() {
            for v in p {
                w.write_all(&(*v as f32).to_le_bytes())?;
            }
            if let Some(c) = colors {
                w.write_all(&c[i])?;
            }
        }
        Ok(())
    })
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

/// Writes an N×3 little-endian float64 C-order `.npy` (format 1.0).
pub fn write_npy(path: &Path, points: &[Point3]) -> Result<()> {
    check_finite_output(points)?;
    write_atomically(path, |w| {
        let dict = format!(
            "{{'descr': '<f8', 'fortran_order': False, 'shape': ({}, 3), }}",
            points.len()
        );
        // magic (6) + version (2) + length (2) + dict + padding + '\n', a multiple of 64.
        let unpadded = 10 + dict.len() + 1;
        let pad = (64 - unpadded % 64) % 64;
        let len = (dict.len() + pad + 1) as u16;
        w.write_all(b"\x93NUMPY\x01\x00")?;
        w.write_all(&len.to_le_bytes())?;
        w.write_all(dict.as_bytes())?;
        w.write_all(&vec![b' '; pad])?;
        w.write_all(b"\n")?;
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
    use super::*;

    fn sample_points() -> Vec<Point3> {
        (0..37)
            .map(|i| {
                let t = i as f64;
                [0.25 * t - 3.0, (t * 0.7).sin() * 2.5, 1e-3 * t * t + 0.125]
            })
            .collect()
    }

    fn assert_close(a: &[Point3], b: &[Point3], tol: f64) {
        assert_eq!(a.len(), b.len());
        for (p, q) in a.iter().zip(b) {
            for k in 0..3 {
                assert!(
                    (p[k] - q[k]).abs() <= tol * (1.0 + p[k].abs()),
                    "{p:?} vs {q:?}"
                );
            }
        }
    }

    fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
        let p = dir.join(name);
        fs::write(&p, bytes).unwrap();
        p
    }

    /// `hay` with the first occurrence of `from` replaced by `to`.
    fn replace_bytes(hay: &[u8], from: &[u8], to: &[u8]) -> Vec<u8> {
        let at = hay
            .windows(from.len())
            .position(|w| w == from)
            .expect("pattern present");
        let mut out = hay[..at].to_vec();
        out.extend(to);
        out.extend(&hay[at + from.len()..]);
        out
    }

    fn malformed_reason(r: Result<Vec<Point3>>) -> String {
        match r {
            Err(PcamError::MalformedFile { reason, .. }) => reason,
            other => panic!("expected MalformedFile, got {other:?}"),
        }
    }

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

    #[test]
    fn kitti_bin_round_trip_and_errors() {
        let pts = sample_points();
        let mut b = Vec::new();
        for p in &pts {
            for v in p {
                b.extend((*v as f32).to_le_bytes());
            }
            b.extend(0.3f32.to_le_bytes());
        }
        let dir = tempfile::tempdir().unwrap();
        let p = write(dir.path(), "000000.bin", &b);
        assert_close(&read_point_cloud(&p).unwrap(), &pts, 1e-6);
        let p = write(dir.path(), "bad.bin", &b[..b.len() - 3]);
        assert!(malformed_reason(read_point_cloud(&p)).contains("multiple of 16"));
        let p = write(dir.path(), "empty.bin", b"");
        assert_eq!(malformed_reason(read_point_cloud(&p)), "no points");
    }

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

    #[test]
    fn file_level_errors() {
        let dir = tempfile::tempdir().unwrap();
        // Missing file, directory (even with a point-cloud extension).
        assert!(matches!(
            read_point_cloud(&dir.path().join("nope.ply")),
            Err(PcamError::Io { .. })
        ));
        assert!(matches!(
            read_point_cloud(dir.path()),
            Err(PcamError::Io { .. })
        ));
        let sub = dir.path().join("cloud.ply");
        fs::create_dir(&sub).unwrap();
        assert!(matches!(read_point_cloud(&sub), Err(PcamError::Io { .. })));
        // Unknown extension, no extension.
        let p = write(dir.path(), "a.las", b"x");
        assert!(matches!(
            read_point_cloud(&p),
            Err(PcamError::UnsupportedFormat { .. })
        ));
        let p = write(dir.path(), "noext", b"x");
        assert!(matches!(
            read_point_cloud(&p),
            Err(PcamError::UnsupportedFormat { .. })
        ));
        // Empty files of every format are malformed, never a panic.
        for ext in ["ply", "xyz", "npy", "pcd", "bin", "off", "obj"] {
            let p = write(dir.path(), &format!("empty.{ext}"), b"");
            assert!(
                matches!(read_point_cloud(&p), Err(PcamError::MalformedFile { .. })),
                "{ext}"
            );
        }
        // Explicit format override.
        let p = write(dir.path(), "points.dat", b"1 2 3\n");
        assert_eq!(
            read_point_cloud_as(&p, PointCloudFormat::Text).unwrap(),
            vec![[1.0, 2.0, 3.0]]
        );
    }

    #[test]
    fn writers_are_atomic_and_checked() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out.ply");
        write_ply(&p, &sample_points()).unwrap();
        // A failed write (non-finite input) leaves the previous file untouched.
        let before = fs::read(&p).unwrap();
        let mut bad = sample_points();
        bad[3][1] = f64::NAN;
        assert!(matches!(
            write_ply(&p, &bad),
            Err(PcamError::NonFiniteCoordinate { index: 3, .. })
        ));
        assert_eq!(fs::read(&p).unwrap(), before);
        // Writing onto a directory fails cleanly and leaves no temporary file behind.
        let sub = dir.path().join("sub.xyz");
        fs::create_dir(&sub).unwrap();
        assert!(matches!(
            write_xyz(&sub, &sample_points()),
            Err(PcamError::Io { .. })
        ));
        assert!(write_npy(&dir.path().join("missing_dir/x.npy"), &sample_points()).is_err());
        let names: Vec<String> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert!(names.iter().all(|n| !n.ends_with(".tmp")), "{names:?}");
    }
}
