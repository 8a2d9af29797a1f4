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

    /// Prints the process's resident memory now and at its peak (Linux's `VmRSS` and
    /// `VmHWM`), if enabled: at a render's start and end, what a memory test compares with
    /// `--memory`.
    pub(crate) fn memory(&self, when: &str) {
        if !self.on {
            return;
        }
        let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
        let kib = |key: &str| -> Option<u64> {
            let line = status.lines().find(|l| l.starts_with(key))?;
            line.split_whitespace().nth(1)?.parse().ok()
        };
        if let (Some(now), Some(peak)) = (kib("VmRSS:"), kib("VmHWM:")) {
            self.mark(&format!("{when}: resident {now} KiB, peak {peak} KiB"));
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
