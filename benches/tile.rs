//! Criterion benchmarks of the per-block work between kernel and writer: encoding a 1024 x 1024
//! block of A values as u8 / u16 tiles, nodata 0 ([`Tile::encode_in`] with recycled
//! buffers, on a worker thread in the pipeline) and the journal checksum of an encoded tile ([`Tile::checksum`], on the
//! writer thread), and the row pyramid's overview reductions of a band of rows (`pyramid`:
//! what the staging file's finish and the writer's overview feed run for every base row; an
//! even width, whose level 1 halves exactly, and an odd one, whose weights are fractional).
//! Run with `cargo bench --bench tile`. The A values are the AO of the synthetic mountains
//! (so the spread of values is real) with a nodata hole.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use terrain_ao::engine::buffers::RenderBuffers;
use terrain_ao::engine::{ao_in_memory, NoProgress};
use terrain_ao::grid::{CellSize, Orientation};
use terrain_ao::io::cog::Tile;
use terrain_ao::io::sink::OutputType;
use terrain_ao::kernel::{AoKernel, AoParams};
use terrain_ao::{synth, Window};

fn block_of_a(n: usize) -> Vec<f32> {
    let z = synth::mountains(n, n, 1);
    let cells = vec![CellSize { dx: 10.0, dy: 10.0 }; n];
    let params = AoParams {
        radius_cells: 5.0,
        rays: 8,
        ..AoParams::default()
    };
    let k = AoKernel::new(&params, 10.0, Orientation::default()).unwrap();
    let (mut a, _) = ao_in_memory(&k, &z, n, n, &cells, &NoProgress).unwrap();
    for v in a[n * n / 2..n * n / 2 + 3000].iter_mut() {
        *v = f32::NAN;
    }
    a
}

fn tile(c: &mut Criterion) {
    let n = 1024;
    let a = block_of_a(n);
    let window = Window::new(0, 0, n, n);
    let mut g = c.benchmark_group("tile_1024x1024");
    g.throughput(Throughput::Elements((n * n) as u64));
    for (name, ty) in [("u8", OutputType::U8), ("u16", OutputType::U16)] {
        // As in the pipeline: sample buffers come back for the next block.
        let buffers = RenderBuffers::new(4);
        g.bench_with_input(BenchmarkId::new("encode", name), &ty, |b, &ty| {
            b.iter_batched(
                || a.clone(),
                |a| Tile::encode_in(window, a, ty, &buffers).recycle(&buffers),
                criterion::BatchSize::LargeInput,
            )
        });
        let t = Tile::encode(window, a.clone(), ty);
        g.bench_with_input(BenchmarkId::new("checksum", name), &t, |b, t| {
            b.iter(|| t.checksum())
        });
    }
    g.finish();
}

fn pyramid(c: &mut Criterion) {
    use terrain_ao::io::tiff::overview::{Pyramid, PyramidConfig};
    use terrain_ao::io::tiff::Resampling;
    let n = 1024;
    let a = block_of_a(n);
    // u8 rows as the output has them (nodata 0), 4 blocks wide.
    let block: Vec<u8> = a
        .iter()
        .map(|v| {
            if v.is_nan() {
                0
            } else {
                (1.0 + v * 254.0) as u8
            }
        })
        .collect();
    let mut g = c.benchmark_group("pyramid_u8");
    g.sample_size(10);
    for width in [4096usize, 4097] {
        let rows: Vec<u8> = (0..n)
            .flat_map(|r| (0..width).map(move |x| (r, x)))
            .map(|(r, x)| block[r * n + x % n])
            .collect();
        g.throughput(Throughput::Elements((width * n) as u64));
        g.bench_with_input(BenchmarkId::new("rows", width), &rows, |b, rows| {
            b.iter(|| {
                let mut p = Pyramid::<u8>::new(PyramidConfig {
                    width,
                    height: 4 * n,
                    tile: 512,
                    bands: 1,
                    nodata: Some(0.0),
                    resampling: Resampling::Average,
                    overviews: true,
                    emit_base: false,
                })
                .unwrap();
                let mut tiles = 0usize;
                for row in rows.chunks_exact(width) {
                    p.push_row(row, &mut |_t| {
                        tiles += 1;
                        Ok::<(), terrain_ao::Error>(())
                    })
                    .unwrap();
                }
                tiles
            })
        });
    }
    g.finish();
}

criterion_group!(benches, tile, pyramid);
criterion_main!(benches);
