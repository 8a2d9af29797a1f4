//! The bytes a TIFF stores for one tile back to its samples: the exact inverse of
//! [`super::encode::encode_tile`] (codec, then the predictor undone over each row), for the
//! resume and the shard assembly, which must sometimes read a stored tile as samples (to
//! rebuild the overview pyramid's state, to merge the parts of a tile split between shards).
//! It also reads what GDAL 3.6 writes for the same codecs and predictors (checked against GDAL
//! in `tests/tiff_decode.rs`). Pure: no state is shared between calls (beyond a per-thread
//! codec context, reset by each call), so every worker thread may decode its own tiles at once.
//!
//! Conventions are [`super::encode`]'s: a tile is `tile * tile * bands` samples, row-major and
//! pixel-interleaved, little-endian (`II` files), always full size. The predictors are
//! libtiff's: horizontal (2) adds, within each row, the same band's sample of the pixel to the
//! left (wrapping); floating point (3) adds back each byte `bands` places before it over the
//! whole row (wrapping), then gathers the byte planes, most significant first.
//!
//! Codecs: DEFLATE through libdeflate (zlib wrapper, its Adler-32 checked), ZSTD through the
//! system libzstd (one or more frames), LZW through `weezl` in TIFF's flavour (MSB-first codes,
//! libtiff's early change of code size; a stream that fills the tile but lacks the end code is
//! accepted, as libtiff accepts it). Each decodes into a buffer of the size the tile must
//! have, so a stream that would produce more is refused as soon as it overflows, one that
//! produces less is refused at its end: a tile is either decoded whole or an error, never
//! short, never padded. A corruption that a codec without a checksum cannot see (NONE, LZW,
//! ZSTD frames without a checksum) decodes to other values of the right size, as it would in
//! GDAL. The level of a [`TileEncoding`] plays no part in decoding and is not checked. A
//! sparse tile (byte count 0 in the file) is the caller's to fill; here it is an error.
//!
//! Shapes: a tile is one of [`COG_BLOCK_SIZES`] pixels square, of 1 to [`MAX_BANDS`] samples
//! per pixel; anything else is refused before the output (allocated before the stream is read)
//! is. Memory per call: the output, plus one scratch buffer of the decoded bytes for u16 and
//! f32.

use std::cell::RefCell;

use zstd::zstd_safe;

use super::encode::{Samples, TileEncoding};
use super::overview::Sample;
use super::{Compression, Predictor, SampleType, COG_BLOCK_SIZES};

/// The most samples per pixel a tile may have (RGBA).
pub const MAX_BANDS: usize = 4;

/// A decoded tile: `tile * tile * bands` samples, row-major, pixel-interleaved.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum TileSamples {
    /// Unsigned 8-bit samples.
    U8(Vec<u8>),
    /// Unsigned 16-bit samples.
    U16(Vec<u16>),
    /// 32-bit float samples.
    F32(Vec<f32>),
}

impl TileSamples {
    /// The sample type.
    pub fn sample_type(&self) -> SampleType {
        match self {
            TileSamples::U8(_) => SampleType::U8,
            TileSamples::U16(_) => SampleType::U16,
            TileSamples::F32(_) => SampleType::F32,
        }
    }

    /// The samples as [`super::encode::encode_tile`] takes them.
    pub fn as_samples(&self) -> Samples<'_> {
        match self {
            TileSamples::U8(s) => Samples::U8(s),
            TileSamples::U16(s) => Samples::U16(s),
            TileSamples::F32(s) => Samples::F32(s),
        }
    }

    /// The number of samples.
    pub fn len(&self) -> usize {
        self.as_samples().len()
    }

    /// Whether there are no samples.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Why a stored tile could not be decoded.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DecodeError {
    /// The tile size is not one of [`COG_BLOCK_SIZES`] or the band count not `1..=MAX_BANDS`.
    #[error("cannot decode a {tile} x {tile} tile of {bands} band(s) of {sample_type}: tiles are 256, 512 or 1024 pixels of 1 to 4 bands")]
    TileSize {
        /// The tile size (pixels).
        tile: usize,
        /// Samples per pixel.
        bands: usize,
        /// The sample type.
        sample_type: SampleType,
    },
    /// The predictor does not go with the sample type or the codec.
    #[error(
        "predictor {predictor} does not go with {sample_type} samples compressed with {codec}"
    )]
    Predictor {
        /// The TIFF Predictor tag value.
        predictor: u16,
        /// The sample type.
        sample_type: SampleType,
        /// The codec.
        codec: Compression,
    },
    /// The codec refused the stream: truncated, garbled or failing its checksum.
    #[error("{codec} tile of {stored} stored bytes does not decode to the {expected} bytes of the tile: {message}")]
    Stream {
        /// The codec.
        codec: Compression,
        /// The stored (compressed) length.
        stored: usize,
        /// The decoded length the tile must have.
        expected: usize,
        /// The codec's message.
        message: String,
    },
    /// The stream decodes cleanly, but not to the tile's length.
    #[error("{codec} tile of {stored} stored bytes decodes to {decoded} bytes, not the {expected} of the tile")]
    Length {
        /// The codec.
        codec: Compression,
        /// The stored (compressed) length.
        stored: usize,
        /// The decoded length the tile must have.
        expected: usize,
        /// What the stream decoded to.
        decoded: usize,
    },
    /// The stream goes on after the tile is full (the codec stops at the overflow).
    #[error("{codec} tile of {stored} stored bytes decodes to more than the {expected} bytes of the tile")]
    Overflow {
        /// The codec.
        codec: Compression,
        /// The stored (compressed) length.
        stored: usize,
        /// The decoded length the tile must have.
        expected: usize,
    },
}

/// Decodes one stored tile of `tile * tile * bands` samples of `sample_type`, encoded with
/// `encoding` (its codec and predictor; the level is not needed). `tile` is one of
/// [`COG_BLOCK_SIZES`], `bands` 1 to [`MAX_BANDS`].
pub fn decode_tile(
    bytes: &[u8],
    sample_type: SampleType,
    tile: usize,
    bands: usize,
    encoding: &TileEncoding,
) -> std::result::Result<TileSamples, DecodeError> {
    Ok(match sample_type {
        SampleType::U8 => TileSamples::U8(decode_u8(bytes, tile, bands, encoding)?),
        SampleType::U16 => TileSamples::U16(decode_u16(bytes, tile, bands, encoding)?),
        SampleType::F32 => TileSamples::F32(decode_f32(bytes, tile, bands, encoding)?),
    })
}

/// [`decode_tile`] for the overview pyramid's sample types: the samples as `T`.
pub fn decode_tile_as<T: Sample>(
    bytes: &[u8],
    tile: usize,
    bands: usize,
    encoding: &TileEncoding,
) -> std::result::Result<Vec<T>, DecodeError> {
    T::decode_tile(bytes, tile, bands, encoding)
}

/// The checked shape of a tile to decode: samples per row and in all.
struct Shape {
    row: usize,
    samples: usize,
    bands: usize,
}

/// Checks the sample count and the predictor against the sample type and the codec.
fn shape(
    sample_type: SampleType,
    tile: usize,
    bands: usize,
    encoding: &TileEncoding,
) -> std::result::Result<Shape, DecodeError> {
    let size_error = || DecodeError::TileSize {
        tile,
        bands,
        sample_type,
    };
    // The output's tile sizes and band counts only: the decoded size is allocated before the
    // stream is read, so a caller's wrong shape must not turn into a huge allocation.
    if !COG_BLOCK_SIZES.contains(&tile) || !(1..=MAX_BANDS).contains(&bands) {
        return Err(size_error());
    }
    let row = tile * bands;
    let samples = row * tile;
    let fits = match encoding.predictor {
        Predictor::None => true,
        Predictor::Horizontal => sample_type != SampleType::F32,
        Predictor::FloatingPoint => sample_type == SampleType::F32,
    };
    if !fits || (encoding.codec == Compression::None && encoding.predictor != Predictor::None) {
        return Err(DecodeError::Predictor {
            predictor: encoding.predictor.tiff_code(),
            sample_type,
            codec: encoding.codec,
        });
    }
    Ok(Shape {
        row,
        samples,
        bands,
    })
}

/// Decodes a u8 tile: straight into the output, the predictor undone in place.
pub(crate) fn decode_u8(
    bytes: &[u8],
    tile: usize,
    bands: usize,
    encoding: &TileEncoding,
) -> std::result::Result<Vec<u8>, DecodeError> {
    let s = shape(SampleType::U8, tile, bands, encoding)?;
    let mut out = vec![0u8; s.samples];
    decompress_into(bytes, encoding.codec, &mut out)?;
    if encoding.predictor == Predictor::Horizontal {
        undo_horizontal(&mut out, s.row, s.bands, u8::wrapping_add);
    }
    Ok(out)
}

/// Undoes the horizontal predictor in `rows` (rows of `row` samples of `bands` each): a
/// running sum per band along each row (`add`: the samples' wrapping addition).
fn undo_horizontal<T: Copy>(rows: &mut [T], row: usize, bands: usize, add: fn(T, T) -> T) {
    for r in rows.chunks_exact_mut(row) {
        if bands == 1 {
            // One running sum, without an index per sample.
            if let Some((first, rest)) = r.split_first_mut() {
                let mut acc = *first;
                for v in rest {
                    acc = add(acc, *v);
                    *v = acc;
                }
            }
        } else {
            for i in bands..r.len() {
                r[i] = add(r[i], r[i - bands]);
            }
        }
    }
}

/// Decodes a u16 tile: the little-endian bytes (the input itself when uncompressed) to
/// samples, the predictor undone on the way.
pub(crate) fn decode_u16(
    bytes: &[u8],
    tile: usize,
    bands: usize,
    encoding: &TileEncoding,
) -> std::result::Result<Vec<u16>, DecodeError> {
    let s = shape(SampleType::U16, tile, bands, encoding)?;
    let scratch;
    let raw = match encoding.codec {
        Compression::None => exact(bytes, s.samples * 2)?,
        codec => {
            let mut buf = vec![0u8; s.samples * 2];
            decompress_into(bytes, codec, &mut buf)?;
            scratch = buf;
            &scratch[..]
        }
    };
    let mut out: Vec<u16> = raw
        .chunks_exact(2)
        .map(|b| u16::from_le_bytes([b[0], b[1]]))
        .collect();
    if encoding.predictor == Predictor::Horizontal {
        undo_horizontal(&mut out, s.row, s.bands, u16::wrapping_add);
    }
    Ok(out)
}

/// Decodes an f32 tile: with the floating-point predictor, the byte differences are undone
/// in the scratch buffer and each sample gathered from the row's four byte planes.
pub(crate) fn decode_f32(
    bytes: &[u8],
    tile: usize,
    bands: usize,
    encoding: &TileEncoding,
) -> std::result::Result<Vec<f32>, DecodeError> {
    let s = shape(SampleType::F32, tile, bands, encoding)?;
    let n = s.samples * 4;
    if encoding.codec == Compression::None {
        // No predictor goes with no compression (checked in `shape`).
        let raw = exact(bytes, n)?;
        return Ok(raw
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect());
    }
    let mut raw = vec![0u8; n];
    decompress_into(bytes, encoding.codec, &mut raw)?;
    if encoding.predictor != Predictor::FloatingPoint {
        return Ok(raw
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect());
    }
    let row = s.row;
    let mut out = Vec::with_capacity(s.samples);
    for o in raw.chunks_exact_mut(row * 4) {
        for i in s.bands..o.len() {
            o[i] = o[i].wrapping_add(o[i - s.bands]);
        }
        // Plane 0 holds the most significant byte of every sample of the row.
        let (p3, rest) = o.split_at(row);
        let (p2, rest) = rest.split_at(row);
        let (p1, p0) = rest.split_at(row);
        out.extend(
            p0.iter()
                .zip(p1)
                .zip(p2)
                .zip(p3)
                .map(|(((&b0, &b1), &b2), &b3)| f32::from_le_bytes([b0, b1, b2, b3])),
        );
    }
    Ok(out)
}

/// `bytes` if it is exactly `expected` long (an uncompressed tile).
fn exact(bytes: &[u8], expected: usize) -> std::result::Result<&[u8], DecodeError> {
    if bytes.len() == expected {
        Ok(bytes)
    } else {
        Err(DecodeError::Length {
            codec: Compression::None,
            stored: bytes.len(),
            expected,
            decoded: bytes.len(),
        })
    }
}

thread_local! {
    // Codec contexts are allocated once per worker thread rather than once per tile: a ZSTD
    // context is about 100 KiB, in the order of a small tile's own decoding work. Each call
    // starts from a fresh state (libdeflate keeps none, ZSTD_decompressDCtx resets).
    static DEFLATE: RefCell<Option<libdeflater::Decompressor>> = const { RefCell::new(None) };
    static ZSTD: RefCell<Option<zstd_safe::DCtx<'static>>> = const { RefCell::new(None) };
}

/// Decodes `bytes` with `codec` into `out`, which must come out exactly full.
fn decompress_into(
    bytes: &[u8],
    codec: Compression,
    out: &mut [u8],
) -> std::result::Result<(), DecodeError> {
    let expected = out.len();
    let stored = bytes.len();
    let stream = |message: String| DecodeError::Stream {
        codec,
        stored,
        expected,
        message,
    };
    let length = |decoded: usize| DecodeError::Length {
        codec,
        stored,
        expected,
        decoded,
    };
    let overflow = || DecodeError::Overflow {
        codec,
        stored,
        expected,
    };
    let decoded = match codec {
        Compression::None => {
            exact(bytes, expected)?;
            out.copy_from_slice(bytes);
            expected
        }
        Compression::Deflate => DEFLATE.with(|cell| {
            let mut slot = cell.borrow_mut();
            let d = slot.get_or_insert_with(libdeflater::Decompressor::new);
            match d.zlib_decompress(bytes, out) {
                Ok(n) => Ok(n),
                Err(libdeflater::DecompressionError::InsufficientSpace) => Err(overflow()),
                Err(e) => Err(stream(e.to_string())),
            }
        })?,
        Compression::Zstd => ZSTD.with(|cell| {
            let mut slot = cell.borrow_mut();
            let d = match &mut *slot {
                Some(d) => d,
                None => slot.insert(
                    zstd_safe::DCtx::try_create()
                        .ok_or_else(|| stream("no memory for a ZSTD context".to_string()))?,
                ),
            };
            d.decompress(out, bytes).map_err(|code| {
                // SAFETY: ZSTD_getErrorCode only maps the integer it is given to an enum value.
                let kind = unsafe { zstd_safe::zstd_sys::ZSTD_getErrorCode(code) };
                if kind == zstd_safe::zstd_sys::ZSTD_ErrorCode::ZSTD_error_dstSize_tooSmall {
                    overflow()
                } else {
                    stream(zstd_safe::get_error_name(code).to_string())
                }
            })
        })?,
        Compression::Lzw => lzw_into(bytes, out).map_err(|e| match e {
            LzwFailure::Stream(m) => stream(m),
            LzwFailure::Overflow => overflow(),
        })?,
    };
    if decoded == expected {
        Ok(())
    } else {
        Err(length(decoded))
    }
}

/// How an LZW stream failed: a bad code, or more codes after the tile is full.
enum LzwFailure {
    Stream(String),
    Overflow,
}

/// Decodes TIFF-flavoured LZW into `out`; returns the bytes written.
fn lzw_into(bytes: &[u8], out: &mut [u8]) -> std::result::Result<usize, LzwFailure> {
    let mut d = weezl::decode::Decoder::with_tiff_size_switch(weezl::BitOrder::Msb, 8);
    let mut input = bytes;
    let mut filled = 0;
    loop {
        let r = d.decode_bytes(input, &mut out[filled..]);
        filled += r.consumed_out;
        input = &input[r.consumed_in..];
        match r.status {
            Err(e) => return Err(LzwFailure::Stream(e.to_string())),
            Ok(weezl::LzwStatus::Done) => return Ok(filled),
            // The input is used up without an end code: what was decoded is all there is.
            Ok(weezl::LzwStatus::NoProgress) => return Ok(filled),
            Ok(weezl::LzwStatus::Ok) if filled == out.len() => break,
            Ok(weezl::LzwStatus::Ok) => {
                if r.consumed_in == 0 && r.consumed_out == 0 {
                    return Ok(filled);
                }
            }
        }
    }
    // The tile is full: the stream must end here (end code, or no more codes).
    let mut probe = [0u8; 1];
    loop {
        let r = d.decode_bytes(input, &mut probe);
        input = &input[r.consumed_in..];
        if r.consumed_out > 0 {
            return Err(LzwFailure::Overflow);
        }
        match r.status {
            Err(e) => return Err(LzwFailure::Stream(e.to_string())),
            Ok(weezl::LzwStatus::Done | weezl::LzwStatus::NoProgress) => return Ok(filled),
            Ok(weezl::LzwStatus::Ok) if r.consumed_in == 0 => return Ok(filled),
            Ok(weezl::LzwStatus::Ok) => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::encode::encode_tile;
    use super::*;

    /// xorshift64*: reproducible pseudo-random bytes without a dependency.
    struct Rng(u64);

    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
        }
    }

    /// The shapes of the matrix: sample type and bands.
    const KINDS: [(SampleType, usize); 4] = [
        (SampleType::U8, 1),
        (SampleType::U8, 4),
        (SampleType::U16, 1),
        (SampleType::F32, 1),
    ];

    /// f32 values that a decoder must keep bit for bit.
    fn specials() -> [f32; 12] {
        [
            f32::NAN,
            f32::from_bits(0xffc0_0001), // a negative NaN with a payload
            f32::from_bits(0x7f80_0001), // a signalling NaN
            -0.0,
            0.0,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::from_bits(1), // the smallest subnormal
            -f32::from_bits(0x007f_ffff),
            f32::MIN_POSITIVE,
            f32::MAX,
            f32::MIN,
        ]
    }

    /// A tile of `kind`, random (`smooth` false) or a smooth surface, with f32 specials
    /// scattered in both.
    fn tile_of(kind: (SampleType, usize), tile: usize, smooth: bool, seed: u64) -> TileSamples {
        let (st, bands) = kind;
        let mut rng = Rng(seed | 1);
        let n = tile * tile * bands;
        let surface = |i: usize| {
            let (x, y) = ((i / bands) % tile, (i / bands) / tile);
            let b = i % bands;
            ((x as f64 * 0.03).sin() + (y as f64 * 0.05).cos()) * 0.25 + 0.5 + b as f64 * 0.01
        };
        match st {
            SampleType::U8 => TileSamples::U8(
                (0..n)
                    .map(|i| {
                        if smooth {
                            (surface(i) * 255.0).round() as u8
                        } else {
                            rng.next() as u8
                        }
                    })
                    .collect(),
            ),
            SampleType::U16 => TileSamples::U16(
                (0..n)
                    .map(|i| {
                        if smooth {
                            (surface(i) * 65535.0).round() as u16
                        } else {
                            (rng.next() >> 7) as u16
                        }
                    })
                    .collect(),
            ),
            SampleType::F32 => {
                let sp = specials();
                let mut v: Vec<f32> = (0..n)
                    .map(|i| {
                        if smooth {
                            (surface(i) * 1500.0) as f32
                        } else {
                            f32::from_bits((rng.next() >> 32) as u32)
                        }
                    })
                    .collect();
                for (k, &s) in sp.iter().enumerate() {
                    let at = (rng.next() as usize) % n;
                    v[at] = s;
                    v[(k * 977) % n] = s;
                }
                TileSamples::F32(v)
            }
        }
    }

    /// Bit-for-bit equality (NaN payloads and the sign of zero included).
    fn same(a: &TileSamples, b: &TileSamples) -> bool {
        match (a, b) {
            (TileSamples::F32(x), TileSamples::F32(y)) => {
                x.len() == y.len() && x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits())
            }
            _ => a == b,
        }
    }

    /// Every (codec, level): the default, and an explicit level where the codec has them.
    fn codec_levels() -> Vec<(Compression, Option<u32>)> {
        vec![
            (Compression::None, None),
            (Compression::Deflate, None),
            (Compression::Deflate, Some(1)),
            (Compression::Zstd, None),
            (Compression::Zstd, Some(3)),
            (Compression::Lzw, None),
        ]
    }

    /// Every valid encoding of `st`: each codec and level, with GDAL's predictor and none.
    fn encodings(st: SampleType) -> Vec<TileEncoding> {
        let mut v = Vec::new();
        for (codec, level) in codec_levels() {
            let gdal = TileEncoding {
                level,
                ..TileEncoding::gdal(codec, st)
            };
            v.push(gdal);
            if gdal.predictor != Predictor::None {
                v.push(TileEncoding {
                    predictor: Predictor::None,
                    ..gdal
                });
            }
        }
        v
    }

    #[test]
    fn decode_inverts_encode_for_every_codec_level_type_predictor_and_tile() {
        let mut cases = 0;
        for kind in KINDS {
            for e in encodings(kind.0) {
                for tile in [256, 512] {
                    for smooth in [false, true] {
                        let x = tile_of(kind, tile, smooth, tile as u64 * 31 + cases);
                        let bytes = encode_tile(x.as_samples(), tile, kind.1, &e).unwrap();
                        let y = decode_tile(&bytes, kind.0, tile, kind.1, &e)
                            .unwrap_or_else(|err| panic!("{kind:?} {e:?} {tile}: {err}"));
                        assert_eq!(y.sample_type(), kind.0);
                        assert!(
                            same(&x, &y),
                            "{kind:?} {e:?} tile {tile} smooth {smooth}: not the tile encoded"
                        );
                        cases += 1;
                    }
                }
            }
        }
        // 4 kinds; u8/u16/f32 have 6 (codec, level) x 2 predictors less NONE's one = 11.
        assert_eq!(cases, 4 * 11 * 2 * 2);
    }

    #[test]
    fn decode_tile_as_gives_the_pyramid_types() {
        let e = TileEncoding::gdal(Compression::Zstd, SampleType::U16);
        let x = tile_of((SampleType::U16, 1), 256, true, 7);
        let bytes = encode_tile(x.as_samples(), 256, 1, &e).unwrap();
        let y: Vec<u16> = decode_tile_as(&bytes, 256, 1, &e).unwrap();
        assert_eq!(TileSamples::U16(y), x);
        let e = TileEncoding::gdal(Compression::Lzw, SampleType::F32);
        let x = tile_of((SampleType::F32, 1), 256, false, 8);
        let bytes = encode_tile(x.as_samples(), 256, 1, &e).unwrap();
        let y: Vec<f32> = decode_tile_as(&bytes, 256, 1, &e).unwrap();
        assert!(same(&TileSamples::F32(y), &x));
        let e = TileEncoding::gdal(Compression::Deflate, SampleType::U8);
        let x = tile_of((SampleType::U8, 4), 256, true, 9);
        let bytes = encode_tile(x.as_samples(), 256, 4, &e).unwrap();
        let y: Vec<u8> = decode_tile_as(&bytes, 256, 4, &e).unwrap();
        assert_eq!(TileSamples::U8(y), x);
    }

    /// The stored bytes of a smooth tile of `kind` with GDAL's encoding for `codec`.
    fn stored(kind: (SampleType, usize), codec: Compression) -> (Vec<u8>, TileEncoding) {
        let e = TileEncoding::gdal(codec, kind.0);
        let x = tile_of(kind, 256, true, 11);
        (encode_tile(x.as_samples(), 256, kind.1, &e).unwrap(), e)
    }

    #[test]
    fn truncated_streams_are_errors_for_every_codec() {
        for kind in KINDS {
            for (codec, _) in codec_levels() {
                let (bytes, e) = stored(kind, codec);
                // LZW may lose only its end code to a one-byte cut, which libtiff accepts;
                // three bytes (24 bits) always take part of a data code.
                let cuts = [0, 1, bytes.len() / 2, bytes.len() - 3];
                for cut in cuts {
                    let r = decode_tile(&bytes[..cut], kind.0, 256, kind.1, &e);
                    assert!(
                        r.is_err(),
                        "{kind:?} {codec}: {cut} of {} bytes",
                        bytes.len()
                    );
                }
                if codec != Compression::Lzw {
                    let r = decode_tile(&bytes[..bytes.len() - 1], kind.0, 256, kind.1, &e);
                    assert!(r.is_err(), "{kind:?} {codec}: one byte short");
                }
            }
        }
    }

    #[test]
    fn garbled_streams_are_errors_where_the_codec_can_tell() {
        let kind = (SampleType::F32, 1);
        // DEFLATE checks Adler-32: any changed byte is seen.
        let (bytes, e) = stored(kind, Compression::Deflate);
        for at in [0, 1, bytes.len() / 3, bytes.len() / 2, bytes.len() - 1] {
            let mut b = bytes.clone();
            b[at] ^= 0x5a;
            let r = decode_tile(&b, kind.0, 256, 1, &e);
            assert!(r.is_err(), "DEFLATE with byte {at} changed");
        }
        // ZSTD: a bad magic number, a bad frame header.
        let (bytes, e) = stored(kind, Compression::Zstd);
        for at in [0, 3, 4] {
            let mut b = bytes.clone();
            b[at] ^= 0xff;
            assert!(
                decode_tile(&b, kind.0, 256, 1, &e).is_err(),
                "ZSTD byte {at}"
            );
        }
        // LZW: a first code that is not yet in the table.
        let e = TileEncoding::gdal(Compression::Lzw, kind.0);
        assert!(decode_tile(&[0xff; 64], kind.0, 256, 1, &e).is_err());
        // Random bytes as a stream: never a panic, never a tile of the wrong size.
        let mut rng = Rng(99);
        for (codec, _) in codec_levels() {
            for k in KINDS {
                let e = TileEncoding::gdal(codec, k.0);
                let (bytes, _) = stored(k, codec);
                for _ in 0..40 {
                    let mut b = bytes.clone();
                    for _ in 0..4 {
                        let at = rng.next() as usize % b.len();
                        b[at] = rng.next() as u8;
                    }
                    if let Ok(t) = decode_tile(&b, k.0, 256, k.1, &e) {
                        assert_eq!(t.len(), 256 * 256 * k.1, "{codec} {k:?}");
                    }
                    let junk: Vec<u8> = (0..1000).map(|_| rng.next() as u8).collect();
                    if let Ok(t) = decode_tile(&junk, k.0, 256, k.1, &e) {
                        assert_eq!(t.len(), 256 * 256 * k.1, "{codec} {k:?} junk");
                    }
                }
            }
        }
    }

    #[test]
    fn a_stream_of_another_length_is_an_error() {
        for (codec, _) in codec_levels() {
            let e = TileEncoding::gdal(codec, SampleType::U8);
            let x = tile_of((SampleType::U8, 4), 256, true, 3);
            let bytes = encode_tile(x.as_samples(), 256, 4, &e).unwrap();
            // Too short for a 512 tile, too long for 1, 2 or 3 bands (for NONE, a wrong
            // byte count either way).
            for (tile, bands) in [(512, 4), (256, 1), (256, 2), (256, 3)] {
                let r = decode_tile(&bytes, SampleType::U8, tile, bands, &e);
                let ok = match r {
                    Err(DecodeError::Length { decoded, .. }) => {
                        decoded == 256 * 256 * 4 && (tile == 512 || codec == Compression::None)
                    }
                    Err(DecodeError::Overflow { .. }) => tile == 256 && codec != Compression::None,
                    _ => false,
                };
                assert!(
                    ok,
                    "{codec}: 256 x 256 x 4 read as {tile} x {tile} x {bands}: {r:?}"
                );
            }
            // The same bytes as u16: half the samples per byte.
            let r = decode_tile(
                &bytes,
                SampleType::U16,
                256,
                4,
                &TileEncoding::gdal(codec, SampleType::U16),
            );
            assert!(r.is_err(), "{codec} as u16");
        }
    }

    #[test]
    fn bad_predictors_and_sizes_are_errors() {
        let x = vec![0u8; 256 * 256 * 4];
        let e = TileEncoding::gdal(Compression::Deflate, SampleType::F32);
        let bytes = encode_tile(
            Samples::U8(&x),
            256,
            4,
            &TileEncoding::gdal(Compression::Deflate, SampleType::U8),
        )
        .unwrap();
        let cases = [
            (SampleType::F32, Predictor::Horizontal, Compression::Deflate),
            (
                SampleType::U8,
                Predictor::FloatingPoint,
                Compression::Deflate,
            ),
            (SampleType::U16, Predictor::FloatingPoint, Compression::Zstd),
            (SampleType::U8, Predictor::Horizontal, Compression::None),
            (SampleType::F32, Predictor::FloatingPoint, Compression::None),
        ];
        for (st, predictor, codec) in cases {
            let bad = TileEncoding {
                codec,
                predictor,
                ..e
            };
            let r = decode_tile(&bytes, st, 256, 1, &bad);
            assert!(
                matches!(r, Err(DecodeError::Predictor { .. })),
                "{st} {predictor:?} {codec}: {r:?}"
            );
        }
        for (tile, bands) in [
            (0, 1),
            (128, 1),
            (2048, 1),
            (256, 0),
            (256, 5),
            (1024, usize::MAX),
        ] {
            let r = decode_tile(&bytes, SampleType::F32, tile, bands, &e);
            assert!(
                matches!(r, Err(DecodeError::TileSize { .. })),
                "{tile} x {bands}"
            );
        }
        let msg = decode_tile(
            &bytes[..10],
            SampleType::U8,
            256,
            4,
            &TileEncoding::gdal(Compression::Deflate, SampleType::U8),
        )
        .unwrap_err()
        .to_string();
        assert!(msg.contains("DEFLATE") || msg.contains("deflate"), "{msg}");
        assert!(
            msg.contains("262144") && msg.contains("10 stored bytes"),
            "{msg}"
        );
    }
}
