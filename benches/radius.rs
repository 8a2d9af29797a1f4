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
//! - with `TERRAIN_AO_BENCH_ORDER=both` (default `auto`, the kernel's own choice), each
//!   radius of each round runs in both loop orders of the exact path, each pair of vectors
//!   through all its rays at once (`pairs`) and the band sweep (`bands`), in turns (which one
//!   goes first alternates by round), then per radius the median of each round's
//!   pairs / bands samples/s ratio: the measurement behind the kernel's
//!   [`AoKernel::pair_order_max_steps`] threshold (e.g. `TERRAIN_AO_BENCH_RADII=5,10,16,20,30,50
//!   TERRAIN_AO_BENCH_ORDER=both TERRAIN_AO_BENCH_BIG=0`); `TERRAIN_AO_BENCH_RAYS` sets the rays
//!   (default 20); `pairs` or `bands` runs that order alone (for a profiler).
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

/// Exact AO of the `n` x `n` mountains at `radius` cells with `rays` rays, in the loop order
/// `order` (a [`AoKernel::with_pair_order_max_steps`] threshold; `None`: the kernel's own):
/// (seconds, samples per second).
fn run(
    z: &[f32],
    n: usize,
    radius: f64,
    rays: usize,
    order: Option<usize>,
    backend: Backend,
) -> (f64, f64) {
    let cell = 10.0;
    let params = AoParams {
        radius_cells: radius,
        rays,
        ..AoParams::default()
    };
    let mut kernel = AoKernel::new(&params, cell, Orientation::default())
        .expect("kernel")
        .with_backend(backend);
    if let Some(steps) = order {
        kernel = kernel.with_pair_order_max_steps(steps);
    }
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
    let rays = env_usize("TERRAIN_AO_BENCH_RAYS", AoParams::default().rays);
    // (name, threshold): `pairs` takes every ray at once whatever its length, `bands` never.
    let orders: Vec<(&str, Option<usize>)> = match std::env::var("TERRAIN_AO_BENCH_ORDER")
        .as_deref()
    {
        Ok("both") => vec![("pairs", Some(usize::MAX)), ("bands", Some(0))],
        Ok("pairs") => vec![("pairs", Some(usize::MAX))],
        Ok("bands") => vec![("bands", Some(0))],
        Ok("auto") | Err(_) => vec![("auto", None)],
        Ok(other) => panic!("TERRAIN_AO_BENCH_ORDER: {other:?}, not auto, both, pairs or bands"),
    };
    let backend = Backend::detect();
    let threads = rayon::current_num_threads();
    println!(
        "exact AO, synthetic {n} x {n}, 10 m cells, {rays} rays, step 1, {threads} threads, back-end {}, default pair order up to {} steps\n",
        backend.name(),
        AoKernel::new(&AoParams::default(), 10.0, Orientation::default())
            .expect("kernel")
            .pair_order_max_steps()
    );
    let z = synth::mountains(n, n, 1);
    // rates[i][o][round]; ratios[i][o][round] against radius 0 in the same order and round.
    let mut rates = vec![vec![Vec::new(); orders.len()]; radii.len()];
    let mut ratios = vec![vec![Vec::new(); orders.len()]; radii.len()];
    println!(
        "| round | radius | order | seconds | G samples/s | vs r{} |",
        radii[0]
    );
    println!("|---|---|---|---|---|---|");
    for round in 0..rounds {
        let mut first = vec![0.0; orders.len()];
        for (i, &r) in radii.iter().enumerate() {
            for turn in 0..orders.len() {
                // Alternate which order goes first, so that a drift between them cancels.
                let o = (turn + round) % orders.len();
                let (name, order) = orders[o];
                let (s, rate) = run(&z, n, r, rays, order, backend);
                if i == 0 {
                    first[o] = rate;
                }
                rates[i][o].push(rate);
                ratios[i][o].push(rate / first[o]);
                println!(
                    "| {round} | {r} | {name} | {s:.3} | {:.3} | {:.3} |",
                    rate / 1e9,
                    rate / first[o]
                );
            }
        }
    }
    let range = |v: &[f64]| {
        let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = v.iter().copied().fold(0.0, f64::max);
        (lo, hi)
    };
    println!(
        "\n| radius | order | median G samples/s | median ratio vs r{} | min ratio | max ratio |",
        radii[0]
    );
    println!("|---|---|---|---|---|---|");
    for (i, &r) in radii.iter().enumerate() {
        for (o, (name, _)) in orders.iter().enumerate() {
            let (lo, hi) = range(&ratios[i][o]);
            println!(
                "| {r} | {name} | {:.3} | {:.3} | {lo:.3} | {hi:.3} |",
                median(rates[i][o].clone()) / 1e9,
                median(ratios[i][o].clone())
            );
        }
    }
    if orders.len() == 2 {
        println!("\n| radius | median pairs / bands (samples/s, per round) | min | max |");
        println!("|---|---|---|---|");
        for (i, &r) in radii.iter().enumerate() {
            let per_round: Vec<f64> = rates[i][0]
                .iter()
                .zip(&rates[i][1])
                .map(|(p, b)| p / b)
                .collect();
            let (lo, hi) = range(&per_round);
            println!("| {r} | {:.3} | {lo:.3} | {hi:.3} |", median(per_round));
        }
    }
    if big > 0 {
        let z = synth::mountains(big, big, 1);
        let mut secs = Vec::new();
        let mut rate = Vec::new();
        for _ in 0..big_runs {
            let (s, r) = run(&z, big, 30.0, rays, None, backend);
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
