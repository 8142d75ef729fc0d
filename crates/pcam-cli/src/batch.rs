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
use pcam_core::batch::plan::{BatchPair, Plan};
use pcam_core::batch::{BatchInfo, Counts, SettingsRecord, Verdict, result_file_name};

use crate::cli::BatchArgs;
use crate::model::{LoadedModel, load_model};
use crate::output::write_text;
use crate::pipeline::{PairInput, Settings, run_pair};
use pcam_pairs::{PairSpec, read_pairs};

/// summary.json's entries and file name: the core's batch rules.
pub use pcam_core::batch::{Entry, SUMMARY_FILE as SUMMARY};

struct State {
    plan: Plan,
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
    let plan = Plan::new(pairs.iter().map(batch_pair), &out_dir, args.force)?;
    plan.remove_stale_temporaries();
    let todo = plan.todo().to_vec();
    let jobs = args.jobs.min(pairs.len()).max(1);
    let per_job = if jobs == 1 {
        total_threads
    } else {
        (total_threads / jobs).max(1)
    };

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
        plan,
        write_error: None,
    });
    let write_summary = |st: &mut State, complete: bool| {
        let elapsed = started.elapsed().as_secs_f64();
        let summary = st.plan.summary(&info, complete, elapsed);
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
            if let Some(msg) = settle(&mut st.plan, idx, outcome, elapsed)?
                && !crate::quiet()
            {
                bar.suspend(|| eprintln!("warning: pair {} failed: {msg}", pair.name));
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
        say_done(st.plan.counts(), &out_dir);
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
) -> Result<Verdict> {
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
fn say_done(c: Counts, out_dir: &Path) {
    eprintln!(
        "{} pairs: {} ok ({} kept from an earlier run), {} failed; summary in {}",
        c.pairs,
        c.ok,
        c.skipped,
        c.failed,
        out_dir.join(SUMMARY).display()
    );
}

/// Records a finished pair in the plan; a failure's one-line message comes back.
fn settle(
    plan: &mut Plan,
    idx: usize,
    outcome: Result<Verdict>,
    elapsed: f64,
) -> Result<Option<String>> {
    Ok(match outcome {
        Ok(verdict) => {
            plan.record_ok(idx, verdict, elapsed)?;
            None
        }
        // The plan also removes a leftover file of an earlier run.
        Err(err) => Some(plan.record_failed(idx, &crate::error_line(&err), Some(elapsed))?),
    })
}

/// A pair of the list as the batch plan takes it.
fn batch_pair(p: &PairSpec) -> BatchPair {
    BatchPair {
        name: p.name.clone(),
        source: p.source.display().to_string(),
        target: p.target.display().to_string(),
        gt: p.gt,
    }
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

/// Registers one pair and writes DIR/<name>.json; returns the reliability verdict.
fn run_one(
    model: &LoadedModel,
    settings: &Settings,
    pair: &PairSpec,
    out_dir: &Path,
    threads: usize,
) -> Result<Verdict> {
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
    let path: PathBuf = out_dir.join(result_file_name(&pair.name));
    write_text(&path, &out.record.to_json())?;
    Ok(Verdict::of(&out.record))
}
