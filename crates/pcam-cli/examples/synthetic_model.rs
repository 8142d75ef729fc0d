//! Writes deterministic synthetic PCAM weights (pcam-core's `Weights::synthetic`) to a
//! safetensors file, for trying the CLI without a trained model:
//!
//! ```sh
//! cargo run -p pcam-cli --release --example synthetic_model -- /tmp/synthetic.safetensors [SEED]
//! ```

fn main() {
    let mut args = std::env::args().skip(1);
    let Some(out) = args.next() else {
        eprintln!("usage: synthetic_model OUT.safetensors [SEED]");
        std::process::exit(2);
    };
    let seed: u64 = match args.next().map(|s| s.parse()) {
        None => 1234,
        Some(Ok(s)) => s,
        Some(Err(_)) => {
            eprintln!("error: the seed must be an unsigned integer");
            std::process::exit(2);
        }
    };
    let bytes = pcam_core::weights::Weights::synthetic(seed)
        .to_safetensors()
        .unwrap_or_else(|e| {
            eprintln!("error: {e}");
            std::process::exit(1);
        });
    if let Err(e) = std::fs::write(&out, bytes) {
        eprintln!("error: cannot write {out}: {e}");
        std::process::exit(1);
    }
}
