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
use crate::kernel::simd::Backend;

/// Sample type of the output raster.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[non_exhaustive]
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
    /// The names of the plain types (`--output-type`), in order; RGB comes from a recipe.
    pub const NAMES: &'static [&'static str] = &["u8", "u16", "f32"];

    /// The type's name: one of [`Self::NAMES`], or `rgb`.
    pub fn name(self) -> &'static str {
        match self {
            OutputType::U8 => "u8",
            OutputType::U16 => "u16",
            OutputType::F32 => "f32",
            OutputType::Rgb { .. } => "rgb",
        }
    }

    /// Bands of the output.
    pub fn bands(self) -> usize {
        match self {
            OutputType::Rgb { .. } => 3,
            _ => 1,
        }
    }

    /// Bytes per cell of an encoded tile ([`crate::io::cog::Tile`]: samples and mask).
    pub fn tile_bytes_per_cell(self) -> usize {
        match self {
            OutputType::U8 => 2,
            OutputType::U16 => 3,
            OutputType::F32 => 4,
            OutputType::Rgb { .. } => 4,
        }
    }
}

impl std::str::FromStr for OutputType {
    type Err = Error;

    /// A plain type of [`OutputType::NAMES`] (RGB needs its colours: a recipe's `[output]`).
    fn from_str(text: &str) -> Result<Self> {
        match text {
            "u8" => Ok(OutputType::U8),
            "u16" => Ok(OutputType::U16),
            "f32" => Ok(OutputType::F32),
            _ => Err(crate::kernel::unknown_name(
                "output-type",
                text,
                OutputType::NAMES,
            )),
        }
    }
}

impl std::fmt::Display for OutputType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Compression of the output tiles (`--compress`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[non_exhaustive]
pub enum Compression {
    /// DEFLATE with a predictor.
    #[default]
    Deflate,
    /// ZSTD with a predictor.
    Zstd,
    /// No compression.
    None,
}

crate::kernel::named_enum!(Compression, "compress", {
    Deflate => "deflate",
    Zstd => "zstd",
    None => "none",
});

/// How the staging file (the intermediate tiled GeoTIFF, see [`crate::io::cog`]) is stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
pub enum StagingCodec {
    /// Uncompressed when it fits in a quarter of the free disk space, else ZSTD.
    #[default]
    Auto,
    /// Always ZSTD (least disk, costs CPU: slow shared file systems, small disks). GDAL 3.6
    /// compresses a reopened file at ZSTD's default level 9 whatever it was created with,
    /// several times the CPU of level 1 (see [`crate::io::cog`]).
    Zstd,
    /// Always uncompressed (least CPU; 2 bytes per cell for u8, 4 for f32 and RGB).
    None,
}

crate::kernel::named_enum!(StagingCodec, "staging", {
    Auto => "auto",
    Zstd => "zstd",
    None => "none",
});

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

/// Checks that `path` can be an output file: not a directory, named `.tif`/`.tiff`, absent
/// or a regular file, parent directory exists.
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
    super::guard::check_cog_name(path)?;
    super::guard::check_regular_or_absent(path, "output")?;
    let parent = path.parent().filter(|p| !p.as_os_str().is_empty());
    if let Some(parent) = parent {
        if !parent.is_dir() {
            return Err(err("the output directory does not exist"));
        }
    }
    Ok(())
}

/// Quantises A to `round(max clamp(A, 0, 1))` (half away from zero); NaN gives 0.
///
/// The product is taken in f64, where `max A` is exact (at most 24 + 16 significant bits), so
/// a value like 0.9 * 255 = 229.4999... never rounds up. The rounding is `trunc(max A + 0.5)`
/// rather than `f64::round` (on baseline x86-64 a libm call per cell, which dominated the
/// cost of encoding a tile): adding 0.5 to the exact product is itself exact unless the
/// product is tiny (far below 0.5), where both give 0, so the two agree for every f32 (checked
/// for all 2^32 once; the tests check every f32 near each rounding boundary and a sweep of the
/// rest). The truncation is the conversion to an integer (the sum is positive and below
/// 2^31), unchecked, which vectorises with AVX2 ([`quantise_into`]; baseline x86-64 keeps it
/// scalar).
#[inline]
fn quantise(a: f32, max: f64) -> i32 {
    // `max`/`min` return the other operand for NaN, so NaN becomes 0 (`clamp` keeps NaN).
    #[allow(clippy::manual_clamp)]
    let x = a.max(0.0).min(1.0);
    let q = x as f64 * max + 0.5;
    debug_assert!((0.5..=65535.5).contains(&q));
    // SAFETY: x is in [0, 1] and max at most 65535, so q is finite and in [0.5, 65535.5],
    // which i32 holds: the unchecked conversion (a plain truncation, where `as` adds
    // saturation and NaN handling) is defined.
    unsafe { q.to_int_unchecked::<i32>() }
}

/// `quantise` to 8 bits.
#[inline]
pub fn quantise_u8(a: f32) -> u8 {
    quantise(a, 255.0) as u8
}

/// `quantise` to 16 bits.
#[inline]
pub fn quantise_u16(a: f32) -> u16 {
    quantise(a, 65535.0) as u16
}

/// Quantises every value of `a` into `out` (the same length) with [`quantise_u8`] or
/// [`quantise_u16`]. The portable loop stays scalar on baseline x86-64 (SSE2 has no
/// convenient f32 -> f64 -> i32 -> u8 vector chain), so on CPUs with AVX2 the same loop is
/// compiled for AVX2 and taken instead, chosen once per process ([`Backend::detect`]: also
/// `TERRAIN_AO_SIMD=scalar` forces the portable loop). Both run the same IEEE operations per
/// value, so they agree bit for bit (tested). `cargo bench --bench tile` compares them.
pub fn quantise_into<T: Quantised>(a: &[f32], out: &mut [T]) {
    quantise_into_on(encode_backend(), a, out)
}

/// [`quantise_into`] on a given back-end (`Scalar` for the portable loop; either vector
/// back-end for the AVX2 one, where the CPU has AVX2, else the portable one).
pub fn quantise_into_on<T: Quantised>(backend: Backend, a: &[f32], out: &mut [T]) {
    assert_eq!(a.len(), out.len(), "one output per value");
    #[cfg(target_arch = "x86_64")]
    if backend != Backend::Scalar && std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2 (checked just above).
        unsafe { quantise_avx2(a, out) };
        return;
    }
    let _ = backend;
    quantise_portable(a, out);
}

/// An integer sample type of the outputs.
pub trait Quantised: Copy + Send {
    /// `quantise_u8` or `quantise_u16`.
    fn from_a(a: f32) -> Self;
}

impl Quantised for u8 {
    #[inline(always)]
    fn from_a(a: f32) -> Self {
        quantise_u8(a)
    }
}

impl Quantised for u16 {
    #[inline(always)]
    fn from_a(a: f32) -> Self {
        quantise_u16(a)
    }
}

#[inline(always)]
fn quantise_portable<T: Quantised>(a: &[f32], out: &mut [T]) {
    for (o, &x) in out.iter_mut().zip(a) {
        *o = T::from_a(x);
    }
}

/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn quantise_avx2<T: Quantised>(a: &[f32], out: &mut [T]) {
    quantise_portable(a, out)
}

/// The back-end for encoding, detected once.
fn encode_backend() -> Backend {
    static BACKEND: std::sync::OnceLock<Backend> = std::sync::OnceLock::new();
    *BACKEND.get_or_init(Backend::detect)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The definition: `round(max clamp(a, 0, 1))` with `f64::round`, NaN to 0.
    fn reference(a: f32, max: f64) -> i64 {
        if a.is_nan() {
            0
        } else {
            (a.clamp(0.0, 1.0) as f64 * max).round() as i64
        }
    }

    fn check(a: f32) {
        assert_eq!(quantise_u8(a) as i64, reference(a, 255.0), "u8 of {a:e}");
        assert_eq!(
            quantise_u16(a) as i64,
            reference(a, 65535.0),
            "u16 of {a:e}"
        );
    }

    #[test]
    fn quantise_rounds_like_f64_round_at_every_boundary() {
        // Every f32 within 16 ulps of each rounding boundary (k + 0.5) / max, where an
        // inexact `+ 0.5` would show. (All 2^32 f32 agree too; checked once in release.)
        for max in [255.0f64, 65535.0] {
            for k in 0..max as u32 {
                let b = ((k as f64 + 0.5) / max) as f32;
                for d in -16i32..=16 {
                    check(f32::from_bits((b.to_bits() as i32 + d) as u32));
                }
            }
        }
        // A sweep of all of [0, 1], the tiny values included.
        let mut bits = 0u32;
        while bits <= 1.0f32.to_bits() {
            check(f32::from_bits(bits));
            bits += 997;
        }
        for a in [
            0.0,
            -0.0,
            1.0,
            0.9,
            0.5,
            -1.0,
            2.0,
            f32::MIN_POSITIVE,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
        ] {
            check(a);
        }
    }

    #[test]
    fn every_quantise_path_equals_the_portable_one() {
        // Boundary neighbourhoods, a sweep with negative values, NaNs of several payloads and
        // infinities, in a length that is not a multiple of any vector width.
        let mut a: Vec<f32> = Vec::new();
        for k in 0..255u32 {
            let b = ((k as f64 + 0.5) / 255.0) as f32;
            for d in -3i32..=3 {
                a.push(f32::from_bits((b.to_bits() as i32 + d) as u32));
            }
        }
        let mut bits = 0u32;
        while bits <= 1.0f32.to_bits() {
            a.push(f32::from_bits(bits));
            a.push(-f32::from_bits(bits));
            bits += 40_009;
        }
        a.extend([
            f32::NAN,
            f32::from_bits(0x7fc0_0001),
            f32::from_bits(0xffc0_0000),
            f32::INFINITY,
            f32::NEG_INFINITY,
            1.5,
            -0.0,
        ]);
        let portable8: Vec<u8> = a.iter().map(|&x| quantise_u8(x)).collect();
        let portable16: Vec<u16> = a.iter().map(|&x| quantise_u16(x)).collect();
        for backend in Backend::available() {
            let mut v8 = vec![0u8; a.len()];
            let mut v16 = vec![0u16; a.len()];
            quantise_into_on(backend, &a, &mut v8);
            quantise_into_on(backend, &a, &mut v16);
            assert_eq!(v8, portable8, "u8 on {backend:?}");
            assert_eq!(v16, portable16, "u16 on {backend:?}");
        }
    }

    #[test]
    fn output_names_parse_back() {
        for name in OutputType::NAMES {
            assert_eq!(name.parse::<OutputType>().unwrap().name(), *name);
        }
        for name in Compression::NAMES {
            assert_eq!(name.parse::<Compression>().unwrap().name(), *name);
        }
        for name in StagingCodec::NAMES {
            assert_eq!(name.parse::<StagingCodec>().unwrap().name(), *name);
        }
        let e = "rgb".parse::<OutputType>().unwrap_err().to_string();
        assert_eq!(
            e,
            "invalid parameter --output-type: \"rgb\"; it must be one of u8, u16, f32"
        );
        let e = "lzw".parse::<Compression>().unwrap_err().to_string();
        assert!(e.starts_with("invalid parameter --compress: "), "{e}");
    }
}
