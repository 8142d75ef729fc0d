//! `pcam register SOURCE TARGET`.
//!
//! stdout shows a short summary on a terminal and the full JSON record when it is piped
//! (`--format` chooses); `-o` always gets the full record (the matrix alone with `--format txt`).

use std::io::{IsTerminal, Write};
use std::path::Path;
use std::time::Instant;

use anyhow::{Result, bail};
use pcam_core::ReverseCheck;
use pcam_core::metrics::transform_points;
use pcam_core::pipeline::search::MAX_FREE_SPACE_VIOLATION;
use pcam_core::record::Record;

use crate::cli::{Format, RegisterArgs};
use crate::model::load_model;
use crate::output::{
    Written, check_cloud_output, check_output_path, write_cloud, write_matches, write_text,
};
use crate::pipeline::{PairInput, Settings, matrix_text, run_pair};

pub fn run(args: RegisterArgs, threads: Option<usize>) -> Result<()> {
    let started = Instant::now();
    // Check every output location before the (long) computation.
    if let Some(p) = &args.output {
        check_output_path(p, "result")?;
    }
    if let Some(p) = &args.transformed {
        check_cloud_output(p)?;
    }
    if let Some(p) = &args.save_matches {
        check_output_path(p, "matches")?;
    }
    if let Some(p) = &args.plot {
        check_output_path(p, "plot")?;
        if !p.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")) {
            bail!(
                "cannot write the plot to {}: the file name must end in .png",
                p.display()
            );
        }
    }
    let settings = Settings::from_args(&args.pipeline)?;
    let pool = crate::thread_pool(threads)?;
    let clock = Instant::now();
    let model = pool.install(|| load_model(&args.pipeline, None))?;
    let load_s = clock.elapsed().as_secs_f64();
    let n_threads = pool.current_num_threads();

    let mut written = Written::default();
    let result = pool.install(|| -> Result<()> {
        let input = PairInput {
            name: None,
            source: &args.source,
            target: &args.target,
            gt: None,
        };
        let mut out = run_pair(&model, &settings, &input, n_threads)?;
        out.record.timings_s.0.insert(0, ("load_model".into(), load_s));
        let reg = &out.registration;
        let clock = Instant::now();
        if let Some(p) = &args.transformed {
            let moved = transform_points(&reg.target_from_source, &out.source_points);
            write_cloud(p, &moved)?;
            written.push(p);
        }
        if let Some(p) = &args.save_matches {
            write_matches(p, reg)?;
            written.push(p);
        }
        if let Some(p) = &args.plot {
            crate::plot::plot_registration(p, &out.source_points, &out.target_points, reg)?;
            written.push(p);
        }
        if args.transformed.is_some() || args.save_matches.is_some() || args.plot.is_some() {
            out.record.push_timing("write_outputs", clock.elapsed().as_secs_f64());
        }
        out.record.push_timing("total", started.elapsed().as_secs_f64());
        // -o holds the full record (the matrix with txt); stdout what --format says.
        let file_text = match args.format {
            Format::Txt => matrix_text(&out.record.target_from_source),
            Format::Auto | Format::Summary | Format::Json => out.record.to_json(),
        };
        if let Some(p) = &args.output {
            write_text(p, &file_text)?;
            written.push(p);
        }
        let summary = match args.format {
            Format::Summary => true,
            Format::Auto => std::io::stdout().is_terminal(),
            Format::Json | Format::Txt => false,
        };
        let text = if summary {
            summary_text(&out.record, args.output.as_deref())
        } else {
            file_text
        };
        if reg.planar_warning {
            crate::warn("the weighted matches are nearly planar: the rotation is poorly determined");
        }
        if reg.safeguard_fired {
            crate::warn(&format!(
                "safeguard fired: confidence mass {:.4} < {}; the pose comes from RANSAC on the matches",
                reg.confidence_mass,
                out.record.safeguard.unwrap_or(0.0)
            ));
        }
        if !(crate::quiet() && args.output.is_some()) {
            // A closed stdout (e.g. `| head`) is not an error of the registration.
            let mut so = std::io::stdout().lock();
            let _ = so.write_all(text.as_bytes()).and_then(|_| so.flush());
        }
        Ok(())
    });
    if result.is_err() {
        written.remove_all();
    }
    result
}

/// The short summary of a registration: the 4×4, the fitness, the verdict with its reasons, the
/// time, and where the full record is.
pub fn summary_text(record: &Record, output: Option<&Path>) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    let name = |p: &Option<String>| p.as_deref().unwrap_or("?").to_string();
    let _ = writeln!(out, "{} -> {}", name(&record.source), name(&record.target));
    let _ = writeln!(out, "target_from_source (p_target = R p_source + t):");
    let cells: Vec<Vec<String>> = record
        .target_from_source
        .iter()
        .map(|row| row.iter().map(|v| fixed6(*v)).collect())
        .collect();
    let width = cells.iter().flatten().map(String::len).max().unwrap_or(0);
    for row in &cells {
        let row: Vec<String> = row.iter().map(|c| format!("{c:>width$}")).collect();
        let _ = writeln!(out, "  {}", row.join("  "));
    }
    let _ = writeln!(
        out,
        "rotation {:.2}°, translation {}",
        record.rotation_angle_deg,
        significant(record.translation_norm)
    );
    let _ = writeln!(
        out,
        "fitness {:.3} within {} (inlier RMSE {})",
        record.fitness,
        significant(record.fitness_distance),
        significant(record.inlier_rmse)
    );
    match record.reliable {
        Some(true) => {
            let _ = writeln!(out, "verdict: reliable");
        }
        Some(false) => {
            let _ = writeln!(out, "verdict: UNRELIABLE");
            for reason in &record.reliability_reasons {
                let _ = writeln!(out, "  - {reason}");
            }
        }
        None => {
            let _ = writeln!(
                out,
                "verdict: not assessed (the exact PCAM path: no rotation search)"
            );
        }
    }
    if record.reliable.is_some() {
        let _ = writeln!(out, "{}", free_space_line(record.free_space_violation));
    }
    let reverse = record
        .search
        .as_ref()
        .and_then(|s| s.reverse_check.as_ref());
    if let Some(check) = reverse {
        let _ = writeln!(out, "{}", reverse_line(check));
    }
    let total = record
        .timings_s
        .0
        .iter()
        .find(|(stage, _)| stage == "total")
        .map(|(_, t)| *t);
    if let Some(t) = total {
        let _ = writeln!(out, "time {t:.2} s");
    }
    match output {
        Some(p) => {
            let _ = writeln!(out, "full record: {}", p.display());
        }
        None => {
            let _ = writeln!(out, "full record: -o FILE, or --format json");
        }
    }
    out
}

/// The verdict's free-space test: its figure when the sensors were declared, and otherwise what
/// the verdict went without, since a pose can pass on fit alone and still be wrong.
fn free_space_line(violation: Option<f64>) -> String {
    match violation {
        Some(v) => format!(
            "free space: {:.1} % of the judged points in the other sensor's free space \
             (flagged above {:.0} %)",
            100.0 * v,
            100.0 * MAX_FREE_SPACE_VIOLATION
        ),
        None => {
            "free space: not judged (--sensors-at-origin if each cloud is in its sensor's frame)"
                .to_string()
        }
    }
}

/// The reverse check, when it ran: whether the other way round agrees, and by how much.
fn reverse_line(check: &ReverseCheck) -> String {
    match (check.rotation_difference_deg, check.centroid_shift) {
        (Some(angle), Some(shift)) => format!(
            "other way round: {} ({angle:.2}°, {} at the source's centroid)",
            if check.consistent {
                "agrees"
            } else {
                "DIFFERS"
            },
            significant(shift)
        ),
        _ => "other way round: no pose found".to_string(),
    }
}

/// Six decimals, without the sign of a value that rounds to zero.
fn fixed6(v: f64) -> String {
    let s = format!("{v:.6}");
    match s.strip_prefix('-') {
        Some(rest) if rest.bytes().all(|b| b == b'0' || b == b'.') => rest.to_string(),
        _ => s,
    }
}

/// Four significant digits (scientific notation for very small or large magnitudes).
fn significant(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let decimals = 3 - v.abs().log10().floor() as i32;
    if (0..=9).contains(&decimals) {
        format!("{v:.*}", decimals as usize)
    } else if decimals < 0 && v.abs() < 1e15 {
        format!("{v:.0}")
    } else {
        format!("{v:.3e}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_of_the_summary() {
        assert_eq!(fixed6(-1e-9), "0.000000");
        assert_eq!(fixed6(-0.5), "-0.500000");
        assert_eq!(significant(0.0015000000000000002), "0.001500");
        assert_eq!(significant(0.05229), "0.05229");
        assert_eq!(significant(2.71234), "2.712");
        assert_eq!(significant(12345.6), "12346");
        assert_eq!(significant(2e-12), "2.000e-12");
        assert_eq!(significant(0.0), "0");
    }
}
