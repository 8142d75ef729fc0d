//! `pcam batch PAIRS --out-dir DIR`: every pair into DIR/<name>.json, plus DIR/summary.json,
//! rewritten (whole) after each pair so that an interrupted batch leaves a valid summary.

use std::io::IsTerminal;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use pcam_core::batch::{
    BatchInfo, FAILED, OK, SettingsRecord, Summary, existing_result, remove_stale_temporaries,
    result_file_name,
};

use crate::cli::BatchArgs;
use crate::model::{LoadedModel, load_model};
use crate::output::write_text;
use crate::pipeline::{PairInput, Settings, run_pair};
use pcam_pairs::{PairSpec, read_pairs};

/// summary.json's entries and file name: the core's batch rules.
pub use pcam_core::batch::{Entry, SUMMARY_FILE as SUMMARY};

struct State {
    entries: Vec<Entry>,
    write_error: Option<anyhow::Error>,
}

pub fn run(args: BatchArgs, threads: Option<usize>) -> Result<()> {
    let started = Instant::now();
    if args.jobs == 0 {
        bail!("invalid option --jobs: must be at least 1");
    }
    if threads == Some(0) {
        bail!("invalid option --threads: must be at least 1");
    }
    let settings = Settings::from_args(&args.pipeline)?;
    let pairs = read_pairs(&args.pairs, args.fragments.as_deref())?;
    let out_dir = args.out_dir.clone();
    std::fs::create_dir_all(&out_dir)
        .with_context(|| format!("cannot create the output folder {}", out_dir.display()))?;
    let total_threads = threads.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    let model = load_model(&args.pipeline, Some(total_threads))?;
    remove_stale_temporaries(&out_dir, pairs.iter().map(|p| p.name.as_str()));
    let jobs = args.jobs.min(pairs.len()).max(1);
    let per_job = if jobs == 1 {
        total_threads
    } else {
        (total_threads / jobs).max(1)
    };

    let (entries, todo) = plan(&pairs, &out_dir, args.force);
    let info = BatchInfo {
        pairs_file: args.pairs.display().to_string(),
        out_dir: out_dir.display().to_string(),
        jobs,
        threads_per_job: per_job,
        model: model.record.clone(),
        settings: SettingsRecord::new(&settings),
        executor: None,
    };

    let state = Mutex::new(State {
        entries,
        write_error: None,
    });
    let write_summary = |st: &mut State, complete: bool| {
        let elapsed = started.elapsed().as_secs_f64();
        let summary = Summary::new(&info, &st.entries, complete, elapsed);
        let text = crate::pipeline::to_json_text(&summary);
        if let Err(e) = write_text(&out_dir.join(SUMMARY), &text)
            && st.write_error.is_none()
        {
            st.write_error = Some(e);
        }
    };
    {
        let mut st = state.lock().unwrap();
        write_summary(&mut st, todo.is_empty());
        if let Some(e) = st.write_error.take() {
            return Err(e);
        }
    }

    let bar = progress_bar(todo.len());

    let next = AtomicUsize::new(0);
    let failures = AtomicUsize::new(0);
    let worker = || -> Result<()> {
        let pool = crate::thread_pool(Some(per_job))?;
        loop {
            let k = next.fetch_add(1, Ordering::SeqCst);
            let Some(&idx) = todo.get(k) else {
                return Ok(());
            };
            let pair = &pairs[idx];
            let clock = Instant::now();
            let outcome = run_guarded(&pool, &model, &settings, pair, &out_dir, per_job);
            let elapsed = clock.elapsed().as_secs_f64();
            let mut st = state.lock().unwrap();
            if let Err(msg) = settle(&mut st.entries[idx], outcome, elapsed) {
                failures.fetch_add(1, Ordering::Relaxed);
                // A leftover file from an earlier run does not belong to this result.
                let _ = std::fs::remove_file(out_dir.join(result_file_name(&pair.name)));
                if !crate::quiet() {
                    bar.suspend(|| eprintln!("warning: pair {} failed: {msg}", pair.name));
                }
            }
            bar.set_message(pair.name.clone());
            write_summary(&mut st, false);
            drop(st);
            bar.inc(1);
        }
    };
    let results: Vec<Result<()>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..jobs).map(|_| s.spawn(worker)).collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a batch worker panicked")))
            })
            .collect()
    });
    bar.finish_and_clear();
    for r in results {
        r?;
    }
    let mut st = state.lock().unwrap();
    write_summary(&mut st, true);
    if let Some(e) = st.write_error.take() {
        return Err(e.context("cannot write the batch summary"));
    }
    if !crate::quiet() {
        say_done(&st.entries, failures.load(Ordering::Relaxed), &out_dir);
    }
    Ok(())
}

/// [`run_one`] on the pair's pool, a panic turned into the pair's error.
fn run_guarded(
    pool: &rayon::ThreadPool,
    model: &LoadedModel,
    settings: &Settings,
    pair: &PairSpec,
    out_dir: &Path,
    threads: usize,
) -> Result<(String, Option<bool>)> {
    catch_unwind(AssertUnwindSafe(|| {
        pool.install(|| run_one(model, settings, pair, out_dir, threads))
    }))
    .unwrap_or_else(|p| {
        Err(anyhow::anyhow!(
            "internal error (panic): {}",
            crate::panic_message(p.as_ref())
        ))
    })
}

/// The closing line on stderr: the counts and where the summary is.
fn say_done(entries: &[Entry], failures: usize, out_dir: &Path) {
    let ok = entries.iter().filter(|e| e.status == OK).count();
    let skipped = entries.iter().filter(|e| e.skipped).count();
    eprintln!(
        "{} pairs: {} ok ({} kept from an earlier run), {} failed; summary in {}",
        entries.len(),
        ok,
        skipped,
        failures,
        out_dir.join(SUMMARY).display()
    );
}

/// One entry per pair, and the pairs to run: all of them with `force`, else those without an
/// earlier result that a rerun may keep (kept ones are `ok` and `skipped` already).
fn plan(pairs: &[PairSpec], out_dir: &Path, force: bool) -> (Vec<Entry>, Vec<usize>) {
    let mut entries: Vec<Entry> = pairs
        .iter()
        .map(|p| {
            let source = p.source.display().to_string();
            Entry::pending(&p.name, &source, &p.target.display().to_string(), p.gt)
        })
        .collect();
    let mut todo = Vec::new();
    for (k, p) in pairs.iter().enumerate() {
        let json = result_file_name(&p.name);
        let e = &mut entries[k];
        if !force && let Some(t) = existing_result(&out_dir.join(&json), &e.source, &e.target) {
            e.status = OK.into();
            e.skipped = true;
            e.time_s = Some(t);
            e.json = Some(json);
            continue;
        }
        todo.push(k);
    }
    (entries, todo)
}

/// The progress bar on a terminal (hidden with --quiet or when stderr is not one).
fn progress_bar(len: usize) -> ProgressBar {
    if crate::quiet() || !std::io::stderr().is_terminal() {
        return ProgressBar::with_draw_target(Some(len as u64), ProgressDrawTarget::hidden());
    }
    let b = ProgressBar::new(len as u64);
    b.set_style(
        ProgressStyle::with_template(
            "{bar:40.cyan/blue} {pos}/{len} pairs  {elapsed_precise} (eta {eta})  {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    b
}

/// Records a finished pair in its entry; a failure's one-line message comes back as the error.
fn settle(
    e: &mut Entry,
    outcome: Result<(String, Option<bool>)>,
    elapsed: f64,
) -> std::result::Result<(), String> {
    e.time_s = Some(elapsed);
    match outcome {
        Ok((json, reliable)) => {
            e.status = OK.into();
            e.json = Some(json);
            e.reliable = reliable;
            e.error = None;
            Ok(())
        }
        Err(err) => {
            let msg = crate::error_line(&err);
            e.status = FAILED.into();
            e.error = Some(msg.clone());
            e.json = None;
            e.reliable = None;
            Err(msg)
        }
    }
}

/// Registers one pair and writes DIR/<name>.json; returns the JSON's file name.
fn run_one(
    model: &LoadedModel,
    settings: &Settings,
    pair: &PairSpec,
    out_dir: &Path,
    threads: usize,
) -> Result<(String, Option<bool>)> {
    let started = Instant::now();
    let input = PairInput {
        name: Some(&pair.name),
        source: &pair.source,
        target: &pair.target,
        gt: pair.gt,
    };
    let mut out = run_pair(model, settings, &input, threads)?;
    out.record
        .push_timing("total", started.elapsed().as_secs_f64());
    let json = result_file_name(&pair.name);
    let path: PathBuf = out_dir.join(&json);
    write_text(&path, &out.record.to_json())?;
    Ok((json, out.record.reliable))
}
