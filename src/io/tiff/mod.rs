//! The output stage's own COG writer (issue #13): a Cloud-Optimized GeoTIFF written by
//! terrain-ao itself from tiles that are already encoded, so that the finish becomes a byte
//! copy. A fresh render feeds a [`builder`] as its blocks arrive
//! ([`crate::io::cog_stream`]); a resumed render's finish reads its staging file
//! ([`from_staging`]). An append-only store of the encoded tiles (the durable state in place
//! of the staging GeoTIFF) and byte-copy assembly of shards are the next steps. The module is
//! public (and hidden from the docs) so that the integration tests can drive it against GDAL.
//!
//! - [`encode`]: one tile's samples to the bytes stored in the file (predictor, then codec): a
//!   pure function, safe to call from every worker thread;
//! - [`decode`]: its exact inverse, stored bytes back to a tile's samples (what GDAL writes
//!   with the same codecs and predictors too), for the tile store's resume and the shard
//!   assembly to come (tested against GDAL, not yet called by the engine);
//! - [`overview`]: the overview pyramid (AVERAGE over valid cells, or NEAREST), built
//!   incrementally from base rows in row order, in bounded memory;
//! - [`cog`]: the file itself: header, GDAL's structural metadata, every IFD, then the tile
//!   data in COG order, from a source of encoded tiles that it never decodes;
//! - [`builder`]: the COG from base rows pushed in order (pyramid, background encodes on the
//!   rayon pool, spill of encoded tiles, layout), fed by the engine's writer as blocks arrive;
//! - [`from_staging`]: a builder fed the rows of a finished staging GeoTIFF (read through
//!   GDAL), the finish of a resumed render.
//!
//! Conventions shared by them all: a tile is square, `tile` x `tile` pixels (256, 512 or
//! 1024), row-major, pixel-interleaved (`PLANARCONFIG=CONTIG`: the `bands` samples of a pixel
//! are adjacent), always full size: edge tiles are padded (with the nodata value) to the full
//! tile, as TIFF requires. Level 0 is the full-resolution image, level `k` its `k`-th overview
//! (`floor(W / 2^k)` x `floor(H / 2^k)`, as GDAL's COG driver sizes them). Tile `(col, row)`
//! of a level covers pixels `col * tile ..` and rows `row * tile ..` of that level.

pub use crate::io::sink::{Compression, Resampling, COG_BLOCK_SIZES};

pub mod builder;
pub mod cog;
pub mod decode;
pub mod encode;
pub mod from_staging;
pub mod overview;
pub mod tiling;

/// The sample type of an output: unsigned 8 or 16 bit integers or 32-bit IEEE floats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum SampleType {
    /// Unsigned 8-bit.
    U8,
    /// Unsigned 16-bit.
    U16,
    /// 32-bit float.
    F32,
}

crate::kernel::named_enum!(SampleType, "type", {
    U8 => "u8",
    U16 => "u16",
    F32 => "f32",
});

impl SampleType {
    /// Bytes per sample.
    pub fn bytes(self) -> usize {
        match self {
            SampleType::U8 => 1,
            SampleType::U16 => 2,
            SampleType::F32 => 4,
        }
    }

    /// TIFF SampleFormat (tag 339): 1 unsigned integer, 3 IEEE float.
    pub fn sample_format(self) -> u16 {
        match self {
            SampleType::U8 | SampleType::U16 => 1,
            SampleType::F32 => 3,
        }
    }

    /// The predictor GDAL uses with `PREDICTOR=YES`: horizontal differencing for integers,
    /// the floating-point predictor for floats.
    pub fn gdal_predictor(self) -> Predictor {
        match self {
            SampleType::U8 | SampleType::U16 => Predictor::Horizontal,
            SampleType::F32 => Predictor::FloatingPoint,
        }
    }
}

/// The TIFF predictor (tag 317) applied to each tile row before compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum Predictor {
    /// No predictor (1).
    None,
    /// Horizontal differencing of samples (2), for integer samples.
    Horizontal,
    /// The floating-point predictor (3): byte planes of each row, then byte differencing.
    FloatingPoint,
}

impl Predictor {
    /// The TIFF Predictor tag value.
    pub fn tiff_code(self) -> u16 {
        match self {
            Predictor::None => 1,
            Predictor::Horizontal => 2,
            Predictor::FloatingPoint => 3,
        }
    }
}

/// Refuses a tile size other than [`COG_BLOCK_SIZES`].
pub(crate) fn check_tile_size(tile: usize) -> crate::Result<()> {
    if COG_BLOCK_SIZES.contains(&tile) {
        Ok(())
    } else {
        Err(crate::Error::InvalidParameter {
            name: "blocksize",
            message: format!("{tile}; it must be one of 256, 512, 1024"),
        })
    }
}
