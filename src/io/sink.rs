//! Output types and paths: the encodings of A, compression, the output's description, and the
//! checks on the output path. The file itself is written by [`super::cog`].
//!
//! Encodings (`--output-type`):
//! - `u8`: `round(255 A)`; nodata cells are 0 **and** masked out by an internal per-dataset
//!   mask band (GDAL, QGIS and rasterio honour it), because 0 is also a valid value (A = 0);
//! - `u16`: `round(65535 A)`, with the same mask;
//! - `f32`: A itself, NaN at nodata cells, with the nodata tag set to NaN.
//!
//! Everything is written under `OUT.partial*` names next to `OUT`; `OUT` appears only when
//! complete, so a failed or killed run never leaves a file under the final name.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::grid::GeoTransform;

/// Sample type of the output raster.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OutputType {
    /// 8-bit, `round(255 A)`, masked nodata.
    #[default]
    U8,
    /// 16-bit, `round(65535 A)`, masked nodata.
    U16,
    /// 32-bit float, A, NaN nodata.
    F32,
    /// Three 8-bit bands: `shadow + A (light - shadow)` per channel, rounded, masked nodata.
    Rgb {
        /// Colour of A = 1.
        light: [u8; 3],
        /// Colour of A = 0.
        shadow: [u8; 3],
    },
}

impl OutputType {
    /// Bands of the output.
    pub fn bands(self) -> usize {
        match self {
            OutputType::Rgb { .. } => 3,
            _ => 1,
        }
    }
}

/// Compression of the output tiles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Compression {
    /// DEFLATE with a predictor.
    #[default]
    Deflate,
    /// ZSTD with a predictor.
    Zstd,
    /// No compression.
    None,
}

/// How the staging file (the intermediate tiled GeoTIFF, see [`crate::io::cog`]) is stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum StagingCodec {
    /// Uncompressed when it fits in a quarter of the free disk space, else ZSTD.
    #[default]
    Auto,
    /// Always ZSTD (least disk, costs CPU: slow shared file systems, small disks). GDAL 3.6
    /// compresses a reopened file at ZSTD's default level 9 whatever it was created with,
    /// about 27 ns per u8 cell here (see [`crate::io::cog`]).
    Zstd,
    /// Always uncompressed (least CPU; 2 bytes per cell for u8, 4 for f32 and RGB).
    None,
}

/// What to write and where.
#[derive(Debug, Clone)]
pub struct OutputSpec {
    /// Final path of the output.
    pub path: PathBuf,
    /// Width in cells.
    pub width: usize,
    /// Height in cells.
    pub height: usize,
    /// Geotransform of the output.
    pub geotransform: GeoTransform,
    /// CRS as WKT ("" for none).
    pub projection_wkt: String,
    /// Sample type.
    pub output_type: OutputType,
    /// Tile compression.
    pub compression: Compression,
    /// Storage of the staging file.
    pub staging: StagingCodec,
}

/// The temporary name a run writes before the final rename.
pub fn partial_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".partial.tif");
    PathBuf::from(s)
}

/// Checks that `path` can be an output file: not a directory, parent directory exists.
pub fn check_output_path(path: &Path) -> Result<()> {
    let err = |message: &str| Error::Write {
        path: path.to_path_buf(),
        message: message.into(),
    };
    if path.as_os_str().is_empty() {
        return Err(err("empty output path"));
    }
    if path.is_dir() {
        return Err(err("is a directory; give a file name for the output"));
    }
    let parent = path.parent().filter(|p| !p.as_os_str().is_empty());
    if let Some(parent) = parent {
        if !parent.is_dir() {
            return Err(err("the output directory does not exist"));
        }
    }
    Ok(())
}

/// Quantises A in [0, 1] to `round(max A)` (half away from zero), computed in f64 so the
/// product is exact and a value like 0.9 * 255 = 229.4999... never rounds up.
pub fn quantise(a: f32, max: f32) -> f32 {
    (a.clamp(0.0, 1.0) as f64 * max as f64).round() as f32
}
