//! The overview pyramid, built incrementally: fed the base image's rows in row order, a
//! [`Pyramid`] hands out every full tile of every overview level (and, if asked, of the base)
//! as soon as its last row is known, so overviews cost no pass after the last block.
//!
//! **Levels.** Level `k` is `floor(W / 2^(k))` x `floor(H / 2^(k))` (at least 1 x 1), halving
//! until a level fits in one tile, as GDAL's COG driver does with `OVERVIEWS=AUTO`
//! ([`level_sizes`]). Each level is computed from the level below (cascaded, as GDAL's
//! `gdaladdo` does): integer levels are rounded before they feed the next one, as GDAL's are.
//!
//! **AVERAGE** is GDAL's: destination cell `i` covers source cells `[i r, (i+1) r)` with
//! `r = source size / destination size` on each axis (exactly 2 but at odd sizes), and a
//! source cell counts with the fraction of it inside that interval. Only valid source cells
//! count, so nodata never pulls the mean; a cell is nodata when all of its sources are.
//! Integers are rounded half up. Validity: for one band, a cell equal to the nodata value
//! (any NaN when the nodata value is NaN) is nodata; for RGBA, a pixel (its alpha included)
//! is valid where its alpha is not 0, so an overview pixel is transparent only when all of
//! its sources are, and its colour is not darkened by transparent neighbours. This is what
//! GDAL 3.6's COG driver does with an alpha band (checked against it in
//! `tests/tiff_writer.rs`).
//!
//! **NEAREST** takes source cell `floor((i + 0.5) r)` of the level below (cascaded too, so it
//! is a source cell of the base, though not always the one GDAL would pick from the base).
//!
//! **Memory.** Each level that emits tiles holds one band of `tile` rows of its width; each
//! overview level holds at most 5 source rows of the level below (a destination row spans at
//! most 4 source rows at a ratio below 3, plus the one just received). So, with `s` bytes per
//! sample and `b` bands, at most `s b (tile (W_e + W_1 + W_2 + ...) + 5 (W_0 + W_1 + ...))`
//! bytes of samples (`W_e` = `W_0` when base tiles are emitted, else 0), which is below
//! `s b W (2 tile + 10)` with base tiles and `s b W (tile + 10)` without, plus one tile being
//! cut and one row of `f64` sums per level. [`Pyramid::memory_bound_bytes`] gives the exact
//! figure. The pyramid never holds a whole level.

use std::collections::VecDeque;

use super::decode::DecodeError;
use super::encode::{Samples, TileEncoding};
use super::{check_tile_size, Resampling, SampleType};
use crate::error::{Error, Result};
use crate::grid::Window;

/// A sample type the pyramid works in.
pub trait Sample: Copy + Send + Sync + PartialEq + 'static {
    /// The TIFF sample type.
    const TYPE: SampleType;
    /// Whether the type is an integer (any sum of a few of its values is exact in `f64`).
    const INTEGER: bool;
    /// The value as `f64`.
    fn to_f64(self) -> f64;
    /// A mean back to the type: rounded half up and clamped for integers.
    fn from_mean(m: f64) -> Self;
    /// A value from a configured nodata value (an `f64`, checked to be representable).
    fn from_nodata(v: f64) -> Self;
    /// Whether this is the nodata value `nodata` (NaN matches any NaN).
    fn is_nodata(self, nodata: Self) -> bool;
    /// Whether the sample is zero (alpha "transparent").
    fn is_zero(self) -> bool;
    /// A slice of samples as the encoder takes them.
    fn as_samples(s: &[Self]) -> Samples<'_>;
    /// One stored tile decoded to samples of this type ([`super::decode::decode_tile_as`]).
    fn decode_tile(
        bytes: &[u8],
        tile: usize,
        bands: usize,
        encoding: &TileEncoding,
    ) -> std::result::Result<Vec<Self>, DecodeError>;
}

/// [`Sample`] for an unsigned integer type `$t` (variant `$variant` of [`SampleType`] and
/// [`Samples`], decoded by `$decode`): means rounded half up and clamped to `0..=$t::MAX`,
/// nodata compared exactly.
macro_rules! unsigned_sample {
    ($t:ty, $variant:ident, $decode:ident) => {
        impl Sample for $t {
            const TYPE: SampleType = SampleType::$variant;
            const INTEGER: bool = true;
            fn as_samples(s: &[Self]) -> Samples<'_> {
                Samples::$variant(s)
            }
            fn decode_tile(
                bytes: &[u8],
                tile: usize,
                bands: usize,
                encoding: &TileEncoding,
            ) -> std::result::Result<Vec<Self>, DecodeError> {
                super::decode::$decode(bytes, tile, bands, encoding)
            }
            fn to_f64(self) -> f64 {
                f64::from(self)
            }
            fn from_mean(m: f64) -> Self {
                // `floor` then clamp, as one saturating cast: `as` truncates towards zero
                // (the floor for every value at or above 0, and 0 either way below it),
                // saturates at the type's bounds and makes NaN 0, which is what the clamp
                // did; without SSE4.1, `floor` is a call per cell.
                (m + 0.5) as $t
            }
            fn from_nodata(v: f64) -> Self {
                v as $t
            }
            fn is_nodata(self, nodata: Self) -> bool {
                self == nodata
            }
            fn is_zero(self) -> bool {
                self == 0
            }
        }
    };
}

unsigned_sample!(u8, U8, decode_u8);
unsigned_sample!(u16, U16, decode_u16);

impl Sample for f32 {
    const TYPE: SampleType = SampleType::F32;
    const INTEGER: bool = false;
    fn as_samples(s: &[Self]) -> Samples<'_> {
        Samples::F32(s)
    }
    fn decode_tile(
        bytes: &[u8],
        tile: usize,
        bands: usize,
        encoding: &TileEncoding,
    ) -> std::result::Result<Vec<Self>, DecodeError> {
        super::decode::decode_f32(bytes, tile, bands, encoding)
    }
    fn to_f64(self) -> f64 {
        f64::from(self)
    }
    fn from_mean(m: f64) -> Self {
        m as f32
    }
    fn from_nodata(v: f64) -> Self {
        v as f32
    }
    fn is_nodata(self, nodata: Self) -> bool {
        self == nodata || (self.is_nan() && nodata.is_nan())
    }
    fn is_zero(self) -> bool {
        self == 0.0
    }
}

/// What a [`Pyramid`] builds.
#[derive(Debug, Clone, PartialEq)]
pub struct PyramidConfig {
    /// Base width (pixels).
    pub width: usize,
    /// Base height (pixels).
    pub height: usize,
    /// Tile size (256, 512 or 1024).
    pub tile: usize,
    /// Samples per pixel: 1, or 4 for RGBA (alpha last).
    pub bands: usize,
    /// The nodata value of a one-band image (`None`: every cell is valid). Must be `None`
    /// for RGBA, whose alpha says what is valid.
    pub nodata: Option<f64>,
    /// Overview resampling.
    pub resampling: Resampling,
    /// Whether to build overviews at all (without them only base tiles can come out).
    pub overviews: bool,
    /// Whether to cut and hand out the base level's tiles too.
    pub emit_base: bool,
}

impl Default for PyramidConfig {
    fn default() -> Self {
        Self {
            width: 1,
            height: 1,
            tile: 512,
            bands: 1,
            nodata: None,
            resampling: Resampling::Average,
            overviews: true,
            emit_base: false,
        }
    }
}

/// A full tile of one level, padded with the fill value (nodata, else 0) past the level's
/// edges: `tile * tile * bands` samples, row-major, pixel-interleaved.
#[derive(Debug, Clone, PartialEq)]
pub struct LevelTile<T> {
    /// Level (0 = base).
    pub level: usize,
    /// Tile column.
    pub col: usize,
    /// Tile row.
    pub row: usize,
    /// The samples.
    pub samples: Vec<T>,
}

/// The sizes of the base (first) and of every overview level: halving (rounding down, at
/// least 1) until a level fits in one `tile` x `tile` tile, as GDAL's COG driver does.
pub fn level_sizes(
    width: usize,
    height: usize,
    tile: usize,
    overviews: bool,
) -> Vec<(usize, usize)> {
    let mut v = vec![(width, height)];
    let (mut w, mut h) = (width, height);
    while overviews && (w > tile || h > tile) {
        w = (w / 2).max(1);
        h = (h / 2).max(1);
        v.push((w, h));
    }
    v
}

/// How the cells of one axis of a level come from the level below.
#[derive(Debug, Clone)]
struct Axis {
    /// Source size.
    src: usize,
    /// Source over destination size.
    ratio: f64,
}

impl Axis {
    fn new(src: usize, dst: usize) -> Self {
        Self {
            src,
            ratio: src as f64 / dst as f64,
        }
    }

    /// The source cells `[start, end)` of destination cell `i` for AVERAGE, with GDAL's
    /// epsilon against rounding noise.
    fn span(&self, i: usize) -> (usize, usize) {
        let lo = i as f64 * self.ratio;
        let hi = (i + 1) as f64 * self.ratio;
        let start = ((lo + 1e-8).floor() as usize).min(self.src - 1);
        let end = ((hi - 1e-8).ceil() as usize).clamp(start + 1, self.src);
        (start, end)
    }

    /// The weight of source cell `s` in destination cell `i`: the part of `[s, s+1)` inside
    /// `[i r, (i+1) r)`.
    fn weight(&self, i: usize, s: usize) -> f64 {
        let lo = i as f64 * self.ratio;
        let hi = (i + 1) as f64 * self.ratio;
        let w = (s as f64 + 1.0).min(hi) - (s as f64).max(lo);
        // Integer ratios give exact weights of 1; guard the epsilon cases to stay positive.
        if w <= 0.0 {
            0.0
        } else {
            w
        }
    }

    /// The source cell NEAREST takes for destination cell `i`.
    fn nearest(&self, i: usize) -> usize {
        (((i as f64 + 0.5) * self.ratio) as usize).min(self.src - 1)
    }
}

/// How one overview level is computed from the level below it: per destination column its
/// first source column and the weights of its source columns (AVERAGE), or the source column
/// (NEAREST, one weight of 1), and the row axis. [`Pyramid`] uses it row by row as the rows
/// come; [`LevelStep::reduce_window`] computes any window of the level from a window of the
/// level below with the same arithmetic, cell for cell, so a level built tile by tile (as an
/// assembly of shards does) is the same, bit for bit, as one built from rows.
#[derive(Debug, Clone)]
pub struct LevelStep {
    /// Size of the level below.
    src: (usize, usize),
    /// Size of this level.
    dst: (usize, usize),
    resampling: Resampling,
    cols: Vec<(usize, Vec<f64>)>,
    rows: Axis,
    /// See [`Self::halves`].
    halves: bool,
}

impl LevelStep {
    /// The step from a level of `src` (width, height) to one of `dst`.
    pub fn new(src: (usize, usize), dst: (usize, usize), resampling: Resampling) -> Self {
        let x = Axis::new(src.0, dst.0);
        let cols = (0..dst.0)
            .map(|i| match resampling {
                Resampling::Nearest => (x.nearest(i), vec![1.0]),
                Resampling::Average => {
                    let (a, b) = x.span(i);
                    (a, (a..b).map(|s| x.weight(i, s)).collect())
                }
            })
            .collect();
        Self {
            src,
            dst,
            resampling,
            cols,
            rows: Axis::new(src.1, dst.1),
            halves: src.0 == 2 * dst.0 && src.1 == 2 * dst.1,
        }
    }

    /// The steps between the levels of `sizes` ([`level_sizes`]): entry `k` makes level
    /// `k + 1` from level `k`.
    pub fn all(sizes: &[(usize, usize)], resampling: Resampling) -> Vec<Self> {
        sizes
            .windows(2)
            .map(|p| Self::new(p[0], p[1], resampling))
            .collect()
    }

    /// Whether the AVERAGE weights may be skipped: this level is exactly half the one below
    /// on both axes (every weight is then exactly 1: destination cell `i` is source cells
    /// `2i` and `2i + 1`).
    pub(crate) fn halves(&self) -> bool {
        self.halves
    }

    /// Size of the level this step makes.
    pub fn size(&self) -> (usize, usize) {
        self.dst
    }

    /// The source rows `[start, end)` destination row `j` reads.
    fn row_span(&self, j: usize) -> (usize, usize) {
        match self.resampling {
            Resampling::Average => self.rows.span(j),
            Resampling::Nearest => {
                let s = self.rows.nearest(j);
                (s, s + 1)
            }
        }
    }

    /// The window of the level below that the cells of `dst` (a non-empty window of this
    /// level) read: spans only grow with the destination index, so the first and the last
    /// row and column bound it.
    pub fn source_window(&self, dst: Window) -> Window {
        let (r0, _) = self.row_span(dst.row);
        let (_, r1) = self.row_span(dst.row_end() - 1);
        let c0 = self.cols[dst.col].0;
        let (last, w) = &self.cols[dst.col_end() - 1];
        Window::new(c0, r0, last + w.len() - c0, r1 - r0)
    }

    /// Destination row `j`, columns `cols`, into `out` (`cols.len() * nb` samples, left as
    /// they are where no source is valid) from the source rows `src` (ascending row index,
    /// each the samples of source columns `x0..` of that row, pixel-interleaved). `false`
    /// when a row it reads is not in `src`.
    #[allow(clippy::too_many_arguments)]
    fn reduce_row<T: Sample>(
        &self,
        j: usize,
        cols: std::ops::Range<usize>,
        src: &[(usize, &[T])],
        x0: usize,
        nb: usize,
        nodata: Option<T>,
        out: &mut [T],
    ) -> bool {
        let (start, end) = self.row_span(j);
        match self.resampling {
            Resampling::Nearest => {
                let Some((_, row)) = src.iter().find(|(i, _)| *i == start) else {
                    return false;
                };
                for (o, i) in cols.enumerate() {
                    let c = self.cols[i].0 - x0;
                    out[o * nb..(o + 1) * nb].copy_from_slice(&row[c * nb..(c + 1) * nb]);
                }
            }
            Resampling::Average => {
                let rows: Vec<(f64, &[T])> = src
                    .iter()
                    .filter(|(i, _)| (start..end).contains(i))
                    .map(|(i, r)| (self.rows.weight(j, *i), *r))
                    .collect();
                if rows.len() != end - start {
                    return false;
                }
                let alpha = nb == 4;
                let mut tot = [0f64; 4];
                let mut wt = [0f64; 4];
                if self.halves() && nb == 1 && T::INTEGER {
                    // One band of integers, two rows of two: their sum is exact in f64 in any
                    // order, with or without the invalid ones added as 0, so this branch-free
                    // loop gives the general loop's values, bit for bit.
                    let (a, b) = (rows[0].1, rows[1].1);
                    for (o, i) in cols.enumerate() {
                        let c = 2 * i - x0;
                        let (mut sum, mut n) = (0f64, 0f64);
                        for v in [a[c], a[c + 1], b[c], b[c + 1]] {
                            let ok = nodata.is_none_or(|nd| !v.is_nodata(nd));
                            sum += if ok { v.to_f64() } else { 0.0 };
                            n += if ok { 1.0 } else { 0.0 };
                        }
                        if n > 0.0 {
                            out[o] = T::from_mean(sum / n);
                        }
                    }
                    return true;
                }
                if self.halves() {
                    // Every weight is exactly 1: the loop below, in the same order, without
                    // looking the weights up.
                    for (o, i) in cols.enumerate() {
                        let c0 = 2 * i - x0;
                        tot.fill(0.0);
                        wt.fill(0.0);
                        for &(_, r) in &rows {
                            for px in r[c0 * nb..(c0 + 2) * nb].chunks_exact(nb) {
                                add_pixel(px, 1.0, alpha, nodata, &mut tot, &mut wt);
                            }
                        }
                        for b in 0..nb {
                            if wt[b] > 0.0 {
                                out[o * nb + b] = T::from_mean(tot[b] / wt[b]);
                            }
                        }
                    }
                    return true;
                }
                if nb == 1 {
                    // One band: the loop below with its sums in registers, in the same order
                    // (row by row, column by column, each weight `wx * wy`), so the same bits.
                    for (o, i) in cols.enumerate() {
                        let (c0, wx) = &self.cols[i];
                        let c0 = c0 - x0;
                        let (mut tot, mut wt) = (0f64, 0f64);
                        for &(wy, r) in &rows {
                            for (&v, &w) in r[c0..c0 + wx.len()].iter().zip(wx) {
                                if nodata.is_none_or(|n| !v.is_nodata(n)) {
                                    let w = w * wy;
                                    tot += v.to_f64() * w;
                                    wt += w;
                                }
                            }
                        }
                        if wt > 0.0 {
                            out[o] = T::from_mean(tot / wt);
                        }
                    }
                    return true;
                }
                for (o, i) in cols.enumerate() {
                    let (c0, wx) = &self.cols[i];
                    let c0 = c0 - x0;
                    tot.fill(0.0);
                    wt.fill(0.0);
                    for &(wy, r) in &rows {
                        for (k, &w) in wx.iter().enumerate() {
                            let px = &r[(c0 + k) * nb..(c0 + k + 1) * nb];
                            add_pixel(px, w * wy, alpha, nodata, &mut tot, &mut wt);
                        }
                    }
                    for b in 0..nb {
                        if wt[b] > 0.0 {
                            out[o * nb + b] = T::from_mean(tot[b] / wt[b]);
                        }
                    }
                }
            }
        }
        true
    }

    /// The cells of `dst` (a window of this level), row-major, `nb` samples per pixel, from
    /// `src`: the cells of `src_win` of the level below, which must hold
    /// [`Self::source_window`] of `dst`. Cells without a valid source are `fill`. The same
    /// values as [`Pyramid`] gives those cells.
    pub fn reduce_window<T: Sample>(
        &self,
        dst: Window,
        src: &[T],
        src_win: Window,
        nb: usize,
        nodata: Option<T>,
        fill: T,
    ) -> Result<Vec<T>> {
        let need = self.source_window(dst);
        let inside = need.col >= src_win.col
            && need.row >= src_win.row
            && need.col_end() <= src_win.col_end()
            && need.row_end() <= src_win.row_end();
        if !inside || src.len() != src_win.cells() * nb {
            return Err(invalid(
                "window",
                format!("{src_win} ({} samples) does not hold {need}", src.len()),
            ));
        }
        let stride = src_win.width * nb;
        let rows: Vec<(usize, &[T])> = (need.row..need.row_end())
            .map(|r| {
                let at = (r - src_win.row) * stride;
                (r, &src[at..at + stride])
            })
            .collect();
        let mut out = vec![fill; dst.cells() * nb];
        for (y, j) in (dst.row..dst.row_end()).enumerate() {
            let o = &mut out[y * dst.width * nb..(y + 1) * dst.width * nb];
            // Only the rows this row reads (`rows` runs from `need.row` up, one per row):
            // `reduce_row` looks its rows up among those it is given, so handing it the whole
            // window's made a tile's reduction quadratic in its height.
            let (start, end) = self.row_span(j);
            let mine = &rows[start - need.row..end - need.row];
            if !self.reduce_row(j, dst.col..dst.col_end(), mine, src_win.col, nb, nodata, o) {
                return Err(invalid(
                    "window",
                    format!("{src_win} misses rows of {need}"),
                ));
            }
        }
        Ok(out)
    }
}

/// Adds the valid samples of one source pixel `px` (its bands), each weighted `w`, to the
/// sums `tot` and weights `wt` of its bands. A weight of exactly 1 leaves each sample as it
/// is (`v * 1 == v`), so an exact halving gives the bits the weighted loop gives.
#[inline(always)]
fn add_pixel<T: Sample>(
    px: &[T],
    w: f64,
    alpha: bool,
    nodata: Option<T>,
    tot: &mut [f64; 4],
    wt: &mut [f64; 4],
) {
    for (b, &v) in px.iter().enumerate() {
        let valid = if alpha {
            !px[3].is_zero()
        } else {
            nodata.is_none_or(|n| !v.is_nodata(n))
        };
        if valid {
            tot[b] += v.to_f64() * w;
            wt[b] += w;
        }
    }
}

/// One overview level under construction.
#[derive(Debug)]
struct Level<T> {
    step: LevelStep,
    /// Source rows not yet consumed, with their indices.
    src: VecDeque<(usize, Vec<T>)>,
    /// Next destination row to produce.
    next: usize,
}

/// Tiles under construction for a level that emits them.
#[derive(Debug)]
struct Band<T> {
    width: usize,
    height: usize,
    /// `tile` rows of `width * bands` samples.
    rows: Vec<T>,
}

/// The incremental pyramid builder (see the module docs).
#[derive(Debug)]
pub struct Pyramid<T: Sample> {
    config: PyramidConfig,
    sizes: Vec<(usize, usize)>,
    fill: T,
    nodata: Option<T>,
    /// Overview levels 1.. (index 0 is level 1).
    levels: Vec<Level<T>>,
    /// Tile bands, per level (`None` for a level whose tiles are not emitted).
    bands: Vec<Option<Band<T>>>,
    rows_in: usize,
}

impl<T: Sample> Pyramid<T> {
    /// A builder for `config` (checked: sizes, tile size, bands, nodata representable).
    pub fn new(config: PyramidConfig) -> Result<Self> {
        check_tile_size(config.tile)?;
        if config.width == 0 || config.height == 0 {
            return Err(invalid(
                "size",
                format!("{} x {} is empty", config.width, config.height),
            ));
        }
        if config.bands != 1 && config.bands != 4 {
            return Err(invalid("bands", format!("{}; 1 or 4 (RGBA)", config.bands)));
        }
        if config.bands == 4 && (config.nodata.is_some() || T::TYPE != SampleType::U8) {
            return Err(invalid(
                "bands",
                "RGBA is u8 with alpha and no nodata value".to_string(),
            ));
        }
        let nodata = match config.nodata {
            None => None,
            Some(v) => {
                let t = T::from_nodata(v);
                let back = t.to_f64();
                if !(back == v || (v.is_nan() && back.is_nan())) {
                    return Err(invalid("nodata", format!("{v} is not a {} value", T::TYPE)));
                }
                Some(t)
            }
        };
        config
            .width
            .checked_mul(config.bands)
            .and_then(|n| n.checked_mul(config.tile))
            .and_then(|n| n.checked_mul(2 * T::TYPE.bytes()))
            .ok_or_else(|| invalid("size", format!("{} columns are too many", config.width)))?;
        let fill = nodata.unwrap_or(T::from_mean(0.0));
        let sizes = level_sizes(config.width, config.height, config.tile, config.overviews);
        let levels = LevelStep::all(&sizes, config.resampling)
            .into_iter()
            .map(|step| Level {
                step,
                src: VecDeque::new(),
                next: 0,
            })
            .collect();
        let bands = sizes
            .iter()
            .enumerate()
            .map(|(k, &(w, h))| {
                (k > 0 || config.emit_base).then(|| Band {
                    width: w,
                    height: h,
                    rows: vec![fill; config.tile * w * config.bands],
                })
            })
            .collect();
        Ok(Self {
            config,
            sizes,
            fill,
            nodata,
            levels,
            bands,
            rows_in: 0,
        })
    }

    /// The sizes of the base and of every overview level.
    pub fn sizes(&self) -> &[(usize, usize)] {
        &self.sizes
    }

    /// The most bytes of samples the builder holds at once (see the module docs), excluding
    /// the tile being handed out and the per-row sums.
    pub fn memory_bound_bytes(&self) -> usize {
        let s = T::TYPE.bytes() * self.config.bands;
        let tiles: usize = self
            .bands
            .iter()
            .flatten()
            .map(|b| self.config.tile * b.width)
            .sum();
        let src: usize = self.levels.iter().map(|l| 5 * l.step.src.0).sum();
        s * (tiles + src)
    }

    /// The bytes of samples held now (tile bands and buffered source rows): never above
    /// [`Self::memory_bound_bytes`].
    pub fn held_bytes(&self) -> usize {
        let s = T::TYPE.bytes();
        let tiles: usize = self.bands.iter().flatten().map(|b| b.rows.len()).sum();
        let src: usize = self
            .levels
            .iter()
            .flat_map(|l| l.src.iter().map(|(_, r)| r.len()))
            .sum();
        s * (tiles + src)
    }

    /// Base rows pushed so far.
    pub fn rows_in(&self) -> usize {
        self.rows_in
    }

    /// Whether every base row has been pushed.
    pub fn is_complete(&self) -> bool {
        self.rows_in == self.config.height
    }

    /// Pushes the next base row (`width * bands` samples, pixel-interleaved) and hands every
    /// tile it completes to `out`, in the order they complete (for one level: row-major).
    pub fn push_row<E>(
        &mut self,
        row: &[T],
        out: &mut impl FnMut(LevelTile<T>) -> std::result::Result<(), E>,
    ) -> std::result::Result<(), E>
    where
        E: From<Error>,
    {
        let cfg = &self.config;
        if row.len() != cfg.width * cfg.bands {
            return Err(invalid(
                "row",
                format!(
                    "a row has {} samples, not {}",
                    row.len(),
                    cfg.width * cfg.bands
                ),
            )
            .into());
        }
        if self.rows_in >= cfg.height {
            return Err(invalid("row", format!("all {} rows were pushed", cfg.height)).into());
        }
        let mut work = vec![(0usize, self.rows_in, row.to_vec())];
        self.rows_in += 1;
        while let Some((level, index, samples)) = work.pop() {
            self.fill_band(level, index, &samples, out)?;
            if level + 1 < self.sizes.len() {
                let l = &mut self.levels[level];
                l.src.push_back((index, samples));
                while let Some((j, r)) = self.produce(level) {
                    work.push((level + 1, j, r));
                }
            }
        }
        Ok(())
    }

    /// Copies row `index` of `level` into that level's tile band and hands out the band's
    /// tiles when it is full or the level's last row came.
    fn fill_band<E: From<Error>>(
        &mut self,
        level: usize,
        index: usize,
        samples: &[T],
        out: &mut impl FnMut(LevelTile<T>) -> std::result::Result<(), E>,
    ) -> std::result::Result<(), E> {
        let tile = self.config.tile;
        let nb = self.config.bands;
        let fill = self.fill;
        let Some(band) = self.bands[level].as_mut() else {
            return Ok(());
        };
        let stride = band.width * nb;
        let r = index % tile;
        band.rows[r * stride..(r + 1) * stride].copy_from_slice(samples);
        if r + 1 < tile && index + 1 < band.height {
            return Ok(());
        }
        let tile_row = index / tile;
        let cols = band.width.div_ceil(tile);
        for c in 0..cols {
            let x0 = c * tile;
            let w = tile.min(band.width - x0);
            let mut t = vec![fill; tile * tile * nb];
            for y in 0..=r {
                let src = &band.rows[y * stride + x0 * nb..y * stride + (x0 + w) * nb];
                t[y * tile * nb..y * tile * nb + w * nb].copy_from_slice(src);
            }
            out(LevelTile {
                level,
                col: c,
                row: tile_row,
                samples: t,
            })?;
        }
        band.rows.fill(fill);
        Ok(())
    }

    /// The next row of level `below + 1`, if its source rows (of level `below`) have all
    /// come; drops the source rows no later row needs.
    fn produce(&mut self, below: usize) -> Option<(usize, Vec<T>)> {
        let nb = self.config.bands;
        let nodata = self.nodata;
        let fill = self.fill;
        let l = &mut self.levels[below];
        let (width, height) = l.step.dst;
        if l.next >= height {
            return None;
        }
        let j = l.next;
        let last_in = l.src.back().map(|(i, _)| *i)?;
        let (_, end) = l.step.row_span(j);
        if last_in + 1 < end {
            return None;
        }
        let mut out = vec![fill; width * nb];
        let src: Vec<(usize, &[T])> = l.src.iter().map(|(i, r)| (*i, r.as_slice())).collect();
        if !l
            .step
            .reduce_row(j, 0..width, &src, 0, nb, nodata, &mut out)
        {
            return None;
        }
        l.next += 1;
        // Rows below the first one the next destination row reads are no longer needed.
        let keep_from = if l.next < height {
            l.step.row_span(l.next).0
        } else {
            usize::MAX
        };
        while l.src.front().is_some_and(|(i, _)| *i < keep_from) {
            l.src.pop_front();
        }
        Some((j, out))
    }
}

fn invalid(name: &'static str, message: String) -> Error {
    Error::InvalidParameter { name, message }
}

#[cfg(test)]
mod tests;
