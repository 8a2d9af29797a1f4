use std::sync::mpsc;

use super::*;
use crate::io::block_tiles::tests::{f32_image, u8_image};
use crate::io::block_tiles::TilesAt;
use crate::io::cog::{Tile, TileData};
use crate::io::tiff::tiling::{make_tiles, BaseCells, NoStoredTiles};
use crate::io::tile_store::TileFile;

/// One band of `width` columns, row-major: the whole image (the reference's cells), or a
/// staging file in memory (nodata until a block's cells are written into it).
struct Image<T> {
    width: usize,
    cells: Vec<T>,
}

impl<T: Copy + Send + Sync> BaseCells<T> for Image<T> {
    fn read(&self, w: Window) -> Result<Vec<T>> {
        let mut v = Vec::with_capacity(w.cells());
        for r in w.row..w.row_end() {
            v.extend_from_slice(&self.cells[r * self.width + w.col..r * self.width + w.col_end()]);
        }
        Ok(v)
    }
}

impl<T: Sample> StripSource<T> for Image<T> {
    fn read(&mut self, row0: usize, h: usize) -> Result<&[T]> {
        Ok(&self.cells[row0 * self.width..(row0 + h) * self.width])
    }
}

fn overlaps(a: Window, b: Window) -> bool {
    a.col < b.col_end() && b.col < a.col_end() && a.row < b.row_end() && b.row < a.row_end()
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

/// Two "workers" put the blocks of `cells` (a `size` image of one band) into a base-only
/// store, in an order that is neither the plan's nor its reverse, and hand each block's
/// window to the "writer", which writes its cells into the staging rows and advances the
/// feed; the blocks at `skipped` (indices in plan order) are all nodata and only handed
/// over, as the engine does. Then every overview tile stored is the row pyramid's (the
/// staging file's finish), and the base tiles are those of the computed blocks.
fn feed_case<T: StreamSample + GdalType>(
    size: (usize, usize),
    block: usize,
    cog: &CogOptions,
    output_type: OutputType,
    cells: Vec<T>,
    skipped: &[usize],
    data: impl Fn(Vec<T>) -> TileData + Sync,
) {
    let what = format!("{size:?} in blocks of {block}, tiles of {}", cog.block_size);
    let dir = tempfile::tempdir().unwrap();
    let store = BlockTiles::base_only(size, output_type, cog, block, TilesAt::Unnamed(dir.path()))
        .unwrap()
        .expect("blocks of whole tiles");
    let mut feed = Feed::<T>::new(size, output_type, cog).unwrap();
    let (w, h) = size;
    let mut blocks = Vec::new();
    for r in (0..h).step_by(block) {
        for c in (0..w).step_by(block) {
            blocks.push(Window::new(c, r, block.min(w - c), block.min(h - r)));
        }
    }
    let skipped: Vec<Window> = skipped.iter().map(|&i| blocks[i]).collect();
    let n = blocks.len();
    let stride = (n / 2 + 1..).find(|s| gcd(*s, n) == 1).unwrap();
    let order: Vec<Window> = (0..n).map(|i| blocks[i * stride % n]).collect();
    let fill = style_for::<T>(output_type, cog).fill();
    let mut cells = cells;
    for b in &skipped {
        for r in b.row..b.row_end() {
            cells[r * w + b.col..r * w + b.col_end()].fill(fill);
        }
    }
    let image = Image { width: w, cells };
    let mut staged = Image {
        width: w,
        cells: vec![fill; image.cells.len()],
    };
    let (tx, rx) = mpsc::channel::<Window>();
    std::thread::scope(|scope| {
        for half in 0..2 {
            let (store, order, image, data, skipped) = (&store, &order, &image, &data, &skipped);
            let tx = tx.clone();
            scope.spawn(move || {
                for b in order.iter().skip(half).step_by(2) {
                    if !skipped.contains(b) {
                        let cells = BaseCells::read(image, *b).unwrap();
                        store.put(&Tile {
                            window: *b,
                            data: data(cells),
                        });
                    }
                    tx.send(*b).unwrap();
                }
            });
        }
        drop(tx);
        for b in rx {
            if !skipped.contains(&b) {
                for r in b.row..b.row_end() {
                    let at = r * w + b.col..r * w + b.col_end();
                    staged.cells[at.clone()].copy_from_slice(&image.cells[at]);
                }
            }
            feed.filled(b).unwrap();
            feed.advance(&mut staged, &store).unwrap();
        }
    });
    assert!(feed.is_complete(), "{what}: every strip went through");
    assert!(store.usable(), "{what}: every put succeeded");
    let grid = super::super::block_tiles::grid_for(size, output_type, cog);
    let reference = TileFile::unnamed_in(dir.path()).unwrap();
    make_tiles(
        &grid,
        &style_for::<T>(output_type, cog),
        &image,
        &NoStoredTiles,
        &|_| true,
        1,
        &reference,
        &|_| {},
    )
    .unwrap();
    assert!(grid.levels() > 2, "{what}: overviews to make");
    let mut base_missing = 0;
    for key in reference.keys() {
        let got = store.stored(key).unwrap();
        if key.0 == 0 && got.is_none() {
            let tw = grid.window(key);
            assert!(
                skipped.iter().any(|&s| overlaps(s, tw)),
                "{what}: base tile {key:?} of a computed block is missing"
            );
            base_missing += 1;
            continue;
        }
        assert!(got == reference.get(key).unwrap(), "{what}: tile {key:?}");
    }
    assert_eq!(
        base_missing > 0,
        !skipped.is_empty(),
        "{what}: only the skipped blocks' base tiles are left to the finish"
    );
}

#[test]
fn overviews_fed_from_the_staged_strips_are_the_staging_files_at_odd_sizes() {
    let cog = |tile: usize| CogOptions {
        block_size: tile,
        ..CogOptions::default()
    };
    // u8 with a nodata corner (0), odd sizes (and one even, which the feed takes as well),
    // blocks of one, two and four tiles, some all nodata.
    for (size, block, tile, skipped) in [
        ((1001, 777), 512, 256, &[][..]),
        ((1300, 901), 256, 256, &[3, 7][..]),
        ((1537, 1100), 1024, 256, &[1][..]),
        ((1024, 1024), 512, 256, &[][..]),
        // Wide: a level-1 tile row of 9 tiles, over a batch of encodes.
        ((4501, 301), 512, 256, &[2][..]),
    ] {
        let (w, h) = size;
        let cells = u8_image(w, h);
        feed_case(
            size,
            block,
            &cog(tile),
            OutputType::U8,
            cells,
            skipped,
            TileData::U8,
        );
    }
    // f32 with NaN nodata, an odd size.
    let (w, h) = (901, 613);
    let cells = f32_image(w, h);
    feed_case(
        (w, h),
        256,
        &cog(256),
        OutputType::F32,
        cells,
        &[2],
        TileData::F32,
    );
}

#[test]
fn a_feed_beyond_its_budget_or_without_whole_tiles_is_not_made() {
    let cog = CogOptions::default();
    let size = (5001, 3001);
    let feed = OverviewFeed::new(size, OutputType::U8, &cog, 1024, usize::MAX)
        .unwrap()
        .expect("blocks of whole tiles");
    let need = feed.memory_bytes();
    // The pyramid's band of level 1 (a tile row of it) at least, and the rows read back.
    assert!(need >= 2500 * 512 + 5001 * 64, "{need} bytes");
    assert!(OverviewFeed::new(size, OutputType::U8, &cog, 1024, need)
        .unwrap()
        .is_some());
    assert!(
        OverviewFeed::new(size, OutputType::U8, &cog, 1024, need - 1)
            .unwrap()
            .is_none()
    );
    assert!(
        OverviewFeed::new(size, OutputType::U8, &cog, 700, usize::MAX)
            .unwrap()
            .is_none()
    );
    let none = CogOptions {
        overviews: Overviews::None,
        ..cog
    };
    assert!(
        OverviewFeed::new(size, OutputType::U8, &none, 1024, usize::MAX)
            .unwrap()
            .is_none()
    );
}

#[test]
fn the_feeds_bound_holds_what_it_allocates() {
    // The bound comes from the sizes alone (checked before anything is allocated): it must
    // cover the pyramid's own bound and the strip buffers, for one band and for RGBA.
    let cog = CogOptions::default();
    for (size, output_type) in [
        ((5001, 3001), OutputType::U8),
        ((1197, 643), OutputType::F32),
        ((4097, 2049), OutputType::U16),
        (
            (3001, 1001),
            OutputType::Rgb {
                light: [255; 3],
                shadow: [0; 3],
            },
        ),
    ] {
        let (held, bound) = match output_type {
            OutputType::U16 => {
                let f = Feed::<u16>::new(size, output_type, &cog).unwrap();
                (
                    f.pyramid.memory_bound_bytes() + f.buffers.bytes(),
                    f.memory_bytes(),
                )
            }
            OutputType::F32 => {
                let f = Feed::<f32>::new(size, output_type, &cog).unwrap();
                (
                    f.pyramid.memory_bound_bytes() + f.buffers.bytes(),
                    f.memory_bytes(),
                )
            }
            _ => {
                let f = Feed::<u8>::new(size, output_type, &cog).unwrap();
                (
                    f.pyramid.memory_bound_bytes() + f.buffers.bytes(),
                    f.memory_bytes(),
                )
            }
        };
        assert!(
            held < bound,
            "{size:?} {output_type}: {held} held, bound {bound}"
        );
        // The raw tiles and their encodings: a batch of each.
        let tile_bytes = 512 * 512 * output_type.tile_bytes_per_cell();
        assert!(bound - held >= 2 * ENCODE_BATCH * tile_bytes, "{size:?}");
    }
    // Sizes beyond memory saturate and are refused, never wrap.
    let huge = OverviewFeed::new(
        (usize::MAX / 2, 3),
        OutputType::F32,
        &cog,
        1024,
        usize::MAX - 1,
    );
    assert!(
        matches!(huge, Ok(None)),
        "a bound that saturates is refused"
    );
}
