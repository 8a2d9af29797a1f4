//! Output types and paths: the encodings of A, compression, the output's description, and the
//! checks on the output path. The file itself is written by [`super::cog`].
//!
//! Encodings (`--output-type`):
//! - `u8`: `max(1, round(255 A))`, 0 at nodata cells, with the GeoTIFF nodata tag set to 0
//!   (as gdaldem's hillshade): a plain nodata value, which every client honours (GDAL's
//!   statistics, `gdalwarp`, QGIS, geotiff.js), where an internal mask band was dropped or
//!   ignored by several of them. A = 0 and A < 1/510 therefore share the value 1;
//! - `u16`: `max(1, round(65535 A))`, 0 and the nodata tag 0 likewise;
//! - `f32`: A itself, NaN at nodata cells, with the nodata tag set to NaN;
//! - RGB (a recipe's `mode = "rgb"`): three colour bands and an alpha band (255 valid, 0
//!   nodata), which `gdalwarp` carries over and QGIS uses as transparency.
//!
//! The COG's creation options ([`CogOptions`]: codec, level, tile size, overviews and their
//! resampling) and the provenance written into its metadata ([`Provenance`]) live here too.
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
    /// 8-bit, `max(1, round(255 A))`, nodata 0.
    #[default]
    U8,
    /// 16-bit, `max(1, round(65535 A))`, nodata 0.
    U16,
    /// 32-bit float, A, NaN nodata.
    F32,
    /// Three 8-bit bands: `shadow + A (light - shadow)` per channel, rounded, and an alpha
    /// band (255 valid, 0 nodata).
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

    /// Bands of the output (RGB: red, green, blue and alpha).
    pub fn bands(self) -> usize {
        match self {
            OutputType::Rgb { .. } => 4,
            _ => 1,
        }
    }

    /// Bytes per cell of an encoded tile ([`crate::io::cog::Tile`]: every band's samples),
    /// which is also a cell's bytes in the staging file and in an uncompressed COG.
    pub fn tile_bytes_per_cell(self) -> usize {
        match self {
            OutputType::U8 => 1,
            OutputType::U16 => 2,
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
    /// LZW with a predictor.
    Lzw,
    /// No compression.
    None,
}

crate::kernel::named_enum!(Compression, "compress", {
    Deflate => "deflate",
    Zstd => "zstd",
    Lzw => "lzw",
    None => "none",
});

impl Compression {
    /// The name GDAL's `COMPRESS` creation option takes.
    pub fn gdal_name(self) -> &'static str {
        match self {
            Compression::Deflate => "DEFLATE",
            Compression::Zstd => "ZSTD",
            Compression::Lzw => "LZW",
            Compression::None => "NONE",
        }
    }

    /// The levels the codec accepts (`--level`; 1 is fastest), `None` for codecs without
    /// levels. DEFLATE goes to 12 because GDAL 3.6 compresses it with libdeflate; ZSTD to 22.
    pub fn levels(self) -> Option<std::ops::RangeInclusive<u32>> {
        match self {
            Compression::Deflate => Some(1..=12),
            Compression::Zstd => Some(1..=22),
            Compression::Lzw | Compression::None => None,
        }
    }

    /// GDAL's level when none is given (DEFLATE 6, ZSTD 9), `None` for codecs without levels.
    pub fn default_level(self) -> Option<u32> {
        match self {
            Compression::Deflate => Some(6),
            Compression::Zstd => Some(9),
            Compression::Lzw | Compression::None => None,
        }
    }

    /// The TIFF Compression tag value (259): 1 none, 5 LZW, 8 DEFLATE ("Adobe deflate", with
    /// the zlib wrapper, as GDAL writes it), 50000 ZSTD.
    pub fn tiff_code(self) -> u16 {
        match self {
            Compression::None => 1,
            Compression::Lzw => 5,
            Compression::Deflate => 8,
            Compression::Zstd => 50000,
        }
    }
}

/// Whether the COG has overviews (`--overviews`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[non_exhaustive]
pub enum Overviews {
    /// Halving levels until one fits in a single tile (GDAL's `OVERVIEWS=AUTO`).
    #[default]
    Auto,
    /// None: the full resolution only.
    None,
}

crate::kernel::named_enum!(Overviews, "overviews", {
    Auto => "auto",
    None => "none",
});

/// How overview cells are computed from the level below (`--resampling`). Both skip nodata
/// cells of the source (a cell is nodata when all of its sources are).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[non_exhaustive]
pub enum Resampling {
    /// The mean of the valid source cells.
    #[default]
    Average,
    /// One source cell.
    Nearest,
}

crate::kernel::named_enum!(Resampling, "resampling", {
    Average => "average",
    Nearest => "nearest",
});

impl Resampling {
    /// The name GDAL's `RESAMPLING` creation option takes.
    pub fn gdal_name(self) -> &'static str {
        match self {
            Resampling::Average => "AVERAGE",
            Resampling::Nearest => "NEAREST",
        }
    }
}

/// The tile sides a COG may have (`--blocksize`, cells).
pub const COG_BLOCK_SIZES: &[usize] = &[256, 512, 1024];

/// How the finished COG is laid out and compressed: the output's creation options, recorded
/// in the render's manifest (a resume with others is refused; `assemble` uses the shards').
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct CogOptions {
    /// Tile codec (`--compress`).
    pub compression: Compression,
    /// Codec level (`--level`), within [`Compression::levels`]; `None` for GDAL's default
    /// (DEFLATE 6, ZSTD 9).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub level: Option<u32>,
    /// Tile side in cells (`--blocksize`), one of [`COG_BLOCK_SIZES`].
    pub block_size: usize,
    /// Overviews (`--overviews`).
    pub overviews: Overviews,
    /// Resampling of the overviews (`--resampling`).
    pub resampling: Resampling,
}

impl Default for CogOptions {
    fn default() -> Self {
        Self {
            compression: Compression::default(),
            level: None,
            block_size: 512,
            overviews: Overviews::default(),
            resampling: Resampling::default(),
        }
    }
}

impl CogOptions {
    /// Bytes each thread that encodes these tiles holds for its codec meanwhile
    /// ([`crate::io::tiff::encode::codec_state_bytes`] at the level used).
    pub fn encoder_state_bytes(&self) -> usize {
        crate::io::tiff::encode::TileEncoding {
            codec: self.compression,
            level: self.level,
            predictor: crate::io::tiff::Predictor::None,
        }
        .state_bytes()
    }

    /// Checks the level against the codec and the tile side.
    pub fn validate(&self) -> Result<()> {
        let invalid = |name, message: String| Err(Error::InvalidParameter { name, message });
        if let Some(level) = self.level {
            match self.compression.levels() {
                None => {
                    return invalid(
                        "level",
                        format!(
                            "{level}; --compress {} has no compression level",
                            self.compression
                        ),
                    )
                }
                Some(r) if !r.contains(&level) => {
                    return invalid(
                        "level",
                        format!(
                            "{level}; it must be between {} and {} for --compress {}",
                            r.start(),
                            r.end(),
                            self.compression
                        ),
                    )
                }
                Some(_) => {}
            }
        }
        if !COG_BLOCK_SIZES.contains(&self.block_size) {
            let sizes: Vec<String> = COG_BLOCK_SIZES.iter().map(|s| s.to_string()).collect();
            return invalid(
                "blocksize",
                format!(
                    "{}; it must be one of {}",
                    self.block_size,
                    sizes.join(", ")
                ),
            );
        }
        Ok(())
    }

    /// The COG driver's creation options for these settings (and BigTIFF when needed), on
    /// every core.
    pub fn gdal_options(&self) -> Vec<String> {
        self.options_with("NUM_THREADS=ALL_CPUS".into())
    }

    /// [`Self::gdal_options`] with at most `threads` threads encoding.
    pub fn gdal_options_on(&self, threads: usize) -> Vec<String> {
        self.options_with(format!("NUM_THREADS={}", threads.max(1)))
    }

    fn options_with(&self, num_threads: String) -> Vec<String> {
        let mut opts = vec![
            format!("COMPRESS={}", self.compression.gdal_name()),
            format!("BLOCKSIZE={}", self.block_size),
            format!("RESAMPLING={}", self.resampling.gdal_name()),
            format!(
                "OVERVIEWS={}",
                match self.overviews {
                    Overviews::Auto => "AUTO",
                    Overviews::None => "NONE",
                }
            ),
            "BIGTIFF=IF_SAFER".into(),
            num_threads,
        ];
        if self.compression != Compression::None {
            opts.push("PREDICTOR=YES".into());
        }
        if let Some(level) = self.level {
            opts.push(format!("LEVEL={level}"));
        }
        opts
    }
}

/// What made an output, as its GDAL metadata records it (default domain, visible in
/// `gdalinfo`): `TERRAIN_AO_PRODUCT` (`ao`, `hillshade`, `recipe`), `TERRAIN_AO_PARAMS` (the
/// product's canonical parameters as the render's manifest records them, on one line: a TOML
/// inline table), `TERRAIN_AO_INPUT` (how the DEM was read: its band, the z-factor applied
/// to its elevations, GDAL's open options; a TOML inline table) and `TERRAIN_AO_VERSION`
/// (the tool's version).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Provenance {
    /// The product's name.
    pub product: String,
    /// Its canonical parameters, one line.
    pub params: String,
    /// How the DEM was read, one line.
    pub input: String,
    /// The tool version.
    pub version: String,
}

impl Provenance {
    /// The provenance of a render of `canonical` (the product table of a manifest, one key
    /// naming the product: [`crate::products::Product::canonical_params`]) from a DEM read
    /// as `input` says (band, z-factor, open options) by `version`.
    pub fn new(canonical: &toml::Table, input: &toml::Table, version: &str) -> Self {
        let (product, params) = match canonical.iter().next() {
            Some((name, value)) if canonical.len() == 1 => {
                (name.to_ascii_lowercase(), one_line(value))
            }
            _ => (
                String::new(),
                one_line(&toml::Value::Table(canonical.clone())),
            ),
        };
        Self {
            product,
            params,
            input: one_line(&toml::Value::Table(input.clone())),
            version: version.to_string(),
        }
    }

    /// The metadata items, in order.
    pub fn items(&self) -> [(&'static str, &str); 4] {
        [
            ("TERRAIN_AO_PRODUCT", &self.product),
            ("TERRAIN_AO_PARAMS", &self.params),
            ("TERRAIN_AO_INPUT", &self.input),
            ("TERRAIN_AO_VERSION", &self.version),
        ]
    }
}

/// A TOML value on one line: inline tables and arrays, strings as basic strings with their
/// line breaks escaped (`toml` would write a multi-line string), the rest as `toml` writes
/// it. It parses back to the same value.
fn one_line(value: &toml::Value) -> String {
    use std::fmt::Write;
    fn quoted(s: &str) -> String {
        let mut out = String::with_capacity(s.len() + 2);
        out.push('"');
        for c in s.chars() {
            match c {
                '"' => out.push_str("\\\""),
                '\\' => out.push_str("\\\\"),
                '\n' => out.push_str("\\n"),
                '\r' => out.push_str("\\r"),
                '\t' => out.push_str("\\t"),
                c if c.is_control() => {
                    let _ = write!(out, "\\u{:04X}", c as u32);
                }
                c => out.push(c),
            }
        }
        out.push('"');
        out
    }
    fn key(k: &str) -> String {
        let bare = !k.is_empty()
            && k.chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
        if bare {
            k.to_string()
        } else {
            quoted(k)
        }
    }
    match value {
        toml::Value::String(s) => quoted(s),
        toml::Value::Array(items) => {
            let items: Vec<String> = items.iter().map(one_line).collect();
            format!("[{}]", items.join(", "))
        }
        toml::Value::Table(t) if t.is_empty() => "{}".into(),
        toml::Value::Table(t) => {
            let items: Vec<String> = t
                .iter()
                .map(|(k, v)| format!("{} = {}", key(k), one_line(v)))
                .collect();
            format!("{{ {} }}", items.join(", "))
        }
        other => other.to_string(),
    }
}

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
    /// The COG's creation options.
    pub cog: CogOptions,
    /// Storage of the staging file.
    pub staging: StagingCodec,
    /// What made it, for the output's metadata.
    pub provenance: Provenance,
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

/// Quantises A to `max(1, round(max clamp(A, 0, 1)))` (half away from zero); NaN (nodata)
/// gives 0, the output's nodata value, which no valid cell takes.
///
/// The product is taken in f64, where `max A` is exact (at most 24 + 16 significant bits), so
/// a value like 0.9 * 255 = 229.4999... never rounds up. The rounding is `trunc(max A + 0.5)`
/// rather than `f64::round` (on baseline x86-64 a libm call per cell, which dominated the
/// cost of encoding a tile): adding 0.5 to the exact product is itself exact unless the
/// product is tiny (far below 0.5), where both give 0, so the two agree for every f32 (checked
/// for all 2^32 once; the tests check every f32 near each rounding boundary and a sweep of the
/// rest). The truncation is the conversion to an integer (the sum is positive and below
/// 2^31), unchecked; the floor of 1 and the NaN select are branch-free. All of it vectorises
/// with AVX2 ([`quantise_into`]; baseline x86-64 keeps it scalar).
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
    let v = unsafe { q.to_int_unchecked::<i32>() }.max(1);
    if a.is_nan() {
        0
    } else {
        v
    }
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

    /// The definition: `max(1, round(max clamp(a, 0, 1)))` with `f64::round`, NaN (nodata)
    /// to 0.
    fn reference(a: f32, max: f64) -> i64 {
        if a.is_nan() {
            0
        } else {
            ((a.clamp(0.0, 1.0) as f64 * max).round() as i64).max(1)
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
        for name in Overviews::NAMES {
            assert_eq!(name.parse::<Overviews>().unwrap().name(), *name);
        }
        for name in Resampling::NAMES {
            assert_eq!(name.parse::<Resampling>().unwrap().name(), *name);
        }
        let e = "jpeg".parse::<Compression>().unwrap_err().to_string();
        assert!(e.starts_with("invalid parameter --compress: "), "{e}");
    }

    #[test]
    fn valid_cells_never_take_the_nodata_value() {
        for a in [0.0, -0.0, -1.0, 1e-30, 1.0 / 600.0, f32::NEG_INFINITY] {
            assert_eq!(quantise_u8(a), 1, "u8 of {a:e}");
        }
        for a in [0.0, 1e-30, 1.0 / 200_000.0] {
            assert_eq!(quantise_u16(a), 1, "u16 of {a:e}");
        }
        assert_eq!((quantise_u8(2.0 / 255.0), quantise_u8(1.0)), (2, 255));
        assert_eq!(quantise_u16(1.0), 65535);
        for nan in [f32::NAN, f32::from_bits(0xffc0_0001)] {
            assert_eq!((quantise_u8(nan), quantise_u16(nan)), (0, 0));
        }
        // Every back-end: 0 only at NaN.
        let a: Vec<f32> = (0..4099)
            .map(|i| {
                if i % 7 == 3 {
                    f32::NAN
                } else {
                    i as f32 / 4098.0 - 0.25
                }
            })
            .collect();
        for backend in Backend::available() {
            let mut v8 = vec![9u8; a.len()];
            let mut v16 = vec![9u16; a.len()];
            quantise_into_on(backend, &a, &mut v8);
            quantise_into_on(backend, &a, &mut v16);
            for (i, &x) in a.iter().enumerate() {
                assert_eq!(v8[i] == 0, x.is_nan(), "u8 {x} on {backend:?}");
                assert_eq!(v16[i] == 0, x.is_nan(), "u16 {x} on {backend:?}");
            }
        }
    }

    #[test]
    fn cog_options_are_checked_per_codec() {
        let ok = CogOptions::default();
        assert!(ok.validate().is_ok());
        let with = |compression, level| CogOptions {
            compression,
            level,
            ..ok
        };
        for (c, lo, hi) in [(Compression::Deflate, 1, 12), (Compression::Zstd, 1, 22)] {
            assert!(with(c, Some(lo)).validate().is_ok());
            assert!(with(c, Some(hi)).validate().is_ok());
            for bad in [0, hi + 1, u32::MAX] {
                let e = with(c, Some(bad)).validate().unwrap_err().to_string();
                assert_eq!(
                    e,
                    format!(
                        "invalid parameter --level: {bad}; it must be between {lo} and {hi} \
                         for --compress {c}"
                    )
                );
            }
        }
        for c in [Compression::Lzw, Compression::None] {
            assert!(with(c, None).validate().is_ok());
            let e = with(c, Some(1)).validate().unwrap_err().to_string();
            assert_eq!(
                e,
                format!("invalid parameter --level: 1; --compress {c} has no compression level")
            );
        }
        for &b in COG_BLOCK_SIZES {
            assert!(CogOptions {
                block_size: b,
                ..ok
            }
            .validate()
            .is_ok());
        }
        for b in [0, 128, 300, 2048, usize::MAX] {
            let e = CogOptions {
                block_size: b,
                ..ok
            }
            .validate()
            .unwrap_err()
            .to_string();
            assert_eq!(
                e,
                format!("invalid parameter --blocksize: {b}; it must be one of 256, 512, 1024")
            );
        }
    }

    #[test]
    fn provenance_is_the_manifests_product_on_one_line() {
        let mut params = toml::Table::new();
        params.insert("radius_cells".into(), toml::Value::Float(30.0));
        params.insert("rays".into(), toml::Value::Integer(20));
        params.insert(
            "note \"x\"".into(),
            toml::Value::String("a\nb\t\"c\" \\ \u{1}".into()),
        );
        params.insert("empty".into(), toml::Value::Table(toml::Table::new()));
        let mut inner = toml::Table::new();
        inner.insert("params".into(), toml::Value::Table(params.clone()));
        inner.insert(
            "layers".into(),
            toml::Value::Array(vec![toml::Value::Table(params)]),
        );
        let mut product = toml::Table::new();
        product.insert("Ao".into(), toml::Value::Table(inner.clone()));
        let mut input = toml::Table::new();
        input.insert("zfactor".into(), toml::Value::Float(5.0));
        let p = Provenance::new(&product, &input, "9.9.9");
        assert_eq!(p.product, "ao");
        assert_eq!(p.input, "{ zfactor = 5.0 }");
        assert_eq!(p.version, "9.9.9");
        assert!(!p.params.contains('\n'), "{}", p.params);
        // It parses back to the manifest's table.
        let back: toml::Table = toml::from_str(&format!("x = {}", p.params)).unwrap();
        assert_eq!(back["x"], toml::Value::Table(inner));
    }
}
