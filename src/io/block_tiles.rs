//! A render's COG tiles encoded by the workers, block by block: each block computed is cut
//! into the COG's base tiles, and reduced into the overview tiles that its cells alone make
//! ([`tiles_within`]: level 1 for blocks of twice the tile size at even sizes, level 2 for
//! four times), all encoded on the worker that computed it, right after its kernel, into the
//! render's journaled [`TileFile`] `OUT.partial.tiles` ([`TilesAt::Journaled`]). The same worker then makes every overview tile
//! that its tiles complete, from the tiles of the level below stored so far
//! ([`overview_from_store`]), and in turn those these complete: so the overviews are built
//! as the blocks arrive. The finish then makes only what the workers did not with
//! [`make_tiles`] (the tiles of blocks a resume found done or that were all nodata, from
//! the staging file, and the overview tiles over them), and lays out the COG by copying
//! ([`BlockTiles::write_cog`]): the same bytes as a finish from the staging file alone.
//!
//! Only for block sizes that are multiples of the tile size (every base tile then lies in
//! one block, [`crate::plan`]). When the first overview level is not half the base (odd
//! sizes, [`TileGrid::first_level_halves`]), a level-1 tile over a block edge would be made
//! from up to nine decoded base tiles (for a sliver of a cell or two of most of them):
//! decoding the base about twice over made such renders slower in all than the staging
//! file's one pass over its rows (docs/performance.md). So there the workers encode only
//! the base tiles ([`BlockTiles::base_only`]), and the writer makes the overview tiles from
//! strips of one tile row of the base as the blocks complete them, each strip read once:
//! decoded from this store (a render staged in it alone), or read from the staging file
//! (the crate-private `io::overview_feed`, `BlockTiles::put_encoded`); without room for
//! that feed in the memory budget, the finish reads the staging file for every tile
//! ([`BlockTiles::new`] returns none). A shard's store takes any size
//! ([`BlockTiles::for_shard`], or [`BlockTiles::for_pack`] beside a part file): the
//! overview tiles its blocks leave are made from the store at its end (from its part
//! file, one at a time, beside one). Where the workers make
//! every tile ([`BlockTiles::make_every_tile`]), or every base tile with the writer's feed
//! reading them back, a render is staged in the store alone (no staging file:
//! [`BlockTiles::waiting`], [`RestFrom::Nodata`]); otherwise the staging
//! file stays the durable state of the cells, and the store that of the tiles: the writer commits the
//! store with the staging file ([`BlockTiles::commit`]) and the journal records both, so a
//! resume keeps every tile committed and its finish makes only the rest. Memory per worker, beyond
//! its block: a copy of the block's samples for several bands (one band is read in place),
//! and for one tile at a time its source window one level down (under `(2 tile + 2)^2`
//! pixels), one decoded tile, its cells and its encoding.

use std::collections::HashSet;
use std::io::{Seek, Write};
use std::path::Path;
use std::sync::Mutex;

use super::cog::{Tile, TileData};
use super::cog_stream::{build_options, interleaved, StreamSample};
use super::sink::{CogOptions, OutputType, Overviews};
use super::staged_cells::{Part, PartCells};
use super::tiff::cog::{write_cog, GeoTags};
use super::tiff::overview::Sample;
use super::tiff::tiling::{
    make_tiles, overview_from_store, tiles_within, BaseCells, NoStoredTiles, TileGrid, TileStyle,
};
use super::tile_store::{Kept, StoredTile, TileFile, TileKey};
use crate::error::{Error, Result};
use crate::grid::Window;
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

/// Where the finish ([`BlockTiles::write_cog`]) reads the cells of the base tiles the
/// workers did not make.
#[derive(Clone, Copy)]
pub enum RestFrom<'a> {
    /// The staging file at this path, holding every block of the plan; keeping at most this
    /// many blocks read ([`BlockTiles::finish_plan`]).
    Staging(&'a Path, &'a BlockPlan, usize),
    /// Nowhere (a render staged in its tile store alone): every such tile is of an
    /// all-nodata block, of whose windows the function says yes.
    Nodata(&'a (dyn Fn(Window) -> bool + Sync)),
}

/// The cells of all-nodata blocks: `fill` everywhere; an error for a window not in one.
struct NodataCells<'a, T> {
    empty: &'a (dyn Fn(Window) -> bool + Sync),
    fill: T,
    bands: usize,
}

impl<T: Copy + Sync> BaseCells<T> for NodataCells<'_, T> {
    fn read(&self, w: Window) -> Result<Vec<T>> {
        if !(self.empty)(w) {
            return Err(Error::Internal {
                stage: "COG finish",
                message: format!(
                    "the tiles of {w} were never stored, and its block is not all nodata"
                ),
            });
        }
        Ok(vec![self.fill; w.cells() * self.bands])
    }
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
    /// Every tile a worker has set out to store, so that each is made and stored once.
    claimed: Mutex<HashSet<TileKey>>,
    /// Tiles the finish made ([`Self::write_cog`]).
    finish_made: std::sync::atomic::AtomicUsize,
    /// Whether the workers make overview tiles too; else only base tiles, the overview
    /// tiles coming from the writer's `io::overview_feed` ([`Self::base_only`]).
    overviews_here: bool,
    /// Most puts encoding at once ([`Self::with_encoders`]): each holds a codec's state.
    encoders: usize,
    /// Puts encoding now.
    encoding: std::sync::atomic::AtomicUsize,
    /// What a resume kept of the journaled store.
    kept: Kept,
    /// Whether a put waits for a busy encoder ([`Self::waiting`]).
    wait_for_encoder: bool,
    /// The first cause of a failed put or commit.
    failure: Mutex<Option<String>>,
}

/// Where a [`BlockTiles`] keeps its tiles.
#[derive(Debug, Clone, Copy)]
pub enum TilesAt<'a> {
    /// An unnamed file in this directory, gone with the process.
    Unnamed(&'a Path),
    /// A render's journaled store at this path, with the tiles its journal recorded (none
    /// for a fresh render: [`TileFile::journaled`]).
    Journaled(&'a Path, &'a [StoredTile]),
}

impl TilesAt<'_> {
    fn open(self) -> Result<(TileFile, Kept)> {
        match self {
            TilesAt::Unnamed(dir) => Ok((TileFile::unnamed_in(dir)?, Kept::default())),
            TilesAt::Journaled(path, recorded) => TileFile::journaled(path, recorded),
        }
    }
}

/// How tiles are made from the blocks of a staging or part file within a memory bound
/// ([`FinishPlan::within`]): a render's finish ([`BlockTiles::finish_plan`]), a shard's
/// pack, `assemble`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FinishPlan {
    /// Threads it runs on.
    pub threads: usize,
    /// Blocks it keeps read at once (0: nothing to make).
    pub blocks: usize,
}

impl FinishPlan {
    /// The most threads, up to `threads`, that make tiles of `cog`'s layout and an output of
    /// `output_type` from blocks of at most `block_cells` cells within `room` bytes, and the blocks they
    /// keep read; `None` when not even one thread fits. What they hold grows with the block
    /// and the threads, not with the raster: per thread the block it is reading (GDAL's
    /// buffer and the interleaved copy) and one tile's work (the source window one level
    /// down, under `(2 tile + 2)^2` cells, the tile's cells, their predicted copy and the
    /// encoding, and the codec's state: [`CogOptions::encoder_state_bytes`]), and the blocks
    /// kept read (at least one more than the threads, at most two per thread and two more:
    /// so neighbouring tiles read a block once). Fewer threads are taken rather than the
    /// budget exceeded.
    pub fn within(
        block_cells: usize,
        output_type: OutputType,
        cog: &CogOptions,
        room: usize,
        threads: usize,
    ) -> Option<FinishPlan> {
        let cell = output_type.tile_bytes_per_cell();
        let block = block_cells.saturating_mul(cell).max(1);
        let t = cog.block_size;
        let window = t.saturating_mul(2).saturating_add(2);
        let tile_work = window
            .saturating_mul(window)
            .saturating_add(t.saturating_mul(t).saturating_mul(3))
            .saturating_mul(cell);
        let per_thread = block
            .saturating_mul(2)
            .saturating_add(tile_work)
            .saturating_add(cog.encoder_state_bytes());
        // The most threads k with k per-thread shares and k + 1 blocks kept in `room`.
        let k = (room.checked_sub(block)? / per_thread.saturating_add(block)).min(threads);
        if k == 0 {
            return None;
        }
        let left = room.saturating_sub(per_thread.saturating_mul(k));
        let blocks = (left / block).min(k.saturating_mul(2).saturating_add(2));
        Some(FinishPlan { threads: k, blocks })
    }

    /// Runs `make` on the current rayon pool if it has at most [`Self::threads`] threads,
    /// else on a pool of that many of its own.
    pub fn run<R: Send>(&self, make: impl FnOnce() -> Result<R> + Send) -> Result<R> {
        if self.threads >= rayon::current_num_threads() {
            return make();
        }
        super::bounded_pool(self.threads, "ao-tiles")?.install(make)
    }
}

impl BlockTiles {
    /// The store for a `size` output of `output_type` with `cog`'s layout, rendered in
    /// blocks of `block_size`, in `at`; `None` when blocks do not hold whole tiles,
    /// or when the first overview level is not half the base (odd sizes: see the module
    /// docs).
    pub fn new(
        size: (usize, usize),
        output_type: OutputType,
        cog: &CogOptions,
        block_size: usize,
        at: TilesAt<'_>,
    ) -> Result<Option<Self>> {
        if !Self::make_every_tile(size, output_type, cog, block_size) {
            return Ok(None);
        }
        let (store, kept) = at.open()?;
        Ok(Some(Self {
            kept,
            ..Self::with_store(store, size, output_type, cog)
        }))
    }

    /// The store of an output whose first overview level is not half its base (odd
    /// sizes; any size is accepted): the workers encode only the base tiles, and the
    /// overview tiles come from the writer's `io::overview_feed` through
    /// `put_encoded`. `None` when blocks do not hold whole tiles.
    pub fn base_only(
        size: (usize, usize),
        output_type: OutputType,
        cog: &CogOptions,
        block_size: usize,
        at: TilesAt<'_>,
    ) -> Result<Option<Self>> {
        Self::of_whole_tiles((size, output_type, cog, block_size), at, false)
    }

    /// The store in `at` of blocks of whole tiles (else `None`), whose workers make the
    /// overview tiles their cells make too (`overviews_here`) or only the base tiles.
    fn of_whole_tiles(
        (size, output_type, cog, block_size): ((usize, usize), OutputType, &CogOptions, usize),
        at: TilesAt<'_>,
        overviews_here: bool,
    ) -> Result<Option<Self>> {
        if block_size == 0 || !block_size.is_multiple_of(cog.block_size) {
            return Ok(None);
        }
        let (store, kept) = at.open()?;
        Ok(Some(Self {
            overviews_here,
            kept,
            ..Self::with_store(store, size, output_type, cog)
        }))
    }

    fn with_store(
        store: TileFile,
        size: (usize, usize),
        output_type: OutputType,
        cog: &CogOptions,
    ) -> Self {
        // A resumed store's tiles are made: nobody makes them again.
        let claimed = store.keys().into_iter().collect();
        Self {
            store,
            grid: grid_for(size, output_type, cog),
            size,
            output_type,
            cog: *cog,
            failed: std::sync::atomic::AtomicBool::new(false),
            claimed: Mutex::new(claimed),
            kept: Kept::default(),
            wait_for_encoder: false,
            failure: Mutex::new(None),
            finish_made: std::sync::atomic::AtomicUsize::new(0),
            overviews_here: true,
            encoders: usize::MAX,
            encoding: std::sync::atomic::AtomicUsize::new(0),
        }
    }

    /// At most `n` workers encode at once (each holds its codec's state meanwhile, counted
    /// in the memory plan); a worker that finds them all busy leaves its block's tiles to
    /// the finish, which makes whatever is missing from the staging file.
    pub fn with_encoders(mut self, n: usize) -> Self {
        self.encoders = n;
        self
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

    /// The same for a shard staged in its tile store alone, at `at` (its journaled store,
    /// sealed into its pack once its blocks are done: [`crate::assemble`]): as
    /// [`Self::for_pack`], at any size.
    pub fn for_shard(
        size: (usize, usize),
        output_type: OutputType,
        cog: &CogOptions,
        block_size: usize,
        at: TilesAt<'_>,
    ) -> Result<Option<Self>> {
        Self::of_whole_tiles((size, output_type, cog, block_size), at, true)
    }

    /// The store, if every put succeeded.
    pub fn into_store(self) -> Option<TileFile> {
        self.usable().then_some(self.store)
    }

    /// Encodes the tiles of a computed block (on the calling worker) into the store: its
    /// base tiles, the overview tiles made of its cells alone ([`tiles_within`]) and those
    /// that these complete (made from the stored tiles below them).
    /// A failure (a full disk under the store, say) only makes the store unusable: the
    /// staging file holds the block, and the finish then reads it for every tile.
    /// A store that holds the only copy of the blocks ([`Self::waiting`]): a failure is
    /// the render's, which the writer reports ([`Self::failure`]).
    pub fn put(&self, tile: &Tile) {
        use std::sync::atomic::Ordering;
        if !self.usable() {
            return;
        }
        while self.encoding.fetch_add(1, Ordering::AcqRel) >= self.encoders {
            self.encoding.fetch_sub(1, Ordering::AcqRel);
            if !self.wait_for_encoder {
                return;
            }
            std::thread::sleep(std::time::Duration::from_micros(200));
        }
        // A panic here would be a bug: it too only unuses the store.
        let put = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| self.try_put(tile)));
        self.encoding.fetch_sub(1, Ordering::AcqRel);
        match put {
            Ok(Ok(())) => {}
            Ok(Err(e)) => self.fail(e.to_string()),
            Err(_) => self.fail(format!(
                "encoding the tiles of block {} panicked",
                tile.window
            )),
        }
    }

    /// Marks the store unusable, keeping the first cause.
    fn fail(&self, why: String) {
        self.failure
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get_or_insert(why);
        self.failed
            .store(true, std::sync::atomic::Ordering::Relaxed);
    }

    /// Why the store became unusable, if it did.
    pub fn failure(&self) -> Option<String> {
        if self.usable() {
            return None;
        }
        let why = self.failure.lock().unwrap_or_else(|p| p.into_inner());
        Some(
            why.clone()
                .unwrap_or_else(|| "a tile could not be stored".into()),
        )
    }

    /// For a store that holds the only copy of the blocks (a render staged in it alone): a
    /// worker that finds every encoder busy waits for one instead of leaving its tiles to
    /// the finish.
    pub fn waiting(mut self) -> Self {
        self.wait_for_encoder = true;
        self
    }

    /// Whether the store holds every base tile of the output window `w` (a block's).
    pub fn holds_block(&self, w: Window) -> bool {
        self.grid.base_tiles_over(w).all(|k| self.store.contains(k))
    }

    /// The base tiles that the output window `w` touches.
    pub fn base_tiles_over(&self, w: Window) -> impl Iterator<Item = TileKey> + '_ {
        self.grid.base_tiles_over(w)
    }

    /// Whether blocks of `block_size` hold whole tiles of a `size` output of `output_type`
    /// with `cog`'s layout and its first overview level is half the base: then the workers
    /// make every tile ([`Self::new`]), and a render may be staged in its store alone.
    pub fn make_every_tile(
        size: (usize, usize),
        output_type: OutputType,
        cog: &CogOptions,
        block_size: usize,
    ) -> bool {
        block_size != 0
            && block_size.is_multiple_of(cog.block_size)
            && grid_for(size, output_type, cog).first_level_halves()
    }

    /// What a resume kept of the journaled store's tiles ([`TilesAt::Journaled`]).
    pub fn kept(&self) -> Kept {
        self.kept
    }

    /// Makes the tiles stored since the last commit durable and returns them for the
    /// journal ([`TileFile::commit`]): none if the store is not journaled or not usable (a
    /// failed fsync makes it unusable, as a failed put does: the staging file has every
    /// block).
    pub fn commit(&self) -> Vec<StoredTile> {
        if !self.usable() {
            return Vec::new();
        }
        self.store.commit().unwrap_or_else(|e| {
            self.fail(e.to_string());
            Vec::new()
        })
    }

    /// Tiles the last [`Self::write_cog`] made itself (0 before one).
    pub fn finish_made(&self) -> usize {
        self.finish_made.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// How the finish ([`Self::write_cog`]) makes the tiles the workers did not, within
    /// `room` bytes with at most `threads` threads ([`FinishPlan::within`]; a resume's
    /// finish makes the tiles of the blocks it found done that the tile store did not keep,
    /// and any finish those of all-nodata blocks); `None` when not even one thread fits (the finish is then the
    /// staging file's, which has a bound of its own).
    pub fn finish_plan(&self, plan: &BlockPlan, room: usize, threads: usize) -> Option<FinishPlan> {
        if self.store.len() >= self.grid.total() {
            return Some(FinishPlan {
                threads: threads.max(1),
                blocks: 0,
            });
        }
        FinishPlan::within(
            plan.max_core_cells(),
            self.output_type,
            &self.cog,
            room,
            threads,
        )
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
        let mut made = Vec::new();
        let levels = if self.overviews_here { usize::MAX } else { 1 };
        tiles_within(
            &self.grid,
            &style,
            (w, &cells),
            levels,
            &mut |key, bytes| {
                if self.claim(key) {
                    self.store.put(key, bytes)?;
                    made.push(key);
                } else if self.store.contains(key) {
                    // A resume kept it (its block is computed again): the tiles it
                    // completes may not have been, and are made here as if it were new.
                    made.push(key);
                }
                Ok(())
            },
        )?;
        if !self.overviews_here {
            return Ok(());
        }
        self.make_completed(&style, made)
    }

    /// Stores the encoded tile `key` made elsewhere (the writer's overview feed), unless it
    /// is claimed already. An error also makes the store unusable, as a failed put does.
    pub(crate) fn put_encoded(&self, key: TileKey, bytes: &[u8]) -> Result<()> {
        if !self.usable() || !self.claim(key) {
            return Ok(());
        }
        let r = self.store.put(key, bytes);
        if let Err(e) = &r {
            self.fail(e.to_string());
        }
        r
    }

    /// The bytes of tile `key`, if stored (checked against its checksum): what the
    /// writer's overview feed reads of a render staged in its tile store alone.
    pub(crate) fn stored(&self, key: TileKey) -> Result<Option<Vec<u8>>> {
        self.store.get(key)
    }

    /// Whether tile `key` is stored.
    pub(crate) fn holds(&self, key: TileKey) -> bool {
        self.store.contains(key)
    }

    /// Claims tile `key` for the calling worker: false if another has claimed it (and
    /// makes the same bytes).
    fn claim(&self, key: TileKey) -> bool {
        self.claimed
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(key)
    }

    /// Makes every overview tile that the tiles `made` complete: those whose sources are now
    /// all stored, from them ([`overview_from_store`]), and in turn those these complete. So
    /// the overviews are made as the blocks arrive, on the workers, and the finish is left
    /// only the tiles of blocks not computed in this run (resumed or all nodata). Each tile
    /// is claimed before it is made: when two workers store the last two sources of a tile
    /// at once, the store's lock orders them and the second sees both.
    fn make_completed<T: Sample>(
        &self,
        style: &TileStyle<T>,
        mut made: Vec<TileKey>,
    ) -> Result<()> {
        while let Some(key) = made.pop() {
            for up in self.grid.readers(key) {
                let complete = !self.store.contains(up)
                    && self
                        .grid
                        .sources(up)
                        .iter()
                        .all(|&s| self.store.contains(s));
                if complete && self.claim(up) {
                    let bytes = overview_from_store(&self.grid, style, &self.store, up)?;
                    self.store.put(up, &bytes)?;
                    made.push(up);
                }
            }
        }
        Ok(())
    }

    /// Makes the tiles the workers did not from the staging file at `staging` (every block
    /// of `plan` in it), keeping at most `blocks` of them read ([`Self::finish_plan`]), then
    /// writes the COG to `out` (named `fin`) with `geo`'s tags. `progress` is told the
    /// fraction done (making, then copying).
    pub fn write_cog<W: Write + Seek>(
        &self,
        ctx: RestFrom<'_>,
        geo: GeoTags,
        (out, fin): (&mut W, &Path),
        progress: &mut dyn FnMut(f64),
    ) -> Result<()> {
        match self.output_type {
            OutputType::U8 | OutputType::Rgb { .. } => {
                self.write_typed::<u8, W>(ctx, geo, out, fin, progress)
            }
            OutputType::U16 => self.write_typed::<u16, W>(ctx, geo, out, fin, progress),
            OutputType::F32 => self.write_typed::<f32, W>(ctx, geo, out, fin, progress),
        }
    }

    fn write_typed<T: StreamSample, W: Write + Seek>(
        &self,
        rest: RestFrom<'_>,
        geo: GeoTags,
        out: &mut W,
        fin: &Path,
        progress: &mut dyn FnMut(f64),
    ) -> Result<()> {
        // Progress moves as the tiles are copied: the making, if any, is told only once done.
        let left = self.grid.total().saturating_sub(self.store.len());
        match rest {
            _ if left == 0 => {}
            RestFrom::Staging(staging, plan, blocks) => {
                self.make_rest::<T>(staging, plan, blocks)?
            }
            RestFrom::Nodata(empty) => self.make_rest_nodata::<T>(empty)?,
        }
        self.finish_made
            .store(left, std::sync::atomic::Ordering::Relaxed);
        progress(0.5);
        copy_cog::<T, W>(
            out,
            fin,
            (self.size, self.output_type, &self.cog),
            geo,
            &|k| self.store.get(k),
            &mut |f| progress(0.5 + 0.5 * f),
        )
    }

    /// Makes the tiles the workers did not when there is no staging file: base tiles of
    /// all-nodata blocks (`empty` says of a tile's window whether its block is one: any
    /// other missing base tile is an error, never nodata made up), and the overview tiles
    /// over them.
    fn make_rest_nodata<T: StreamSample>(
        &self,
        empty: &(dyn Fn(Window) -> bool + Sync),
    ) -> Result<()> {
        let style = style_for::<T>(self.output_type, &self.cog);
        let cells = NodataCells {
            empty,
            fill: style.fill(),
            bands: self.output_type.bands(),
        };
        // An overview tile over an all-nodata block and blocks with data reads the latter's
        // base tiles from the store, decoded.
        make_tiles(
            &self.grid,
            &style,
            &cells,
            &self.store,
            &|k| !self.store.contains(k),
            1,
            &self.store,
            &|_| {},
        )
    }

    /// Makes the tiles the workers did not, from the staging file at `staging`, keeping
    /// at most `blocks` of its blocks read.
    fn make_rest<T: StreamSample>(
        &self,
        staging: &Path,
        plan: &BlockPlan,
        blocks: usize,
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
        )?
        .with_cache_blocks(blocks);
        let group = plan.block_size.div_ceil(self.grid.tile());
        make_tiles(
            &self.grid,
            &style_for::<T>(self.output_type, &self.cog),
            &cells,
            &NoStoredTiles,
            &|k| !self.store.contains(k),
            group,
            &self.store,
            &|_| {},
        )
    }
}

#[cfg(test)]
pub(crate) mod tests;
