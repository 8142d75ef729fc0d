//! `Model::register` on arbitrary small clouds, with a synthetic model: it must return a finite
//! rigid motion or a typed error, never panic. The input format (and the check) is
//! `crates/pcam-core/tests/fuzz_case/mod.rs`, which the regression test replays too.
#![no_main]

use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use pcam_core::Model;
use pcam_core::weights::Weights;

#[path = "../../crates/pcam-core/tests/fuzz_case/mod.rs"]
mod fuzz_case;

fn model() -> &'static Model {
    static MODEL: OnceLock<Model> = OnceLock::new();
    MODEL.get_or_init(|| Model::from_weights(&Weights::synthetic(7)))
}

fuzz_target!(|data: &[u8]| {
    let Some((source, target, opts)) = fuzz_case::decode(data) else {
        return;
    };
    if let Ok(r) = model().register(&source, &target, &opts) {
        if let Err(e) = fuzz_case::check(&r) {
            panic!("{e}");
        }
    }
});
