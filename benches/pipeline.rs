//! `bash scripts/bench-pipeline.sh` (`TERRAIN_AO_REPORT=1 cargo bench --bench pipeline`):
//! what the streaming engine costs on top of the kernel.
//!
//! Writes the deterministic synthetic mountains (default 5000 x 5000, 10 m cells) as a tiled
//! float32 GeoTIFF, then, in one run, times (a) the kernel alone on the whole raster in memory
//! and (b) the full `ao` pipeline (read, blocks, kernel, staging writes and commits), reporting
//! the AO phase and the COG phase separately, and (c) reading and decoding the input alone.
//! The AO phase is also given against the kernel alone on the same 1024 blocks, each whole on
//! one thread with as many at once as threads (how the pipeline computes them), the fairer
//! baseline for large sizes (where the one-block run pays for allocating and padding the
//! whole raster); the same blocks one after the other with their rows split over the threads
//! are shown too. Rounds alternate the runs; figures are medians. `TERRAIN_AO_BENCH_SIZE` overrides the
//! size, `TERRAIN_AO_BENCH_REPS` the rounds (3), `TERRAIN_AO_BENCH_COMPRESS` the input's
//! compression (DEFLATE; NONE isolates the pipeline from decoding), `TERRAIN_AO_BENCH_RADIUS`
//! and `TERRAIN_AO_BENCH_RAYS` the kernel (radius 30, 20 rays).

use std::time::Instant;

use gdal::raster::{Buffer, RasterCreationOptions};
use gdal::DriverManager;
use rayon::prelude::*;
use terrain_ao::engine::{ao_in_memory, render_ao, NoProgress, Progress, RenderJob, Split};
use terrain_ao::grid::{CellSize, Orientation};
use terrain_ao::kernel::{AoKernel, AoParams};
use terrain_ao::synth;

mod common;

/// Records when the AO phase ends (the COG phase starts), and the process CPU time then.
struct PhaseClock {
    cog_start: std::sync::Mutex<Option<Instant>>,
    ao_cpu: std::sync::Mutex<Option<f64>>,
}

impl Progress for PhaseClock {
    fn start(&self, phase: &'static str, _total: u64, _unit: &'static str) {
        if phase.contains("COG") {
            *self.cog_start.lock().unwrap() = Some(Instant::now());
            *self.ao_cpu.lock().unwrap() = Some(cpu_secs());
        }
    }
}

/// CPU seconds (user + system) of this process so far, from /proc (NaN where unavailable).
fn cpu_secs() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return f64::NAN;
    };
    let fields: Vec<&str> = stat
        .rsplit(')')
        .next()
        .unwrap_or("")
        .split_whitespace()
        .collect();
    let tick = |i: usize| {
        fields
            .get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    (tick(11) + tick(12)) / 100.0
}

/// One pipeline run of a round (seconds).
#[derive(Debug, Clone, Copy)]
struct Round {
    /// AO phase wall.
    ao: f64,
    /// COG phase wall.
    cog: f64,
    /// Kernel busy time the report gives.
    kernel: f64,
    /// Process CPU over the AO phase.
    cpu: f64,
    /// Reader thread CPU.
    reader: f64,
    /// Writer thread CPU in the AO phase.
    writer: f64,
}

fn main() {
    // A report generator that takes minutes: `cargo bench` runs criterion benches only.
    if !common::report_requested("pipeline", "scripts/bench-pipeline.sh") {
        return;
    }
    let n: usize = common::env_or("TERRAIN_AO_BENCH_SIZE", 5000);
    let cell = 10.0;
    let dir = tempfile::tempdir().unwrap();
    let dem = dir.path().join("synth.tif");
    let z = synth::mountains(n, n, 1);
    // TERRAIN_AO_BENCH_COMPRESS=NONE writes the input uncompressed (reads then cost little).
    let compress = std::env::var("TERRAIN_AO_BENCH_COMPRESS").unwrap_or_else(|_| "DEFLATE".into());
    {
        let drv = DriverManager::get_driver_by_name("GTiff").unwrap();
        let compress = compress.clone();
        let opts = RasterCreationOptions::from_iter([
            "TILED=YES".to_string(),
            format!("COMPRESS={compress}"),
            "PREDICTOR=3".to_string(),
        ]);
        let mut ds = drv
            .create_with_band_type_with_options::<f32, _>(&dem, n, n, 1, &opts)
            .unwrap();
        ds.set_geo_transform(&[500_000.0, cell, 0.0, 5_000_000.0, 0.0, -cell])
            .unwrap();
        ds.set_spatial_ref(&gdal::spatial_ref::SpatialRef::from_epsg(32631).unwrap())
            .unwrap();
        let mut band = ds.rasterband(1).unwrap();
        band.write((0, 0), (n, n), &mut Buffer::new((n, n), z.clone()))
            .unwrap();
    }
    // TERRAIN_AO_BENCH_RADIUS / _RAYS change the kernel's cost (the memory bench's cheap
    // kernel is radius 5, 8 rays): the cheaper the kernel, the more the I/O shows.
    let env_f64 = |k: &str| std::env::var(k).ok().and_then(|s| s.parse::<f64>().ok());
    let mut params = AoParams::default();
    if let Some(r) = env_f64("TERRAIN_AO_BENCH_RADIUS") {
        params.radius_cells = r;
    }
    if let Some(r) = env_f64("TERRAIN_AO_BENCH_RAYS") {
        params.rays = r as usize;
    }
    let kernel = AoKernel::new(&params, cell, Orientation::default()).unwrap();
    let cells = vec![CellSize { dx: cell, dy: cell }; n];
    let reps: usize = common::env_or("TERRAIN_AO_BENCH_REPS", 3).max(1);
    let blocks = [1024usize, 512];
    // Rounds alternate the runs, so a slow spell of the shared machine hits all of them;
    // each figure is the median over the rounds.
    let mut kernel_only = Vec::new();
    let mut decode = Vec::new();
    let mut blocked = Vec::new();
    let mut whole_blocks = Vec::new();
    let mut runs: Vec<Vec<Round>> = vec![Vec::new(); blocks.len()];
    for _ in 0..reps {
        let (t, c) = (Instant::now(), cpu_secs());
        let out = ao_in_memory(&kernel, &z, n, n, &cells, &NoProgress).unwrap();
        kernel_only.push((t.elapsed().as_secs_f64(), cpu_secs() - c));
        drop(out);
        // The kernel alone on the same 1024 blocks (with their halos), in memory: one after
        // the other with their rows split over the threads (timing only the kernel calls),
        // and as the pipeline computes them, each whole on one thread, as many at once as
        // threads (timing the whole loop): what the block layout costs without I/O.
        let mut in_kernel = 0.0;
        let mut prepared = Vec::new();
        let halo = terrain_ao::engine::halo_for_raster(&kernel, &cells, n, n);
        for row in (0..n).step_by(1024) {
            for col in (0..n).step_by(1024) {
                let core =
                    terrain_ao::grid::Window::new(col, row, 1024.min(n - col), 1024.min(n - row));
                let block = terrain_ao::grid::Block { core, halo };
                let clip = terrain_ao::kernel::clipped_window(&block, n, n);
                let part: Vec<f32> = (clip.row..clip.row_end())
                    .flat_map(|r| z[r * n + clip.col..r * n + clip.col_end()].iter().copied())
                    .collect();
                let dem = terrain_ao::kernel::DemBlock::from_raster_part(&block, n, n, &part);
                let mut a = vec![0.0f32; core.cells()];
                let cells = &cells[row..row + core.height];
                let t = Instant::now();
                terrain_ao::engine::compute_block(&kernel, &dem, cells, &mut a, Split::Rows)
                    .unwrap();
                in_kernel += t.elapsed().as_secs_f64();
                prepared.push((dem, row, a));
            }
        }
        blocked.push(in_kernel);
        let t = Instant::now();
        prepared.par_iter_mut().for_each(|(dem, row, a)| {
            let cells = &cells[*row..*row + dem.core().height];
            terrain_ao::engine::compute_block(&kernel, dem, cells, a, Split::Serial).unwrap();
        });
        whole_blocks.push(t.elapsed().as_secs_f64());
        drop(prepared);
        // Reading and decoding the input alone (one thread, like the pipeline's reader).
        let t = Instant::now();
        let src = terrain_ao::io::source::DemSource::open(&dem, 1, 1.0).unwrap();
        let whole = src
            .read_window(terrain_ao::grid::Window::new(0, 0, n, n))
            .unwrap();
        decode.push(t.elapsed().as_secs_f64());
        drop((whole, src));
        for (bi, &block) in blocks.iter().enumerate() {
            let mut job = RenderJob::new(&dem, dir.path().join(format!("ao_{block}.tif")));
            job.block_size = block;
            job.product = terrain_ao::products::Product::Ao {
                params,
                fast: Default::default(),
            };
            let clock = PhaseClock {
                cog_start: Default::default(),
                ao_cpu: Default::default(),
            };
            let (t, c) = (Instant::now(), cpu_secs());
            let report = render_ao(&job, &clock).unwrap();
            let ao_cpu = clock.ao_cpu.lock().unwrap().map_or(f64::NAN, |x| x - c);
            let total = t.elapsed().as_secs_f64();
            let cog_at = clock
                .cog_start
                .lock()
                .unwrap()
                .map_or(total, |c| (c - t).as_secs_f64());
            runs[bi].push(Round {
                ao: cog_at,
                cog: total - cog_at,
                kernel: report.kernel_time.as_secs_f64(),
                cpu: ao_cpu,
                reader: report.reader_cpu.map_or(f64::NAN, |d| d.as_secs_f64()),
                writer: report.writer_cpu.map_or(f64::NAN, |d| d.as_secs_f64()),
            });
            std::fs::remove_file(dir.path().join(format!("ao_{block}.tif"))).unwrap();
        }
    }
    let median = common::median;
    let kernel_wall: Vec<f64> = kernel_only.iter().map(|x| x.0).collect();
    let kernel_cpu: Vec<f64> = kernel_only.iter().map(|x| x.1).collect();
    // The median over the rounds of each round's `runs` over its `base`.
    let ratio =
        |runs: &[f64], base: &[f64]| median(runs.iter().zip(base).map(|(r, b)| r / b).collect());
    let k = median(kernel_wall.clone());
    let kc = median(kernel_cpu.clone());
    println!(
        "medians of {reps} rounds; input {compress}, {n} x {n} float32, radius {}, {} rays",
        params.radius_cells, params.rays
    );
    println!("(ratio = median over rounds of the run / the kernel-only run of the same round; CPU = process user + system seconds)");
    println!(
        "| run | AO phase (s) | COG phase (s) | kernel (s) | AO phase / kernel-only, wall | / blocked kernel-only | CPU | reader, writer threads (CPU-s) |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    println!(
        "| kernel only, in memory, one block | {k:.2} | - | {k:.2} | 1.00 | - | {kc:.2} CPU-s | - |"
    );
    let b = median(blocked.clone());
    let br = ratio(&blocked, &kernel_wall);
    println!(
        "| kernel only, in memory, blocks of 1024 one after the other, rows split | {b:.2} | - | {b:.2} | {br:.2} | {:.2} | - | - |",
        ratio(&blocked, &whole_blocks)
    );
    let w = median(whole_blocks.clone());
    let wr = ratio(&whole_blocks, &kernel_wall);
    println!(
        "| kernel only, in memory, blocks of 1024 each whole on a thread | {w:.2} | - | {w:.2} | {wr:.2} | 1.00 | - | - |"
    );
    for (bi, block) in blocks.iter().enumerate() {
        let r = &runs[bi];
        let aos: Vec<f64> = r.iter().map(|x| x.ao).collect();
        let cpus: Vec<f64> = r.iter().map(|x| x.cpu).collect();
        let ao = median(aos.clone());
        let cog = median(r.iter().map(|x| x.cog).collect());
        let kt = median(r.iter().map(|x| x.kernel).collect());
        let wall = ratio(&aos, &kernel_wall);
        let vs_blocked = ratio(&aos, &whole_blocks);
        let cpu = ratio(&cpus, &kernel_cpu);
        let rc = median(r.iter().map(|x| x.reader).collect());
        let wc = median(r.iter().map(|x| x.writer).collect());
        println!(
            "| pipeline, --block {block} | {ao:.2} | {cog:.2} | {kt:.2} | {wall:.2} | {vs_blocked:.2} | {cpu:.2} | {rc:.2}, {wc:.2} |"
        );
    }
    let d = median(decode.clone());
    println!(
        "| reading + decoding the input alone (one thread) | {d:.2} | - | - | {:.2} | - | - | - |",
        ratio(&decode, &kernel_wall)
    );
}
