//! Progress events: what the engine tells a user interface while it works, and the
//! timestamps of a render's phases for profiling ([`Marks`]).

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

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

/// Timestamps of a render's phases, for measuring its fixed costs (`docs/performance.md`):
/// when the job asks for them ([`super::RenderJob::timings`], which the CLI sets from
/// `TERRAIN_AO_TIMINGS`), each mark prints one line to stderr, `timing: +MS ms (unix SECONDS) WHAT`, milliseconds since the render began
/// and the wall clock, so that a script can put the process's start and exit around them.
/// Without it a mark costs a branch.
#[derive(Debug)]
pub(crate) struct Marks {
    t0: Instant,
    on: bool,
    /// Whether each [`Marks::first`] slot has printed.
    once: [AtomicBool; Marks::SLOTS],
}

impl Marks {
    /// Slots of [`Marks::first`].
    pub(crate) const SLOTS: usize = 4;

    /// Marks relative to `t0`, printed if `on`.
    pub(crate) fn new(t0: Instant, on: bool) -> Self {
        Self {
            t0,
            on,
            once: Default::default(),
        }
    }

    /// Prints the mark `what`, if enabled.
    pub(crate) fn mark(&self, what: &str) {
        if self.on {
            let ms = self.t0.elapsed().as_secs_f64() * 1e3;
            let unix = SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map_or(0.0, |d| d.as_secs_f64());
            // One write (stderr is unbuffered): marks from several threads do not interleave.
            let line = format!("timing: +{ms:.1} ms (unix {unix:.6}) {what}\n");
            let _ = std::io::Write::write_all(&mut std::io::stderr().lock(), line.as_bytes());
        }
    }

    /// Prints `what` the first time slot `slot` (below [`Marks::SLOTS`]) is marked, from any
    /// thread; later marks of the slot print nothing.
    pub(crate) fn first(&self, slot: usize, what: &str) {
        if self.on && !self.once[slot].swap(true, Ordering::Relaxed) {
            self.mark(what);
        }
    }
}
