//! `bash scripts/bench.sh` (`TERRAIN_AO_REPORT=1 cargo bench --bench table`):
//! the AO engine's headline figures as a markdown table.
//!
//! - the exact fast path on the synthetic 5000 x 5000 DEM (10 m cells), radius 30, 20 rays,
//!   step 1, all threads: median wall time of several runs, ray samples per second, time per
//!   megacell;
//! - the same fast path and the f64 reference on one crop, single-threaded, for the speed
//!   ratio (measured in the same run, so machine noise mostly cancels).
//!
//! `TERRAIN_AO_BENCH_SIZE` overrides 5000 (e.g. 2000 for a quick look); `TERRAIN_AO_SIMD`
//! forces a back-end.

use std::time::{Duration, Instant};

use terrain_ao::engine::{ao_in_memory, NoProgress};
use terrain_ao::grid::{CellSize, Orientation};
use terrain_ao::kernel::reference::{self, RasterRef};
use terrain_ao::kernel::{AoKernel, AoParams, Backend};
use terrain_ao::synth;

mod common;

fn median(v: Vec<Duration>) -> Duration {
    common::median_by(v, Ord::cmp)
}

fn main() {
    // A report generator that takes minutes: `cargo bench` runs criterion benches only.
    if !common::report_requested("table", "scripts/bench.sh") {
        return;
    }
    let n: usize = common::env_or("TERRAIN_AO_BENCH_SIZE", 5000);
    let runs: usize = common::env_or("TERRAIN_AO_BENCH_RUNS", 5);
    let cell = 10.0;
    let params = AoParams::default();
    let z = synth::mountains(n, n, 1);
    let cells = vec![CellSize { dx: cell, dy: cell }; n];
    let kernel = AoKernel::new(&params, cell, Orientation::default())
        .unwrap()
        .with_backend(Backend::detect());
    let samples_per_cell = (params.rays * 30) as f64;
    let threads = rayon::current_num_threads();

    // Whole raster, all threads.
    let mut times = Vec::new();
    for _ in 0..runs {
        let t = Instant::now();
        let out = ao_in_memory(&kernel, &z, n, n, &cells, &NoProgress).unwrap();
        times.push(t.elapsed());
        std::hint::black_box(out);
    }
    let full = median(times);
    let cells_total = (n * n) as f64;

    // One crop, one thread: fast vs reference.
    let c = 300.min(n);
    let crop: Vec<f32> = (0..c * c)
        .map(|i| z[(i / c + 100) * n + i % c + 100])
        .collect();
    let crop_cells = vec![CellSize { dx: cell, dy: cell }; c];
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let mut ft = Vec::new();
    for _ in 0..runs {
        let t = Instant::now();
        let out =
            one.install(|| ao_in_memory(&kernel, &crop, c, c, &crop_cells, &NoProgress).unwrap());
        ft.push(t.elapsed());
        std::hint::black_box(out);
    }
    let fast_crop = median(ft);
    let r = RasterRef {
        z: &crop,
        width: c,
        height: c,
        cells: &crop_cells,
        orientation: Orientation::default(),
        reference_cell_m: cell,
    };
    let t = Instant::now();
    std::hint::black_box(reference::ambient_occlusion(&r, &params).unwrap());
    let ref_crop = t.elapsed();

    let sps = cells_total * samples_per_cell / full.as_secs_f64();
    println!(
        "AO engine benchmark (backend {:?}, {threads} threads, radius 30, 20 rays, step 1)\n",
        kernel.backend()
    );
    println!("| case | time (median of {runs}) | samples/s | ms per megacell |");
    println!("|---|---|---|---|");
    println!(
        "| exact fast path, synthetic {n} x {n}, {threads} threads | {:.3} s | {:.2e} | {:.1} |",
        full.as_secs_f64(),
        sps,
        full.as_secs_f64() * 1e3 / (cells_total / 1e6)
    );
    let crop_cells_n = (c * c) as f64;
    println!(
        "| exact fast path, {c} x {c} crop, 1 thread | {:.4} s | {:.2e} | {:.1} |",
        fast_crop.as_secs_f64(),
        crop_cells_n * samples_per_cell / fast_crop.as_secs_f64(),
        fast_crop.as_secs_f64() * 1e3 / (crop_cells_n / 1e6)
    );
    println!(
        "| f64 reference, {c} x {c} crop, 1 thread (1 run) | {:.3} s | {:.2e} | {:.1} |",
        ref_crop.as_secs_f64(),
        crop_cells_n * samples_per_cell / ref_crop.as_secs_f64(),
        ref_crop.as_secs_f64() * 1e3 / (crop_cells_n / 1e6)
    );
    println!(
        "\nfast / reference speed ratio on the crop (1 thread each): {:.0}x",
        ref_crop.as_secs_f64() / fast_crop.as_secs_f64()
    );
}
