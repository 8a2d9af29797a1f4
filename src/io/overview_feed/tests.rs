use std::collections::HashSet;
use std::sync::mpsc;

use super::*;
use crate::io::block_tiles::tests::{f32_image, reference_tiles, u8_image};
use crate::io::block_tiles::TilesAt;
use crate::io::cog::{Tile, TileData};
use crate::io::tiff::tiling::BaseCells;
use crate::io::tile_store::TileKey;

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
/// window to the "writer", which advances the feed: `from` the staging file (it first
/// writes the block's cells into the staging rows), or from the store's base tiles. The
/// blocks at `skipped` (indices in plan order) are all nodata and only handed over, as the
/// engine does. Then every overview tile stored is the row pyramid's (the staging file's
/// finish), and the base tiles are those of the computed blocks.
#[allow(clippy::too_many_arguments)]
fn feed_case<T: StreamSample + GdalType>(
    size: (usize, usize),
    block: usize,
    cog: &CogOptions,
    output_type: OutputType,
    cells: Vec<T>,
    skipped: &[usize],
    data: impl Fn(Vec<T>) -> TileData + Sync,
    from: FeedFrom,
) {
    let what = format!(
        "{size:?} in blocks of {block}, tiles of {}, from {from:?}",
        cog.block_size
    );
    let dir = tempfile::tempdir().unwrap();
    let store = BlockTiles::base_only(size, output_type, cog, block, TilesAt::Unnamed(dir.path()))
        .unwrap()
        .expect("blocks of whole tiles");
    let mut feed = Feed::<T>::new(size, output_type, cog, from).unwrap();
    let (w, h) = size;
    let mut blocks = Vec::new();
    for r in (0..h).step_by(block) {
        for c in (0..w).step_by(block) {
            blocks.push(Window::new(c, r, block.min(w - c), block.min(h - r)));
        }
    }
    let skipped: Vec<Window> = skipped.iter().map(|&i| blocks[i]).collect();
    let nodata: HashSet<TileKey> = skipped
        .iter()
        .flat_map(|w| store.base_tiles_over(*w))
        .collect();
    let nodata = |k: TileKey| nodata.contains(&k);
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
            match from {
                FeedFrom::Staging => feed.advance(&mut staged, &store).unwrap(),
                FeedFrom::Store => feed.advance_in(StripsIn::Store(&nodata), &store).unwrap(),
            }
        }
    });
    assert!(feed.is_complete(), "{what}: every strip went through");
    assert!(store.usable(), "{what}: every put succeeded");
    let grid = super::super::block_tiles::grid_for(size, output_type, cog);
    let reference = reference_tiles(&grid, &style_for::<T>(output_type, cog), &image, dir.path());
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
    for from in [FeedFrom::Staging, FeedFrom::Store] {
        for (size, block, tile, skipped) in [
            ((1001, 777), 512, 256, &[][..]),
            ((1300, 901), 256, 256, &[3, 7][..]),
            ((1537, 1100), 1024, 256, &[1][..]),
            ((1024, 1024), 512, 256, &[][..]),
            // Wide: a level-1 tile row of 9 tiles, over a batch of encodes (and of decodes).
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
                from,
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
            from,
        );
    }
}

/// From the store, a base tile that is neither stored nor of an all-nodata block is an
/// error naming it, never nodata made up; and a feed asked of a source it was not made for
/// refuses.
#[test]
fn a_feed_from_the_store_refuses_a_missing_base_tile() {
    let cog = CogOptions {
        block_size: 256,
        ..CogOptions::default()
    };
    let (w, h) = (513, 300);
    let dir = tempfile::tempdir().unwrap();
    let store = BlockTiles::base_only(
        (w, h),
        OutputType::U8,
        &cog,
        256,
        TilesAt::Unnamed(dir.path()),
    )
    .unwrap()
    .unwrap();
    let mut feed = Feed::<u8>::new((w, h), OutputType::U8, &cog, FeedFrom::Store).unwrap();
    let cells = u8_image(w, h);
    let image = Image { width: w, cells };
    // Blocks 0 and 2 of the first strip computed, block 1 handed over but never stored.
    for b in [Window::new(0, 0, 256, 256), Window::new(512, 0, 1, 256)] {
        store.put(&Tile {
            window: b,
            data: TileData::U8(BaseCells::read(&image, b).unwrap()),
        });
    }
    for b in [
        Window::new(0, 0, 256, 256),
        Window::new(256, 0, 256, 256),
        Window::new(512, 0, 1, 256),
    ] {
        feed.filled(b).unwrap();
    }
    let err = feed
        .advance_in(StripsIn::Store(&|_| false), &store)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("base tile 1,0 is not in the tile store"),
        "{err}"
    );
    let mut other = Feed::<u8>::new((w, h), OutputType::U8, &cog, FeedFrom::Staging).unwrap();
    other.filled(Window::new(0, 0, w, h)).unwrap();
    let err = other
        .advance_in(StripsIn::Store(&|_| true), &store)
        .unwrap_err()
        .to_string();
    assert!(err.contains("not made for"), "{err}");
}

#[test]
fn a_feed_beyond_its_budget_or_without_whole_tiles_is_not_made() {
    let cog = CogOptions::default();
    let size = (5001, 3001);
    let mut needs = Vec::new();
    for from in [FeedFrom::Staging, FeedFrom::Store] {
        let feed = OverviewFeed::new(size, OutputType::U8, &cog, 1024, usize::MAX, from)
            .unwrap()
            .expect("blocks of whole tiles");
        let need = feed.memory_bytes();
        // The pyramid's band of level 1 (a tile row of it) at least, and the rows read back.
        assert!(need >= 2500 * 512 + 5001 * 64, "{need} bytes");
        assert!(
            OverviewFeed::new(size, OutputType::U8, &cog, 1024, need, from)
                .unwrap()
                .is_some()
        );
        assert!(
            OverviewFeed::new(size, OutputType::U8, &cog, 1024, need - 1, from)
                .unwrap()
                .is_none()
        );
        assert!(!OverviewFeed::fits(
            size,
            OutputType::U8,
            &cog,
            1024,
            need - 1,
            from
        ));
        assert!(
            OverviewFeed::new(size, OutputType::U8, &cog, 700, usize::MAX, from)
                .unwrap()
                .is_none()
        );
        let none = CogOptions {
            overviews: Overviews::None,
            ..cog
        };
        assert!(
            OverviewFeed::new(size, OutputType::U8, &none, 1024, usize::MAX, from)
                .unwrap()
                .is_none()
        );
        needs.push(need);
    }
    // From the store a whole strip (a tile row of the base) is held decoded.
    assert!(needs[1] >= needs[0] + 5001 * (512 - 64), "{needs:?}");
}

#[test]
fn the_feeds_bound_holds_what_it_allocates() {
    // The bound comes from the sizes alone (checked before anything is allocated): it must
    // cover the pyramid's own bound and the strip buffers, for one band and for RGBA.
    let cog = CogOptions::default();
    for from in [FeedFrom::Staging, FeedFrom::Store] {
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
                    let f = Feed::<u16>::new(size, output_type, &cog, from).unwrap();
                    (
                        f.pyramid.memory_bound_bytes() + f.buffer_bytes(),
                        f.memory_bytes(),
                    )
                }
                OutputType::F32 => {
                    let f = Feed::<f32>::new(size, output_type, &cog, from).unwrap();
                    (
                        f.pyramid.memory_bound_bytes() + f.buffer_bytes(),
                        f.memory_bytes(),
                    )
                }
                _ => {
                    let f = Feed::<u8>::new(size, output_type, &cog, from).unwrap();
                    (
                        f.pyramid.memory_bound_bytes() + f.buffer_bytes(),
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
    }
    // Sizes beyond memory saturate and are refused, never wrap.
    let huge = OverviewFeed::new(
        (usize::MAX / 2, 3),
        OutputType::F32,
        &cog,
        1024,
        usize::MAX - 1,
        FeedFrom::Store,
    );
    assert!(
        matches!(huge, Ok(None)),
        "a bound that saturates is refused"
    );
}

/// Several bands (RGBA) and u16 from the store: the same overview tiles as the staging
/// feed's, with an all-nodata block, blocks in reverse order.
#[test]
fn the_store_feed_is_the_staging_feeds_for_rgba_and_u16() {
    struct Multi<T> {
        width: usize,
        bands: usize,
        cells: Vec<T>,
    }
    impl<T: Sample> StripSource<T> for Multi<T> {
        fn read(&mut self, row0: usize, h: usize) -> Result<&[T]> {
            let r = self.width * self.bands;
            Ok(&self.cells[row0 * r..(row0 + h) * r])
        }
    }
    fn run<T: StreamSample + GdalType>(
        (w, h): (usize, usize),
        block: usize,
        tile: usize,
        ot: OutputType,
        px: impl Fn(usize, usize, usize) -> T,
        data: impl Fn(&Window, &dyn Fn(usize, usize, usize) -> T) -> TileData,
        skipped: &[usize],
    ) {
        let cog = CogOptions {
            block_size: tile,
            ..CogOptions::default()
        };
        let nb = ot.bands();
        let fill = style_for::<T>(ot, &cog).fill();
        let mut blocks = Vec::new();
        for r in (0..h).step_by(block) {
            for c in (0..w).step_by(block) {
                blocks.push(Window::new(c, r, block.min(w - c), block.min(h - r)));
            }
        }
        let skip: Vec<Window> = skipped.iter().map(|&i| blocks[i]).collect();
        let inside = |x: usize, y: usize| {
            !skip
                .iter()
                .any(|b| x >= b.col && x < b.col_end() && y >= b.row && y < b.row_end())
        };
        let pxf = |x: usize, y: usize, b: usize| if inside(x, y) { px(x, y, b) } else { fill };
        let mut cells = Vec::with_capacity(w * h * nb);
        for y in 0..h {
            for x in 0..w {
                for b in 0..nb {
                    cells.push(pxf(x, y, b));
                }
            }
        }
        let d1 = tempfile::tempdir().unwrap();
        let d2 = tempfile::tempdir().unwrap();
        let s1 = BlockTiles::base_only((w, h), ot, &cog, block, TilesAt::Unnamed(d1.path()))
            .unwrap()
            .unwrap();
        let s2 = BlockTiles::base_only((w, h), ot, &cog, block, TilesAt::Unnamed(d2.path()))
            .unwrap()
            .unwrap();
        let mut f1 = Feed::<T>::new((w, h), ot, &cog, FeedFrom::Staging).unwrap();
        let mut f2 = Feed::<T>::new((w, h), ot, &cog, FeedFrom::Store).unwrap();
        let nodata: HashSet<TileKey> = skip.iter().flat_map(|b| s2.base_tiles_over(*b)).collect();
        let nd = |k: TileKey| nodata.contains(&k);
        let mut src = Multi {
            width: w,
            bands: nb,
            cells,
        };
        for b in blocks.iter().rev() {
            if !skip.contains(b) {
                let t = Tile {
                    window: *b,
                    data: data(b, &pxf),
                };
                s1.put(&t);
                s2.put(&t);
            }
            f1.filled(*b).unwrap();
            f2.filled(*b).unwrap();
            f1.advance(&mut src, &s1).unwrap();
            f2.advance_in(StripsIn::Store(&nd), &s2).unwrap();
        }
        assert!(f1.is_complete() && f2.is_complete());
        let grid = super::super::block_tiles::grid_for((w, h), ot, &cog);
        let mut n = 0;
        for l in 1..grid.levels() {
            let (tc, tr) = grid.tiles(l);
            for k in (0..tr).flat_map(|r| (0..tc).map(move |c| (l, c, r))) {
                n += 1;
                assert_eq!(s1.stored(k).unwrap(), s2.stored(k).unwrap(), "{ot} {k:?}");
                assert!(s1.stored(k).unwrap().is_some(), "{k:?}");
            }
        }
        assert!(n > 0);
    }
    let rgb = OutputType::Rgb {
        light: [255; 3],
        shadow: [0; 3],
    };
    let px8 = |x: usize, y: usize, b: usize| {
        if b == 3 {
            if (x + y).is_multiple_of(97) {
                0
            } else {
                255
            }
        } else {
            ((x * 7 + y * 13 + b * 31) % 251) as u8
        }
    };
    run::<u8>(
        (1301, 777),
        256,
        256,
        rgb,
        px8,
        &|b: &Window, p: &dyn Fn(usize, usize, usize) -> u8| {
            let mut rgbp = Vec::new();
            for band in 0..3 {
                for y in b.row..b.row_end() {
                    for x in b.col..b.col_end() {
                        rgbp.push(p(x, y, band));
                    }
                }
            }
            let mut a = Vec::new();
            for y in b.row..b.row_end() {
                for x in b.col..b.col_end() {
                    a.push(p(x, y, 3));
                }
            }
            TileData::Rgb(rgbp, a)
        },
        &[2],
    );
    let px16 = |x: usize, y: usize, _b: usize| {
        if x + y < 200 {
            0
        } else {
            (1 + (x * 977 + y * 131) % 65000) as u16
        }
    };
    run::<u16>(
        (1025, 513),
        512,
        256,
        OutputType::U16,
        px16,
        &|b: &Window, p: &dyn Fn(usize, usize, usize) -> u16| {
            let mut v = Vec::new();
            for y in b.row..b.row_end() {
                for x in b.col..b.col_end() {
                    v.push(p(x, y, 0));
                }
            }
            TileData::U16(v)
        },
        &[1],
    );
}
