//! Output files, all written whole by the core's atomic writer (`pcam_core::io::atomic`).

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use pcam_core::Point3;
use pcam_core::Registration;

/// The folder a file will be written into (`.` for a bare file name).
pub use pcam_core::io::atomic::parent_dir;

/// Writes `path` whole through `write`: the core's atomic writer (temporary file beside it,
/// fsync, mode 0644, rename).
pub fn write_atomic(
    path: &Path,
    write: impl FnOnce(&mut dyn Write) -> std::io::Result<()>,
) -> Result<()> {
    if path.is_dir() {
        bail!("cannot write {}: is a directory", path.display());
    }
    pcam_core::io::atomic::write_file_with(path, write)
        .with_context(|| format!("cannot write {}", path.display()))
}

pub fn write_text(path: &Path, text: &str) -> Result<()> {
    write_atomic(path, |w| w.write_all(text.as_bytes()))
}

/// Fails early (before any computation) when an output cannot be created where asked.
pub fn check_output_path(path: &Path, what: &str) -> Result<()> {
    if path.is_dir() {
        bail!(
            "cannot write the {what} to {}: is a directory",
            path.display()
        );
    }
    let dir = parent_dir(path);
    if !dir.is_dir() {
        bail!(
            "cannot write the {what} to {}: the folder {} does not exist",
            path.display(),
            dir.display()
        );
    }
    Ok(())
}

fn extension(path: &Path) -> String {
    path.extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default()
}

/// Checks the extension of a --transformed path.
pub fn check_cloud_output(path: &Path) -> Result<()> {
    check_output_path(path, "transformed cloud")?;
    match extension(path).as_str() {
        "ply" | "xyz" | "txt" | "npy" => Ok(()),
        other => bail!(
            "cannot write the transformed cloud to {}: unsupported extension '{}' (use .ply, .xyz, .txt or .npy)",
            path.display(),
            other
        ),
    }
}

/// Writes a cloud in the format of its extension (.ply, .xyz/.txt, .npy).
pub fn write_cloud(path: &Path, points: &[Point3]) -> Result<()> {
    match extension(path).as_str() {
        "ply" => pcam_core::io::write_ply(path, points)?,
        "xyz" | "txt" => pcam_core::io::write_xyz(path, points)?,
        "npy" => pcam_core::io::write_npy(path, points)?,
        other => bail!("unsupported point-cloud output extension '{other}'"),
    }
    Ok(())
}

/// Writes the matches: source xyz, matched xyz, raw weight, normalised weight.
/// `.npy`: an N×8 little-endian float64 array; anything else: TSV with a header.
pub fn write_matches(path: &Path, r: &Registration) -> Result<()> {
    let rows = r.source_points.len();
    let row = |i: usize| -> [f64; 8] {
        let s = r.source_points[i];
        let m = r.matched_points[i];
        [
            s[0],
            s[1],
            s[2],
            m[0],
            m[1],
            m[2],
            r.weights_raw[i] as f64,
            r.weights[i],
        ]
    };
    if extension(path) == "npy" {
        write_atomic(path, |w| {
            pcam_core::io::write_npy_header(w, rows, 8)?;
            for i in 0..rows {
                for v in row(i) {
                    w.write_all(&v.to_le_bytes())?;
                }
            }
            Ok(())
        })
    } else {
        write_atomic(path, |w| {
            writeln!(
                w,
                "source_x\tsource_y\tsource_z\tmatched_x\tmatched_y\tmatched_z\tweight_raw\tweight"
            )?;
            for i in 0..rows {
                let v = row(i);
                let cells: Vec<String> = v.iter().map(|x| format!("{x}")).collect();
                writeln!(w, "{}", cells.join("\t"))?;
            }
            Ok(())
        })
    }
}

/// Files written so far by one command, removed again if the command fails later.
#[derive(Default)]
pub struct Written(Vec<PathBuf>);

impl Written {
    pub fn push(&mut self, p: &Path) {
        self.0.push(p.to_path_buf());
    }
    pub fn remove_all(&mut self) {
        for p in self.0.drain(..) {
            let _ = std::fs::remove_file(p);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.json");
        write_text(&p, "one\n").unwrap();
        write_text(&p, "two\n").unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "two\n");
        let err = write_atomic(&p, |_| Err(std::io::Error::other("boom"))).unwrap_err();
        assert!(format!("{err:#}").contains("boom"));
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "two\n");
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1, "{names:?}");
        assert!(write_text(dir.path(), "x").is_err());
        assert!(check_output_path(&dir.path().join("no/such/x.json"), "result").is_err());
    }
}
