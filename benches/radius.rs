//! `bash scripts/bench-radius.sh` (`TERRAIN_AO_REPORT=1 cargo bench --bench radius`): how the
//! exact AO path's speed holds up at large radii (issue #15), as a markdown table.
//!
//! - exact samples per second at each radius of `TERRAIN_AO_BENCH_RADII` (default `30,100,300`)
//!   on the same synthetic DEM (`TERRAIN_AO_BENCH_SIZE`, default 2000, 10 m cells, 20 rays,
//!   step 1, all threads, in memory), in alternating rounds (r30, r100, r300, r30, ...:
//!   `TERRAIN_AO_BENCH_ROUNDS`, default 5), so that a shared machine's drift hits every radius
//!   alike; each round's ratio against the first radius, then the medians;
//! - exact samples per second at radius 30 on a `TERRAIN_AO_BENCH_BIG` square (default 5000,
//!   0 to skip), median of `TERRAIN_AO_BENCH_BIG_RUNS` (default 3) runs.
//!
//! Samples are cells x rays x samples per ray (`floor(radius / step)`), the count the contract
//! defines, whether or not a sample raises the horizon. `TERRAIN_AO_SIMD` forces a back-end.
//! One round of one radius with `TERRAIN_AO_BENCH_BIG=0` is what the cache profile runs under
//! `valgrind --tool=cachegrind` (see `docs/performance.md`).

use std::time::Instant;

use terrain_ao::engine::{ao_in_memory, NoProgress};
use terrain_ao::grid::{CellSize, Orientation};
use terrain_ao::kernel::{AoKernel, AoParams, Backend};
use terrain_ao::synth;

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// Exact AO of the `n` x `n` mountains at `radius` cells: (seconds, samples per second).
fn run(z: &[f32], n: usize, radius: f64, backend: Backend) -> (f64, f64) {
    let cell = 10.0;
    let params = AoParams {
        radius_cells: radius,
        ..AoParams::default()
    };
    let kernel = AoKernel::new(&params, cell, Orientation::default())
        .expect("kernel")
        .with_backend(backend);
    let cells = vec![CellSize { dx: cell, dy: cell }; n];
    let samples = (n * n * params.rays) as f64 * (radius / params.step_cells).floor();
    let t = Instant::now();
    let out = ao_in_memory(&kernel, z, n, n, &cells, &NoProgress).expect("ao");
    let s = t.elapsed().as_secs_f64();
    std::hint::black_box(out);
    (s, samples / s)
}

fn main() {
    // A report generator that takes minutes: `cargo bench` runs criterion benches only.
    if std::env::var_os("TERRAIN_AO_REPORT").is_none() {
        eprintln!("radius: a report generator, skipped; run `bash scripts/bench-radius.sh` (or set TERRAIN_AO_REPORT=1)");
        return;
    }
    let n = env_usize("TERRAIN_AO_BENCH_SIZE", 2000);
    let rounds = env_usize("TERRAIN_AO_BENCH_ROUNDS", 5).max(1);
    let big = env_usize("TERRAIN_AO_BENCH_BIG", 5000);
    let big_runs = env_usize("TERRAIN_AO_BENCH_BIG_RUNS", 3).max(1);
    let radii: Vec<f64> = std::env::var("TERRAIN_AO_BENCH_RADII")
        .unwrap_or_else(|_| "30,100,300".into())
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect();
    assert!(!radii.is_empty(), "TERRAIN_AO_BENCH_RADII: no radius");
    let backend = Backend::detect();
    let threads = rayon::current_num_threads();
    println!(
        "exact AO, synthetic {n} x {n}, 10 m cells, 20 rays, step 1, {threads} threads, back-end {}\n",
        backend.name()
    );
    let z = synth::mountains(n, n, 1);
    // rates[i][round], ratios[i][round] against radius 0 of the same round.
    let mut rates = vec![Vec::new(); radii.len()];
    let mut ratios = vec![Vec::new(); radii.len()];
    println!(
        "| round | radius | seconds | G samples/s | vs r{} |",
        radii[0]
    );
    println!("|---|---|---|---|---|");
    for round in 0..rounds {
        let mut first = 0.0;
        for (i, &r) in radii.iter().enumerate() {
            let (s, rate) = run(&z, n, r, backend);
            if i == 0 {
                first = rate;
            }
            rates[i].push(rate);
            ratios[i].push(rate / first);
            println!(
                "| {round} | {r} | {s:.3} | {:.3} | {:.3} |",
                rate / 1e9,
                rate / first
            );
        }
    }
    println!(
        "\n| radius | median G samples/s | median ratio vs r{} | min ratio | max ratio |",
        radii[0]
    );
    println!("|---|---|---|---|---|");
    for (i, &r) in radii.iter().enumerate() {
        let lo = ratios[i].iter().copied().fold(f64::INFINITY, f64::min);
        let hi = ratios[i].iter().copied().fold(0.0, f64::max);
        println!(
            "| {r} | {:.3} | {:.3} | {lo:.3} | {hi:.3} |",
            median(rates[i].clone()) / 1e9,
            median(ratios[i].clone())
        );
    }
    if big > 0 {
        let z = synth::mountains(big, big, 1);
        let mut secs = Vec::new();
        let mut rate = Vec::new();
        for _ in 0..big_runs {
            let (s, r) = run(&z, big, 30.0, backend);
            secs.push(s);
            rate.push(r);
        }
        println!(
            "\nexact r30 on {big} x {big} in memory: median {:.3} s, {:.3} G samples/s ({big_runs} runs)",
            median(secs),
            median(rate) / 1e9
        );
    }
}
