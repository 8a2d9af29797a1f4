//! The overview tiles of a render whose first overview level is not half its base (odd
//! sizes), made while its blocks arrive: the writer reads back each strip of one tile row
//! as soon as every block over it is in, and pushes its rows through a row [`Pyramid`] that
//! cuts no base tiles; the overview tiles it completes are encoded (on the rayon pool) and
//! stored with the base tiles that the workers encoded ([`BlockTiles::base_only`]). The
//! finish is then a copy, as at even sizes.
//!
//! Why a strip at a time and not tile by tile: at odd sizes the levels are `floor(n / 2)`
//! (GDAL's), so a level-1 tile over a block edge reads slivers of up to nine base tiles,
//! and making each from the stored tiles decodes the base about twice over
//! (docs/performance.md). A strip's rows are read once, as the staging file's own finish
//! reads them: the same reductions of the same rows, so the same bytes
//! ([`super::tiff::from_staging`]). Where the rows come from ([`StripsIn`]):
//! - **the staging file** (the writer owns it), [`READ_ROWS`] rows at a time. The feed is
//!   then an optimisation beside the staging file: a failure drops it, and the finish makes
//!   the tiles it did not from the staging file. A resume's blocks done are in the staging
//!   file; their base tiles are left to the finish.
//! - **the tile store's base tiles**, for a render staged in its tile store alone (no
//!   staging file, [`FeedFrom::Store`]): a strip's base tiles are decoded at once, each
//!   once, those of all-nodata blocks (stored only by the finish) read as nodata, and a
//!   missing tile of any other block is an error. The feed is then the only maker of the
//!   overview tiles: its failure is the render's. A resume's blocks done have their base
//!   tiles in the store (verified); overview tiles the store kept are not encoded again.
//!
//! Blocks arrive in any order; a strip goes to the pyramid once every cell of it is written
//! or belongs to a block that is all nodata (which reads back as nodata: the staging file
//! is sparse), and strips go in order. A resume counts its blocks done before the first
//! block arrives.
//!
//! **Memory**: the pyramid's bands of the overview levels ([`Pyramid::memory_bound_bytes`]),
//! the rows read back (from the staging file 64 rows of the full width, every band: a strip
//! is read in pieces; from the store a whole strip, one tile row of every band, and a batch
//! of 8 tiles decoding with their bytes), and a batch of 8 raw overview tiles with their
//! encodings and the codecs' state of those encoding at once (`bound_bytes`, from the sizes
//! alone; about 30 MiB for a 40,000-wide u8 DEFLATE output on 2 cores read from the staging
//! file, about 22 MiB more from the store, a ZSTD level of large state adding its state per
//! core). The engine makes a feed only when that fits in what the memory plan leaves the
//! writer.

use std::collections::HashSet;

use rayon::prelude::*;

use gdal::raster::GdalType;
use gdal::Dataset;

use super::block_tiles::{style_for, BlockTiles};
use super::cog_stream::StreamSample;
use super::sink::{CogOptions, OutputType, Overviews};
use super::tiff::encode::{encode_tile, TileEncoding};
use super::tiff::from_staging::StripBuffers;
use super::tiff::overview::{level_sizes, LevelTile, Pyramid, PyramidConfig, Sample};
use super::tile_store::TileKey;
use crate::error::{Error, Result};
use crate::grid::Window;

/// Where a feed reads its strips ([`OverviewFeed::new`]; see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum FeedFrom {
    /// The staging file, [`READ_ROWS`] rows at a time.
    Staging,
    /// The tile store's base tiles, a strip decoded at once.
    Store,
}

/// What a feed reads its strips from, for one [`OverviewFeed::advance`].
#[derive(Clone, Copy)]
pub(crate) enum StripsIn<'a> {
    /// The staging dataset (what was written to it must be readable through it: flushed or
    /// in its cache).
    Staging(&'a Dataset),
    /// The base tiles of the tile store the feed stores into; of a base tile not stored,
    /// the function says whether its block is all nodata (else it is an error).
    Store(&'a (dyn Fn(TileKey) -> bool + Sync)),
}

/// Rows of an image, read a strip at a time: the staging file for a render, an image in
/// memory for the tests.
pub(crate) trait StripSource<T> {
    /// Rows `row0 .. row0 + h` of every band, pixel-interleaved.
    fn read(&mut self, row0: usize, h: usize) -> Result<&[T]>;
}

/// The staging file's rows, through the writer's open dataset.
struct StagingRows<'a, T> {
    ds: &'a Dataset,
    buffers: &'a mut StripBuffers<T>,
}

impl<T: Sample + GdalType> StripSource<T> for StagingRows<'_, T> {
    fn read(&mut self, row0: usize, h: usize) -> Result<&[T]> {
        self.buffers.read(self.ds, row0, h)
    }
}

/// The base tiles of a strip, decoded from the tile store ([`FeedFrom::Store`]).
struct StoreRows<'a, T> {
    tiles: &'a BlockTiles,
    nodata: &'a (dyn Fn(TileKey) -> bool + Sync),
    strip: &'a mut DecodedStrip<T>,
}

/// A strip decoded from the tile store: which, and its rows (pixel-interleaved).
pub(crate) struct DecodedStrip<T> {
    index: Option<usize>,
    rows: Vec<T>,
    width: usize,
    height: usize,
    tile: usize,
    bands: usize,
    encoding: TileEncoding,
    fill: T,
}

impl<T: Sample> DecodedStrip<T> {
    /// Decodes strip `s` from `tiles` ([`DECODE_BATCH`] tiles at a time, on the rayon pool).
    fn decode(
        &mut self,
        s: usize,
        tiles: &BlockTiles,
        nodata: &(dyn Fn(TileKey) -> bool + Sync),
    ) -> Result<()> {
        self.index = None;
        let (width, tile, nb) = (self.width, self.tile, self.bands);
        let h = tile.min(self.height - s * tile);
        let row_len = width * nb;
        self.rows.clear();
        self.rows.resize(h * row_len, self.fill);
        let cols: Vec<usize> = (0..width.div_ceil(tile)).collect();
        let encoding = self.encoding;
        for batch in cols.chunks(DECODE_BATCH) {
            let decoded = batch
                .par_iter()
                .map(|&c| {
                    let key = (0, c, s);
                    match tiles.stored(key)? {
                        Some(b) => T::decode_tile(&b, tile, nb, &encoding)
                            .map(|t| (c, Some(t)))
                            .map_err(|e| Error::Internal {
                                stage: "overview feed",
                                message: format!("decoding base tile {c},{s}: {e}"),
                            }),
                        None if nodata(key) => Ok((c, None)),
                        None => Err(Error::Internal {
                            stage: "overview feed",
                            message: format!(
                                "base tile {c},{s} is not in the tile store, and its block \
                                 is not all nodata"
                            ),
                        }),
                    }
                })
                .collect::<Result<Vec<_>>>()?;
            for (c, t) in decoded {
                // Nodata tiles are the fill already.
                let Some(t) = t else { continue };
                let n = (tile.min(width - c * tile)) * nb;
                for r in 0..h {
                    let at = r * row_len + c * tile * nb;
                    self.rows[at..at + n].copy_from_slice(&t[r * tile * nb..r * tile * nb + n]);
                }
            }
        }
        self.index = Some(s);
        Ok(())
    }
}

impl<T: Sample> StripSource<T> for StoreRows<'_, T> {
    fn read(&mut self, row0: usize, h: usize) -> Result<&[T]> {
        let (tile, row_len) = (self.strip.tile, self.strip.width * self.strip.bands);
        let s = row0 / tile;
        if h == 0 || row0 + h > ((s + 1) * tile).min(self.strip.height) {
            return Err(Error::Internal {
                stage: "overview feed",
                message: format!("rows {row0}..{} are not within one strip", row0 + h),
            });
        }
        if self.strip.index != Some(s) {
            self.strip.decode(s, self.tiles, self.nodata)?;
        }
        let at = (row0 - s * tile) * row_len;
        Ok(&self.strip.rows[at..at + h * row_len])
    }
}

/// The buffers a feed reads its strips into.
enum StripRows<T> {
    /// From the staging file.
    Staging(StripBuffers<T>),
    /// From the tile store.
    Store(DecodedStrip<T>),
}

/// The feed of one sample type (see the module docs).
pub(crate) struct Feed<T: Sample> {
    pyramid: Pyramid<T>,
    encoding: TileEncoding,
    width: usize,
    height: usize,
    tile: usize,
    bands: usize,
    /// Cells written so far of each strip (blocks do not overlap).
    filled: Vec<usize>,
    /// The blocks counted (their windows' corners): one counted twice (a journal that
    /// names a block twice, say) would let a strip go before all its cells are written.
    counted: HashSet<(usize, usize)>,
    /// The next strip the pyramid takes.
    next: usize,
    /// Lent to the source during [`Self::advance_in`] (`None` meanwhile).
    buffers: Option<StripRows<T>>,
}

impl<T: StreamSample + GdalType> Feed<T> {
    /// The feed of a `size` output of `output_type` with `cog`'s layout, reading its strips
    /// `from` there.
    pub(crate) fn new(
        size: (usize, usize),
        output_type: OutputType,
        cog: &CogOptions,
        from: FeedFrom,
    ) -> Result<Self> {
        let (width, height) = size;
        let style = style_for::<T>(output_type, cog);
        let tile = cog.block_size;
        let bands = output_type.bands();
        let pyramid = Pyramid::<T>::new(PyramidConfig {
            width,
            height,
            tile,
            bands,
            nodata: style.nodata.map(Sample::to_f64),
            resampling: cog.resampling,
            overviews: cog.overviews == Overviews::Auto,
            emit_base: false,
        })?;
        Ok(Self {
            pyramid,
            encoding: style.encoding,
            width,
            height,
            tile,
            bands,
            filled: vec![0; height.div_ceil(tile)],
            counted: HashSet::new(),
            next: 0,
            buffers: Some(match from {
                FeedFrom::Staging => StripRows::Staging(StripBuffers::new(width, bands, READ_ROWS)),
                FeedFrom::Store => StripRows::Store(DecodedStrip {
                    index: None,
                    rows: Vec::with_capacity(tile * width * bands),
                    width,
                    height,
                    tile,
                    bands,
                    encoding: style.encoding,
                    fill: style.fill(),
                }),
            }),
        })
    }

    /// Bytes the strip buffers hold (allocated: a decoded strip's capacity).
    #[cfg(test)]
    fn buffer_bytes(&self) -> usize {
        match &self.buffers {
            Some(StripRows::Staging(b)) => b.bytes(),
            Some(StripRows::Store(d)) => d.rows.capacity() * std::mem::size_of::<T>(),
            None => 0,
        }
    }

    /// Where the feed reads its strips.
    #[cfg(test)]
    fn from(&self) -> FeedFrom {
        match self.buffers {
            Some(StripRows::Store(_)) => FeedFrom::Store,
            _ => FeedFrom::Staging,
        }
    }

    /// Bytes the feed holds at most (see the module docs).
    #[cfg(test)]
    fn memory_bytes(&self) -> usize {
        bound_bytes::<T>(
            (self.width, self.height),
            self.bands,
            self.tile,
            (self.encoding.state_bytes(), encoders()),
            self.from(),
        )
    }

    /// Counts `window`'s cells as written (or all nodata).
    pub(crate) fn filled(&mut self, window: Window) -> Result<()> {
        if window.col_end() > self.width || window.row_end() > self.height {
            return Err(Error::Internal {
                stage: "overview feed",
                message: format!(
                    "block {window} lies outside {} x {}",
                    self.width, self.height
                ),
            });
        }
        if window.cells() == 0 || !self.counted.insert((window.col, window.row)) {
            return Ok(());
        }
        let t = self.tile;
        for s in window.row / t..window.row_end().div_ceil(t) {
            let rows = window.row_end().min((s + 1) * t) - window.row.max(s * t);
            self.filled[s] += rows * window.width;
        }
        Ok(())
    }

    /// Whether every strip went through the pyramid.
    pub(crate) fn is_complete(&self) -> bool {
        self.next == self.filled.len()
    }

    /// Pushes every strip now complete, in order, from `source` ([`READ_ROWS`] rows at a
    /// time), and stores the overview tiles they complete in `tiles`, encoded
    /// [`ENCODE_BATCH`] at a time.
    pub(crate) fn advance(
        &mut self,
        source: &mut dyn StripSource<T>,
        tiles: &BlockTiles,
    ) -> Result<()> {
        let (tile, bands, encoding) = (self.tile, self.bands, self.encoding);
        // On the rayon pool (never the kernel's: this runs on the writer's thread). A tile a
        // resume kept is the same bytes: not encoded again.
        let store = |made: &mut Vec<LevelTile<T>>| -> Result<()> {
            let encoded = std::mem::take(made)
                .into_par_iter()
                .filter(|t| !tiles.holds((t.level, t.col, t.row)))
                .map(|t| {
                    let bytes = encode_tile(T::as_samples(&t.samples), tile, bands, &encoding)?;
                    Ok(((t.level, t.col, t.row), bytes))
                })
                .collect::<Result<Vec<_>>>()?;
            for (key, bytes) in encoded {
                tiles.put_encoded(key, &bytes)?;
            }
            Ok(())
        };
        while self.next < self.filled.len() {
            let row0 = self.next * self.tile;
            let h = self.tile.min(self.height - row0);
            if self.filled[self.next] < h * self.width {
                break;
            }
            let mut made: Vec<LevelTile<T>> = Vec::with_capacity(ENCODE_BATCH);
            for r0 in (row0..row0 + h).step_by(READ_ROWS) {
                let n = READ_ROWS.min(row0 + h - r0);
                let rows = source.read(r0, n)?;
                if rows.len() != n * self.width * self.bands {
                    return Err(Error::Internal {
                        stage: "overview feed",
                        message: format!(
                            "rows {r0}..{} read back as {} samples, not {}",
                            r0 + n,
                            rows.len(),
                            n * self.width * self.bands
                        ),
                    });
                }
                for row in rows.chunks_exact(self.width * self.bands) {
                    self.pyramid.push_row(row, &mut |t| {
                        made.push(t);
                        if made.len() >= ENCODE_BATCH {
                            store(&mut made)?;
                        }
                        Ok::<(), Error>(())
                    })?;
                }
            }
            store(&mut made)?;
            self.next += 1;
        }
        Ok(())
    }
}

/// Rows of the staging file read back at a time: a strip is read in pieces, so that the
/// feed of a wide raster fits in a small budget.
const READ_ROWS: usize = 64;

/// Overview tiles encoded at once (on the rayon pool), so that a level's whole tile row is
/// never held raw.
const ENCODE_BATCH: usize = 8;

/// Base tiles decoded at once from the tile store (on the rayon pool).
const DECODE_BATCH: usize = 8;

/// The most bytes the feed of a `size` output of `bands` samples of `T` per pixel with
/// `tile`-sided tiles holds, from the sizes alone (so a feed that would not fit is never
/// allocated): the pyramid's bands of the overview levels and its buffered source rows (as
/// [`Pyramid::memory_bound_bytes`] counts them), the rows read back (`from` the staging
/// file [`READ_ROWS`] of them, [`StripBuffers`]; from the store a whole strip, and a batch
/// of [`DECODE_BATCH`] tiles decoding, each with its stored bytes and a decoded copy), a
/// batch of raw overview tiles ([`ENCODE_BATCH`], and the one the pyramid is handing out)
/// with their encodings (each at most half as large again as the tile: LZW's worst), and
/// for each of the `encoders` encodes that run at once a predicted copy of its tile and its
/// codec's `state` bytes.
fn bound_bytes<T>(
    (width, height): (usize, usize),
    bands: usize,
    tile: usize,
    (state, encoders): (usize, usize),
    from: FeedFrom,
) -> usize {
    let sizes = level_sizes(width, height, tile, true);
    let s = std::mem::size_of::<T>().saturating_mul(bands);
    let sum = |it: &mut dyn Iterator<Item = usize>| it.fold(0usize, usize::saturating_add);
    let band_cells = sum(&mut sizes.iter().skip(1).map(|&(w, _)| tile.saturating_mul(w)));
    let src_cells = sum(&mut sizes
        .iter()
        .rev()
        .skip(1)
        .map(|&(w, _)| w.saturating_mul(5)));
    let tile_bytes = tile.saturating_mul(tile).saturating_mul(s);
    // Pixels (of every band).
    let (strip_cells, decoding) = match from {
        FeedFrom::Staging => (
            READ_ROWS
                .saturating_mul(width)
                .saturating_mul(if bands == 1 { 1 } else { 2 }),
            0,
        ),
        FeedFrom::Store => (
            tile.saturating_mul(width),
            DECODE_BATCH.saturating_mul(
                tile_bytes
                    .saturating_mul(2)
                    .saturating_add(tile_bytes / 2 + 1024),
            ),
        ),
    };
    let cells = sum(&mut [band_cells, src_cells, strip_cells].into_iter()).saturating_mul(s);
    let raw = (ENCODE_BATCH + 1)
        .saturating_mul(tile_bytes)
        .saturating_add(decoding);
    let encoded = ENCODE_BATCH.saturating_mul(tile_bytes.saturating_add(tile_bytes / 2 + 1024));
    let encoding = encoders
        .min(ENCODE_BATCH)
        .saturating_mul(tile_bytes.saturating_add(state));
    sum(&mut [cells, raw, encoded, encoding].into_iter())
}

/// The encodes a feed runs at once: a batch on the rayon pool it is advanced from.
fn encoders() -> usize {
    rayon::current_num_threads().min(ENCODE_BATCH)
}

/// The overview feed of an output (see the module docs), of its sample type.
pub(crate) enum OverviewFeed {
    /// u8 outputs and RGB (four u8 bands).
    U8(Feed<u8>),
    /// u16 outputs.
    U16(Feed<u16>),
    /// f32 outputs.
    F32(Feed<f32>),
}

impl OverviewFeed {
    /// Whether the feed of a `size` output of `output_type` with `cog`'s layout, rendered
    /// in blocks of `block_size`, reading its strips `from` there, can be made: with
    /// overviews, blocks that hold whole tiles (else the workers encode no tiles), and at
    /// most `budget` bytes held ([`OverviewFeed::new`]). From the sizes alone.
    pub(crate) fn fits(
        size: (usize, usize),
        output_type: OutputType,
        cog: &CogOptions,
        block_size: usize,
        budget: usize,
        from: FeedFrom,
    ) -> bool {
        if cog.overviews != Overviews::Auto
            || block_size == 0
            || !block_size.is_multiple_of(cog.block_size)
        {
            return false;
        }
        let (bands, tile) = (output_type.bands(), cog.block_size);
        let codec = (cog.encoder_state_bytes(), encoders());
        let need = match output_type {
            OutputType::U8 | OutputType::Rgb { .. } => {
                bound_bytes::<u8>(size, bands, tile, codec, from)
            }
            OutputType::U16 => bound_bytes::<u16>(size, bands, tile, codec, from),
            OutputType::F32 => bound_bytes::<f32>(size, bands, tile, codec, from),
        };
        need <= budget
    }

    /// The feed of a `size` output of `output_type` with `cog`'s layout, rendered in
    /// blocks of `block_size`, reading its strips `from` there; `None` unless it
    /// [fits](Self::fits) in `budget` bytes.
    pub(crate) fn new(
        size: (usize, usize),
        output_type: OutputType,
        cog: &CogOptions,
        block_size: usize,
        budget: usize,
        from: FeedFrom,
    ) -> Result<Option<Self>> {
        if !Self::fits(size, output_type, cog, block_size, budget, from) {
            return Ok(None);
        }
        let feed = match output_type {
            OutputType::U8 | OutputType::Rgb { .. } => {
                OverviewFeed::U8(Feed::new(size, output_type, cog, from)?)
            }
            OutputType::U16 => OverviewFeed::U16(Feed::new(size, output_type, cog, from)?),
            OutputType::F32 => OverviewFeed::F32(Feed::new(size, output_type, cog, from)?),
        };
        Ok(Some(feed))
    }

    /// Whether every strip went through the pyramid (every overview tile is made).
    pub(crate) fn is_complete(&self) -> bool {
        match self {
            OverviewFeed::U8(f) => f.is_complete(),
            OverviewFeed::U16(f) => f.is_complete(),
            OverviewFeed::F32(f) => f.is_complete(),
        }
    }

    /// Bytes the feed holds at most (see the module docs).
    #[cfg(test)]
    pub(crate) fn memory_bytes(&self) -> usize {
        match self {
            OverviewFeed::U8(f) => f.memory_bytes(),
            OverviewFeed::U16(f) => f.memory_bytes(),
            OverviewFeed::F32(f) => f.memory_bytes(),
        }
    }

    /// Counts `window`'s cells (output pixels) as written to the staging file, or as a
    /// block that is all nodata.
    pub(crate) fn filled(&mut self, window: Window) -> Result<()> {
        match self {
            OverviewFeed::U8(f) => f.filled(window),
            OverviewFeed::U16(f) => f.filled(window),
            OverviewFeed::F32(f) => f.filled(window),
        }
    }

    /// Pushes every strip now complete, read `from` there (the one the feed was made
    /// for), and stores the overview tiles they complete in `tiles`.
    pub(crate) fn advance(&mut self, from: StripsIn<'_>, tiles: &BlockTiles) -> Result<()> {
        match self {
            OverviewFeed::U8(f) => f.advance_in(from, tiles),
            OverviewFeed::U16(f) => f.advance_in(from, tiles),
            OverviewFeed::F32(f) => f.advance_in(from, tiles),
        }
    }
}

impl<T: StreamSample + GdalType> Feed<T> {
    fn advance_in(&mut self, from: StripsIn<'_>, tiles: &BlockTiles) -> Result<()> {
        // The buffers are the feed's own; they lend themselves to the source for the call.
        let mut buffers = self.buffers.take().ok_or_else(|| Error::Internal {
            stage: "overview feed",
            message: "a failed read left the feed without its buffers".into(),
        })?;
        let r = match (from, &mut buffers) {
            (StripsIn::Staging(ds), StripRows::Staging(b)) => {
                self.advance(&mut StagingRows { ds, buffers: b }, tiles)
            }
            (StripsIn::Store(nodata), StripRows::Store(strip)) => self.advance(
                &mut StoreRows {
                    tiles,
                    nodata,
                    strip,
                },
                tiles,
            ),
            _ => Err(Error::Internal {
                stage: "overview feed",
                message: "strips asked of a source the feed was not made for".into(),
            }),
        };
        self.buffers = Some(buffers);
        r
    }
}

#[cfg(test)]
mod tests;
