//! The overview tiles of a render whose first overview level is not half its base (odd
//! sizes), made while its blocks arrive: the writer, which owns the staging file, reads
//! back each strip of one tile row as soon as every block over it is written, and pushes its
//! rows through a row [`Pyramid`] that cuts no base tiles; the overview tiles it completes
//! are encoded (on the rayon pool) and stored with the base tiles that the workers encoded
//! ([`BlockTiles::base_only`]). The finish is then a copy, as at even sizes.
//!
//! Why from the staging file and not from the workers' tiles: at odd sizes the levels are
//! `floor(n / 2)` (GDAL's), so a level-1 tile over a block edge reads slivers of up to nine
//! base tiles, and making it from the stored tiles decodes the base about twice over
//! (docs/performance.md). The staging file's rows are the same cells, uncompressed and just
//! written, and the pyramid reads each of them once, as the staging file's own finish does:
//! the same reductions of the same rows, so the same bytes ([`super::tiff::from_staging`]).
//!
//! Blocks arrive in any order; a strip goes to the pyramid once every cell of it is written
//! or belongs to a block that is all nodata (which reads back as nodata: the staging file
//! is sparse), and strips go in order. A resume counts its blocks done (in the staging
//! file) before the first block arrives; their base tiles are left to the finish. It is an optimisation beside the staging file: a
//! failure drops it, and the finish makes the tiles it did not from the staging file.
//!
//! **Memory**: the pyramid's bands of the overview levels ([`Pyramid::memory_bound_bytes`]),
//! the rows read back (64 rows of the full width, every band: a strip is read in pieces),
//! and a batch of 8 raw overview tiles with their encodings and the codecs' state of those
//! encoding at once (`bound_bytes`, from the sizes alone; about 30 MiB for a 40,000-wide
//! u8 DEFLATE output on 2 cores, a ZSTD level of large state adding its state per core). The engine makes a feed only when that
//! fits in what the memory plan leaves the writer.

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
use crate::error::{Error, Result};
use crate::grid::Window;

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
    buffers: StripBuffers<T>,
}

impl<T: StreamSample + GdalType> Feed<T> {
    /// The feed of a `size` output of `output_type` with `cog`'s layout.
    pub(crate) fn new(
        size: (usize, usize),
        output_type: OutputType,
        cog: &CogOptions,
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
            buffers: StripBuffers::new(width, bands, READ_ROWS),
        })
    }

    /// Bytes the feed holds at most (see the module docs).
    #[cfg(test)]
    fn memory_bytes(&self) -> usize {
        bound_bytes::<T>(
            (self.width, self.height),
            self.bands,
            self.tile,
            (self.encoding.state_bytes(), encoders()),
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
    #[cfg(test)]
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
        // On the rayon pool (never the kernel's: this runs on the writer's thread).
        let store = |made: &mut Vec<LevelTile<T>>| -> Result<()> {
            let encoded = std::mem::take(made)
                .into_par_iter()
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

/// The most bytes the feed of a `size` output of `bands` samples of `T` per pixel with
/// `tile`-sided tiles holds, from the sizes alone (so a feed that would not fit is never
/// allocated): the pyramid's bands of the overview levels and its buffered source rows (as
/// [`Pyramid::memory_bound_bytes`] counts them), the rows read back ([`READ_ROWS`] of them,
/// [`StripBuffers`]), a batch of raw overview tiles ([`ENCODE_BATCH`], and the one the
/// pyramid is handing out) with their encodings (each at most half as large again as the
/// tile: LZW's worst), and for each of the `encoders` encodes that run at once a predicted
/// copy of its tile and its codec's `state` bytes.
fn bound_bytes<T>(
    (width, height): (usize, usize),
    bands: usize,
    tile: usize,
    (state, encoders): (usize, usize),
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
    let strip_cells = READ_ROWS
        .saturating_mul(width)
        .saturating_mul(if bands == 1 { 1 } else { 2 });
    let tile_bytes = tile.saturating_mul(tile).saturating_mul(s);
    let cells = sum(&mut [band_cells, src_cells, strip_cells].into_iter()).saturating_mul(s);
    let raw = (ENCODE_BATCH + 1).saturating_mul(tile_bytes);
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
    /// The feed of a `size` output of `output_type` with `cog`'s layout, rendered in
    /// blocks of `block_size`; `None` without overviews, when blocks do not hold whole
    /// tiles (the workers then encode no tiles), or when the feed would hold more than
    /// `budget` bytes.
    pub(crate) fn new(
        size: (usize, usize),
        output_type: OutputType,
        cog: &CogOptions,
        block_size: usize,
        budget: usize,
    ) -> Result<Option<Self>> {
        if cog.overviews != Overviews::Auto
            || block_size == 0
            || !block_size.is_multiple_of(cog.block_size)
        {
            return Ok(None);
        }
        let (bands, tile) = (output_type.bands(), cog.block_size);
        let codec = (cog.encoder_state_bytes(), encoders());
        let need = match output_type {
            OutputType::U8 | OutputType::Rgb { .. } => bound_bytes::<u8>(size, bands, tile, codec),
            OutputType::U16 => bound_bytes::<u16>(size, bands, tile, codec),
            OutputType::F32 => bound_bytes::<f32>(size, bands, tile, codec),
        };
        if need > budget {
            return Ok(None);
        }
        let feed = match output_type {
            OutputType::U8 | OutputType::Rgb { .. } => {
                OverviewFeed::U8(Feed::new(size, output_type, cog)?)
            }
            OutputType::U16 => OverviewFeed::U16(Feed::new(size, output_type, cog)?),
            OutputType::F32 => OverviewFeed::F32(Feed::new(size, output_type, cog)?),
        };
        Ok(Some(feed))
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

    /// Pushes every strip now complete from the staging dataset `ds` (what was written to
    /// it must be readable through it: flushed or in its cache) and stores the overview
    /// tiles they complete in `tiles`.
    pub(crate) fn advance(&mut self, ds: &Dataset, tiles: &BlockTiles) -> Result<()> {
        match self {
            OverviewFeed::U8(f) => f.advance_from(ds, tiles),
            OverviewFeed::U16(f) => f.advance_from(ds, tiles),
            OverviewFeed::F32(f) => f.advance_from(ds, tiles),
        }
    }
}

impl<T: StreamSample + GdalType> Feed<T> {
    fn advance_from(&mut self, ds: &Dataset, tiles: &BlockTiles) -> Result<()> {
        // The buffers are the feed's own; they lend themselves to the source for the call.
        let mut buffers = std::mem::replace(&mut self.buffers, StripBuffers::new(0, 1, 0));
        let r = self.advance(
            &mut StagingRows {
                ds,
                buffers: &mut buffers,
            },
            tiles,
        );
        self.buffers = buffers;
        r
    }
}

#[cfg(test)]
mod tests;
