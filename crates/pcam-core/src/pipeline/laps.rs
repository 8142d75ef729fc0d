//! Wall time per stage, in pipeline order (the record's `timings`).

use std::time::Instant;

/// A clock that records the time since the last lap under each stage's name.
#[derive(Clone)]
pub(crate) struct Laps {
    clock: Instant,
    /// Seconds per stage, in order.
    pub timings: Vec<(&'static str, f64)>,
}

impl Laps {
    /// A clock started now.
    pub fn new() -> Self {
        Laps {
            clock: Instant::now(),
            timings: Vec::new(),
        }
    }

    /// Records the time since the last lap as `name`'s.
    pub fn lap(&mut self, name: &'static str) {
        self.timings
            .push((name, self.clock.elapsed().as_secs_f64()));
        self.clock = Instant::now();
    }
}
