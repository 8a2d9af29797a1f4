//! The COG of a fresh render that asks for it (`RenderJob::stream_cog`), built while its
//! blocks arrive (an assembly copies the shards' tiles instead: [`crate::assemble`]): each
//! finished block's samples are
//! laid into strips of one tile row of the full width, and each strip, once every block over
//! it has come (blocks arrive in any order), goes to a [`CogBuilder`], which encodes its tiles
//! and the overview tiles it completes on the rayon pool while the kernel goes on. The finish
//! is then a copy of encoded tiles ([`crate::io::cog::Staging::finish`]).
//!
//! It is an addition beside the staging file, never instead of it: the staging file and its
//! journal stay the durable state a resume starts from, and the stream is abandoned (the
//! finish then reads the staging file, as a resumed render's does) when it would hold more
//! than its share of the memory budget or an encode or its spill fails. Either way the COG is
//! the same, byte for byte: the same rows reach the same pyramid and encoder.
//!
//! Samples per output type, as the staging file holds them (so as its COG reads them): u8 and
//! u16 with 0 at nodata, f32 with NaN, RGB as four u8 bands (alpha last, 0 at nodata). Blocks
//! that are all nodata only count as filled: strips start out as nodata.
//!
//! **Memory**: the builder's bound ([`CogBuilder::memory_bytes`]) and the strips not yet
//! complete, `tile * width * bands` samples each; with blocks arriving in plan order (row
//! by row of blocks) that is about a block's height of strips, a few more when the workers
//! finish blocks out of order. [`CogStream::held_bytes`] counts it.

use std::collections::BTreeMap;
use std::io::{Seek, Write};
use std::path::Path;

use super::cog::{Tile, TileData};
use super::sink::{CogOptions, OutputType, Overviews};
use super::tiff::builder::{BuildOptions, CogBuilder};
use super::tiff::cog::{BigTiff, CogSummary, GeoTags};
use super::tiff::overview::Sample;
use crate::error::{Error, Result};
use crate::grid::Window;

/// A sample type the stream lays blocks out in, with the planes a [`TileData`] holds of it.
pub(crate) trait StreamSample: Sample {
    /// Band `b` of `data` (cells of its window, row-major), if `data` is of this type.
    fn band(data: &TileData, b: usize) -> Option<&[Self]>;
}

impl StreamSample for u8 {
    fn band(data: &TileData, b: usize) -> Option<&[u8]> {
        match data {
            TileData::U8(v) if b == 0 => Some(v),
            TileData::Rgb(planes, _) if b < 3 => {
                let n = planes.len() / 3;
                planes.get(b * n..(b + 1) * n)
            }
            TileData::Rgb(_, alpha) if b == 3 => Some(alpha),
            _ => None,
        }
    }
}

impl StreamSample for u16 {
    fn band(data: &TileData, b: usize) -> Option<&[u16]> {
        match data {
            TileData::U16(v) if b == 0 => Some(v),
            _ => None,
        }
    }
}

impl StreamSample for f32 {
    fn band(data: &TileData, b: usize) -> Option<&[f32]> {
        match data {
            TileData::F32(v) if b == 0 => Some(v),
            _ => None,
        }
    }
}

/// The samples of `data` (`cells` cells of `bands` planes) pixel-interleaved, if `data` is
/// of type `T` and that size: one band as it is, several interleaved into a copy.
pub(crate) fn interleaved<T: StreamSample>(
    data: &TileData,
    cells: usize,
    bands: usize,
) -> Option<std::borrow::Cow<'_, [T]>> {
    let planes = (0..bands)
        .map(|b| T::band(data, b).filter(|p| p.len() == cells))
        .collect::<Option<Vec<_>>>()?;
    if let [one] = planes.as_slice() {
        return Some(std::borrow::Cow::Borrowed(one));
    }
    let mut out = Vec::with_capacity(cells * bands);
    for i in 0..cells {
        out.extend(planes.iter().map(|p| p[i]));
    }
    Some(std::borrow::Cow::Owned(out))
}

/// One tile row of the output being filled.
struct Strip<T> {
    /// `rows * width * bands` samples, pixel-interleaved.
    samples: Vec<T>,
    /// Cells written so far (blocks do not overlap, so it is complete at `rows * width`).
    filled: usize,
    rows: usize,
}

/// The strips of one sample type and their builder.
struct Strips<T: StreamSample> {
    width: usize,
    height: usize,
    tile: usize,
    bands: usize,
    fill: T,
    /// The next strip the builder takes (strips go to it in order).
    next: usize,
    open: BTreeMap<usize, Strip<T>>,
    builder: CogBuilder<T>,
}

impl<T: StreamSample> Strips<T> {
    /// Lays `window`'s cells into their strips (`data` `None`: all nodata) and pushes every
    /// strip that completes, in order.
    fn put(&mut self, window: Window, data: Option<&TileData>) -> Result<()> {
        if window.col_end() > self.width || window.row_end() > self.height {
            return Err(Error::Internal {
                stage: "COG stream",
                message: format!("block {window} lies outside the output"),
            });
        }
        let planes: Option<Vec<&[T]>> = match data {
            None => None,
            Some(d) => {
                let planes = (0..self.bands)
                    .map(|b| T::band(d, b).filter(|p| p.len() == window.cells()))
                    .collect::<Option<Vec<_>>>()
                    .ok_or_else(|| Error::Internal {
                        stage: "COG stream",
                        message: format!("block {window}: samples of another type or size"),
                    })?;
                Some(planes)
            }
        };
        let (w, nb, tile) = (self.width, self.bands, self.tile);
        let mut y = window.row;
        while y < window.row_end() {
            let s = y / tile;
            let strip_end = ((s + 1) * tile).min(self.height);
            let y_end = strip_end.min(window.row_end());
            if s < self.next {
                return Err(Error::Internal {
                    stage: "COG stream",
                    message: format!("block {window} arrived after its strip was complete"),
                });
            }
            let rows = strip_end - s * tile;
            let fill = self.fill;
            let strip = self.open.entry(s).or_insert_with(|| Strip {
                samples: vec![fill; rows * w * nb],
                filled: 0,
                rows,
            });
            if let Some(planes) = &planes {
                for yy in y..y_end {
                    let src = (yy - window.row) * window.width;
                    let dst = ((yy - s * tile) * w + window.col) * nb;
                    let out = &mut strip.samples[dst..dst + window.width * nb];
                    if nb == 1 {
                        out.copy_from_slice(&planes[0][src..src + window.width]);
                    } else {
                        for (b, plane) in planes.iter().enumerate() {
                            let row = &plane[src..src + window.width];
                            for (o, &v) in out.chunks_exact_mut(nb).zip(row) {
                                o[b] = v;
                            }
                        }
                    }
                }
            }
            strip.filled += (y_end - y) * window.width;
            y = y_end;
        }
        while let Some(strip) = self.open.get(&self.next) {
            if strip.filled < strip.rows * w {
                break;
            }
            if let Some(strip) = self.open.remove(&self.next) {
                self.builder.push_rows(&strip.samples)?;
            }
            self.next += 1;
        }
        Ok(())
    }

    fn held_bytes(&self) -> usize {
        self.open
            .values()
            .map(|s| s.samples.len() * std::mem::size_of::<T>())
            .sum()
    }

    fn is_complete(&self) -> bool {
        self.next * self.tile >= self.height
    }
}

/// The stream of one output (see the module docs).
pub struct CogStream {
    strips: Kind,
    /// Bytes the stream may hold; beyond it [`CogStream::put`] says to abandon it.
    room: usize,
    /// The builder's own bound, part of what is held.
    builder_bytes: usize,
}

/// The strips by sample type.
enum Kind {
    U8(Strips<u8>),
    U16(Strips<u16>),
    F32(Strips<f32>),
}

impl std::fmt::Debug for CogStream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CogStream")
            .field("room", &self.room)
            .field("held_bytes", &self.held_bytes())
            .finish()
    }
}

/// Dispatches `$body` over the sample type of a [`Kind`], `$s` bound to its strips.
macro_rules! with_strips {
    ($kind:expr, $s:ident => $body:expr) => {
        match $kind {
            Kind::U8($s) => $body,
            Kind::U16($s) => $body,
            Kind::F32($s) => $body,
        }
    };
}

/// The builder's options for `cog`.
pub fn build_options(cog: &CogOptions) -> BuildOptions {
    BuildOptions {
        tile: cog.block_size,
        codec: cog.compression,
        level: cog.level,
        predictor: true,
        overviews: cog.overviews == Overviews::Auto,
        resampling: cog.resampling,
        bigtiff: BigTiff::Auto,
        encode_threads: None,
    }
}

impl CogStream {
    /// A stream for a `width` x `height` output of `output_type` with `cog`'s layout and
    /// `geo`'s tags (`nodata` as the staging file has it), spilling beside `out_path`; `None`
    /// when the builder alone would not fit in `room` bytes.
    pub fn new(
        (width, height): (usize, usize),
        output_type: OutputType,
        cog: &CogOptions,
        (geo, nodata): (GeoTags, Option<f64>),
        room: usize,
        out_path: &Path,
    ) -> Result<Option<Self>> {
        let bands = output_type.bands();
        let per_cell = output_type.tile_bytes_per_cell();
        let builder_bytes = CogBuilder::<u8>::memory_bytes(width, per_cell, cog.block_size);
        if builder_bytes > room {
            return Ok(None);
        }
        let options = build_options(cog);
        let dir = super::tiff::from_staging::spill_dir_of(out_path);
        fn strips<T: StreamSample>(
            size: (usize, usize),
            bands: usize,
            nodata: Option<f64>,
            geo: GeoTags,
            options: &BuildOptions,
            dir: &Path,
        ) -> Result<Strips<T>> {
            Ok(Strips {
                width: size.0,
                height: size.1,
                tile: options.tile,
                bands,
                fill: T::from_nodata(nodata.unwrap_or(0.0)),
                next: 0,
                open: BTreeMap::new(),
                builder: CogBuilder::new(size, bands, nodata, geo, options, dir)?,
            })
        }
        let size = (width, height);
        let kind = match output_type {
            OutputType::U8 | OutputType::Rgb { .. } => {
                Kind::U8(strips(size, bands, nodata, geo, &options, &dir)?)
            }
            OutputType::U16 => Kind::U16(strips(size, bands, nodata, geo, &options, &dir)?),
            OutputType::F32 => Kind::F32(strips(size, bands, nodata, geo, &options, &dir)?),
        };
        Ok(Some(Self {
            strips: kind,
            room,
            builder_bytes,
        }))
    }

    /// Lays a finished block into the stream. `Ok(false)`: the stream now holds more than its
    /// room and should be dropped (the finish then reads the staging file).
    pub fn put(&mut self, tile: &Tile) -> Result<bool> {
        with_strips!(&mut self.strips, s => s.put(tile.window, Some(&tile.data)))?;
        Ok(self.held_bytes() <= self.room)
    }

    /// Counts a block that is all nodata (nothing to lay out: strips start as nodata).
    pub fn skip(&mut self, window: Window) -> Result<bool> {
        with_strips!(&mut self.strips, s => s.put(window, None))?;
        Ok(self.held_bytes() <= self.room)
    }

    /// Bytes held: the builder's bound and the open strips.
    pub fn held_bytes(&self) -> usize {
        self.builder_bytes
            .saturating_add(with_strips!(&self.strips, s => s.held_bytes()))
    }

    /// Whether every strip went to the builder (every block came).
    pub fn is_complete(&self) -> bool {
        with_strips!(&self.strips, s => s.is_complete())
    }

    /// Writes the COG to `out` (`out_path` names it in errors): a copy of the encoded tiles,
    /// `progress` told the fraction copied.
    pub fn write<W: Write + Seek>(
        self,
        out: &mut W,
        out_path: &Path,
        progress: &mut dyn FnMut(f64),
    ) -> Result<CogSummary> {
        with_strips!(self.strips, s => s.builder.write(out, out_path, progress))
    }
}
