//! `pcam register SOURCE TARGET`.

use std::io::Write;
use std::time::Instant;

use anyhow::{Result, bail};
use pcam_core::metrics::transform_points;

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
        let text = match args.format {
            Format::Json => out.record.to_json(),
            Format::Txt => matrix_text(&out.record.target_from_source),
        };
        if let Some(p) = &args.output {
            write_text(p, &text)?;
            written.push(p);
        }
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
