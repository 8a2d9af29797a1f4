//! `cargo bench --bench pipeline`: what the streaming engine costs on top of the kernel.
//!
//! Writes the deterministic synthetic mountains (default 5000 x 5000, 10 m cells) as a tiled
//! float32 GeoTIFF, then, in one run, times (a) the kernel alone on the whole raster in memory
//! and (b) the full `ao` pipeline (read, blocks, kernel, staging writes and commits), reporting
//! the AO phase and the COG phase separately. `TERRAIN_AO_BENCH_SIZE` overrides the size.

use std::time::Instant;

use gdal::raster::{Buffer, RasterCreationOptions};
use gdal::DriverManager;
use terrain_ao::grid::{CellSize, Orientation};
use terrain_ao::kernel::{AoKernel, AoParams};
use terrain_ao::pipeline::{render_ao, RenderJob};
use terrain_ao::render::{ao_in_memory, NoProgress, Progress};
use terrain_ao::synth;

/// Records when the AO phase ends (the COG phase starts).
struct PhaseClock {
    cog_start: std::sync::Mutex<Option<Instant>>,
}

impl Progress for PhaseClock {
    fn start(&self, phase: &'static str, _total: u64, _unit: &'static str) {
        if phase.contains("COG") {
            *self.cog_start.lock().unwrap() = Some(Instant::now());
        }
    }
}

fn main() {
    let n: usize = std::env::var("TERRAIN_AO_BENCH_SIZE")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(5000);
    let cell = 10.0;
    let dir = tempfile::tempdir().unwrap();
    let dem = dir.path().join("synth.tif");
    let z = synth::mountains(n, n, 1);
    {
        let drv = DriverManager::get_driver_by_name("GTiff").unwrap();
        // TERRAIN_AO_BENCH_COMPRESS=NONE writes the input uncompressed (reads then cost little).
        let compress =
            std::env::var("TERRAIN_AO_BENCH_COMPRESS").unwrap_or_else(|_| "DEFLATE".into());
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
    let params = AoParams::default();
    let kernel = AoKernel::new(&params, cell, Orientation::default()).unwrap();
    let cells = vec![CellSize { dx: cell, dy: cell }; n];

    let t = Instant::now();
    let out = ao_in_memory(&kernel, &z, n, n, &cells, &NoProgress).unwrap();
    let kernel_only = t.elapsed().as_secs_f64();
    drop(out);
    drop(z);

    println!("| run | AO phase (s) | COG phase (s) | kernel (s) | AO phase / kernel-only |");
    println!("|---|---|---|---|---|");
    println!(
        "| kernel only, in memory, one block | {kernel_only:.2} | - | {kernel_only:.2} | 1.00 |"
    );
    for block in [1024usize, 512] {
        let mut job = RenderJob::new(&dem, dir.path().join(format!("ao_{block}.tif")));
        job.block_size = block;
        job.product = terrain_ao::products::Product::Ao {
            params,
            fast: Default::default(),
        };
        let clock = PhaseClock {
            cog_start: Default::default(),
        };
        let t = Instant::now();
        let report = render_ao(&job, &clock).unwrap();
        let total = t.elapsed().as_secs_f64();
        let cog_at = clock
            .cog_start
            .lock()
            .unwrap()
            .map_or(total, |c| (c - t).as_secs_f64());
        println!(
            "| pipeline, --block {block} | {cog_at:.2} | {:.2} | {:.2} | {:.2} |",
            total - cog_at,
            report.kernel_time.as_secs_f64(),
            cog_at / kernel_only
        );
    }
}
