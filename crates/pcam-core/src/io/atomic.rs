//! The one way pcam writes an output file: a temporary file in the destination's folder, written
//! whole, synced, given mode 0644, then renamed over the destination. A reader (or a crash) sees
//! the old file or the complete new one, never a part; a failed write leaves the old file and no
//! temporary behind. Every front end (the command, the Python package, both batch runners, the
//! model cache) writes through [`write_file_with`]. A device or a FIFO (`/dev/null`, `/dev/stdout`,
//! a named pipe) is written into as it is, not replaced.

use std::fs::{self, File, OpenOptions};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// The mode of every file pcam writes (readable by all, as results on shared storage must be;
/// temporary files would otherwise stay private).
pub const FILE_MODE: u32 = 0o644;

static COUNTER: AtomicU64 = AtomicU64::new(0);

/// The folder `path` is written into (`.` for a bare file name).
pub fn parent_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// A new hidden file beside `path`: `.NAME.PID-N.tmp`, created exclusively.
fn create_temporary(path: &Path) -> io::Result<(PathBuf, File)> {
    let name = path
        .file_name()
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "the path has no file name"))?;
    let dir = parent_dir(path);
    loop {
        let tmp = dir.join(format!(
            ".{}.{}-{}.tmp",
            name.to_string_lossy(),
            std::process::id(),
            COUNTER.fetch_add(1, Ordering::Relaxed)
        ));
        match OpenOptions::new().write(true).create_new(true).open(&tmp) {
            Ok(file) => return Ok((tmp, file)),
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(e),
        }
    }
}

fn set_mode(file: &File) -> io::Result<()> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        file.set_permissions(fs::Permissions::from_mode(FILE_MODE))?;
    }
    #[cfg(not(unix))]
    let _ = file;
    Ok(())
}

/// Writes `path` whole through `write` (given a buffered writer on the temporary file), then
/// syncs, sets mode 0644 and renames it into place. On any error the temporary file is removed
/// and `path` is left as it was.
pub fn write_file_with(
    path: &Path,
    write: impl FnOnce(&mut dyn Write) -> io::Result<()>,
) -> io::Result<()> {
    write_file_before_rename(path, write, || Ok(()))
}

/// [`write_file_with`], running `before_rename` once the temporary file is complete and synced
/// (a test's hook to stop a writer at the worst moment); its error fails the write.
pub fn write_file_before_rename(
    path: &Path,
    write: impl FnOnce(&mut dyn Write) -> io::Result<()>,
    before_rename: impl FnOnce() -> io::Result<()>,
) -> io::Result<()> {
    if is_special(path) {
        return write_in_place(path, write);
    }
    let (tmp, file) = create_temporary(path)?;
    let result = (|| {
        let mut w = BufWriter::new(file);
        write(&mut w)?;
        let file = w.into_inner().map_err(io::IntoInnerError::into_error)?;
        set_mode(&file)?;
        file.sync_all()?;
        drop(file);
        before_rename()?;
        fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// Whether `path` (followed through links) is a device, a FIFO or a socket: renaming over it
/// would replace `/dev/null` or a pipe with a plain file.
fn is_special(path: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if let Ok(meta) = fs::metadata(path) {
            let t = meta.file_type();
            return t.is_char_device() || t.is_block_device() || t.is_fifo() || t.is_socket();
        }
    }
    let _ = path;
    false
}

/// Writes into a special file as it is: no temporary, no rename (its errors, such as
/// `/dev/full`'s, are the write's).
fn write_in_place(
    path: &Path,
    write: impl FnOnce(&mut dyn Write) -> io::Result<()>,
) -> io::Result<()> {
    let mut w = BufWriter::new(OpenOptions::new().write(true).open(path)?);
    write(&mut w)?;
    w.flush()
}

/// [`write_file_with`] of `bytes`.
pub fn write_file(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_file_with(path, |w| w.write_all(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn writes_whole_files_with_mode_0644_and_no_temporary_left() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.json");
        write_file(&p, b"one\n").unwrap();
        write_file(&p, b"two\n").unwrap();
        assert_eq!(fs::read_to_string(&p).unwrap(), "two\n");
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = fs::metadata(&p).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, FILE_MODE, "{mode:o}");
        }
        assert_eq!(names(dir.path()), ["a.json"]);
    }

    #[cfg(unix)]
    #[test]
    fn special_files_are_written_into_not_replaced() {
        use std::os::unix::fs::FileTypeExt;
        write_file(Path::new("/dev/null"), b"gone\n").unwrap();
        assert!(
            fs::metadata("/dev/null")
                .unwrap()
                .file_type()
                .is_char_device()
        );
        if fs::metadata("/dev/full").is_ok_and(|m| m.file_type().is_char_device()) {
            let err = write_file(Path::new("/dev/full"), b"x").unwrap_err();
            assert!(!err.to_string().is_empty());
            assert!(
                fs::metadata("/dev/full")
                    .unwrap()
                    .file_type()
                    .is_char_device()
            );
        }
    }

    #[test]
    fn a_failed_write_leaves_the_old_file_and_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.json");
        write_file(&p, b"old\n").unwrap();
        let err = write_file_with(&p, |w| {
            w.write_all(b"half")?;
            Err(io::Error::other("boom"))
        })
        .unwrap_err();
        assert_eq!(err.to_string(), "boom");
        assert_eq!(fs::read_to_string(&p).unwrap(), "old\n");
        assert_eq!(names(dir.path()), ["a.json"]);
        // Renaming over a folder fails: the folder stays, the temporary goes.
        let sub = dir.path().join("sub");
        fs::create_dir(&sub).unwrap();
        assert!(write_file(&sub, b"x").is_err());
        assert_eq!(names(dir.path()), ["a.json", "sub"]);
        assert!(write_file(&dir.path().join("no/such/x"), b"x").is_err());
        let hook = write_file_before_rename(
            &p,
            |w| w.write_all(b"new\n"),
            || {
                assert_eq!(
                    names(dir.path()).len(),
                    3,
                    "the temporary is there before the rename"
                );
                Err(io::Error::other("stopped"))
            },
        );
        assert_eq!(hook.unwrap_err().to_string(), "stopped");
        assert_eq!(fs::read_to_string(&p).unwrap(), "old\n");
        assert_eq!(names(dir.path()), ["a.json", "sub"]);
        assert!(write_file(Path::new("/"), b"x").is_err());
    }
}
