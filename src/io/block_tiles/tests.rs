use super::*;

/// A `w` x `h` test image of u8 with a nodata corner (0).
pub(crate) fn u8_image(w: usize, h: usize) -> Vec<u8> {
    (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            if x + y < 300 {
                0
            } else {
                (1 + (x * 7 + y * 13 + x * y / 64) % 255) as u8
            }
        })
        .collect()
}

/// A `w` x `h` test image of f32 with squares of NaN.
pub(crate) fn f32_image(w: usize, h: usize) -> Vec<f32> {
    (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            if (x / 40 + y / 40) % 7 == 0 {
                f32::NAN
            } else {
                ((x as f32 * 0.013).sin() * (y as f32 * 0.021).cos()).abs()
            }
        })
        .collect()
}

#[test]
fn a_worker_finding_every_encoder_busy_leaves_its_tiles_to_the_finish() {
    let dir = tempfile::tempdir().unwrap();
    let cog = CogOptions::default();
    let tile = Tile {
        window: Window::new(0, 0, 512, 512),
        data: TileData::U8(vec![7; 512 * 512]),
    };
    let store = |n| {
        BlockTiles::new(
            (1024, 1024),
            OutputType::U8,
            &cog,
            512,
            TilesAt::Unnamed(dir.path()),
        )
        .unwrap()
        .unwrap()
        .with_encoders(n)
    };
    let none = store(0);
    none.put(&tile);
    assert_eq!(none.store.len(), 0, "no encoder: nothing stored");
    assert!(none.usable(), "a skipped block is not a failure");
    let one = store(1);
    one.put(&tile);
    assert_eq!(one.store.len(), 1, "the block's base tile");
    // The slot is given back: the next block encodes too.
    one.put(&Tile {
        window: Window::new(512, 0, 512, 512),
        ..tile.clone()
    });
    assert_eq!(one.store.len(), 2);
}

#[test]
fn a_resumed_store_keeps_its_committed_tiles_and_the_workers_make_only_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("o.tif.partial.tiles");
    let cog = CogOptions::default();
    let block = |c: usize, v: u8| Tile {
        window: Window::new(c, 0, 512, 512),
        data: TileData::U8(vec![v; 512 * 512]),
    };
    let open = |recorded: &[StoredTile]| {
        BlockTiles::new(
            (1024, 512),
            OutputType::U8,
            &cog,
            512,
            TilesAt::Journaled(&path, recorded),
        )
        .unwrap()
        .unwrap()
    };
    let first = open(&[]);
    first.put(&block(0, 7));
    let committed = first.commit();
    assert_eq!(committed.len(), 1, "block 0's base tile");
    // Block 1 and the overview it completes, never committed.
    first.put(&block(512, 9));
    assert_eq!(first.store.len(), 3);
    let want = first.store.get((0, 0, 0)).unwrap();
    drop(first);
    let resumed = open(&committed);
    assert_eq!(
        resumed.kept(),
        Kept {
            tiles: 1,
            dropped: 0
        }
    );
    assert_eq!(resumed.store.get((0, 0, 0)).unwrap(), want);
    assert!(!resumed.store.contains((0, 1, 0)), "uncommitted: gone");
    // Block 0 computed again (its `done` line was lost): its tile is not made twice.
    resumed.put(&block(0, 7));
    resumed.put(&block(512, 9));
    assert!(resumed.usable(), "no tile stored twice");
    assert_eq!(resumed.store.len(), 3, "both base tiles and the overview");
    assert_eq!(
        resumed.commit().len(),
        2,
        "only the new tiles are committed"
    );
    drop(resumed);

    // Both base tiles committed, the overview they complete not (a kill between): the
    // block computed again completes it although its own tile was kept.
    let first = open(&[]);
    first.put(&block(0, 7));
    first.put(&block(512, 9));
    let bases: Vec<StoredTile> = first
        .commit()
        .into_iter()
        .filter(|t| t.key.0 == 0)
        .collect();
    assert_eq!(bases.len(), 2);
    let overview = first.store.get((1, 0, 0)).unwrap();
    drop(first);
    let resumed = open(&bases);
    assert!(!resumed.store.contains((1, 0, 0)));
    resumed.put(&block(512, 9));
    assert!(resumed.usable());
    assert_eq!(
        resumed.store.get((1, 0, 0)).unwrap(),
        overview,
        "made again"
    );
}

#[test]
fn the_finish_takes_fewer_threads_rather_than_more_room() {
    let dir = tempfile::tempdir().unwrap();
    let cog = CogOptions::default();
    let (w, block) = (4096, 2048);
    let plan = BlockPlan::new(w, w, Window::new(0, 0, w, w), block, |_| 0).unwrap();
    let tiles = BlockTiles::new(
        (w, w),
        OutputType::F32,
        &cog,
        block,
        TilesAt::Unnamed(dir.path()),
    )
    .unwrap()
    .unwrap();
    // The definition: f32 blocks of 16 MiB, per thread two of them and a tile's work.
    let b = block * block * 4;
    let per_thread = 2 * b + (1026 * 1026 + 3 * 512 * 512) * 4 + cog.encoder_state_bytes();
    let need = |k: usize, blocks: usize| k * per_thread + blocks * b;
    let plan_for = |room| tiles.finish_plan(&plan, room, 16);
    // Room for everything: 16 threads, two blocks each and two more kept read.
    assert_eq!(
        plan_for(need(16, 34)),
        Some(FinishPlan {
            threads: 16,
            blocks: 34
        })
    );
    // A little less: as many blocks as fit, more than the threads.
    assert_eq!(
        plan_for(need(16, 34) - 1),
        Some(FinishPlan {
            threads: 16,
            blocks: 33
        })
    );
    // Not even one block more than 16 threads: fewer threads, and what they take fits.
    let room = need(16, 16);
    let how = plan_for(room).unwrap();
    assert!(how.threads < 16 && how.blocks > how.threads, "{how:?}");
    assert!(need(how.threads, how.blocks) <= room, "{how:?} in {room}");
    // Not one thread: the staging file's finish.
    assert_eq!(plan_for(need(1, 2) - 1), None);
    assert_eq!(
        plan_for(need(1, 2)),
        Some(FinishPlan {
            threads: 1,
            blocks: 2
        })
    );
    // Extremes saturate: the threads asked for are a bound, the room too.
    let huge = tiles.finish_plan(&plan, usize::MAX, usize::MAX).unwrap();
    assert!(huge.blocks > huge.threads, "{huge:?}");
    assert_eq!(tiles.finish_plan(&plan, 0, 16), None);
}

#[test]
fn blocks_that_do_not_hold_whole_tiles_or_odd_sizes_get_no_store() {
    let dir = tempfile::tempdir().unwrap();
    let cog = CogOptions::default();
    let at = TilesAt::Unnamed(dir.path());
    for (block, some) in [(1024, true), (512, true), (300, false), (768, false)] {
        let s = BlockTiles::new((1000, 1000), OutputType::U8, &cog, block, at).unwrap();
        assert_eq!(s.is_some(), some, "block {block}");
    }
    // An odd size: the first overview level is not half the base.
    let odd = BlockTiles::new((1001, 1000), OutputType::U8, &cog, 1024, at).unwrap();
    assert!(odd.is_none(), "odd width");
    let none = CogOptions {
        overviews: Overviews::None,
        ..cog
    };
    let odd = BlockTiles::new((1001, 1000), OutputType::U8, &none, 1024, at).unwrap();
    assert!(odd.is_some(), "odd width without overviews");
    // A shard's pack takes them at any size.
    let pack = dir.path().join("o.tiles.tmp");
    let odd = BlockTiles::for_pack((1001, 1000), OutputType::U8, &cog, 1024, &pack).unwrap();
    assert!(odd.is_some(), "odd width in a pack");
    // The base tiles alone (the writer's feed makes the overviews): any size.
    let base = BlockTiles::base_only((1001, 1000), OutputType::U8, &cog, 1024, at).unwrap();
    assert!(
        base.is_some_and(|b| !b.overviews_here),
        "odd width, base tiles only"
    );
    let base = BlockTiles::base_only((1001, 1000), OutputType::U8, &cog, 768, at).unwrap();
    assert!(base.is_none(), "blocks that do not hold whole tiles");
    let s = BlockTiles::new((1000, 1000), OutputType::U8, &cog, 1024, at)
        .unwrap()
        .unwrap();
    let bad = Tile {
        window: Window::new(0, 0, 10, 10),
        data: TileData::F32(vec![0.0; 100]),
    };
    assert!(s.usable());
    s.put(&bad);
    assert!(!s.usable(), "a block of another type is refused");
}

/// A whole image's cells, read as the finish reads the staging file's.
struct Image<T> {
    width: usize,
    cells: Vec<T>,
}

impl<T: Copy + Sync> BaseCells<T> for Image<T> {
    fn read(&self, w: Window) -> Result<Vec<T>> {
        let mut v = Vec::with_capacity(w.cells());
        for r in w.row..w.row_end() {
            v.extend_from_slice(&self.cells[r * self.width + w.col..r * self.width + w.col_end()]);
        }
        Ok(v)
    }
}

/// Puts the blocks of `block` cells of `cells` (`size`) in a scrambled order from two
/// threads, then checks that the store holds every tile of every level, each the bytes
/// that [`make_tiles`] makes from the whole image (what the finish would make).
fn every_tile_made_as_blocks_arrive<T: StreamSample>(
    size: (usize, usize),
    block: usize,
    cog: &CogOptions,
    output_type: OutputType,
    cells: Vec<T>,
    data: impl Fn(Vec<T>) -> TileData + Sync,
) {
    let what = format!("{size:?} in blocks of {block}, tiles of {}", cog.block_size);
    let dir = tempfile::tempdir().unwrap();
    // A shard's pack: the one store that takes odd sizes too.
    let pack = dir.path().join("o.tiles.tmp");
    let store = BlockTiles::for_pack(size, output_type, cog, block, &pack)
        .unwrap()
        .expect("blocks of whole tiles");
    let (w, h) = size;
    let mut blocks = Vec::new();
    for r in (0..h).step_by(block) {
        for c in (0..w).step_by(block) {
            blocks.push(Window::new(c, r, block.min(w - c), block.min(h - r)));
        }
    }
    // Neither plan order nor its reverse: a stride through the blocks.
    let n = blocks.len();
    let stride = (n / 2 + 1..).find(|s| gcd(*s, n) == 1).unwrap();
    let order: Vec<Window> = (0..n).map(|i| blocks[i * stride % n]).collect();
    let image = Image { width: w, cells };
    std::thread::scope(|scope| {
        for half in 0..2 {
            let (store, order, image, data) = (&store, &order, &image, &data);
            scope.spawn(move || {
                for b in order.iter().skip(half).step_by(2) {
                    let cells = image.read(*b).unwrap();
                    store.put(&Tile {
                        window: *b,
                        data: data(cells),
                    });
                }
            });
        }
    });
    assert!(store.usable(), "{what}: every put succeeded");
    let grid = grid_for(size, output_type, cog);
    assert_eq!(store.store.len(), grid.total(), "{what}: every tile made");
    let reference = reference_tiles(&grid, &style_for::<T>(output_type, cog), &image, dir.path());
    for key in reference.keys() {
        assert!(
            store.store.get(key).unwrap() == reference.get(key).unwrap(),
            "{what}: tile {key:?}"
        );
    }
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

#[test]
fn overviews_made_as_blocks_arrive_are_the_finishs_at_any_size() {
    let cog = |tile: usize| CogOptions {
        block_size: tile,
        ..CogOptions::default()
    };
    // u8 with a nodata corner (0), odd and even sizes, blocks of one, two and four tiles.
    for (size, block, tile) in [
        ((1001, 777), 512, 256),
        ((1024, 1024), 512, 256),
        ((1300, 901), 256, 256),
        ((1537, 1100), 1024, 256),
    ] {
        let (w, h) = size;
        let cells = u8_image(w, h);
        every_tile_made_as_blocks_arrive(
            size,
            block,
            &cog(tile),
            OutputType::U8,
            cells,
            TileData::U8,
        );
    }
    // f32 with NaN nodata, an odd size.
    let (w, h) = (901, 613);
    let cells = f32_image(w, h);
    every_tile_made_as_blocks_arrive(
        (w, h),
        512,
        &cog(256),
        OutputType::F32,
        cells,
        TileData::F32,
    );
}

/// Every tile of `grid` made from `image` by the staging file's finish ([`make_tiles`]), in
/// an unnamed store in `dir`: the reference the stores' other feeders are compared with.
pub(crate) fn reference_tiles<T: Sample>(
    grid: &TileGrid,
    style: &TileStyle<T>,
    image: &dyn BaseCells<T>,
    dir: &std::path::Path,
) -> TileFile {
    let reference = TileFile::unnamed_in(dir).unwrap();
    make_tiles(
        grid,
        style,
        image,
        &NoStoredTiles,
        &|_| true,
        1,
        &reference,
        &|_| {},
    )
    .unwrap();
    reference
}
