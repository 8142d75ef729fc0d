//! The `pcam` command as a library: register point clouds with PCAM, run batches of pairs, and
//! evaluate them. [`run`] is the whole command (the `pcam` binary calls it, and so does
//! `python -m pcam`, through the Python extension), from the arguments to the exit code.
//!
//! Errors are printed as one `error: …` line on stderr with a non-zero exit code; a panic is
//! reported the same way by the panic hook ([`install_panic_hook`]), as a last resort.

mod batch;
mod cli;
mod eval;
mod model;
mod models;
mod output;
mod pipeline;
mod plot;
mod register;

use std::ffi::OsString;
use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};

use clap::{CommandFactory, FromArgMatches};

static QUIET: AtomicBool = AtomicBool::new(false);

/// Prints `warning: …` on stderr unless --quiet.
pub fn warn(msg: &str) {
    if !QUIET.load(Ordering::Relaxed) {
        eprintln!("warning: {}", one_line(msg));
    }
}

pub fn quiet() -> bool {
    QUIET.load(Ordering::Relaxed)
}

/// Collapses whitespace runs with line breaks into single spaces.
pub fn one_line(s: &str) -> String {
    if !s.contains(['\n', '\r']) {
        return s.to_string();
    }
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// An error and its causes on one line, without repeating a cause that the message above it
/// already quotes (pcam-core's messages include their source).
pub fn error_line(err: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in err.chain() {
        let s = cause.to_string();
        if s.is_empty() || out.contains(&s) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&s);
    }
    one_line(&out)
}

/// The message of a panic payload.
pub fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "unknown panic".into()
    }
}

/// Reports a panic as one `error: internal error …` line (the binary's last resort).
pub fn install_panic_hook() {
    std::panic::set_hook(Box::new(|info| {
        let msg = panic_message(info.payload());
        let place = info
            .location()
            .map(|l| format!(" at {}:{}", l.file(), l.line()))
            .unwrap_or_default();
        eprintln!(
            "error: internal error (this is a bug in pcam): {}{place}",
            one_line(&msg)
        );
    }));
}

/// The `--version` text: whether a model is embedded.
fn long_version() -> &'static str {
    if model::has_bundled_model() {
        concat!(env!("CARGO_PKG_VERSION"), " (with an embedded model)")
    } else {
        concat!(
            env!("CARGO_PKG_VERSION"),
            " (no embedded model: --model or PCAM_MODEL required)"
        )
    }
}

/// Runs the command on `args` (the first is the program's name, as usage lines show it) with
/// `bundled` as the embedded model; returns the exit code: 0, 1 after an `error:` line, or
/// clap's (2 for a usage error, 0 for --help / --version).
pub fn run<I, T>(args: I, bundled: Option<&'static [u8]>) -> u8
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    model::set_bundled_model(bundled);
    let parsed = cli::Cli::command()
        .long_version(long_version())
        .try_get_matches_from(args)
        .and_then(|m| cli::Cli::from_arg_matches(&m));
    let cli = match parsed {
        Ok(c) => c,
        Err(e) => {
            let _ = e.print();
            let _ = std::io::stdout().flush();
            return e.exit_code().clamp(0, 255) as u8;
        }
    };
    QUIET.store(cli.quiet, Ordering::Relaxed);
    let result = match cli.command {
        cli::Command::Register(a) => register::run(a, cli.threads),
        cli::Command::Batch(a) => batch::run(a, cli.threads),
        cli::Command::Eval(a) => eval::run(a),
        cli::Command::Models(c) => models::run(c),
    };
    let _ = std::io::stdout().flush();
    match result {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("error: {}", error_line(&e));
            1
        }
    }
}

/// A rayon pool of `threads` workers (all cores by default).
pub fn thread_pool(threads: Option<usize>) -> anyhow::Result<rayon::ThreadPool> {
    if threads == Some(0) {
        anyhow::bail!("invalid option --threads: must be at least 1");
    }
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads.unwrap_or(0))
        .build()
        .map_err(|e| anyhow::anyhow!("cannot start the thread pool: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_lines_do_not_repeat_causes() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "No such file");
        let e: anyhow::Error = pcam_core::PcamError::Io {
            path: "/x.ply".into(),
            source: io,
        }
        .into();
        let e = e.context("source");
        assert_eq!(error_line(&e), "source: cannot read /x.ply: No such file");
        assert_eq!(one_line("a\n  b"), "a b");
    }
}
