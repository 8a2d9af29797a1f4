//! Criterion benchmarks of the AO kernel (stable Rust): the exact fast path per back-end and
//! the f64 reference, on a crop of the deterministic synthetic mountains (10 m cells), radius
//! 30, 20 rays; and every `--quality` preset on the bundled Big Tujunga DEM at radius 30 and
//! 300 with all threads (the timing half of `scripts/bench-accuracy.sh`, whose table also
//! measures the errors). Run with `cargo bench --bench kernel` (`-- presets` for the presets
//! only); the headline table for the 5000 x 5000 raster comes from `cargo bench --bench
//! table` (see `scripts/bench.sh`).

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use terrain_ao::engine::{ao_in_memory, NoProgress};
use terrain_ao::grid::{CellSize, Orientation};
use terrain_ao::kernel::reference::{self, RasterRef};
use terrain_ao::kernel::simd::Backend;
use terrain_ao::kernel::{AoKernel, AoParams, Quality};
use terrain_ao::synth;

fn kernel(c: &mut Criterion) {
    let n = 512;
    let cell = 10.0;
    let z = synth::mountains(n, n, 1);
    let cells = vec![CellSize { dx: cell, dy: cell }; n];
    let params = AoParams::default();
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let mut g = c.benchmark_group("ao_512x512_r30_1thread");
    g.sample_size(10);
    g.throughput(Throughput::Elements((n * n * params.rays * 30) as u64));
    for backend in Backend::available() {
        let k = AoKernel::new(&params, cell, Orientation::default())
            .unwrap()
            .with_backend(backend);
        g.bench_with_input(
            BenchmarkId::new("fast", format!("{backend:?}")),
            &k,
            |b, k| {
                b.iter(|| one.install(|| ao_in_memory(k, &z, n, n, &cells, &NoProgress).unwrap()))
            },
        );
    }
    let small = 96;
    let zc: Vec<f32> = (0..small * small)
        .map(|i| z[(i / small) * n + i % small])
        .collect();
    let rc = RasterRef {
        z: &zc,
        width: small,
        height: small,
        cells: &cells[..small],
        orientation: Orientation::default(),
        reference_cell_m: cell,
    };
    g.throughput(Throughput::Elements(
        (small * small * params.rays * 30) as u64,
    ));
    g.bench_function("reference_96x96", |b| {
        b.iter(|| reference::ambient_occlusion(&rc, &params).unwrap())
    });
    g.finish();
}

/// Every preset on the bundled Big Tujunga DEM (1197 x 643, 30 m), whole raster in memory.
fn presets(c: &mut Criterion) {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("data/bigtujunga_30m.tif");
    let src = terrain_ao::io::source::DemSource::open(&path, 1, 1.0).expect("bundled DEM");
    let (w, h) = (src.width(), src.height());
    let z = src
        .read_window(terrain_ao::grid::Window::new(0, 0, w, h))
        .expect("read");
    let g = *src.georef();
    let cells: Vec<CellSize> = (0..h).map(|r| g.cell_size(r)).collect();
    for radius in [30.0, 300.0] {
        let mut group = c.benchmark_group(format!("presets_bigtujunga_r{radius}"));
        group.sample_size(10);
        let params = AoParams {
            radius_cells: radius,
            ..AoParams::default()
        };
        for (name, q) in [
            ("exact", Quality::Exact),
            ("high", Quality::High),
            ("balanced", Quality::Balanced),
            ("fast", Quality::Fast),
            ("draft", Quality::Draft),
        ] {
            let k =
                AoKernel::with_fast(&params, g.reference_cell_m(), g.orientation(), q.options())
                    .expect("kernel");
            group.bench_function(name, |b| {
                b.iter(|| ao_in_memory(&k, &z, w, h, &cells, &NoProgress).unwrap())
            });
        }
        group.finish();
    }
}

criterion_group!(benches, kernel, presets);
criterion_main!(benches);
