//! The kernel on blocks: any split of a raster into blocks with the kernel's halo, and any
//! split of rows over threads, gives the whole-raster result bit for bit.

mod common;

use common::{have_shared, Crop};
use terrain_ao::grid::{Block, CellSize, Window};
use terrain_ao::kernel::Backend;
use terrain_ao::kernel::{clipped_window, AoKernel, AoParams, DemBlock, Falloff};
use terrain_ao::Error;

/// Cuts `crop` into cores of `bw x bh` cells, pads each core's block (halo `halo(core)`) from
/// the crop as the reader pads a raster's, and pastes the tile `tile(block, core)` computes of
/// it into the assembled raster.
fn blockwise(
    crop: &Crop,
    (bw, bh): (usize, usize),
    halo: impl Fn(Window) -> usize,
    mut tile: impl FnMut(&DemBlock, Window) -> Vec<f32>,
) -> Vec<f32> {
    let (w, h) = (crop.width, crop.height);
    let mut out = vec![f32::NAN; w * h];
    for row in (0..h).step_by(bh) {
        for col in (0..w).step_by(bw) {
            let core = Window::new(col, row, bw.min(w - col), bh.min(h - row));
            let block = Block {
                core,
                halo: halo(core),
            };
            let clip = clipped_window(&block, w, h);
            let part: Vec<f32> = (clip.row..clip.row_end())
                .flat_map(|r| {
                    crop.z[r * w + clip.col..r * w + clip.col_end()]
                        .iter()
                        .copied()
                })
                .collect();
            let dem = DemBlock::from_raster_part(&block, w, h, &part);
            let tile = tile(&dem, core);
            for r in 0..core.height {
                out[(core.row + r) * w + core.col..(core.row + r) * w + core.col_end()]
                    .copy_from_slice(&tile[r * core.width..(r + 1) * core.width]);
            }
        }
    }
    out
}

/// Renders `crop` block by block (blocks of `bw x bh` cells, halo from the kernel) and
/// returns the assembled raster.
fn by_blocks(crop: &Crop, kernel: &AoKernel, bw: usize, bh: usize) -> Vec<f32> {
    let cells = |core: Window| &crop.cells[core.row..core.row_end()];
    blockwise(
        crop,
        (bw, bh),
        |core| kernel.halo_for(cells(core).iter().copied()),
        |dem, core| {
            let mut tile = vec![0.0f32; core.cells()];
            kernel
                .run_rows(dem, cells(core), 0..core.height, &mut tile)
                .unwrap();
            tile
        },
    )
}

fn assert_bitwise_equal(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()),
            "{what}: cell {i} differs: {x} vs {y}"
        );
    }
}

fn matrix(name: &str, window: Window) {
    if !have_shared(name) {
        eprintln!("skipping {name}: not present");
        return;
    }
    let crop = Crop::load(name, Some(window));
    let params = [
        AoParams {
            radius_cells: 10.0,
            ..AoParams::default()
        },
        AoParams {
            radius_cells: 7.0,
            aperture_deg: 135.0,
            flat: 3.0,
            step_cells: 0.8,
            ..AoParams::default()
        },
        AoParams {
            radius_cells: 5.0,
            rays: 6,
            falloff: Falloff::None,
            ..AoParams::default()
        },
    ];
    for p in params {
        for backend in common::backends(name) {
            let kernel = common::on_backend(
                AoKernel::new(&p, crop.reference_cell_m, crop.georef.orientation()).unwrap(),
                backend,
            );
            let whole = crop.run(&kernel);
            // Block sizes: tiny (narrower than a vector), odd, not a multiple of anything,
            // and one block.
            for (bw, bh) in [
                (5, 7),
                (13, 11),
                (40, 23),
                (64, 64),
                (crop.width, crop.height),
            ] {
                let tiled = by_blocks(&crop, &kernel, bw, bh);
                assert_bitwise_equal(
                    &whole,
                    &tiled,
                    &format!("{name} {backend:?} {bw}x{bh} {p:?}"),
                );
            }
            // Row splits over 1 and 2 threads.
            for threads in [1, 2] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let again = pool.install(|| crop.run(&kernel));
                assert_bitwise_equal(&whole, &again, &format!("{name} {threads} threads"));
            }
        }
    }
}

#[test]
fn blocks_equal_whole_projected() {
    matrix("bigtujunga_30m.tif", Window::new(200, 100, 97, 71));
}

#[test]
fn blocks_equal_whole_geographic_with_voids() {
    matrix("N44E005.hgt", Window::new(620, 860, 83, 66));
}

#[test]
fn blocks_equal_whole_nan_holes() {
    matrix("slovenia_lidar_1m_nan.tif", Window::new(0, 0, 90, 75));
}

#[test]
fn a_halo_too_small_is_an_error_not_a_wrong_answer() {
    let crop = Crop::load("bigtujunga_30m.tif", Some(Window::new(0, 0, 60, 60)));
    let p = AoParams {
        radius_cells: 10.0,
        ..AoParams::default()
    };
    let kernel = AoKernel::new(&p, crop.reference_cell_m, crop.georef.orientation()).unwrap();
    let core = Window::new(20, 20, 20, 20);
    let block = Block { core, halo: 5 };
    let clip = clipped_window(&block, 60, 60);
    let part: Vec<f32> = (clip.row..clip.row_end())
        .flat_map(|r| {
            crop.z[r * 60 + clip.col..r * 60 + clip.col_end()]
                .iter()
                .copied()
        })
        .collect();
    let dem = DemBlock::from_raster_part(&block, 60, 60, &part);
    let mut out = vec![0.0; 400];
    let err = kernel
        .run_rows(&dem, &crop.cells[20..40], 0..20, &mut out)
        .unwrap_err();
    assert!(
        matches!(err, Error::HaloTooSmall { need, .. } if need == 12),
        "{err}"
    );
}

#[test]
fn fast_presets_are_seamless_too() {
    use terrain_ao::kernel::Quality;
    let crop = Crop::load("bigtujunga_30m.tif", Some(Window::new(100, 100, 150, 120)));
    for q in [
        Quality::High,
        Quality::Balanced,
        Quality::Fast,
        Quality::Draft,
    ] {
        let mut fast = q.options();
        fast.smoothing_cells = 1.5; // details < 1 as well
        let p = AoParams {
            radius_cells: 45.0,
            ..AoParams::default()
        };
        let kernel = crop.kernel(&p, fast);
        let whole = crop.run(&kernel);
        for (bw, bh) in [(13, 11), (64, 37)] {
            let tiled = by_blocks(&crop, &kernel, bw, bh);
            assert_bitwise_equal(&whole, &tiled, &format!("{q:?} {bw}x{bh}"));
        }
    }
}

/// The coarse levels at a large radius on a geographic DEM: levels up to 32 cells, halos
/// capped at the crop's size (so samples beyond the buffer take the gathered path in some
/// layouts and the interior one in others), per-row cell sizes.
#[test]
fn coarse_levels_are_seamless_on_a_geographic_dem() {
    use terrain_ao::kernel::Quality;
    if !have_shared("N44E005.hgt") {
        eprintln!("skipping: N44E005.hgt not present");
        return;
    }
    let crop = Crop::load("N44E005.hgt", Some(Window::new(300, 400, 150, 120)));
    for q in [Quality::Balanced, Quality::Fast, Quality::Draft] {
        let p = AoParams {
            radius_cells: 120.0,
            ..AoParams::default()
        };
        let kernel = crop.kernel(&p, q.options());
        let whole = crop.run(&kernel);
        for (bw, bh) in [(13, 11), (64, 37), (150, 1)] {
            let tiled = by_blocks(&crop, &kernel, bw, bh);
            assert_bitwise_equal(&whole, &tiled, &format!("{q:?} {bw}x{bh}"));
        }
    }
}

/// Runs `product`, bound to `crop` taken as a whole raster (`georef`), block by block
/// (`bw x bh` cores, the product's halo plus `extra_halo`), rows spread as `split` says, and
/// returns the assembled raster.
fn product_by_blocks(
    crop: &Crop,
    kernel: &dyn terrain_ao::products::BlockKernel,
    georef: &terrain_ao::units::Georef,
    (bw, bh): (usize, usize),
    extra_halo: usize,
    split: terrain_ao::engine::Split,
) -> Vec<f32> {
    let cells = |core: Window| -> Vec<CellSize> {
        (core.row..core.row_end())
            .map(|r| georef.cell_size(r))
            .collect()
    };
    blockwise(
        crop,
        (bw, bh),
        |core| kernel.halo_for(&mut cells(core).iter().copied()) + extra_halo,
        |dem, core| {
            let mut tile = vec![0.0f32; core.cells()];
            kernel.compute(dem, &cells(core), &mut tile, split).unwrap();
            tile
        },
    )
}

/// A recipe whose layers are masked by the blurred slope (and elevation) of a geographic DEM
/// with voids: the blur reaches past the raster's edges, where every block size, halo and
/// thread count must see the same slope values as the whole raster does.
#[test]
fn recipe_masks_with_blur_are_seamless_on_a_geographic_dem() {
    use terrain_ao::compose::recipe::Recipe;
    use terrain_ao::engine::Split;
    use terrain_ao::products::Product;
    use terrain_ao::units::Georef;
    if !have_shared("N44E005.hgt") {
        eprintln!("skipping: N44E005.hgt not present");
        return;
    }
    let window = Window::new(880, 240, 160, 130);
    let crop = Crop::load("N44E005.hgt", Some(window));
    // The crop is the raster: its first row is the raster's first row.
    let georef = Georef {
        geotransform: crop.georef.geotransform.for_window(&window),
        units: crop.georef.units,
        height: crop.height,
    };
    let recipe = Recipe::from_toml(
        "[[layer]]\nkind = \"hillshade\"\n\n\
         [[layer]]\nkind = \"constant\"\nvalue = 0.2\nblend = \"multiply\"\n\
         [layer.mask]\nsource = \"slope\"\nfrom = 5\nto = 30\nblur = 10\n\n\
         [[layer]]\nkind = \"slope\"\nblend = \"multiply\"\nopacity = 0.5\n\
         [layer.mask]\nsource = \"elevation\"\nfrom = 400\nto = 1500\nblur = 3.5\n",
        "seamless.toml",
    )
    .unwrap();
    let product = Product::Recipe(Box::new(recipe));
    let kernel = product
        .bind(&georef, 0.0, (crop.width, crop.height), "", Backend::best())
        .unwrap();
    let kernel = kernel.as_ref();
    let whole = (crop.width, crop.height);
    let reference = product_by_blocks(&crop, kernel, &georef, whole, 0, Split::Serial);
    assert!(reference.iter().any(|v| v.is_nan()), "the crop has voids");
    for (size, extra) in [
        ((13, 11), 0),
        ((40, 23), 7),
        ((64, 64), 0),
        ((160, 1), 0),
        ((1, 130), 3),
        (whole, 5),
    ] {
        let tiled = product_by_blocks(&crop, kernel, &georef, size, extra, Split::Serial);
        assert_bitwise_equal(
            &reference,
            &tiled,
            &format!("blocks of {size:?}, halo + {extra}"),
        );
    }
    for threads in [1, 2, 3] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        for size in [whole, (64, 37)] {
            let again =
                pool.install(|| product_by_blocks(&crop, kernel, &georef, size, 0, Split::Rows));
            assert_bitwise_equal(
                &reference,
                &again,
                &format!("{threads} threads, blocks of {size:?}"),
            );
        }
    }
}
