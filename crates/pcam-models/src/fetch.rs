//! `pcam models fetch`: the release archive downloaded once (a broken transfer resumes with an
//! HTTP range request and is retried), the asked-for checkpoints extracted, converted and stored in
//! the cache. A local path (or `file://` URL) in place of the URL skips the download.

use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::archive::entry_names;
use crate::cache::{self, Cache};
use crate::catalog::{RELEASE_URL, Released};
use crate::convert::{self, Config};
use crate::error::{ModelsError, Result};

/// Attempts per download (the first and the retries); each resumes where the last stopped.
pub const DOWNLOAD_ATTEMPTS: usize = 4;

/// Progress of a long step, shown by the front end (a progress bar, or nothing).
pub trait Progress {
    /// A new step: what it is, and its size in bytes when known.
    fn start(&self, what: &str, total: Option<u64>);
    /// Bytes done so far in the current step.
    fn position(&self, done: u64);
    /// A line for the user (a retry, a file written).
    fn note(&self, message: &str);
    fn finish(&self);
}

/// No progress shown.
pub struct Silent;

impl Progress for Silent {
    fn start(&self, _: &str, _: Option<u64>) {}
    fn position(&self, _: u64) {}
    fn note(&self, _: &str) {}
    fn finish(&self) {}
}

/// The archive's URL: `PCAM_RELEASE_URL`, else the authors' release.
pub fn release_url() -> String {
    std::env::var("PCAM_RELEASE_URL")
        .ok()
        .filter(|v| !v.trim().is_empty())
        .unwrap_or_else(|| RELEASE_URL.to_string())
}

/// One model written to the cache.
#[derive(Clone, Debug)]
pub struct Fetched {
    pub name: &'static str,
    pub path: PathBuf,
    pub archive_sha256: String,
    pub checkpoint_sha256: String,
}

/// Fetches `models` from the archive at `url` (http(s), `file://` or a local path) into the cache.
/// Models already in the cache are converted again (the archive may be newer) only if
/// `overwrite`; otherwise they are skipped.
pub fn fetch(
    cache: &Cache,
    models: &[&'static Released],
    url: &str,
    overwrite: bool,
    progress: &dyn Progress,
) -> Result<Vec<Fetched>> {
    let mut todo = Vec::new();
    let mut done = Vec::new();
    for &m in models {
        let path = cache.path_of(m);
        if path.is_file() && !overwrite {
            progress.note(&format!(
                "{}: already in the cache ({})",
                m.name,
                path.display()
            ));
            continue;
        }
        todo.push(m);
    }
    if todo.is_empty() {
        return Ok(done);
    }
    let name_for_errors = if todo.len() == 1 { todo[0].name } else { "all" };
    let archive = obtain_archive(cache, url, name_for_errors, progress)?;
    progress.start("checking the archive", None);
    let archive_sha256 = sha256_of_file(&archive)?;
    progress.finish();
    let file = File::open(&archive).map_err(|e| ModelsError::io(&archive, e))?;
    let mut zip = match zip::ZipArchive::new(std::io::BufReader::new(file)) {
        Ok(z) => z,
        Err(e) => {
            if is_download(url) {
                // A corrupt download is useless for resuming: start afresh next time.
                let _ = std::fs::remove_file(&archive);
            }
            return Err(ModelsError::Archive {
                path: archive,
                reason: e.to_string(),
            });
        }
    };
    let zip = &mut zip;
    let scratch = cache.downloads_dir();
    std::fs::create_dir_all(&scratch).map_err(|e| ModelsError::io(&scratch, e))?;
    for m in todo {
        let wanted = m.checkpoint_entry();
        let entry_name = entry_names(zip)
            .into_iter()
            .find(|n| n == &wanted || n.ends_with(&format!("/{wanted}")))
            .ok_or_else(|| ModelsError::MissingCheckpoint {
                archive: archive.clone(),
                name: m.name.to_string(),
                entry: wanted.clone(),
            })?;
        progress.start(&format!("converting {}", m.name), None);
        let mut tmp = tempfile::Builder::new()
            .prefix(".checkpoint-")
            .suffix(".pth")
            .tempfile_in(&scratch)
            .map_err(|e| ModelsError::io(&scratch, e))?;
        {
            let mut entry = zip.by_name(&entry_name).map_err(|e| ModelsError::Archive {
                path: archive.clone(),
                reason: format!("{entry_name}: {e}"),
            })?;
            std::io::copy(&mut entry, tmp.as_file_mut()).map_err(|e| ModelsError::Archive {
                path: archive.clone(),
                reason: format!("{entry_name}: {e}"),
            })?;
        }
        let converted = convert::convert_checkpoint(
            tmp.path(),
            Config::Released(m),
            &format!("{}!{entry_name}", archive.display()),
            &[("pcam_archive_sha256", archive_sha256.clone())],
        )
        .map_err(|e| match e {
            // Name the entry, not the temporary file.
            ModelsError::Checkpoint { reason, .. } => ModelsError::Checkpoint {
                path: PathBuf::from(format!("{}!{entry_name}", archive.display())),
                reason,
            },
            ModelsError::DisallowedGlobal { global, .. } => ModelsError::DisallowedGlobal {
                path: PathBuf::from(format!("{}!{entry_name}", archive.display())),
                global,
            },
            other => other,
        })?;
        let path = cache.path_of(m);
        cache::write_atomic(&path, &converted.bytes)?;
        progress.finish();
        done.push(Fetched {
            name: m.name,
            path,
            archive_sha256: archive_sha256.clone(),
            checkpoint_sha256: converted.checkpoint_sha256,
        });
    }
    Ok(done)
}

fn sha256_of_file(path: &Path) -> Result<String> {
    use sha2::{Digest, Sha256};
    let mut file = File::open(path).map_err(|e| ModelsError::io(path, e))?;
    let mut hasher = Sha256::new();
    std::io::copy(&mut file, &mut hasher).map_err(|e| ModelsError::io(path, e))?;
    Ok(convert::hex(&hasher.finalize()))
}

fn is_download(url: &str) -> bool {
    url.starts_with("http://") || url.starts_with("https://")
}

/// The archive as a local file: the path itself, or the download's destination in the cache.
fn obtain_archive(
    cache: &Cache,
    url: &str,
    name: &str,
    progress: &dyn Progress,
) -> Result<PathBuf> {
    if let Some(path) = url.strip_prefix("file://") {
        return local_archive(Path::new(path));
    }
    if !is_download(url) {
        return local_archive(Path::new(url));
    }
    let file_name = url
        .rsplit('/')
        .next()
        .filter(|s| !s.is_empty() && !s.contains(['?', '#']))
        .unwrap_or("trained_models.zip");
    let dest = cache.downloads_dir().join(file_name);
    download(url, &dest, name, progress)?;
    Ok(dest)
}

fn local_archive(path: &Path) -> Result<PathBuf> {
    if path.is_file() {
        Ok(path.to_path_buf())
    } else {
        Err(ModelsError::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such archive"),
        ))
    }
}

/// Downloads `url` to `dest` through `dest.part`, resuming and retrying a broken transfer. A
/// finished download is reused without asking the server again.
pub fn download(url: &str, dest: &Path, name: &str, progress: &dyn Progress) -> Result<()> {
    if dest.is_file() {
        progress.note(&format!("using the downloaded archive {}", dest.display()));
        return Ok(());
    }
    let part = dest.with_extension(format!(
        "{}.part",
        dest.extension().and_then(|e| e.to_str()).unwrap_or("")
    ));
    // ring rather than rustls' aws-lc-rs default: no cmake and a C build of minutes. Deprecated
    // only for lacking post-quantum key exchange.
    #[allow(deprecated)]
    let _ = rustls::crypto::ring::default_provider().install_default();
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_connect(Some(Duration::from_secs(20)))
        .timeout_per_read(Some(Duration::from_secs(60)))
        .build()
        .into();
    let fail = |reason: String| ModelsError::Download {
        url: url.to_string(),
        reason,
        default_url: RELEASE_URL.to_string(),
        name: name.to_string(),
    };
    let mut last_error = String::new();
    for attempt in 0..DOWNLOAD_ATTEMPTS {
        if attempt > 0 {
            progress.note(&format!(
                "download broken ({last_error}); retrying ({attempt}/{})",
                DOWNLOAD_ATTEMPTS - 1
            ));
            std::thread::sleep(Duration::from_millis(250 << attempt));
        }
        match attempt_download(&agent, url, &part, progress) {
            Ok(()) => {
                std::fs::rename(&part, dest).map_err(|e| ModelsError::io(dest, e))?;
                return Ok(());
            }
            Err(Attempt::Fatal(reason)) => return Err(fail(reason)),
            Err(Attempt::Retry(reason)) => last_error = reason,
        }
    }
    let kept = std::fs::metadata(&part).map(|m| m.len()).unwrap_or(0);
    if kept == 0 {
        let _ = std::fs::remove_file(&part);
    }
    Err(fail(if kept > 0 {
        format!(
            "{last_error} after {DOWNLOAD_ATTEMPTS} attempts (the {kept} bytes received are kept in {} and the next run resumes from there)",
            part.display()
        )
    } else {
        format!("{last_error} after {DOWNLOAD_ATTEMPTS} attempts")
    }))
}

enum Attempt {
    Retry(String),
    Fatal(String),
}

fn attempt_download(
    agent: &ureq::Agent,
    url: &str,
    part: &Path,
    progress: &dyn Progress,
) -> std::result::Result<(), Attempt> {
    let have = std::fs::metadata(part).map(|m| m.len()).unwrap_or(0);
    let mut request = agent.get(url);
    if have > 0 {
        request = request.header("Range", format!("bytes={have}-"));
    }
    let response = match request.call() {
        Ok(r) => r,
        // No route, refused, unknown host before any byte arrived: offline, say so at once.
        // After a broken transfer the same errors are worth a retry.
        Err(e) if have == 0 => return Err(Attempt::Fatal(e.to_string())),
        Err(e) => return Err(Attempt::Retry(e.to_string())),
    };
    let status = response.status().as_u16();
    let header = |name: &str| {
        response
            .headers()
            .get(name)
            .and_then(|v| v.to_str().ok())
            .map(str::to_string)
    };
    let length: Option<u64> = header("content-length").and_then(|v| v.trim().parse().ok());
    let (start, total) = match status {
        200 => (0, length),
        206 => {
            // Content-Range: bytes START-END/TOTAL
            let range = header("content-range").unwrap_or_default();
            let start: Option<u64> = range
                .strip_prefix("bytes ")
                .and_then(|r| r.split('-').next())
                .and_then(|s| s.trim().parse().ok());
            if start != Some(have) {
                return Err(Attempt::Retry(format!(
                    "the server resumed at '{range}', not at byte {have}"
                )));
            }
            let total = range
                .rsplit('/')
                .next()
                .and_then(|t| t.trim().parse().ok())
                .or(length.map(|l| l + have));
            (have, total)
        }
        416 if have > 0 => {
            // The part file is complete already, or the server changed: start afresh.
            let _ = std::fs::remove_file(part);
            return Err(Attempt::Retry("the server refused to resume".into()));
        }
        500..=599 => return Err(Attempt::Retry(format!("HTTP {status}"))),
        _ => return Err(Attempt::Fatal(format!("HTTP {status}"))),
    };
    if let Some(dir) = part.parent() {
        std::fs::create_dir_all(dir)
            .map_err(|e| Attempt::Fatal(format!("{}: {e}", dir.display())))?;
    }
    let mut file = if start == 0 {
        File::create(part)
    } else {
        OpenOptions::new().append(true).open(part)
    }
    .map_err(|e| Attempt::Fatal(format!("{}: {e}", part.display())))?;
    progress.start("downloading the release archive", total);
    let mut reader = response.into_body().into_reader();
    let mut buf = vec![0u8; 1 << 16];
    let mut done = start;
    progress.position(done);
    loop {
        let n = match reader.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) => {
                let _ = file.flush();
                progress.finish();
                return Err(Attempt::Retry(e.to_string()));
            }
        };
        file.write_all(&buf[..n])
            .map_err(|e| Attempt::Fatal(format!("{}: {e}", part.display())))?;
        done += n as u64;
        progress.position(done);
    }
    file.sync_all()
        .map_err(|e| Attempt::Fatal(format!("{}: {e}", part.display())))?;
    progress.finish();
    if let Some(t) = total
        && done < t
    {
        return Err(Attempt::Retry(format!(
            "the connection closed at byte {done} of {t}"
        )));
    }
    Ok(())
}
