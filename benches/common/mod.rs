//! Helpers shared by the report generators under `benches/` (`table`, `pipeline`,
//! `accuracy`): the `TERRAIN_AO_REPORT` gate, settings from the environment, medians.
#![allow(dead_code)]

use std::cmp::Ordering;

/// Whether the report generator `name` is asked for (`TERRAIN_AO_REPORT` set). These take
/// minutes, so that plain `cargo bench` runs the criterion benches only; otherwise this says
/// how to run it (`bash script`) and the caller returns.
pub fn report_requested(name: &str, script: &str) -> bool {
    let asked = std::env::var_os("TERRAIN_AO_REPORT").is_some();
    if !asked {
        eprintln!(
            "{name}: a report generator, skipped; run `bash {script}` (or set TERRAIN_AO_REPORT=1)"
        );
    }
    asked
}

/// The environment variable `key` parsed as a `T`, or `default` when it is unset or does not
/// parse.
pub fn env_or<T: std::str::FromStr>(key: &str, default: T) -> T {
    std::env::var(key)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

/// The median of `v` (the upper one of an even count) in the order `cmp`.
pub fn median_by<T: Copy>(mut v: Vec<T>, cmp: impl FnMut(&T, &T) -> Ordering) -> T {
    v.sort_by(cmp);
    v[v.len() / 2]
}

/// The median of seconds (or ratios), in `f64::total_cmp` order.
pub fn median(v: Vec<f64>) -> f64 {
    median_by(v, f64::total_cmp)
}
