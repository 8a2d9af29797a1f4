//! Progress events: what the engine tells a user interface while it works.

/// Receives progress events. Implementations must be cheap and thread-safe.
pub trait Progress: Sync {
    /// A phase starts with `total` units of work (`unit` names them, e.g. "blocks").
    fn start(&self, _phase: &'static str, _total: u64, _unit: &'static str) {}
    /// `n` more units are done, covering `cells` raster cells (0 if not meaningful).
    fn advance(&self, _n: u64, _cells: u64) {}
    /// The current phase is finished.
    fn finish(&self) {}
    /// A note for the user (e.g. "resuming: 40 of 120 blocks already done").
    fn note(&self, _message: &str) {}
}

/// Progress sink that ignores everything.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoProgress;
impl Progress for NoProgress {}
