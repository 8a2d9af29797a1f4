//! COG tiles made tile by tile, level by level, from tiles already encoded: what a shard's
//! tile pack and an assembly of shards are made with ([`make_tiles`]).
//!
//! Where [`super::builder`] runs the whole base through the row [`super::overview::Pyramid`],
//! this makes only the tiles asked for: a base tile from the base cells ([`BaseCells`]), an
//! overview tile from the tiles of the level below that its cells read
//! ([`LevelStep::source_window`]), decoded from a store of encoded tiles (the shards' packs,
//! or the tiles this run made before) and reduced with [`LevelStep::reduce_window`], the
//! pyramid's own per-cell arithmetic. So a tile made here is the same, bit for bit, as the
//! one the row pyramid and the same encoder make: an assembly copies the tiles the shards
//! made and makes only those none of them could (overview tiles straddling shards, and the
//! levels above), and its COG is the single render's, byte for byte.
//!
//! Levels are made in order, base first, each level's tiles in parallel on the rayon pool;
//! a level's tiles are all stored before the next level reads them. Memory: per tile being
//! made, the source window (under `(2 tile + 2)^2` pixels) and the decoded tiles it reads,
//! one at a time.
//!
//! Also [`tiles_within`]: the tiles one block's cells alone make, with the same arithmetic,
//! made serially on the calling thread from those cells (a worker's, right after the
//! block's kernel: [`crate::io::block_tiles`]), and [`overview_from_store`]: one overview
//! tile from the stored tiles below it, which the same worker makes once the last of them
//! is in (so the overviews are built as the blocks arrive).

use rayon::prelude::*;

use super::encode::{encode_tile, TileEncoding};
use super::overview::{level_sizes, LevelStep, Sample};
use super::Resampling;
use crate::error::{Error, Result};
use crate::grid::Window;
use crate::io::tile_store::{TileFile, TileKey};

/// The tiles of every level of a COG.
#[derive(Debug, Clone)]
pub struct TileGrid {
    /// Base and overview sizes ([`level_sizes`]).
    sizes: Vec<(usize, usize)>,
    /// Entry `k` makes level `k + 1` from level `k`.
    steps: Vec<LevelStep>,
    tile: usize,
    bands: usize,
}

impl TileGrid {
    /// The grid of a `width` x `height` COG with `tile`-sided tiles of `bands` samples per
    /// pixel, with overviews (`resampling`) or without.
    pub fn new(
        (width, height): (usize, usize),
        tile: usize,
        bands: usize,
        overviews: bool,
        resampling: Resampling,
    ) -> Self {
        let sizes = level_sizes(width, height, tile, overviews);
        let steps = LevelStep::all(&sizes, resampling);
        Self {
            sizes,
            steps,
            tile,
            bands,
        }
    }

    /// Whether the first overview level (if any) is exactly half the base each way: then
    /// every overview tile of it lies over whole base tiles ([`tiles_within`] makes them
    /// from blocks of twice the tile size); else its spans drift across tile edges, and a
    /// level-1 tile over a block edge reads slivers of up to nine base tiles.
    pub fn first_level_halves(&self) -> bool {
        self.steps.first().is_none_or(LevelStep::halves)
    }

    /// Levels, the base included.
    pub fn levels(&self) -> usize {
        self.sizes.len()
    }

    /// Tile side (pixels).
    pub fn tile(&self) -> usize {
        self.tile
    }

    /// Samples per pixel.
    pub fn bands(&self) -> usize {
        self.bands
    }

    /// Tiles in every level, the base included.
    pub fn total(&self) -> usize {
        (0..self.levels())
            .map(|l| {
                let (c, r) = self.tiles(l);
                c * r
            })
            .sum()
    }

    /// Tile columns and rows of `level`.
    pub fn tiles(&self, level: usize) -> (usize, usize) {
        let (w, h) = self.sizes[level];
        (w.div_ceil(self.tile), h.div_ceil(self.tile))
    }

    /// The pixels of tile `key` inside its level.
    pub fn window(&self, (level, col, row): TileKey) -> Window {
        let (w, h) = self.sizes[level];
        let t = self.tile;
        Window::new(col * t, row * t, t.min(w - col * t), t.min(h - row * t))
    }

    /// The base tiles that the base window `w` touches (none for an empty window).
    pub fn base_tiles_over(&self, w: Window) -> impl Iterator<Item = TileKey> {
        let t = self.tile;
        let (rows, cols) = match w.width > 0 && w.height > 0 {
            true => (
                w.row / t..(w.row_end() - 1) / t + 1,
                w.col / t..(w.col_end() - 1) / t + 1,
            ),
            false => (0..0, 0..0),
        };
        rows.flat_map(move |r| cols.clone().map(move |c| (0, c, r)))
    }

    /// The tiles of the level above tile `key`'s that read it ([`Self::sources`]); none
    /// at the top level.
    pub fn readers(&self, key: TileKey) -> Vec<TileKey> {
        let (level, _, _) = key;
        if level + 1 >= self.levels() {
            return Vec::new();
        }
        let (cols, rows) = self.tiles_over(self.window(key), level, level + 1);
        rows.flat_map(|r| cols.clone().map(move |c| (level + 1, c, r)))
            .filter(|&k| self.sources(k).contains(&key))
            .collect()
    }

    /// The columns and rows of the tiles of level `to` over window `w` of level `from`,
    /// scaled, with one more on each side for spans that reach past the scaled edge: a
    /// superset of those whose cells read `w` or that `w`'s cells read.
    fn tiles_over(
        &self,
        w: Window,
        from: usize,
        to: usize,
    ) -> (std::ops::Range<usize>, std::ops::Range<usize>) {
        let (wf, hf) = self.sizes[from];
        let (wt, ht) = self.sizes[to];
        let t = self.tile;
        let (cols, rows) = self.tiles(to);
        let span = |start: usize, end: usize, to: usize, from: usize, n: usize| {
            let first = (start * to / from / t).saturating_sub(1);
            let last = (end * to)
                .div_ceil(from)
                .div_ceil(t)
                .saturating_add(1)
                .min(n);
            first..last
        };
        (
            span(w.col, w.col_end(), wt, wf, cols),
            span(w.row, w.row_end(), ht, hf, rows),
        )
    }

    /// The keys of the tiles of `level - 1` that tile `key` of `level >= 1` reads.
    pub fn sources(&self, key: TileKey) -> Vec<TileKey> {
        let (level, _, _) = key;
        let src = self.steps[level - 1].source_window(self.window(key));
        let t = self.tile;
        let mut keys = Vec::new();
        for r in src.row / t..src.row_end().div_ceil(t) {
            for c in src.col / t..src.col_end().div_ceil(t) {
                keys.push((level - 1, c, r));
            }
        }
        keys
    }
}

/// The base cells of a COG being made, however they are stored.
pub trait BaseCells<T>: Sync {
    /// The cells of `window` (base pixels), row-major, pixel-interleaved.
    fn read(&self, window: Window) -> Result<Vec<T>>;
}

/// Encoded tiles found elsewhere (the shards' packs): the bytes of tile `key`, if there.
pub trait StoredTiles: Sync {
    /// The bytes of tile `key`, checked, or `None` if it is not stored.
    fn get(&self, key: TileKey) -> Result<Option<Vec<u8>>>;
}

/// No tiles stored elsewhere: every tile read is made.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoStoredTiles;

impl StoredTiles for NoStoredTiles {
    fn get(&self, _: TileKey) -> Result<Option<Vec<u8>>> {
        Ok(None)
    }
}

/// How the tiles are encoded and padded.
#[derive(Debug, Clone, Copy)]
pub struct TileStyle<T> {
    /// The encoding of every tile (stored ones included).
    pub encoding: TileEncoding,
    /// The nodata value of a one-band image (`None`: every cell is valid, or RGBA).
    pub nodata: Option<T>,
}

impl<T: Sample> TileStyle<T> {
    /// What pads a tile past its level's edge and marks cells without a valid source: the
    /// nodata value, else 0 (as the row pyramid pads).
    pub fn fill(&self) -> T {
        self.nodata.unwrap_or(T::from_mean(0.0))
    }
}

/// Makes, level by level, every tile for which `wanted` says yes, into `out`: a base tile
/// from `base`, an overview tile from the tiles of the level below, found in `stored` or
/// else in `out` (so every tile an overview tile reads must be stored or wanted). Base
/// tiles an overview reads come from `stored` if there, else from `base`. `progress(n)` is
/// told each tile made. Base tiles are made in groups of `group` x `group` tiles (the tiles
/// of one block of the caller's storage, read together).
#[allow(clippy::too_many_arguments)]
pub fn make_tiles<T: Sample>(
    grid: &TileGrid,
    style: &TileStyle<T>,
    base: &dyn BaseCells<T>,
    stored: &dyn StoredTiles,
    wanted: &(dyn Fn(TileKey) -> bool + Sync),
    group: usize,
    out: &TileFile,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<()> {
    let group = group.max(1);
    for level in 0..grid.levels() {
        let (cols, rows) = grid.tiles(level);
        let mut work: Vec<TileKey> = (0..rows)
            .flat_map(|r| (0..cols).map(move |c| (level, c, r)))
            .filter(|&k| wanted(k))
            .collect();
        if level == 0 {
            work.sort_by_key(|&(_, c, r)| (r / group, c / group, r, c));
        }
        work.par_iter().try_for_each(|&key| {
            let cells = if level == 0 {
                base.read(grid.window(key))?
            } else {
                overview_cells(grid, style, base, stored, out, key)?
            };
            out.put(key, &encoded(grid, style, key, &cells)?)?;
            progress(1);
            Ok::<(), Error>(())
        })?;
    }
    Ok(())
}

/// The encoding of tile `key` from the cells of its window.
fn encoded<T: Sample>(
    grid: &TileGrid,
    style: &TileStyle<T>,
    key: TileKey,
    cells: &[T],
) -> Result<Vec<u8>> {
    encode_tile(
        T::as_samples(&padded(grid, style.fill(), key, cells)),
        grid.tile,
        grid.bands,
        &style.encoding,
    )
}

/// The encoded overview tile `key` made from the tiles of the level below, all of which
/// ([`TileGrid::sources`]) must be in `store`: as [`make_tiles`] makes it, the same bytes.
/// Memory: its source window, one decoded tile and its own cells.
pub fn overview_from_store<T: Sample>(
    grid: &TileGrid,
    style: &TileStyle<T>,
    store: &TileFile,
    key: TileKey,
) -> Result<Vec<u8>> {
    let cells = overview_cells(grid, style, &NoBaseCells, store, store, key)?;
    encoded(grid, style, key, &cells)
}

/// Base cells that are never read: every tile read is stored.
struct NoBaseCells;

impl<T> BaseCells<T> for NoBaseCells {
    fn read(&self, window: Window) -> Result<Vec<T>> {
        Err(Error::Internal {
            stage: "tile pyramid",
            message: format!("base cells {window} were read where their tiles were stored"),
        })
    }
}

impl StoredTiles for TileFile {
    fn get(&self, key: TileKey) -> Result<Option<Vec<u8>>> {
        TileFile::get(self, key)
    }
}

/// Every tile, of every level, whose cells depend only on the base cells of `w`: the base
/// tiles inside `w`, and the overview tiles whose sources, down to the base, all lie inside
/// it. `cells` are those of `w` (row-major, pixel-interleaved). Each tile is made as
/// [`make_tiles`] makes it (the same arithmetic on the same cells: the same bytes) and
/// encoded and handed to `put` one at a time: what a worker makes of the block it
/// computed, before it makes the tiles its block completes ([`overview_from_store`]). On
/// the calling thread. Memory: a tile's cells and its encoding, and the cells of its source
/// window one level down.
///
/// The rule is the cells' own ([`LevelStep::source_window`] down to the base), finer than
/// the whole tiles of [`TileGrid::sources`]: a tile can be made here whose source tiles
/// reach past `w` where its cells do not. Only the tiles of the levels below `levels` are
/// made (1: the base tiles alone; `usize::MAX`: every level).
pub fn tiles_within<T: Sample>(
    grid: &TileGrid,
    style: &TileStyle<T>,
    (w, cells): (Window, &[T]),
    levels: usize,
    put: &mut dyn FnMut(TileKey, &[u8]) -> Result<()>,
) -> Result<()> {
    let nb = grid.bands;
    if cells.len() != w.cells() * nb || w.cells() == 0 {
        return Err(Error::Internal {
            stage: "tile pyramid",
            message: format!("{} samples for the cells of {w}", cells.len()),
        });
    }
    let mut work = chains_within(grid, w);
    work.retain(|(key, _)| key.0 < levels);
    let make = |chain: &(TileKey, Vec<Window>)| -> Result<Vec<u8>> {
        let (key, chain) = chain;
        let tile_cells = if key.0 == 0 {
            let mut v = vec![style.fill(); chain[0].cells() * nb];
            let at = Window::new(0, 0, chain[0].width, chain[0].height);
            copy_rows(cells, w.width, chain[0].shifted(w), &mut v, at, at, nb);
            v
        } else {
            let mut src_win = w;
            let mut src = std::borrow::Cow::Borrowed(cells);
            for (l, &dst) in chain.iter().enumerate().skip(1) {
                let next = grid.steps[l - 1].reduce_window(
                    dst,
                    &src,
                    src_win,
                    nb,
                    style.nodata,
                    style.fill(),
                )?;
                src = std::borrow::Cow::Owned(next);
                src_win = dst;
            }
            src.into_owned()
        };
        encoded(grid, style, *key, &tile_cells)
    };
    for chain in &work {
        put(chain.0, &make(chain)?)?;
    }
    Ok(())
}

/// The tiles of [`tiles_within`] for base window `w`, each with the windows it reads, level
/// by level from the base up to its own.
fn chains_within(grid: &TileGrid, w: Window) -> Vec<(TileKey, Vec<Window>)> {
    let mut out = Vec::new();
    for level in 0..grid.levels() {
        // The tiles that can lie inside.
        let (cols, rows) = grid.tiles_over(w, 0, level);
        for r in rows {
            for c in cols.clone() {
                let key = (level, c, r);
                let mut chain = vec![grid.window(key)];
                for l in (0..level).rev() {
                    let above = chain[chain.len() - 1];
                    chain.push(grid.steps[l].source_window(above));
                }
                chain.reverse();
                if w.contains(&chain[0]) {
                    out.push((key, chain));
                }
            }
        }
    }
    out
}

/// The cells of overview tile `key` (its window of its level).
fn overview_cells<T: Sample>(
    grid: &TileGrid,
    style: &TileStyle<T>,
    base: &dyn BaseCells<T>,
    stored: &dyn StoredTiles,
    out: &TileFile,
    key: TileKey,
) -> Result<Vec<T>> {
    let (level, _, _) = key;
    let dst = grid.window(key);
    let step = &grid.steps[level - 1];
    let src_win = step.source_window(dst);
    let nb = grid.bands;
    let fill = style.fill();
    let mut src = vec![fill; src_win.cells() * nb];
    for s in grid.sources(key) {
        let sw = grid.window(s);
        let part = intersection(sw, src_win);
        let bytes = match stored.get(s)? {
            Some(b) => Some(b),
            None if s.0 == 0 => None,
            None => out.get(s)?,
        };
        match bytes {
            Some(b) => {
                let t = T::decode_tile(&b, grid.tile, nb, &style.encoding).map_err(|e| {
                    Error::Internal {
                        stage: "tile pyramid",
                        message: format!("decoding tile {:?}: {e}", s),
                    }
                })?;
                copy_rows(&t, grid.tile, part.shifted(sw), &mut src, src_win, part, nb);
            }
            None if s.0 == 0 => {
                let cells = base.read(part)?;
                let whole = Window::new(0, 0, part.width, part.height);
                copy_rows(&cells, part.width, whole, &mut src, src_win, part, nb);
            }
            None => {
                return Err(Error::Internal {
                    stage: "tile pyramid",
                    message: format!("tile {key:?} reads tile {s:?}, which was not made"),
                })
            }
        }
    }
    step.reduce_window(dst, &src, src_win, nb, style.nodata, fill)
}

trait Shift {
    /// This window relative to the origin of `outer`.
    fn shifted(self, outer: Window) -> Window;
}

impl Shift for Window {
    fn shifted(self, outer: Window) -> Window {
        Window::new(
            self.col - outer.col,
            self.row - outer.row,
            self.width,
            self.height,
        )
    }
}

/// The overlap of two windows that overlap.
fn intersection(a: Window, b: Window) -> Window {
    let (c0, r0) = (a.col.max(b.col), a.row.max(b.row));
    let (c1, r1) = (a.col_end().min(b.col_end()), a.row_end().min(b.row_end()));
    Window::new(c0, r0, c1.saturating_sub(c0), r1.saturating_sub(r0))
}

/// Copies `from_win` (a window of a buffer `from_stride` pixels wide) of `from` into the
/// buffer `to` of window `to_win`, at `at` (a window of the same level as `to_win`).
fn copy_rows<T: Copy>(
    from: &[T],
    from_stride: usize,
    from_win: Window,
    to: &mut [T],
    to_win: Window,
    at: Window,
    nb: usize,
) {
    for y in 0..at.height {
        let s = ((from_win.row + y) * from_stride + from_win.col) * nb;
        let d = ((at.row - to_win.row + y) * to_win.width + (at.col - to_win.col)) * nb;
        to[d..d + at.width * nb].copy_from_slice(&from[s..s + at.width * nb]);
    }
}

/// The tile-sized samples of tile `key` from the cells of its window, padded with `fill`.
fn padded<T: Sample>(grid: &TileGrid, fill: T, key: TileKey, cells: &[T]) -> Vec<T> {
    let w = grid.window(key);
    let (t, nb) = (grid.tile, grid.bands);
    if w.width == t && w.height == t {
        return cells.to_vec();
    }
    let mut out = vec![fill; t * t * nb];
    let whole = Window::new(0, 0, w.width, w.height);
    let at = Window::new(w.col, w.row, w.width, w.height);
    copy_rows(
        cells,
        w.width,
        whole,
        &mut out,
        Window::new(w.col, w.row, t, t),
        at,
        nb,
    );
    out
}

#[cfg(test)]
mod tests {
    use super::super::overview::{Pyramid, PyramidConfig};
    use super::*;
    use std::collections::HashMap;

    struct Image {
        width: usize,
        bands: usize,
        cells: Vec<u8>,
    }

    impl BaseCells<u8> for Image {
        fn read(&self, w: Window) -> Result<Vec<u8>> {
            let mut v = Vec::with_capacity(w.cells() * self.bands);
            for r in w.row..w.row_end() {
                let a = (r * self.width + w.col) * self.bands;
                v.extend_from_slice(&self.cells[a..a + w.width * self.bands]);
            }
            Ok(v)
        }
    }

    struct Map(HashMap<TileKey, Vec<u8>>);

    impl StoredTiles for Map {
        fn get(&self, key: TileKey) -> Result<Option<Vec<u8>>> {
            Ok(self.0.get(&key).cloned())
        }
    }

    /// The row pyramid's encoded tiles, the reference.
    fn reference(
        cfg: &PyramidConfig,
        encoding: &TileEncoding,
        cells: &[u8],
    ) -> HashMap<TileKey, Vec<u8>> {
        let mut p = Pyramid::<u8>::new(cfg.clone()).unwrap();
        let mut tiles = HashMap::new();
        for row in cells.chunks_exact(cfg.width * cfg.bands) {
            p.push_row(row, &mut |t| {
                let b =
                    encode_tile(u8::as_samples(&t.samples), cfg.tile, cfg.bands, encoding).unwrap();
                tiles.insert((t.level, t.col, t.row), b);
                Ok::<(), Error>(())
            })
            .unwrap();
        }
        tiles
    }

    /// A test image (`w` x `h`, 256 tiles, nodata 0 for one band, a few cells nodata), its
    /// grid and style, and the row pyramid's tiles of it.
    struct Case {
        want: HashMap<TileKey, Vec<u8>>,
        grid: TileGrid,
        image: Image,
        style: TileStyle<u8>,
    }

    impl Case {
        fn new(w: usize, h: usize, bands: usize, resampling: Resampling) -> Self {
            let cfg = PyramidConfig {
                width: w,
                height: h,
                tile: 256,
                bands,
                nodata: (bands == 1).then_some(0.0),
                resampling,
                overviews: true,
                emit_base: true,
            };
            let encoding = TileEncoding::gdal(super::super::Compression::Deflate, u8::TYPE);
            let cells: Vec<u8> = (0..w * h * bands)
                .map(|i| {
                    let v = (i * 7919 + i / 31) % 263;
                    if v > 250 {
                        0
                    } else {
                        v as u8
                    }
                })
                .collect();
            Case {
                want: reference(&cfg, &encoding, &cells),
                grid: TileGrid::new((w, h), 256, bands, true, resampling),
                image: Image {
                    width: w,
                    bands,
                    cells,
                },
                style: TileStyle {
                    encoding,
                    nodata: (bands == 1).then_some(0),
                },
            }
        }
    }

    #[test]
    fn tiles_made_from_some_stored_tiles_are_the_row_pyramids() {
        // Odd sizes (fractional ratios, spans reaching into neighbouring tiles), nodata, both
        // resamplings and RGBA; tiles stored for a "shard" that owns a band of rows, the rest
        // made here: every tile equals the row pyramid's, byte for byte.
        for (w, h, bands, resampling) in [
            (1283, 1031, 1, Resampling::Average),
            (1100, 900, 1, Resampling::Nearest),
            (1024, 1024, 4, Resampling::Average),
        ] {
            let Case {
                want,
                grid,
                image,
                style,
            } = Case::new(w, h, bands, resampling);
            let dir = tempfile::tempdir().unwrap();
            // Nothing stored: every tile made.
            let all = TileFile::unnamed_in(dir.path()).unwrap();
            let none = Map(HashMap::new());
            make_tiles(&grid, &style, &image, &none, &|_| true, 2, &all, &|_| {}).unwrap();
            assert_eq!(all.len(), want.len());
            for (k, b) in &want {
                assert_eq!(
                    &all.get(*k).unwrap().unwrap(),
                    b,
                    "{w}x{h} {resampling:?} {k:?}"
                );
            }
            // A "shard" owning the base rows from 512 on stores the tiles wholly its own: the base
            // tiles of those rows and every overview tile whose sources are all its own.
            let mut own: HashMap<TileKey, bool> = HashMap::new();
            for level in 0..grid.levels() {
                let (tc, tr) = grid.tiles(level);
                for r in 0..tr {
                    for c in 0..tc {
                        let k = (level, c, r);
                        let mine = if level == 0 {
                            r >= 2
                        } else {
                            grid.sources(k).iter().all(|s| own[s])
                        };
                        own.insert(k, mine);
                    }
                }
            }
            assert!(
                own.iter().any(|(k, &m)| m && k.0 == 1),
                "a level-1 tile is own"
            );
            let shard = TileFile::unnamed_in(dir.path()).unwrap();
            make_tiles(
                &grid,
                &style,
                &image,
                &none,
                &|k| own[&k],
                2,
                &shard,
                &|_| {},
            )
            .unwrap();
            let stored = Map(own
                .iter()
                .filter(|(_, &m)| m)
                .map(|(k, _)| (*k, shard.get(*k).unwrap().unwrap()))
                .collect());
            // The rest, made from those and the base: the same bytes.
            let rest = TileFile::unnamed_in(dir.path()).unwrap();
            make_tiles(
                &grid,
                &style,
                &image,
                &stored,
                &|k| !own[&k],
                2,
                &rest,
                &|_| {},
            )
            .unwrap();
            for (k, b) in &want {
                let got = match stored.get(*k).unwrap() {
                    Some(s) => s,
                    None => rest.get(*k).unwrap().unwrap(),
                };
                assert_eq!(&got, b, "{w}x{h} {resampling:?} {k:?} (own {})", own[k]);
            }
        }
    }

    #[test]
    fn readers_are_the_inverse_of_sources() {
        // Odd and even sizes, thin ones (ratios clamped), both resamplings' windows.
        for (size, tile) in [
            ((1001, 777), 256),
            ((5001, 5001), 512),
            ((4097, 1025), 256),
            ((300, 10_001), 256),
            ((2048, 2048), 512),
            ((1, 1), 256),
        ] {
            for resampling in [Resampling::Average, Resampling::Nearest] {
                let grid = TileGrid::new(size, tile, 1, true, resampling);
                for level in 1..grid.levels() {
                    let (cols, rows) = grid.tiles(level);
                    for (c, r) in (0..rows).flat_map(|r| (0..cols).map(move |c| (c, r))) {
                        let up = (level, c, r);
                        for s in grid.sources(up) {
                            assert!(
                                grid.readers(s).contains(&up),
                                "{size:?}/{tile} {resampling:?}: {up:?} reads {s:?}"
                            );
                        }
                    }
                    let (cols, rows) = grid.tiles(level - 1);
                    for (c, r) in (0..rows).flat_map(|r| (0..cols).map(move |c| (c, r))) {
                        let key = (level - 1, c, r);
                        for up in grid.readers(key) {
                            assert!(grid.sources(up).contains(&key), "{size:?}: {key:?}");
                        }
                    }
                }
                let top = (grid.levels() - 1, 0, 0);
                assert!(
                    grid.readers(top).is_empty(),
                    "{size:?}: the top has no readers"
                );
            }
        }
    }

    #[test]
    fn tiles_within_blocks_are_the_row_pyramids() {
        // Blocks of 2, 4, 5 and 3 x 5 tiles over odd sizes (fractional ratios whose spans
        // reach past a block's scaled edge), nodata, both resamplings and RGBA: every tile a
        // block makes of its own cells equals the row pyramid's, byte for byte, and is made
        // once; the blocks make every base tile, some overview tiles (of level 2 too, for
        // blocks of 4 tiles) and at least every tile whose source tiles are one block's.
        for (w, h, bands, resampling, (bw, bh)) in [
            (1283, 1031, 1, Resampling::Average, (512, 512)),
            (1283, 1031, 1, Resampling::Average, (1024, 1024)),
            (1283, 1031, 1, Resampling::Average, (1280, 1280)),
            (1100, 900, 1, Resampling::Nearest, (768, 1280)),
            (1024, 1024, 4, Resampling::Average, (512, 512)),
        ] {
            let Case {
                want,
                grid,
                image,
                style,
            } = Case::new(w, h, bands, resampling);
            let mut made: HashMap<TileKey, Window> = HashMap::new();
            for r in (0..h).step_by(bh) {
                for c in (0..w).step_by(bw) {
                    let block = Window::new(c, r, bw.min(w - c), bh.min(h - r));
                    let block_cells = image.read(block).unwrap();
                    tiles_within(
                        &grid,
                        &style,
                        (block, &block_cells),
                        usize::MAX,
                        &mut |k, b| {
                            assert_eq!(b, want[&k], "{w}x{h} {resampling:?} block {block} {k:?}");
                            assert!(made.insert(k, block).is_none(), "{k:?} made twice");
                            Ok(())
                        },
                    )
                    .unwrap();
                }
            }
            let (tc, tr) = grid.tiles(0);
            let base = made.keys().filter(|k| k.0 == 0).count();
            assert_eq!(base, tc * tr, "{w}x{h}: every base tile");
            assert!(made.keys().any(|k| k.0 == 1), "{w}x{h}: level-1 tiles");
            if bw == 1024 {
                assert!(made.keys().any(|k| k.0 == 2), "{w}x{h}: level-2 tiles");
            }
            // Every overview tile whose source tiles, down to the base, are one block's is
            // made by that block; the cells' finer rule may make more (their bytes were
            // checked above).
            let mut finer = 0;
            for level in 1..grid.levels() {
                let (tc, tr) = grid.tiles(level);
                for r in 0..tr {
                    for c in 0..tc {
                        let k = (level, c, r);
                        let mut src = vec![k];
                        while src[0].0 > 0 {
                            src = src.iter().flat_map(|&s| grid.sources(s)).collect();
                        }
                        let blocks: std::collections::HashSet<_> =
                            src.iter().map(|s| made[s]).collect();
                        if blocks.len() == 1 {
                            assert_eq!(made.get(&k), blocks.iter().next().copied().as_ref());
                        } else if made.contains_key(&k) {
                            finer += 1;
                        }
                    }
                }
            }
            if bw == 1280 {
                assert!(finer > 0, "{w}x{h}: a tile only the cells' rule makes");
            }
        }
    }
}
