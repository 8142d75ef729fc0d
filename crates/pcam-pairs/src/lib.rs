//! Pair lists and ground-truth files: pair TSVs, 3DMatch `gt.log`, KITTI poses. Shared by the
//! `pcam` command (`batch`, `eval`) and the Python package (`python -m pcam batch`).

mod error;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::error::{Context, bail};
pub use crate::error::{PairsError, Result};
use nalgebra::Matrix4;

pub type Mat4 = [[f64; 4]; 4];

/// One pair of a pair list.
#[derive(Clone, Debug, PartialEq)]
pub struct PairSpec {
    pub name: String,
    pub source: PathBuf,
    pub target: PathBuf,
    pub gt: Option<Mat4>,
}

/// Parses 16 numbers (row-major 4×4 target_from_source) and checks that they form a rigid motion.
pub fn parse_matrix16(text: &str) -> Result<Mat4> {
    let values: Vec<f64> = text
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.parse::<f64>()
                .with_context(|| format!("cannot parse '{t}' as a number"))
        })
        .collect::<Result<_>>()?;
    if values.len() != 16 {
        bail!(
            "expected 16 numbers (a row-major 4x4 matrix), got {}",
            values.len()
        );
    }
    let mut m = [[0.0; 4]; 4];
    for (k, v) in values.into_iter().enumerate() {
        m[k / 4][k % 4] = v;
    }
    check_rigid(&m)?;
    Ok(m)
}

/// The folder of `path` ("." for a bare file name).
fn parent_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

pub fn check_rigid(m: &Mat4) -> Result<()> {
    pcam_core::metrics::isometry_from_matrix(m)?;
    Ok(())
}

/// A file name reduced to `[A-Za-z0-9._-]`.
pub fn sanitize_name(s: &str) -> String {
    let out: String = s
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-') {
                c
            } else {
                '_'
            }
        })
        .collect();
    let out = out.trim_start_matches('.').to_string();
    if out.is_empty() { "pair".into() } else { out }
}

fn stem(p: &Path) -> String {
    p.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// The default name of a pair: `<source stem>__<target stem>`.
pub fn default_name(source: &Path, target: &Path) -> String {
    format!("{}__{}", stem(source), stem(target))
}

/// Makes names unique (and distinct from the batch's own files) by appending `-2`, `-3`, ….
fn dedupe(pairs: &mut [PairSpec]) {
    let mut seen: HashMap<String, usize> = HashMap::new();
    for p in pairs.iter_mut() {
        let mut name = sanitize_name(&p.name);
        if matches!(name.as_str(), "summary" | "eval") {
            name.push_str("_pair");
        }
        let base = name.clone();
        let mut k = 1;
        while seen.contains_key(&name) {
            k += 1;
            name = format!("{base}-{k}");
        }
        seen.insert(name.clone(), 1);
        p.name = name;
    }
}

fn resolve(base: &Path, p: &str) -> PathBuf {
    let p = PathBuf::from(p);
    if p.is_absolute() { p } else { base.join(p) }
}

/// Whether a file looks like a 3DMatch gt.log: `.log`, or a first data line of three integers.
pub fn looks_like_gt_log(path: &Path, text: &str) -> bool {
    if path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("log"))
    {
        return true;
    }
    text.lines()
        .map(str::trim)
        .find(|l| !l.is_empty() && !l.starts_with('#'))
        .is_some_and(|l| {
            let t: Vec<&str> = l.split_whitespace().collect();
            t.len() == 3 && t.iter().all(|x| x.parse::<i64>().is_ok())
        })
}

/// Reads a pair list: a TSV or a 3DMatch gt.log (`fragments`: the cloud_bin_*.ply folder).
pub fn read_pairs(path: &Path, fragments: Option<&Path>) -> Result<Vec<PairSpec>> {
    let text = std::fs::read_to_string(path).map_err(|cause| PairsError::Read {
        path: path.to_path_buf(),
        cause,
    })?;
    // Absolute, so that the records name the clouds whatever the working folder.
    let base = parent_dir(path);
    let base = std::path::absolute(&base).unwrap_or(base);
    let mut pairs = if looks_like_gt_log(path, &text) {
        let frag = fragments.map(Path::to_path_buf).unwrap_or(base);
        parse_gt_log(&text)
            .with_context(|| format!("malformed gt.log {}", path.display()))?
            .into_iter()
            .map(|e| {
                let source = frag.join(format!("cloud_bin_{}.ply", e.j));
                let target = frag.join(format!("cloud_bin_{}.ply", e.i));
                PairSpec {
                    name: default_name(&source, &target),
                    source,
                    target,
                    gt: Some(e.t),
                }
            })
            .collect()
    } else {
        if fragments.is_some() {
            bail!("--fragments applies to a 3DMatch gt.log, not to a TSV pair list");
        }
        parse_pair_tsv(&text, &base)
            .with_context(|| format!("malformed pair list {}", path.display()))?
    };
    if pairs.is_empty() {
        bail!("the pair list {} has no pairs", path.display());
    }
    dedupe(&mut pairs);
    Ok(pairs)
}

/// Column indices of a TSV header.
struct Header {
    name: Option<usize>,
    source: Option<usize>,
    target: Option<usize>,
    gt: Option<usize>,
}

fn parse_header(line: &str) -> Header {
    let cols: Vec<String> = line
        .split('\t')
        .map(|c| c.trim().to_ascii_lowercase())
        .collect();
    let find = |names: &[&str]| cols.iter().position(|c| names.contains(&c.as_str()));
    Header {
        name: find(&["name", "pair"]),
        source: find(&["source", "src"]),
        target: find(&["target", "tgt"]),
        gt: find(&["gt", "t_src_to_tgt_rowmajor_16", "target_from_source"]),
    }
}

/// Data lines of a TSV: skips blank and `#` lines; yields (1-based line number, line).
fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim_end_matches('\r')))
        .filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'))
}

fn cell<'a>(cells: &[&'a str], idx: usize, line: usize, what: &str) -> Result<&'a str> {
    match cells.get(idx).map(|c| c.trim()) {
        Some(c) if !c.is_empty() => Ok(c),
        _ => bail!("line {line}: no {what} (expected a tab-separated row)"),
    }
}

pub fn parse_pair_tsv(text: &str, base: &Path) -> Result<Vec<PairSpec>> {
    let mut lines = data_lines(text);
    let Some((_, header_line)) = lines.next() else {
        bail!("the file is empty");
    };
    let h = parse_header(header_line);
    let (Some(si), Some(ti)) = (h.source, h.target) else {
        bail!(
            "the header must be tab-separated and name at least 'source' and 'target' columns, got '{}'",
            header_line.trim()
        );
    };
    let mut out = Vec::new();
    for (line, l) in lines {
        let cells: Vec<&str> = l.split('\t').collect();
        let source = resolve(base, cell(&cells, si, line, "source")?);
        let target = resolve(base, cell(&cells, ti, line, "target")?);
        let gt = match h.gt {
            Some(gi) => match cells.get(gi).map(|c| c.trim()).filter(|c| !c.is_empty()) {
                Some(c) => Some(parse_matrix16(c).with_context(|| format!("line {line}: bad gt"))?),
                None => None,
            },
            None => None,
        };
        let name = match h
            .name
            .and_then(|ni| cells.get(ni))
            .map(|c| c.trim())
            .filter(|c| !c.is_empty())
        {
            Some(n) => n.to_string(),
            None => default_name(&source, &target),
        };
        out.push(PairSpec {
            name,
            source,
            target,
            gt,
        });
    }
    Ok(out)
}

/// One gt.log entry: `i j N` and T with `P_i ≈ T · P_j`.
#[derive(Clone, Debug, PartialEq)]
pub struct GtLogEntry {
    pub i: u64,
    pub j: u64,
    pub n: u64,
    pub t: Mat4,
}

pub fn parse_gt_log(text: &str) -> Result<Vec<GtLogEntry>> {
    let lines: Vec<(usize, &str)> = text
        .lines()
        .enumerate()
        .map(|(k, l)| (k + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
        .collect();
    let mut out = Vec::new();
    let mut k = 0;
    while k < lines.len() {
        let (ln, head) = lines[k];
        let ints: Vec<u64> = head
            .split_whitespace()
            .map(|t| t.parse::<u64>())
            .collect::<Result<_, _>>()
            .map_err(|_| {
                PairsError::Malformed(format!(
                    "line {ln}: expected 'i j N' (three integers), got '{head}'"
                ))
            })?;
        if ints.len() != 3 {
            bail!("line {ln}: expected 'i j N' (three integers), got '{head}'");
        }
        if k + 4 >= lines.len() {
            bail!("line {ln}: the entry is truncated (a 4x4 matrix must follow)");
        }
        let mut rows = String::new();
        for r in 1..=4 {
            let (rl, row) = lines[k + r];
            if row.split_whitespace().count() != 4 {
                bail!("line {rl}: expected 4 numbers of the matrix, got '{row}'");
            }
            rows.push_str(row);
            rows.push(' ');
        }
        let t = parse_matrix16(&rows).with_context(|| format!("entry at line {ln}"))?;
        out.push(GtLogEntry {
            i: ints[0],
            j: ints[1],
            n: ints[2],
            t,
        });
        k += 5;
    }
    Ok(out)
}

/// The frame / fragment number of a cloud file: the last run of digits in its stem
/// (`cloud_bin_12.ply` → 12, `000123.bin` → 123).
pub fn trailing_index(path: &str) -> Option<u64> {
    let stem = stem(Path::new(path));
    let digits: String = stem
        .chars()
        .rev()
        .skip_while(|c| !c.is_ascii_digit())
        .take_while(|c| c.is_ascii_digit())
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect();
    digits.parse().ok()
}

/// KITTI odometry poses: one line of 12 numbers (row-major 3×4 `T_world_from_frame`) per frame.
pub fn parse_kitti_poses(text: &str) -> Result<Vec<Matrix4<f64>>> {
    let mut out = Vec::new();
    for (k, l) in text.lines().enumerate() {
        let l = l.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let v: Vec<f64> = l
            .split_whitespace()
            .map(|t| t.parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|_| {
                PairsError::Malformed(format!("line {}: cannot parse the pose numbers", k + 1))
            })?;
        if v.len() != 12 {
            bail!(
                "line {}: expected 12 numbers (a row-major 3x4 pose), got {}",
                k + 1,
                v.len()
            );
        }
        let mut m = Matrix4::identity();
        for r in 0..3 {
            for c in 0..4 {
                m[(r, c)] = v[r * 4 + c];
            }
        }
        out.push(m);
    }
    if out.is_empty() {
        bail!("no poses");
    }
    Ok(out)
}

/// Whether every data line holds exactly 12 numbers (a KITTI poses file).
pub fn looks_like_kitti_poses(text: &str) -> bool {
    let mut any = false;
    for l in text.lines().map(str::trim).filter(|l| !l.is_empty()) {
        let t: Vec<&str> = l.split_whitespace().collect();
        if t.len() != 12 || t.iter().any(|x| x.parse::<f64>().is_err()) {
            return false;
        }
        any = true;
    }
    any
}

/// The velodyne-to-camera calibration: the `Tr:` line of a KITTI calib file, or 12 bare numbers.
pub fn parse_kitti_calib(text: &str) -> Result<Matrix4<f64>> {
    let line = text
        .lines()
        .map(str::trim)
        .find(|l| l.starts_with("Tr:") || l.starts_with("Tr_velo_to_cam:"))
        .map(|l| l.split_once(':').map(|x| x.1).unwrap_or(""))
        .or_else(|| text.lines().map(str::trim).find(|l| !l.is_empty()))
        .unwrap_or("");
    let v: Vec<f64> = line
        .split_whitespace()
        .map(|t| t.parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| PairsError::Malformed("cannot parse the Tr line".into()))?;
    if v.len() != 12 {
        bail!("expected a 'Tr:' line of 12 numbers, got {}", v.len());
    }
    let mut m = Matrix4::identity();
    for r in 0..3 {
        for c in 0..4 {
            m[(r, c)] = v[r * 4 + c];
        }
    }
    Ok(m)
}

pub fn to_array(m: &Matrix4<f64>) -> Mat4 {
    let mut out = [[0.0; 4]; 4];
    for (r, row) in out.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = m[(r, c)];
        }
    }
    out
}

/// The rigid inverse of a `[R t; 0 1]` matrix.
pub fn rigid_inverse(m: &Matrix4<f64>) -> Matrix4<f64> {
    let r = m.fixed_view::<3, 3>(0, 0).into_owned();
    let t = m.fixed_view::<3, 1>(0, 3).into_owned();
    let rt = r.transpose();
    let mut out = Matrix4::identity();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&rt);
    out.fixed_view_mut::<3, 1>(0, 3).copy_from(&(-rt * t));
    out
}

/// A KITTI pair list: `source_frame target_frame` per line, or a tab-separated table with a
/// header naming `source` and `target` (frame numbers or file names) and optionally `name`.
pub fn parse_kitti_pairs(text: &str) -> Result<Vec<(Option<String>, u64, u64)>> {
    let mut lines = data_lines(text).peekable();
    let Some(&(_, first)) = lines.peek() else {
        bail!("the pair list is empty");
    };
    let frame = |s: &str, line: usize| -> Result<u64> {
        s.trim()
            .parse::<u64>()
            .ok()
            .or_else(|| trailing_index(s.trim()))
            .ok_or_else(|| {
                PairsError::Malformed(format!("line {line}: '{s}' is not a frame number"))
            })
    };
    let first_tokens: Vec<&str> = first.split_whitespace().collect();
    let numeric_first = first_tokens.len() >= 2
        && first_tokens
            .iter()
            .take(2)
            .all(|t| t.parse::<u64>().is_ok());
    let mut out = Vec::new();
    if numeric_first {
        for (line, l) in lines {
            let t: Vec<&str> = l.split_whitespace().collect();
            if t.len() < 2 {
                bail!("line {line}: expected 'source_frame target_frame'");
            }
            out.push((None, frame(t[0], line)?, frame(t[1], line)?));
        }
    } else {
        let h = parse_header(first);
        lines.next();
        let (Some(si), Some(ti)) = (h.source, h.target) else {
            bail!("the header must name 'source' and 'target' columns");
        };
        for (line, l) in lines {
            let cells: Vec<&str> = l.split('\t').collect();
            let name = h
                .name
                .and_then(|n| cells.get(n))
                .map(|c| sanitize_name(c.trim()));
            out.push((
                name,
                frame(cell(&cells, si, line, "source")?, line)?,
                frame(cell(&cells, ti, line, "target")?, line)?,
            ));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    const T1: &str = "0.826350588 0.00413668099 -0.56314083 0.0368384619 -0.0106003762 0.999910111 -0.00820987873 -0.000257167502 0.563056248 0.0127537427 0.826320158 0.0383210192 0 0 0 1";

    #[test]
    fn gt_log_entries_and_pairs() {
        let text = "0 1 3\n 1 0 0 0.5\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\n2 5 3\n1 0 0 0\n0 0 -1 0\n0 1 0 1\n0 0 0 1\n";
        let e = parse_gt_log(text).unwrap();
        assert_eq!(e.len(), 2);
        assert_eq!((e[0].i, e[0].j, e[0].n), (0, 1, 3));
        assert_eq!(e[0].t[0][3], 0.5);
        assert_eq!(e[1].t[1][2], -1.0);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("gt.log");
        std::fs::write(&p, text).unwrap();
        let pairs = read_pairs(&p, None).unwrap();
        assert_eq!(pairs[1].source, dir.path().join("cloud_bin_5.ply"));
        assert_eq!(pairs[1].target, dir.path().join("cloud_bin_2.ply"));
        assert_eq!(pairs[1].name, "cloud_bin_5__cloud_bin_2");
        assert_eq!(pairs[1].gt, Some(e[1].t));
        let frag = Path::new("/data/frags");
        assert_eq!(
            read_pairs(&p, Some(frag)).unwrap()[0].source,
            frag.join("cloud_bin_1.ply")
        );
        // Truncated and malformed entries.
        assert!(parse_gt_log("0 1 3\n1 0 0 0\n0 1 0 0\n").is_err());
        assert!(parse_gt_log("0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n").is_err());
        assert!(parse_gt_log("0 1 3\n2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n").is_err());
        assert!(parse_gt_log("0 1 3\n1 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n0 0 0 1\n").is_err());
    }

    #[test]
    fn tsv_pairs() {
        let base = Path::new("/base");
        let text = format!(
            "# comment\nname\tsource\ttarget\tgt\na\tx.ply\t/abs/y.ply\t{T1}\n\tp/q.ply\tr.ply\t\n"
        );
        let p = parse_pair_tsv(&text, base).unwrap();
        assert_eq!(p.len(), 2);
        assert_eq!(p[0].name, "a");
        assert_eq!(p[0].source, base.join("x.ply"));
        assert_eq!(p[0].target, PathBuf::from("/abs/y.ply"));
        assert!(p[0].gt.is_some());
        assert_eq!(p[1].name, "q__r");
        assert_eq!(p[1].gt, None);
        let bad = "source\ttarget\tgt\nx\ty\t1 2 3\n";
        assert!(format!("{:#}", parse_pair_tsv(bad, base).unwrap_err()).contains("16 numbers"));
        assert!(parse_pair_tsv("a b c\nx y z\n", base).is_err());
        let mut dup = vec![
            PairSpec {
                name: "a/b".into(),
                source: "s".into(),
                target: "t".into(),
                gt: None,
            },
            PairSpec {
                name: "a_b".into(),
                source: "s".into(),
                target: "t".into(),
                gt: None,
            },
            PairSpec {
                name: "summary".into(),
                source: "s".into(),
                target: "t".into(),
                gt: None,
            },
        ];
        dedupe(&mut dup);
        assert_eq!(dup[0].name, "a_b");
        assert_eq!(dup[1].name, "a_b-2");
        assert_eq!(dup[2].name, "summary_pair");
    }

    #[test]
    fn kitti_helpers() {
        assert_eq!(trailing_index("/x/000123.bin"), Some(123));
        assert_eq!(trailing_index("cloud_bin_7.ply"), Some(7));
        assert_eq!(trailing_index("abc.ply"), None);
        let poses = "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 2 0 1 0 0 0 0 1 0\n";
        assert!(looks_like_kitti_poses(poses));
        let p = parse_kitti_poses(poses).unwrap();
        let t = rigid_inverse(&p[1]) * p[0];
        assert_eq!(t[(0, 3)], -2.0);
        assert_eq!(
            parse_kitti_pairs("0 1\n5 9\n").unwrap(),
            vec![(None, 0, 1), (None, 5, 9)]
        );
        let tsv = "name\tsource\ttarget\np\t000003.bin\t7\n";
        assert_eq!(
            parse_kitti_pairs(tsv).unwrap(),
            vec![(Some("p".into()), 3, 7)]
        );
        let calib = "P0: 1 2 3\nTr: 1 0 0 0.1 0 1 0 0 0 0 1 0\n";
        assert_eq!(parse_kitti_calib(calib).unwrap()[(0, 3)], 0.1);
    }
}
