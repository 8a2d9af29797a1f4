//! The progress displays: an indicatif bar when stderr is a terminal, else a short log line
//! every few seconds (the only place that draws anything).

use std::io::IsTerminal;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use terrain_ao::engine::{NoProgress, Progress};

/// The display of a command: none when `quiet`, the bar when stderr is a terminal, else the
/// log.
pub(crate) fn on_stderr(quiet: bool) -> Box<dyn Progress> {
    if quiet {
        Box::new(NoProgress)
    } else if std::io::stderr().is_terminal() {
        Box::new(BarProgress::new())
    } else {
        Box::new(LogProgress::default())
    }
}

/// Shared bookkeeping of the two progress displays.
#[derive(Default)]
pub(crate) struct Counters {
    phase: &'static str,
    unit: &'static str,
    total: u64,
    done: u64,
    cells: u64,
    started: Option<std::time::Instant>,
}

impl Counters {
    /// Fresh counters of a phase starting now.
    fn starting(phase: &'static str, total: u64, unit: &'static str) -> Self {
        Counters {
            phase,
            unit,
            total,
            started: Some(std::time::Instant::now()),
            ..Default::default()
        }
    }

    fn line(&self) -> String {
        let secs = self.started.map_or(0.0, |t| t.elapsed().as_secs_f64());
        let rate = if secs > 0.0 {
            self.cells as f64 / secs / 1e6
        } else {
            0.0
        };
        let eta = if self.done > 0 && self.total > self.done {
            format!(
                ", eta {:.0} s",
                secs * (self.total - self.done) as f64 / self.done as f64
            )
        } else {
            String::new()
        };
        if self.cells > 0 {
            format!(
                "{}: {}/{} {} ({:.1} Mcells/s{eta})",
                self.phase, self.done, self.total, self.unit, rate
            )
        } else {
            format!(
                "{}: {}/{} {}{eta}",
                self.phase, self.done, self.total, self.unit
            )
        }
    }
}

/// An indicatif bar on stderr (when it is a terminal), one phase at a time.
pub(crate) struct BarProgress {
    bar: ProgressBar,
    counters: std::sync::Mutex<Counters>,
}

impl BarProgress {
    pub(crate) fn new() -> Self {
        let bar = ProgressBar::with_draw_target(None, ProgressDrawTarget::stderr());
        bar.enable_steady_tick(Duration::from_millis(250));
        Self {
            bar,
            counters: Default::default(),
        }
    }
}

impl Progress for BarProgress {
    fn start(&self, phase: &'static str, total: u64, unit: &'static str) {
        self.bar.reset();
        self.bar.set_length(total);
        self.bar.set_position(0);
        let style =
            ProgressStyle::with_template("{prefix:>18} [{bar:36}] {pos}/{len} {msg} (eta {eta})")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> ");
        self.bar.set_style(style);
        self.bar.set_prefix(phase);
        self.bar.set_message(unit);
        if let Ok(mut c) = self.counters.lock() {
            *c = Counters::starting(phase, total, unit);
        }
    }
    fn advance(&self, n: u64, cells: u64) {
        self.bar.inc(n);
        if let Ok(mut c) = self.counters.lock() {
            c.done += n;
            c.cells += cells;
            if c.cells > 0 {
                let secs = c
                    .started
                    .map_or(1.0, |t| t.elapsed().as_secs_f64().max(1e-3));
                self.bar.set_message(format!(
                    "{}, {:.1} Mcells/s",
                    c.unit,
                    c.cells as f64 / secs / 1e6
                ));
            }
        }
    }
    fn finish(&self) {
        self.bar.finish_and_clear();
    }
    fn note(&self, message: &str) {
        self.bar.println(message);
    }
}

/// When stderr is not a terminal: one short line every 10 seconds, and the notes.
#[derive(Default)]
pub(crate) struct LogProgress {
    counters: std::sync::Mutex<Counters>,
    last: std::sync::Mutex<Option<std::time::Instant>>,
}

impl Progress for LogProgress {
    fn start(&self, phase: &'static str, total: u64, unit: &'static str) {
        if let Ok(mut c) = self.counters.lock() {
            *c = Counters::starting(phase, total, unit);
        }
        if let Ok(mut l) = self.last.lock() {
            *l = Some(std::time::Instant::now());
        }
    }
    fn advance(&self, n: u64, cells: u64) {
        let Ok(mut c) = self.counters.lock() else {
            return;
        };
        c.done += n;
        c.cells += cells;
        let Ok(mut last) = self.last.lock() else {
            return;
        };
        if last.is_some_and(|t| t.elapsed() >= Duration::from_secs(10)) {
            eprintln!("{}", c.line());
            *last = Some(std::time::Instant::now());
        }
    }
    fn note(&self, message: &str) {
        eprintln!("{message}");
    }
}
