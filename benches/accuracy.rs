//! `bash scripts/bench-accuracy.sh` (`TERRAIN_AO_REPORT=1 cargo bench --bench accuracy`):
//! the speed-for-accuracy trade of every `--quality` preset.
//!
//! For each DEM (three real ones from `../shared/dem/` plus the synthetic 5000 x 5000
//! mountains) and radius (10, 30, 100, 300 cells), every preset runs on the whole raster in
//! memory with all threads; its output is compared with the exact path's as 8-bit grey levels
//! (`round(255 A)`, what a user sees): mean absolute, 99th percentile and maximum difference.
//! Prints a markdown table (`scripts/bench-accuracy.sh` puts it into docs/performance.md) and, per
//! preset, the cost growth from radius 30 to radius 300.
//!
//! `TERRAIN_AO_BENCH_SIZE` sets the synthetic raster's side (default 5000);
//! `TERRAIN_AO_BENCH_RADII` a comma-separated list of radii; `TERRAIN_AO_BENCH_PRESETS` a
//! comma-separated list of presets (errors are against `exact`, so keep it first if wanted);
//! `TERRAIN_AO_BENCH_REPS` the rounds (default 3): each round runs every preset once, times
//! are medians over the rounds and speed-ups medians of the rounds' ratios.

use std::path::Path;
use std::time::Instant;

use terrain_ao::engine::{ao_in_memory, NoProgress};
use terrain_ao::grid::{CellSize, Orientation, Window};
use terrain_ao::io::source::DemSource;
use terrain_ao::kernel::{AoKernel, AoParams, Quality};
use terrain_ao::synth;

mod common;

struct Dem {
    name: String,
    z: Vec<f32>,
    width: usize,
    height: usize,
    cells: Vec<CellSize>,
    reference_cell_m: f64,
    orientation: Orientation,
}

fn load(path: &Path) -> Option<Dem> {
    let src = DemSource::open(path, 1, 1.0).ok()?;
    let (w, h) = (src.width(), src.height());
    let z = src.read_window(Window::new(0, 0, w, h)).ok()?;
    let g = *src.georef();
    Some(Dem {
        name: path.file_name()?.to_string_lossy().into_owned(),
        z,
        width: w,
        height: h,
        cells: (0..h).map(|r| g.cell_size(r)).collect(),
        reference_cell_m: g.reference_cell_m(),
        orientation: g.orientation(),
    })
}

fn grey(a: f32) -> i32 {
    (a.clamp(0.0, 1.0) as f64 * 255.0).round() as i32
}

/// Mean, p99 and max absolute difference in grey levels over cells valid in both.
fn errors(fast: &[f32], exact: &[f32]) -> (f64, i32, i32) {
    let mut hist = [0u64; 256];
    let (mut sum, mut n) = (0u64, 0u64);
    for (f, e) in fast.iter().zip(exact) {
        if f.is_nan() || e.is_nan() {
            continue;
        }
        let d = (grey(*f) - grey(*e)).unsigned_abs() as usize;
        hist[d.min(255)] += 1;
        sum += d as u64;
        n += 1;
    }
    let max = hist.iter().rposition(|&c| c > 0).unwrap_or(0) as i32;
    let target = (n as f64 * 0.99).ceil() as u64;
    let mut acc = 0;
    let mut p99 = 0;
    for (d, c) in hist.iter().enumerate() {
        acc += c;
        if acc >= target {
            p99 = d as i32;
            break;
        }
    }
    (sum as f64 / n.max(1) as f64, p99, max)
}

fn main() {
    // A report generator that takes minutes: `cargo bench` runs criterion benches only.
    if !common::report_requested("accuracy", "scripts/bench-accuracy.sh") {
        return;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let shared = root.join("..").join("shared").join("dem");
    let mut dems: Vec<Dem> = [
        root.join("data/bigtujunga_30m.tif"),
        shared.join("slovenia_lidar_1m.tif"),
        shared.join("N44E005.hgt"),
    ]
    .iter()
    .filter_map(|p| load(p))
    .collect();
    let n: usize = common::env_or("TERRAIN_AO_BENCH_SIZE", 5000);
    dems.push(Dem {
        name: format!("synthetic {n} x {n}"),
        z: synth::mountains(n, n, 1),
        width: n,
        height: n,
        cells: vec![CellSize { dx: 10.0, dy: 10.0 }; n],
        reference_cell_m: 10.0,
        orientation: Orientation::default(),
    });
    let radii: Vec<f64> = std::env::var("TERRAIN_AO_BENCH_RADII")
        .ok()
        .map(|s| s.split(',').filter_map(|r| r.trim().parse().ok()).collect())
        .unwrap_or_else(|| vec![10.0, 30.0, 100.0, 300.0]);
    let wanted = std::env::var("TERRAIN_AO_BENCH_PRESETS").ok();
    let reps: usize = common::env_or("TERRAIN_AO_BENCH_REPS", 3).max(1);
    let presets: Vec<(&str, Quality)> = [
        ("exact", Quality::Exact),
        ("high", Quality::High),
        ("balanced", Quality::Balanced),
        ("fast", Quality::Fast),
        ("draft", Quality::Draft),
    ]
    .into_iter()
    .filter(|(name, _)| {
        wanted
            .as_ref()
            .is_none_or(|w| w.split(',').any(|x| x.trim() == *name))
    })
    .collect();
    println!(
        "| DEM | radius | preset | time (s, median) | speed-up vs exact (median of rounds) | mean abs (grey) | p99 (grey) | max (grey) |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    // time[preset][radius] summed over DEMs, for the growth rows.
    let mut totals = vec![vec![0.0f64; radii.len()]; presets.len()];
    for dem in &dems {
        for (ri, &radius) in radii.iter().enumerate() {
            let params = AoParams {
                radius_cells: radius,
                ..AoParams::default()
            };
            let kernels: Vec<AoKernel> = presets
                .iter()
                .map(|(_, q)| {
                    AoKernel::with_fast(&params, dem.reference_cell_m, dem.orientation, q.options())
                        .expect("kernel")
                })
                .collect();
            // Rounds run every preset once, one after the other, so a slow spell of the shared
            // machine hits a round's runs alike; times are medians over the rounds and each
            // speed-up the median of the rounds' exact / preset ratios.
            let mut times = vec![Vec::new(); presets.len()];
            let mut outputs: Vec<Vec<f32>> = vec![Vec::new(); presets.len()];
            for round in 0..reps {
                for (pi, k) in kernels.iter().enumerate() {
                    let t = Instant::now();
                    let (a, _) =
                        ao_in_memory(k, &dem.z, dem.width, dem.height, &dem.cells, &NoProgress)
                            .expect("ao");
                    times[pi].push(t.elapsed().as_secs_f64());
                    if round == 0 {
                        outputs[pi] = a;
                    }
                }
            }
            let median = common::median;
            for (pi, (name, _)) in presets.iter().enumerate() {
                let secs = median(times[pi].clone());
                totals[pi][ri] += secs;
                let speedup = median(
                    times[0]
                        .iter()
                        .zip(&times[pi])
                        .map(|(e, t)| e / t)
                        .collect(),
                );
                let (mean, p99, max) = errors(&outputs[pi], &outputs[0]);
                println!(
                    "| {} | {radius} | {name} | {secs:.3} | {speedup:.1}x | {mean:.3} | {p99} | {max} |",
                    dem.name
                );
            }
        }
    }
    if let (Some(i30), Some(i300)) = (
        radii.iter().position(|&r| r == 30.0),
        radii.iter().position(|&r| r == 300.0),
    ) {
        println!("\n| preset | cost growth: time at radius 300 / time at radius 30 (all DEMs) |");
        println!("|---|---|");
        for (pi, (name, _)) in presets.iter().enumerate() {
            println!("| {name} | {:.1} |", totals[pi][i300] / totals[pi][i30]);
        }
    }
}
