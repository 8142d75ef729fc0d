//! What the refinements' parallel loops share.

/// Points per work item in the parallel loops (fixed, for thread-count-independent sums).
pub(super) const CHUNK: usize = 1024;
