//! One tile's samples to the bytes a TIFF stores for it: the predictor over each row, then
//! the codec. Pure: no state is shared between calls, so every worker thread may encode its
//! own tiles at once.
//!
//! Byte order is little-endian (the writer's files are `II`). The predictors are libtiff's,
//! which is what GDAL reads and writes:
//! - **Horizontal (2)**, for u8/u16: within each row, each sample minus the same band's sample
//!   of the pixel to its left (wrapping), the first pixel kept.
//! - **Floating point (3)**, for f32: each row's samples are split into byte planes, most
//!   significant byte first (plane 0 holds byte 3 of every sample of the row, in order), then
//!   each byte minus the byte `bands` places before it (wrapping).
//!
//! Codecs: DEFLATE through libdeflate with the zlib wrapper (GDAL 3.6 itself compresses DEFLATE
//! tiles with libdeflate, so sizes match), ZSTD through the system libzstd, streamed as
//! libtiff does, LZW through
//! `weezl` in TIFF's flavour (MSB-first codes, the early change of code size libtiff uses).

use super::{Compression, Predictor, SampleType};
use crate::error::{Error, Result};

/// A tile's samples, row-major and pixel-interleaved, `tile * tile * bands` of them.
#[derive(Debug, Clone, Copy)]
#[non_exhaustive]
pub enum Samples<'a> {
    /// Unsigned 8-bit samples.
    U8(&'a [u8]),
    /// Unsigned 16-bit samples.
    U16(&'a [u16]),
    /// 32-bit float samples.
    F32(&'a [f32]),
}

impl Samples<'_> {
    /// The sample type.
    pub fn sample_type(&self) -> SampleType {
        match self {
            Samples::U8(_) => SampleType::U8,
            Samples::U16(_) => SampleType::U16,
            Samples::F32(_) => SampleType::F32,
        }
    }

    /// The number of samples.
    pub fn len(&self) -> usize {
        match self {
            Samples::U8(s) => s.len(),
            Samples::U16(s) => s.len(),
            Samples::F32(s) => s.len(),
        }
    }

    /// Whether there are no samples.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// How tiles are encoded: codec, level and predictor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TileEncoding {
    /// The codec.
    pub codec: Compression,
    /// The codec's level; `None` is GDAL's default for the codec ([`Compression::levels`]). Must be
    /// `None` for a codec without levels.
    pub level: Option<u32>,
    /// The predictor; must be [`Predictor::None`] without compression, and match the sample
    /// type otherwise (horizontal for integers, floating point for f32) or be `None`.
    pub predictor: Predictor,
}

impl Default for TileEncoding {
    /// DEFLATE at GDAL's default level, without a predictor.
    fn default() -> Self {
        Self {
            codec: Compression::Deflate,
            level: None,
            predictor: Predictor::None,
        }
    }
}

impl TileEncoding {
    /// `codec` at its default level with GDAL's predictor for `sample_type` (none when
    /// uncompressed), as GDAL's COG driver writes with `PREDICTOR=YES`.
    pub fn gdal(codec: Compression, sample_type: SampleType) -> Self {
        let predictor = match codec {
            Compression::None => Predictor::None,
            _ => sample_type.gdal_predictor(),
        };
        Self {
            codec,
            level: None,
            predictor,
        }
    }

    /// The level used: the given one or the codec's default (0 for codecs without levels).
    pub fn effective_level(&self) -> u32 {
        self.level.or(self.codec.default_level()).unwrap_or(0)
    }

    /// Bytes one encode holds besides the tile's bytes (see [`codec_state_bytes`]).
    pub fn state_bytes(&self) -> usize {
        codec_state_bytes(self.codec, self.effective_level())
    }

    /// Checks the level against the codec and the predictor against the codec and
    /// `sample_type`.
    pub fn validate(&self, sample_type: SampleType) -> Result<()> {
        match (self.codec.levels(), self.level) {
            (_, None) => {}
            (Some(range), Some(l)) if range.contains(&l) => {}
            (Some(range), Some(l)) => {
                return Err(Error::InvalidParameter {
                    name: "level",
                    message: format!(
                        "{l} is out of range for {}: {}..={}",
                        self.codec,
                        range.start(),
                        range.end()
                    ),
                })
            }
            (None, Some(l)) => {
                return Err(Error::InvalidParameter {
                    name: "level",
                    message: format!("{l}: {} takes no level", self.codec),
                })
            }
        }
        let fits = match self.predictor {
            Predictor::None => true,
            Predictor::Horizontal => sample_type != SampleType::F32,
            Predictor::FloatingPoint => sample_type == SampleType::F32,
        };
        if !fits || (self.codec == Compression::None && self.predictor != Predictor::None) {
            return Err(Error::InvalidParameter {
                name: "predictor",
                message: format!(
                    "predictor {} does not go with {} samples compressed with {}",
                    self.predictor.tiff_code(),
                    sample_type,
                    self.codec
                ),
            });
        }
        Ok(())
    }
}

/// The most bytes one encode with `codec` at `level` holds besides the tile's own bytes
/// (its predicted copy and its output): the codec's working memory, which every thread that
/// encodes holds at once, so the memory plans count it per encoding thread. ZSTD's grows
/// with the level (a window and match tables sized for an input of unknown size, as libtiff
/// streams it; from tens of KiB at level 1 to hundreds of MiB at 22): libzstd's own
/// estimate for a stream at that level. libdeflate's compressor is a fixed table per level
/// class, larger for the near-optimal parser of levels 10 to 12; LZW's dictionary is small.
pub fn codec_state_bytes(codec: Compression, level: u32) -> usize {
    match codec {
        Compression::None => 0,
        Compression::Deflate if level >= 10 => 8 << 20,
        Compression::Deflate => 1 << 20,
        Compression::Lzw => 256 << 10,
        Compression::Zstd => {
            // Within zstd's levels: the estimate takes the largest over every level up to
            // the one given, one at a time (a level near i32::MAX would take minutes).
            let max = zstd::zstd_safe::max_c_level();
            let level = i32::try_from(level).unwrap_or(max).clamp(1, max);
            // SAFETY: ZSTD_estimateCStreamSize only computes a size from the level; it
            // reads and writes no memory of ours.
            let zstd = unsafe { zstd::zstd_safe::zstd_sys::ZSTD_estimateCStreamSize(level) };
            // The stream encoder's own in and out buffers.
            zstd.saturating_add(256 << 10)
        }
    }
}

/// Encodes one full tile: `samples` holds `tile * tile * bands` samples, row-major and
/// pixel-interleaved. Returns the bytes to store (what TileByteCounts counts).
pub fn encode_tile(
    samples: Samples<'_>,
    tile: usize,
    bands: usize,
    encoding: &TileEncoding,
) -> Result<Vec<u8>> {
    encoding.validate(samples.sample_type())?;
    let expected = tile
        .checked_mul(tile)
        .and_then(|n| n.checked_mul(bands))
        .filter(|_| bands > 0)
        .ok_or_else(|| Error::InvalidParameter {
            name: "blocksize",
            message: format!("a tile of {tile} x {tile} x {bands} samples is too large"),
        })?;
    if samples.len() != expected {
        return Err(Error::InvalidParameter {
            name: "blocksize",
            message: format!(
                "a {tile} x {tile} tile of {bands} band(s) has {expected} samples, not {}",
                samples.len()
            ),
        });
    }
    let row = tile * bands;
    let raw = predicted_bytes(samples, row, bands, encoding.predictor);
    compress(raw, encoding)
}

/// The little-endian bytes of `samples` with `predictor` applied to each row of `row`
/// samples.
fn predicted_bytes(
    samples: Samples<'_>,
    row: usize,
    bands: usize,
    predictor: Predictor,
) -> Vec<u8> {
    match (samples, predictor) {
        (Samples::U8(s), Predictor::Horizontal) => {
            let mut out = s.to_vec();
            for r in out.chunks_exact_mut(row) {
                for i in (bands..r.len()).rev() {
                    r[i] = r[i].wrapping_sub(r[i - bands]);
                }
            }
            out
        }
        (Samples::U8(s), _) => s.to_vec(),
        (Samples::U16(s), p) => {
            let mut out = Vec::with_capacity(s.len() * 2);
            for r in s.chunks_exact(row) {
                for (i, &v) in r.iter().enumerate() {
                    let d = if p == Predictor::Horizontal && i >= bands {
                        v.wrapping_sub(r[i - bands])
                    } else {
                        v
                    };
                    out.extend_from_slice(&d.to_le_bytes());
                }
            }
            out
        }
        (Samples::F32(s), Predictor::FloatingPoint) => {
            let mut out = vec![0u8; s.len() * 4];
            for (r, o) in s.chunks_exact(row).zip(out.chunks_exact_mut(row * 4)) {
                // Byte planes, most significant first.
                for (c, v) in r.iter().enumerate() {
                    let b = v.to_le_bytes();
                    for (k, &byte) in b.iter().enumerate() {
                        o[(3 - k) * row + c] = byte;
                    }
                }
                for i in (bands..o.len()).rev() {
                    o[i] = o[i].wrapping_sub(o[i - bands]);
                }
            }
            out
        }
        (Samples::F32(s), _) => s.iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
}

/// Compresses `raw` with the codec of `encoding`.
fn compress(raw: Vec<u8>, encoding: &TileEncoding) -> Result<Vec<u8>> {
    let level = encoding.effective_level();
    match encoding.codec {
        Compression::None => Ok(raw),
        Compression::Deflate => {
            let lvl = libdeflater::CompressionLvl::new(level as i32).map_err(|_| {
                Error::InvalidParameter {
                    name: "level",
                    message: format!("{level} is not a DEFLATE level"),
                }
            })?;
            let mut c = libdeflater::Compressor::new(lvl);
            let mut out = vec![0u8; c.zlib_compress_bound(raw.len())];
            let n = c
                .zlib_compress(&raw, &mut out)
                .map_err(|e| encode_failed("DEFLATE", &e))?;
            out.truncate(n);
            Ok(out)
        }
        // Streamed without a pledged size, as libtiff (so GDAL) compresses: zstd then picks
        // its parameters for an unknown size, not the small-input table a known 256 KiB tile
        // would select, which compresses AO tiles worse at the default level.
        Compression::Zstd => zstd::stream::encode_all(raw.as_slice(), level as i32)
            .map_err(|e| encode_failed("ZSTD", &e)),
        Compression::Lzw => weezl::encode::Encoder::with_tiff_size_switch(weezl::BitOrder::Msb, 8)
            .encode(&raw)
            .map_err(|e| encode_failed("LZW", &e)),
    }
}

/// A codec that refused its input (not expected with a checked level and a bounded buffer).
fn encode_failed(codec: &str, e: &dyn std::fmt::Display) -> Error {
    Error::InvalidParameter {
        name: "compress",
        message: format!("{codec} encoding of a tile failed: {e}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_codecs_state_grows_with_zstds_level_and_covers_an_encode() {
        let zstd = |l| codec_state_bytes(Compression::Zstd, l);
        for l in 1..22 {
            assert!(zstd(l) <= zstd(l + 1), "level {l}");
        }
        // libzstd sizes a stream of unknown size: a window and tables of MiBs at the default
        // level, hundreds of MiB at the top one.
        assert!(zstd(9) > 4 << 20 && zstd(9) < 64 << 20, "{}", zstd(9));
        assert!(zstd(22) > 256 << 20, "{}", zstd(22));
        assert_eq!(codec_state_bytes(Compression::None, 0), 0);
        assert!(
            codec_state_bytes(Compression::Deflate, 12)
                > codec_state_bytes(Compression::Deflate, 6)
        );
        // A level beyond zstd's is taken as its highest, not wrapped into a negative one.
        assert_eq!(zstd(u32::MAX), zstd(22));
    }

    #[test]
    fn horizontal_predictor_differences_each_band() {
        // Two bands, a row of 3 pixels (tile 3 is only for this arithmetic check).
        let s = [10u8, 200, 12, 190, 11, 195];
        let b = predicted_bytes(Samples::U8(&s), 6, 2, Predictor::Horizontal);
        assert_eq!(b, vec![10, 200, 2, 246, 255, 5]);
    }

    #[test]
    fn float_predictor_is_byte_planes_then_differences() {
        let s = [1.0f32, 2.0];
        let b = predicted_bytes(Samples::F32(&s), 2, 1, Predictor::FloatingPoint);
        // 1.0 = 3f800000, 2.0 = 40000000: planes [3f 40] [80 00] [00 00] [00 00], then
        // differences along the whole row.
        let planes = [0x3fu8, 0x40, 0x80, 0x00, 0, 0, 0, 0];
        let mut want = planes;
        for i in (1..8).rev() {
            want[i] = want[i].wrapping_sub(want[i - 1]);
        }
        assert_eq!(b, want.to_vec());
    }

    #[test]
    fn bad_size_level_and_predictor_are_refused() {
        let s = vec![0u8; 256 * 256];
        let e = TileEncoding::gdal(Compression::Deflate, SampleType::U8);
        assert!(encode_tile(Samples::U8(&s), 256, 2, &e).is_err());
        let bad = TileEncoding {
            level: Some(13),
            ..e
        };
        assert!(encode_tile(Samples::U8(&s), 256, 1, &bad).is_err());
        let lzw = TileEncoding {
            codec: Compression::Lzw,
            level: Some(3),
            ..e
        };
        assert!(encode_tile(Samples::U8(&s), 256, 1, &lzw).is_err());
        let float_pred = TileEncoding {
            predictor: Predictor::FloatingPoint,
            ..e
        };
        assert!(encode_tile(Samples::U8(&s), 256, 1, &float_pred).is_err());
        assert!(encode_tile(Samples::U8(&s), 256, 1, &e).is_ok());
    }
}
