//! A shard's tile pack: the COG tiles that lie wholly inside its share of the plan, encoded
//! once by the shard itself, so that `assemble` copies them as they are
//! ([`crate::io::tile_store`] has the file format).
//!
//! **Which tiles.** A base tile is the shard's when every block under it is (with block
//! sizes that are multiples of the tile size, every base tile lies in one block); an overview
//! tile is when every tile of the level below that its cells read is
//! ([`TileGrid::sources`]). The shard's workers, encoding as its blocks come
//! ([`crate::io::block_tiles`]), may add overview tiles whose cells (not whole source
//! tiles) lie in one of its blocks: also its own, and the same bytes. The assembly makes
//! the others (those straddling shards, and the levels above).
//!
//! **When.** A shard staged in its tile store alone (blocks of whole tiles) has its workers
//! append their tiles to its journaled store (`part-I-of-N.partial.tiles`) as the blocks
//! come; after its last block is journaled it makes the rest from the store
//! ([`PackFrom::Store`]: the nodata tiles of its all-nodata blocks, which no worker stores,
//! and its own overview tiles from the stored tiles below them) and seals the store into the
//! pack. A complete shard run again with its pack there reads the pack's tiles back and,
//! if they are whole, does nothing else; with its pack gone or damaged, it is computed
//! again (the store went into the pack). A shard staged in a part file has its
//! workers write into the pack's temporary file; the rest is made after its last block is
//! journaled, from the part file's cells checked against the journal ([`PackFrom::Part`];
//! also on a re-run of a complete shard whose pack is missing or stale), then the pack is
//! sealed. The pack's source digest is that of the shard's journal ([`pack_digest`]:
//! manifest and block checksums), so a pack left by an earlier run of other inputs or
//! parameters is never used; a shard that (re)starts computing removes its pack first.

use std::path::{Path, PathBuf};

use crate::engine::Progress;
use crate::error::{Error, Result};
use crate::grid::Window;
use crate::io::block_tiles::{grid_for, style_for, FinishPlan};
use crate::io::cog::{LaneHash, Tile};
use crate::io::cog_stream::StreamSample;
use crate::io::journal::{Contents, Manifest};
use crate::io::sink::OutputType;
use crate::io::staged_cells::{Part, PartCells};
use crate::io::tiff::overview::Sample;
use crate::io::tiff::tiling::{
    make_tiles, BaseCells, NoStoredTiles, StoredTiles, TileGrid, TileStyle,
};
use crate::io::tile_store::{pack_temporary_path, TileFile, TileKey};
use crate::plan::BlockPlan;

/// The pack beside the part file `part` (`part-I-of-N.tif` -> `part-I-of-N.tiles`).
pub fn pack_path(part: &Path) -> PathBuf {
    part.with_extension("tiles")
}

/// The digest that ties a pack to the journal it was made under: its manifest and every
/// block recorded done, with its checksum.
pub(crate) fn pack_digest(contents: &Contents) -> Result<u64> {
    let text = contents.manifest.to_toml().map_err(|e| Error::Internal {
        stage: "tile pack",
        message: format!("the manifest does not serialise: {e}"),
    })?;
    let mut h = LaneHash::new();
    h.part(text.as_bytes());
    for &b in &contents.done {
        let crc = contents.checksums.get(&b).copied();
        let mut rec = [0u8; 17];
        rec[..8].copy_from_slice(&(b as u64).to_le_bytes());
        rec[8] = u8::from(crc.is_some());
        rec[9..].copy_from_slice(&crc.unwrap_or(0).to_le_bytes());
        h.part(&rec);
    }
    Ok(h.finish())
}

/// The pack at `path` if it is whole and was made under the journal `contents` (its
/// source digest), else `None`.
pub(crate) fn pack_of(path: &Path, contents: &Contents) -> Result<Option<TileFile>> {
    Ok(match TileFile::open_pack(path)? {
        Some((pack, digest)) if digest == pack_digest(contents)? => Some(pack),
        _ => None,
    })
}

/// The block plan a manifest records (halos aside: only the cores matter here).
pub(crate) fn plan_of(manifest: &Manifest) -> Result<BlockPlan> {
    let p = &manifest.plan;
    let w = p.window;
    BlockPlan::new(
        p.raster_width,
        p.raster_height,
        Window::new(w[0], w[1], w[2], w[3]),
        p.block_size,
        |_| 0,
    )
}

/// The tile grid of the output a manifest records.
pub(crate) fn grid_of(manifest: &Manifest) -> TileGrid {
    let p = &manifest.plan;
    grid_for((p.window[2], p.window[3]), p.output_type, &p.cog)
}

/// The style (encoding, nodata) of tiles of `T` for the output a manifest records.
pub(crate) fn style_of<T: Sample>(manifest: &Manifest) -> TileStyle<T> {
    style_for(manifest.plan.output_type, &manifest.plan.cog)
}

/// Per level, per tile (row-major), whether the blocks `run` alone make it (see the module
/// docs).
pub(crate) fn own_tiles(
    grid: &TileGrid,
    plan: &BlockPlan,
    run: &std::ops::Range<usize>,
) -> Vec<Vec<bool>> {
    let mut own: Vec<Vec<bool>> = Vec::with_capacity(grid.levels());
    let bs = plan.block_size;
    for level in 0..grid.levels() {
        let (cols, rows) = grid.tiles(level);
        let mut v = vec![false; cols * rows];
        for r in 0..rows {
            for c in 0..cols {
                let key = (level, c, r);
                v[r * cols + c] = if level == 0 {
                    let w = grid.window(key);
                    (w.row / bs..=(w.row_end() - 1) / bs).all(|br| {
                        (w.col / bs..=(w.col_end() - 1) / bs)
                            .all(|bc| run.contains(&(br * plan.cols + bc)))
                    })
                } else {
                    let below = grid.tiles(level - 1).0;
                    grid.sources(key)
                        .iter()
                        .all(|&(_, sc, sr)| own[level - 1][sr * below + sc])
                };
            }
        }
        own.push(v);
    }
    own
}

/// Looks a tile up in a per-level table made by [`own_tiles`].
pub(crate) fn is_own(grid: &TileGrid, own: &[Vec<bool>], (level, col, row): TileKey) -> bool {
    own[level][row * grid.tiles(level).0 + col]
}

/// What writing a shard's pack did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PackReport {
    /// Tiles in the pack.
    pub tiles: usize,
    /// Bytes of tile data.
    pub bytes: u64,
    /// Whether a valid pack was already there (nothing was written).
    pub kept: bool,
}

/// Where a shard's pack is made from ([`write_shard_pack`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum PackFrom {
    /// The part file's cells, and the tiles the workers put in the pack's temporary file.
    Part,
    /// The shard's journaled tile store (it has no part file), which holds every base tile
    /// of its blocks but those of the all-nodata ones, and is sealed into the pack.
    Store,
}

/// Writes the pack of the complete shard whose part file is `part` and journal `contents`
/// (blocks `run` of the plan), unless a whole pack of this journal is already there, as a
/// progress phase of its own. `workers` is the store of the tiles this run's workers encoded as its
/// blocks came ([`crate::io::block_tiles`]: base tiles and the overview tiles the shard's
/// blocks completed), if they did: the pack being written at its temporary name, or (`from`
/// the store) the shard's journaled store. Only the rest is made here, on the current rayon
/// pool or fewer of its threads, within `room` bytes ([`FinishPlan::within`]).
pub(crate) fn write_shard_pack(
    (part, from): (&Path, PackFrom),
    shard_index: usize,
    contents: &Contents,
    (run, room): (std::ops::Range<usize>, usize),
    workers: Option<TileFile>,
    progress: &dyn Progress,
) -> Result<PackReport> {
    let path = pack_path(part);
    let tmp = pack_temporary_path(&path);
    let digest = pack_digest(contents)?;
    // A shard staged in its store always seals it (a valid pack of its journal is found
    // before it computes anything, `engine::tile_staging::sealed_shard`): its store must
    // not be left behind.
    let found = match from {
        PackFrom::Part => pack_of(&path, contents)?,
        PackFrom::Store => None,
    };
    if let Some(pack) = found {
        // A damaged pack (a tile off its checksum) is made anew.
        if pack.verify()? {
            drop(workers);
            let _ = std::fs::remove_file(&tmp);
            return Ok(PackReport {
                tiles: pack.len(),
                bytes: pack.data_bytes(),
                kept: true,
            });
        }
    }
    let store = match (workers, from) {
        (Some(s), _) => s,
        (None, PackFrom::Part) => {
            let _ = std::fs::remove_file(&tmp);
            TileFile::create_pack(&tmp)?
        }
        (None, PackFrom::Store) => {
            return Err(Error::Internal {
                stage: "tile pack",
                message: "a shard staged in its tile store has no store to seal".into(),
            })
        }
    };
    let manifest = &contents.manifest;
    let how = tile_plan(manifest, room, rayon::current_num_threads());
    let made = how.and_then(|how| {
        let at = (part, shard_index, contents, run, how);
        how.run(|| match (manifest.plan.output_type, from) {
            (OutputType::U8 | OutputType::Rgb { .. }, PackFrom::Part) => {
                make_pack::<u8>(at, store, progress)
            }
            (OutputType::U16, PackFrom::Part) => make_pack::<u16>(at, store, progress),
            (OutputType::F32, PackFrom::Part) => make_pack::<f32>(at, store, progress),
            (OutputType::U8 | OutputType::Rgb { .. }, PackFrom::Store) => {
                pack_from_store::<u8>(at, store, progress)
            }
            (OutputType::U16, PackFrom::Store) => pack_from_store::<u16>(at, store, progress),
            (OutputType::F32, PackFrom::Store) => pack_from_store::<f32>(at, store, progress),
        })
    });
    let store = match made {
        Ok(s) => s,
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
    };
    let report = PackReport {
        tiles: store.len(),
        bytes: store.data_bytes(),
        kept: false,
    };
    store.seal(digest, &path)?;
    Ok(report)
}

/// How tiles of `manifest`'s render are made from its blocks within `room` bytes on at most
/// `threads` threads ([`FinishPlan::within`]), or the refusal naming the budget.
pub(crate) fn tile_plan(manifest: &Manifest, room: usize, threads: usize) -> Result<FinishPlan> {
    let block = manifest.plan.block_size;
    FinishPlan::within(
        plan_of(manifest)?.max_core_cells(),
        manifest.plan.output_type,
        &manifest.plan.cog,
        room,
        threads,
    )
    .ok_or_else(|| Error::InvalidParameter {
        name: "memory",
        message: format!(
            "{} MiB left besides GDAL's cache do not hold one block of {block} and one \
             encoder to make the tiles from; raise --memory",
            room >> 20
        ),
    })
}

/// The pack's tiles the workers did not make, from the part file `part` (blocks `run`),
/// as `how` says.
type PackAt<'a> = (
    &'a Path,
    usize,
    &'a Contents,
    std::ops::Range<usize>,
    FinishPlan,
);

fn make_pack<T: StreamSample>(
    (part, shard_index, contents, run, how): PackAt<'_>,
    store: TileFile,
    progress: &dyn Progress,
) -> Result<TileFile> {
    let manifest = &contents.manifest;
    let plan = plan_of(manifest)?;
    let grid = grid_of(manifest);
    let own = own_tiles(&grid, &plan, &run);
    let group = plan.block_size.div_ceil(grid.tile());
    let cells = PartCells::<T>::open(
        part.parent().unwrap_or(Path::new(".")),
        plan,
        manifest.plan.output_type,
        vec![(
            Part {
                path: part.to_path_buf(),
                shard_index,
                checksums: contents.checksums.clone(),
            },
            run,
        )],
    )?
    .with_cache_blocks(how.blocks);
    let style = style_of::<T>(manifest);
    make_rest(
        (&grid, &own, &style),
        (&cells, &NoStoredTiles),
        group,
        &store,
        progress,
    )?;
    Ok(store)
}

/// Makes into `store`, as a progress phase, the own tiles (`own`, [`own_tiles`]) it does
/// not hold: the workers may have made others too (their rule is the cells', finer than
/// the whole tiles of `own_tiles`). Base tiles come from `base`, the tiles below an
/// overview tile from `stored` or `store` ([`make_tiles`]).
fn make_rest<T: Sample>(
    (grid, own, style): (&TileGrid, &[Vec<bool>], &TileStyle<T>),
    (base, stored): (&dyn BaseCells<T>, &dyn StoredTiles),
    group: usize,
    store: &TileFile,
    progress: &dyn Progress,
) -> Result<()> {
    let wanted = |k| is_own(grid, own, k) && !store.contains(k);
    let count = (0..grid.levels())
        .flat_map(|l| {
            let (cols, rows) = grid.tiles(l);
            (0..rows).flat_map(move |r| (0..cols).map(move |c| (l, c, r)))
        })
        .filter(|&k| wanted(k))
        .count();
    let cells_per_tile = (grid.tile() * grid.tile()) as u64;
    progress.start("encoding the shard's tiles", count as u64, "tiles");
    make_tiles(grid, style, base, stored, &wanted, group, store, &|n| {
        progress.advance(n as u64, n as u64 * cells_per_tile)
    })?;
    progress.finish();
    Ok(())
}

/// The pack's tiles the workers did not make, from the shard's journaled tile store `store`
/// alone (blocks `run`): the base tiles of its all-nodata blocks (the only ones the workers
/// store none of), then its own overview tiles, each from the stored tiles of the level
/// below; the same bytes as [`make_pack`] makes from the part file.
fn pack_from_store<T: StreamSample>(
    (_, _, contents, run, _): PackAt<'_>,
    store: TileFile,
    progress: &dyn Progress,
) -> Result<TileFile> {
    let manifest = &contents.manifest;
    let plan = plan_of(manifest)?;
    let grid = grid_of(manifest);
    let style = style_of::<T>(manifest);
    let own = own_tiles(&grid, &plan, &run);
    let (ot, tile) = (manifest.plan.output_type, grid.tile());
    // Every block of the run is journaled done; one whose base tiles are not all stored
    // must be all nodata (its checksum says so), or the store lost it.
    let mut empty = vec![false; plan.len()];
    // The checksum of an all-nodata block depends on its size alone (the edges' differ).
    let mut nodata_crc = std::collections::HashMap::new();
    for b in run.clone() {
        let Some(pb) = plan.blocks.get(b) else {
            continue;
        };
        let w = pb.output_window(&plan.window);
        let stored = (w.row / tile..=(w.row_end() - 1) / tile)
            .all(|r| (w.col / tile..=(w.col_end() - 1) / tile).all(|c| store.contains((0, c, r))));
        if stored {
            continue;
        }
        let nodata = *nodata_crc
            .entry((w.width, w.height))
            .or_insert_with(|| Tile::nodata(w, ot).checksum());
        match contents.checksums.get(&b) {
            Some(&crc) if crc == nodata => empty[b] = true,
            _ => {
                return Err(Error::Internal {
                    stage: "tile pack",
                    message: format!(
                        "block {b} is journaled done but its base tiles are not all in the \
                         shard's tile store"
                    ),
                })
            }
        }
    }
    let nodata = EmptyBlocks {
        plan: &plan,
        empty,
        fill: style.fill(),
        bands: grid.bands(),
    };
    // The base tiles a level-1 tile reads are looked up in `stored` (the store), not made.
    make_rest(
        (&grid, &own, &style),
        (&nodata, &store),
        1,
        &store,
        progress,
    )?;
    Ok(store)
}

/// The base cells of a shard staged in its tile store: those of its all-nodata blocks
/// (`empty`, by block index), read as nodata; any other is an error (its tiles are stored).
struct EmptyBlocks<'a, T> {
    plan: &'a BlockPlan,
    empty: Vec<bool>,
    fill: T,
    bands: usize,
}

impl<T: Copy + Sync> BaseCells<T> for EmptyBlocks<'_, T> {
    fn read(&self, w: Window) -> Result<Vec<T>> {
        let bs = self.plan.block_size.max(1);
        let all_empty = (w.row / bs..=(w.row_end() - 1) / bs).all(|br| {
            (w.col / bs..=(w.col_end() - 1) / bs)
                .all(|bc| self.empty.get(br * self.plan.cols + bc) == Some(&true))
        });
        match all_empty && w.cells() > 0 {
            true => Ok(vec![self.fill; w.cells() * self.bands]),
            false => Err(Error::Internal {
                stage: "tile pack",
                message: format!("base cells {w} were read where their tiles were stored"),
            }),
        }
    }
}
