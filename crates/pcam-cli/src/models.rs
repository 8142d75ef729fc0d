//! `pcam models list | fetch | convert`: the authors' released models (crate pcam-models).

use std::cell::RefCell;
use std::io::IsTerminal;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use pcam_models::cache::{self, Cache};
use pcam_models::convert::Config;
use pcam_models::fetch::Progress;
use pcam_models::{RELEASED, catalog, fetch};

use crate::cli::{ConvertArgs, FetchArgs, ModelsCommand};

pub fn run(command: ModelsCommand) -> Result<()> {
    match command {
        ModelsCommand::List => list(),
        ModelsCommand::Fetch(a) => fetch_models(a),
        ModelsCommand::Convert(a) => convert(a),
    }
}

fn list() -> Result<()> {
    let cache = Cache::from_env()?;
    println!("cache: {}", cache.models_dir().display());
    println!("{:<24} {:<12} description", "name", "status");
    let bundled = if crate::model::has_bundled_model() {
        "bundled"
    } else {
        "not built in"
    };
    println!(
        "{:<24} {:<12} the default model of this pcam (models/pcam-default.md)",
        "pcam-default", bundled
    );
    for m in RELEASED {
        let status = if cache.path_of(&m).is_file() {
            "fetched"
        } else {
            "-"
        };
        println!("{:<24} {:<12} {}", m.name, status, m.description);
    }
    println!("fetch with `pcam models fetch NAME` (or `all`); use with `--model NAME`");
    Ok(())
}

/// An indicatif bar on stderr (hidden with --quiet or when stderr is not a terminal); notes are
/// printed either way unless --quiet.
struct Bar {
    bar: RefCell<Option<ProgressBar>>,
    visible: bool,
}

impl Bar {
    fn new() -> Self {
        Bar {
            bar: RefCell::new(None),
            visible: !crate::quiet() && std::io::stderr().is_terminal(),
        }
    }
}

impl Progress for Bar {
    fn start(&self, what: &str, total: Option<u64>) {
        if !self.visible {
            return;
        }
        let bar = match total {
            Some(t) => {
                let b = ProgressBar::new(t);
                b.set_style(
                    ProgressStyle::with_template(
                        "{msg} {bar:40.cyan/blue} {bytes}/{total_bytes} ({bytes_per_sec}, eta {eta})",
                    )
                    .unwrap_or_else(|_| ProgressStyle::default_bar()),
                );
                b
            }
            None => ProgressBar::new_spinner(),
        };
        bar.set_message(what.to_string());
        *self.bar.borrow_mut() = Some(bar);
    }

    fn position(&self, done: u64) {
        if let Some(b) = self.bar.borrow().as_ref() {
            b.set_position(done);
        }
    }

    fn note(&self, message: &str) {
        if crate::quiet() {
            return;
        }
        match self.bar.borrow().as_ref() {
            Some(b) => b.println(message),
            None => eprintln!("{message}"),
        }
    }

    fn finish(&self) {
        if let Some(b) = self.bar.borrow_mut().take() {
            b.finish_and_clear();
        }
    }
}

fn fetch_models(args: FetchArgs) -> Result<()> {
    let mut models = Vec::new();
    for n in &args.names {
        if n.eq_ignore_ascii_case("all") {
            models.extend(RELEASED.iter());
        } else {
            let m = catalog::find(n)?;
            if !models.contains(&m) {
                models.push(m);
            }
        }
    }
    let url = args.url.unwrap_or_else(fetch::release_url);
    let fetched = fetch::fetch(&Cache::from_env()?, &models, &url, args.force, &Bar::new())?;
    for f in &fetched {
        println!("{}\t{}", f.name, f.path.display());
    }
    Ok(())
}

fn convert(args: ConvertArgs) -> Result<()> {
    let config = Config::parse(&args.config).context("invalid option --config")?;
    let converted = pcam_models::convert::convert_checkpoint(
        &args.checkpoint,
        config,
        &args.checkpoint.display().to_string(),
        &[],
    )?;
    cache::write_atomic(&args.output, &converted.bytes)?;
    match converted.model {
        Some(m) => eprintln_unless_quiet(&format!(
            "wrote {} (configuration of {}: {})",
            args.output.display(),
            m.name,
            m.convention().to_json()
        )),
        None => eprintln_unless_quiet(&format!(
            "wrote {} without an input convention (pass --config NAME to record one)",
            args.output.display()
        )),
    }
    Ok(())
}

fn eprintln_unless_quiet(msg: &str) {
    if !crate::quiet() {
        eprintln!("{msg}");
    }
}
