//! A render's COG tiles encoded by the workers, block by block: each block computed is cut
//! into the COG's base tiles, and reduced into the overview tiles that its cells alone make
//! (level 1 for blocks of twice the tile size, level 2 for four times: [`tiles_within`]),
//! all encoded on the worker that computed it, right after its kernel (so the encoding
//! shares the core with nothing), into an unnamed [`TileFile`] beside the output. The
//! finish then makes only what the workers did not with [`make_tiles`] (the overview tiles
//! that straddle blocks and the levels above them: a level-1 tile from the staging file's
//! cells, higher ones from the tiles below; the tiles of blocks a resume found done or that
//! were all nodata, from the staging file), and lays out the COG by copying
//! ([`BlockTiles::write_cog`]): the same bytes as a finish from the staging file alone.
//!
//! Only for block sizes that are multiples of the tile size (every base tile then lies in
//! one block, [`crate::plan`]) and outputs whose first overview level is half the base
//! (even sizes, [`TileGrid::first_level_halves`]: at odd sizes the level-1 spans drift
//! across tile edges, the workers could make only base tiles, and the finish then made the
//! overviews tile by tile from the staging file's cells more slowly than it reads its rows
//! once); else the finish reads the staging file for every tile, as before. The staging file and its journal stay the durable state a resume starts from:
//! the tiles here are only an early copy, gone with the process. Memory per worker, beyond
//! its block: a copy of the block's samples for several bands (one band is read in place),
//! the overview cells of one tile at a time and one tile's encoding.

use std::io::{Seek, Write};
use std::path::Path;

use super::cog::{Tile, TileData};
use super::cog_stream::{build_options, interleaved, StreamSample};
use super::sink::{CogOptions, OutputType, Overviews};
use super::staged_cells::{Part, PartCells};
use super::tiff::cog::{write_cog, GeoTags};
use super::tiff::overview::Sample;
use super::tiff::tiling::{make_tiles, tiles_within, NoStoredTiles, TileGrid, TileStyle};
use super::tile_store::{TileFile, TileKey};
use crate::error::{Error, Result};
use crate::plan::BlockPlan;

/// The tile grid of a `size` output of `output_type` with `cog`'s layout.
pub fn grid_for(size: (usize, usize), output_type: OutputType, cog: &CogOptions) -> TileGrid {
    TileGrid::new(
        size,
        cog.block_size,
        output_type.bands(),
        cog.overviews == Overviews::Auto,
        cog.resampling,
    )
}

/// The encoding and nodata value of tiles of `T` for an output of `output_type` with `cog`:
/// the nodata value as staging files and the COG have it (0 for u8 and u16, NaN for f32,
/// none for RGBA, whose alpha says).
pub fn style_for<T: Sample>(output_type: OutputType, cog: &CogOptions) -> TileStyle<T> {
    let nodata = match output_type {
        OutputType::Rgb { .. } => None,
        OutputType::F32 => Some(T::from_nodata(f64::NAN)),
        OutputType::U8 | OutputType::U16 => Some(T::from_nodata(0.0)),
    };
    TileStyle {
        encoding: build_options(cog).encoding::<T>(),
        nodata,
    }
}

/// Writes the COG of `size` cells of `output_type` with `cog`'s layout and `geo`'s tags to
/// `out` (named `fin`), every tile's bytes from `lookup`, telling `progress` the fraction of
/// tiles copied.
pub fn copy_cog<T: Sample, W: Write + Seek>(
    out: &mut W,
    fin: &Path,
    (size, output_type, cog): ((usize, usize), OutputType, &CogOptions),
    geo: GeoTags,
    lookup: &dyn Fn(TileKey) -> Result<Option<Vec<u8>>>,
    progress: &mut dyn FnMut(f64),
) -> Result<()> {
    let config = build_options(cog).cog_config::<T>(size, output_type.bands(), geo)?;
    let total = grid_for(size, output_type, cog).total();
    let mut n = 0usize;
    write_cog(out, fin, &config, &mut |l, c, r| {
        n += 1;
        if n.is_multiple_of(64) {
            progress(n as f64 / total.max(1) as f64);
        }
        lookup((l, c, r))?.ok_or_else(|| Error::Internal {
            stage: "COG layout",
            message: format!("tile {c},{r} of level {l} was never made"),
        })
    })?;
    progress(1.0);
    Ok(())
}

/// The tiles the workers encoded (see the module docs).
#[derive(Debug)]
pub struct BlockTiles {
    store: TileFile,
    grid: TileGrid,
    size: (usize, usize),
    output_type: OutputType,
    cog: CogOptions,
    /// Set when a put failed: the store is then not used (the staging file has every block).
    failed: std::sync::atomic::AtomicBool,
}

impl BlockTiles {
    /// The store for a `size` output of `output_type` with `cog`'s layout, rendered in
    /// blocks of `block_size`, beside `output`; `None` when blocks do not hold whole tiles,
    /// or when the first overview level is not half the base (odd sizes): the workers could
    /// then make only the base tiles, and a finish making the overviews from the staging
    /// file's cells, tile by tile, costs more than one reading its rows once
    /// (docs/performance.md).
    pub fn new(
        size: (usize, usize),
        output_type: OutputType,
        cog: &CogOptions,
        block_size: usize,
        output: &Path,
    ) -> Result<Option<Self>> {
        if block_size == 0
            || !block_size.is_multiple_of(cog.block_size)
            || !grid_for(size, output_type, cog).first_level_halves()
        {
            return Ok(None);
        }
        let dir = super::tiff::from_staging::spill_dir_of(output);
        let store = TileFile::unnamed_in(&dir)?;
        Ok(Some(Self::with_store(store, size, output_type, cog)))
    }

    fn with_store(
        store: TileFile,
        size: (usize, usize),
        output_type: OutputType,
        cog: &CogOptions,
    ) -> Self {
        Self {
            store,
            grid: grid_for(size, output_type, cog),
            size,
            output_type,
            cog: *cog,
            failed: std::sync::atomic::AtomicBool::new(false),
        }
    }

    /// The same for a shard, whose tiles go into its pack being written at `pack_tmp`
    /// ([`crate::assemble`]: the pack then gets the shard's overview tiles too).
    pub fn for_pack(
        size: (usize, usize),
        output_type: OutputType,
        cog: &CogOptions,
        block_size: usize,
        pack_tmp: &Path,
    ) -> Result<Option<Self>> {
        if block_size == 0 || !block_size.is_multiple_of(cog.block_size) {
            return Ok(None);
        }
        let _ = std::fs::remove_file(pack_tmp);
        let store = TileFile::create_pack(pack_tmp)?;
        Ok(Some(Self::with_store(store, size, output_type, cog)))
    }

    /// The store, if every put succeeded.
    pub fn into_store(self) -> Option<TileFile> {
        self.usable().then_some(self.store)
    }

    /// Encodes the tiles of a computed block (on the calling worker) into the store: its
    /// base tiles and the overview tiles made of its cells alone ([`tiles_within`]).
    /// A failure (a full disk under the store, say) only makes the store unusable: the
    /// staging file holds the block, and the finish then reads it for every tile.
    pub fn put(&self, tile: &Tile) {
        if !self.usable() {
            return;
        }
        // A panic here would be a bug in an optimisation: it too only unuses the store.
        let put = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| self.try_put(tile)));
        if !matches!(put, Ok(Ok(()))) {
            self.failed
                .store(true, std::sync::atomic::Ordering::Relaxed);
        }
    }

    /// Whether every put so far succeeded.
    pub fn usable(&self) -> bool {
        !self.failed.load(std::sync::atomic::Ordering::Relaxed)
    }

    fn try_put(&self, tile: &Tile) -> Result<()> {
        match (&tile.data, self.output_type) {
            (TileData::U8(_) | TileData::Rgb(..), OutputType::U8 | OutputType::Rgb { .. }) => {
                self.put_typed::<u8>(tile)
            }
            (TileData::U16(_), OutputType::U16) => self.put_typed::<u16>(tile),
            (TileData::F32(_), OutputType::F32) => self.put_typed::<f32>(tile),
            _ => Err(Error::Internal {
                stage: "block tiles",
                message: format!("block {} is not of the output's type", tile.window),
            }),
        }
    }

    fn put_typed<T: StreamSample>(&self, tile: &Tile) -> Result<()> {
        let w = tile.window;
        let nb = self.output_type.bands();
        let cells = interleaved::<T>(&tile.data, w.cells(), nb).ok_or_else(|| Error::Internal {
            stage: "block tiles",
            message: format!("block {w} has samples of another type or size"),
        })?;
        let style = style_for::<T>(self.output_type, &self.cog);
        tiles_within(&self.grid, &style, w, &cells, &mut |key, bytes| {
            self.store.put(key, bytes)
        })
    }

    /// Makes the tiles the workers did not from the staging file at `staging` (every block
    /// of `plan` in it), then writes the COG to `out` (named `fin`) with `geo`'s tags.
    /// `progress` is told the fraction done (making, then copying).
    pub fn write_cog<W: Write + Seek>(
        &self,
        staging: &Path,
        plan: &BlockPlan,
        geo: GeoTags,
        (out, fin): (&mut W, &Path),
        progress: &mut dyn FnMut(f64),
    ) -> Result<()> {
        match self.output_type {
            OutputType::U8 | OutputType::Rgb { .. } => {
                self.write_typed::<u8, W>(staging, plan, geo, out, fin, progress)
            }
            OutputType::U16 => self.write_typed::<u16, W>(staging, plan, geo, out, fin, progress),
            OutputType::F32 => self.write_typed::<f32, W>(staging, plan, geo, out, fin, progress),
        }
    }

    fn write_typed<T: StreamSample, W: Write + Seek>(
        &self,
        staging: &Path,
        plan: &BlockPlan,
        geo: GeoTags,
        out: &mut W,
        fin: &Path,
        progress: &mut dyn FnMut(f64),
    ) -> Result<()> {
        let cells = PartCells::<T>::open(
            staging.parent().unwrap_or(Path::new(".")),
            plan.clone(),
            self.output_type,
            vec![(
                Part {
                    path: staging.to_path_buf(),
                    shard_index: 0,
                    checksums: Default::default(),
                },
                0..plan.len(),
            )],
        )?;
        let group = plan.block_size.div_ceil(self.grid.tile());
        // Progress moves as the tiles are copied: the making (a third of the tiles, the
        // overviews, on every core) is told only once done.
        make_tiles(
            &self.grid,
            &style_for::<T>(self.output_type, &self.cog),
            &cells,
            &NoStoredTiles,
            &|k| !self.store.contains(k),
            group,
            &self.store,
            &|_| {},
        )?;
        progress(0.5);
        drop(cells);
        copy_cog::<T, W>(
            out,
            fin,
            (self.size, self.output_type, &self.cog),
            geo,
            &|k| self.store.get(k),
            &mut |f| progress(0.5 + 0.5 * f),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::Window;

    #[test]
    fn blocks_that_do_not_hold_whole_tiles_or_odd_sizes_get_no_store() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("o.tif");
        let cog = CogOptions::default();
        for (block, some) in [(1024, true), (512, true), (300, false), (768, false)] {
            let s = BlockTiles::new((1000, 1000), OutputType::U8, &cog, block, &out).unwrap();
            assert_eq!(s.is_some(), some, "block {block}");
        }
        // An odd size: the first overview level is not half the base.
        let odd = BlockTiles::new((1001, 1000), OutputType::U8, &cog, 1024, &out).unwrap();
        assert!(odd.is_none(), "odd width");
        let none = CogOptions {
            overviews: Overviews::None,
            ..cog
        };
        let odd = BlockTiles::new((1001, 1000), OutputType::U8, &none, 1024, &out).unwrap();
        assert!(odd.is_some(), "odd width without overviews");
        let s = BlockTiles::new((1000, 1000), OutputType::U8, &cog, 1024, &out)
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
}
