//! A Cloud-Optimized GeoTIFF written from tiles that are already encoded: the bytes of each
//! tile come from a [`TileSource`] and are copied, never decoded. The caller owns the file:
//! it gives a `Write + Seek` (a fresh file), and does the fsync and the atomic rename.
//!
//! **Byte layout** (what GDAL's COG driver writes, and what
//! `validate_cloud_optimized_geotiff.py --full-check=yes` checks):
//!
//! 1. Header: `II`, 42 and the first IFD's offset (classic TIFF), or `II`, 43, 8, 0 and a
//!    64-bit offset (BigTIFF).
//! 2. At byte 8 (16 for BigTIFF) GDAL's structural metadata, the text
//!    `GDAL_STRUCTURAL_METADATA_SIZE=000140 bytes\n` followed by the 140 bytes
//!    `LAYOUT=IFDS_BEFORE_DATA\nBLOCK_ORDER=ROW_MAJOR\nBLOCK_LEADER=SIZE_AS_UINT4\n`
//!    `BLOCK_TRAILER=LAST_4_BYTES_REPEATED\nKNOWN_INCOMPATIBLE_EDITION=NO\n ` (the final space
//!    is GDAL's padding), then a zero byte to the next even offset. GDAL reads this block to
//!    report `LAYOUT=COG` and to trust the layout; the validator checks that the first IFD
//!    follows it immediately.
//! 3. Every IFD, base first then the overviews by decreasing size, each followed by its
//!    out-of-line values (TileOffsets and TileByteCounts arrays included), all on even
//!    offsets. The base IFD carries the georeferencing tags, the overview IFDs
//!    NewSubfileType = 1 (reduced resolution); every IFD carries the nodata tag, as GDAL's do.
//!    A client that reads the first few KiB has every directory.
//! 4. The tile data, smallest overview first and the base last, each level row-major; every
//!    tile preceded by its size as a little-endian u32 (the "leader") and followed by a copy of
//!    its last 4 bytes (the "trailer"), which lets a reader check a range read was whole. A
//!    tile whose source gives no bytes is sparse (offset and size 0; GDAL reads it as nodata).
//!
//! The directories' size depends only on the tile counts, so the writer leaves room for them,
//! writes the tiles in one pass over the source (a single sequential stream of data), then
//! seeks back once to write the directories with the offsets and sizes it saw.
//!
//! **BigTIFF** is used when asked, or (`Auto`) when a bound on the file's size does not fit
//! classic TIFF's 32-bit offsets: the uncompressed size of every level, times the codec's
//! worst-case expansion (1 for none, 1.01 for DEFLATE and ZSTD, 1.5 for LZW), plus the
//! directories and the leaders and trailers. Like GDAL's `BIGTIFF=IF_NEEDED`, the choice never
//! depends on how well the tiles compress, so it is known before the first tile.
//!
//! **Georeferencing** ([`GeoTags`]): the simplest faithful way to get the GeoKeys exactly as
//! GDAL writes them (EPSG codes, or WKT in the citation, for every CRS GDAL knows) is to let
//! GDAL write a one-pixel GeoTIFF in `/vsimem/` with the same CRS, geotransform, nodata and
//! metadata items, and copy its tags as raw values: ModelPixelScale (33550), ModelTiepoint
//! (33922), ModelTransformation (34264), the GeoKey directory and its double and ASCII
//! parameters (34735-34737), GDAL_METADATA (42112) and GDAL_NODATA (42113).

use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use gdal::raster::RasterCreationOptions;
use gdal::{DriverManager, Metadata};

use super::encode::TileEncoding;
use super::overview::level_sizes;
use super::{check_tile_size, Compression, SampleType};
use crate::error::{Error, Result};
use crate::io::gdal_message;

/// GDAL's structural metadata block, after its size line (140 bytes, GDAL's padding space
/// included).
const STRUCTURAL: &str = "LAYOUT=IFDS_BEFORE_DATA\nBLOCK_ORDER=ROW_MAJOR\nBLOCK_LEADER=SIZE_AS_UINT4\nBLOCK_TRAILER=LAST_4_BYTES_REPEATED\nKNOWN_INCOMPATIBLE_EDITION=NO\n ";

/// The tags copied from GDAL's template (see the module docs).
const GEO_TAGS: [u16; 8] = [33550, 33922, 34264, 34735, 34736, 34737, 42112, 42113];
/// GDAL_NODATA, also written in every overview IFD.
const TAG_NODATA: u16 = 42113;

/// TIFF field types used here.
const SHORT: u16 = 3;
const LONG: u16 = 4;
const LONG8: u16 = 16;

/// Whether the file is BigTIFF.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
pub enum BigTiff {
    /// Only when the size bound needs it (see the module docs).
    #[default]
    Auto,
    /// Always.
    Yes,
}

/// A raw TIFF field: its tag, field type, count and little-endian value bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RawTag {
    /// The tag number.
    pub tag: u16,
    /// The TIFF field type (2 ASCII, 3 SHORT, 12 DOUBLE, ...).
    pub field_type: u16,
    /// The number of values.
    pub count: u64,
    /// The values' bytes, little-endian.
    pub bytes: Vec<u8>,
}

/// The georeferencing and metadata tags of the base IFD (and the nodata tag of every IFD).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct GeoTags {
    /// The tags, in increasing tag order.
    pub tags: Vec<RawTag>,
}

/// What [`GeoTags::from_gdal`] writes into the template.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Georeferencing {
    /// The CRS as WKT (or anything `SpatialRef::from_definition` takes); `None`: none.
    pub srs: Option<String>,
    /// The geotransform; `None`: none.
    pub geotransform: Option<[f64; 6]>,
    /// The nodata value; `None`: none.
    pub nodata: Option<f64>,
    /// Dataset metadata items (default domain), in order.
    pub metadata: Vec<(String, String)>,
}

impl GeoTags {
    /// Lets GDAL write a 1 x 1 GeoTIFF of `sample_type` and `bands` bands with `georef` in
    /// `/vsimem/`, and takes its tags (see the module docs).
    pub fn from_gdal(
        georef: &Georeferencing,
        sample_type: SampleType,
        bands: usize,
    ) -> Result<Self> {
        use std::sync::atomic::{AtomicU64, Ordering};
        static SEQ: AtomicU64 = AtomicU64::new(0);
        let name = format!(
            "/vsimem/terrain-ao-geotags-{}-{}.tif",
            std::process::id(),
            SEQ.fetch_add(1, Ordering::Relaxed)
        );
        let fail = |what: &str, e: gdal::errors::GdalError| Error::InvalidParameter {
            name: "georeferencing",
            message: format!("{what}: {}", gdal_message(e)),
        };
        let driver = DriverManager::get_driver_by_name("GTiff").map_err(|e| fail("GTiff", e))?;
        let opts = RasterCreationOptions::from_iter(["GEOTIFF_VERSION=AUTO"]);
        let created = match sample_type {
            SampleType::U8 => {
                driver.create_with_band_type_with_options::<u8, _>(&name, 1, 1, bands, &opts)
            }
            SampleType::U16 => {
                driver.create_with_band_type_with_options::<u16, _>(&name, 1, 1, bands, &opts)
            }
            SampleType::F32 => {
                driver.create_with_band_type_with_options::<f32, _>(&name, 1, 1, bands, &opts)
            }
        };
        let written = (|| -> Result<()> {
            let mut ds = created.map_err(|e| fail("template", e))?;
            if let Some(srs) = &georef.srs {
                let sr = gdal::spatial_ref::SpatialRef::from_definition(srs)
                    .map_err(|e| fail("CRS", e))?;
                ds.set_spatial_ref(&sr).map_err(|e| fail("CRS", e))?;
            }
            if let Some(gt) = georef.geotransform {
                ds.set_geo_transform(&gt)
                    .map_err(|e| fail("geotransform", e))?;
            }
            if let Some(nd) = georef.nodata {
                for b in 1..=bands {
                    ds.rasterband(b)
                        .and_then(|mut band| band.set_no_data_value(Some(nd)))
                        .map_err(|e| fail("nodata", e))?;
                }
            }
            for (k, v) in &georef.metadata {
                ds.set_metadata_item(k, v, "")
                    .map_err(|e| fail("metadata", e))?;
            }
            Ok(())
        })();
        let bytes = gdal::vsi::get_vsi_mem_file_bytes_owned(&name);
        let _ = gdal::vsi::unlink_mem_file(&name);
        written?;
        let bytes = bytes.map_err(|e| fail("template", e))?;
        let tags = read_first_ifd(&bytes)
            .ok_or_else(|| Error::InvalidParameter {
                name: "georeferencing",
                message: "GDAL's template GeoTIFF could not be parsed".into(),
            })?
            .into_iter()
            .filter(|t| GEO_TAGS.contains(&t.tag))
            .collect();
        Ok(Self { tags })
    }
}

/// The tags of the first IFD of a little-endian classic TIFF (GDAL's template), values
/// resolved to their bytes; `None` if it is not one.
fn read_first_ifd(d: &[u8]) -> Option<Vec<RawTag>> {
    let u16_at = |o: usize| Some(u16::from_le_bytes(d.get(o..o + 2)?.try_into().ok()?));
    let u32_at = |o: usize| Some(u32::from_le_bytes(d.get(o..o + 4)?.try_into().ok()?));
    if d.get(0..2)? != b"II" || u16_at(2)? != 42 {
        return None;
    }
    let ifd = u32_at(4)? as usize;
    let n = u16_at(ifd)? as usize;
    let mut tags = Vec::with_capacity(n);
    for i in 0..n {
        let e = ifd + 2 + 12 * i;
        let (tag, field_type, count) = (u16_at(e)?, u16_at(e + 2)?, u32_at(e + 4)? as usize);
        let size = type_size(field_type)?.checked_mul(count)?;
        let at = if size <= 4 {
            e + 8
        } else {
            u32_at(e + 8)? as usize
        };
        tags.push(RawTag {
            tag,
            field_type,
            count: count as u64,
            bytes: d.get(at..at.checked_add(size)?)?.to_vec(),
        });
    }
    Some(tags)
}

/// Bytes per value of a TIFF field type.
fn type_size(t: u16) -> Option<usize> {
    Some(match t {
        1 | 2 | 6 | 7 => 1,
        3 | 8 => 2,
        4 | 9 | 11 | 13 => 4,
        5 | 10 | 12 | 16 | 17 | 18 => 8,
        _ => return None,
    })
}

/// What to write.
#[derive(Debug, Clone, PartialEq)]
pub struct CogConfig {
    /// Base width (pixels).
    pub width: usize,
    /// Base height (pixels).
    pub height: usize,
    /// Tile size: 256, 512 or 1024.
    pub tile: usize,
    /// Sample type.
    pub sample_type: SampleType,
    /// 1 band (grey), or 4 (u8 RGBA, alpha unassociated: ExtraSamples = 2).
    pub bands: usize,
    /// How the source's tiles were encoded (the writer only records it).
    pub encoding: TileEncoding,
    /// Whether the file has overview levels (sizes as [`level_sizes`]).
    pub overviews: bool,
    /// BigTIFF or not.
    pub bigtiff: BigTiff,
    /// Georeferencing, nodata and metadata tags.
    pub geo: GeoTags,
}

impl Default for CogConfig {
    fn default() -> Self {
        Self {
            width: 1,
            height: 1,
            tile: 512,
            sample_type: SampleType::U8,
            bands: 1,
            encoding: TileEncoding::default(),
            overviews: true,
            bigtiff: BigTiff::Auto,
            geo: GeoTags::default(),
        }
    }
}

impl CogConfig {
    /// Checks the sizes, the tile size, the bands and the encoding.
    pub fn validate(&self) -> Result<()> {
        check_tile_size(self.tile)?;
        if self.width == 0
            || self.height == 0
            || self.width > u32::MAX as usize
            || self.height > u32::MAX as usize
        {
            return Err(Error::InvalidParameter {
                name: "size",
                message: format!("{} x {} cannot be written", self.width, self.height),
            });
        }
        if !(self.bands == 1 || (self.bands == 4 && self.sample_type == SampleType::U8)) {
            return Err(Error::InvalidParameter {
                name: "bands",
                message: format!(
                    "{} band(s) of {}: one band, or u8 RGBA",
                    self.bands, self.sample_type
                ),
            });
        }
        self.encoding.validate(self.sample_type)
    }

    /// The sizes of the base and of each overview level.
    pub fn levels(&self) -> Vec<(usize, usize)> {
        level_sizes(self.width, self.height, self.tile, self.overviews)
    }

    /// Whether the file will be BigTIFF (see the module docs).
    pub fn is_bigtiff(&self) -> bool {
        if self.bigtiff == BigTiff::Yes {
            return true;
        }
        let tile_bytes = (self.tile * self.tile * self.bands * self.sample_type.bytes()) as f64;
        let tiles: usize = self
            .levels()
            .iter()
            .map(|&(w, h)| w.div_ceil(self.tile) * h.div_ceil(self.tile))
            .sum();
        let factor = match self.encoding.codec {
            Compression::None => 1.0,
            Compression::Deflate | Compression::Zstd => 1.01,
            Compression::Lzw => 1.5,
        };
        // Data, leaders and trailers, and (generously) the directories.
        let bound = tiles as f64 * (tile_bytes * factor + 8.0 + 1024.0 + 16.0) + 65536.0;
        bound >= u32::MAX as f64
    }
}

/// Where the encoded tiles come from: tile `(col, row)` of `level` (0 = base), as the bytes
/// to store. An empty result makes the tile sparse.
pub trait TileSource {
    /// The encoded bytes of one tile.
    fn tile(&mut self, level: usize, col: usize, row: usize) -> Result<Vec<u8>>;
}

impl<F: FnMut(usize, usize, usize) -> Result<Vec<u8>>> TileSource for F {
    fn tile(&mut self, level: usize, col: usize, row: usize) -> Result<Vec<u8>> {
        self(level, col, row)
    }
}

/// What was written.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CogSummary {
    /// Total bytes.
    pub bytes: u64,
    /// Whether it is BigTIFF.
    pub bigtiff: bool,
    /// Levels (base included).
    pub levels: usize,
    /// Tiles written (sparse ones not counted).
    pub tiles: usize,
}

/// One IFD entry before layout: tag, type, values (little-endian bytes), count.
struct Entry {
    tag: u16,
    field_type: u16,
    count: u64,
    bytes: Vec<u8>,
}

fn shorts(tag: u16, v: &[u16]) -> Entry {
    Entry {
        tag,
        field_type: SHORT,
        count: v.len() as u64,
        bytes: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    }
}

fn dimension(tag: u16, v: usize) -> Entry {
    match u16::try_from(v) {
        Ok(s) => shorts(tag, &[s]),
        Err(_) => Entry {
            tag,
            field_type: LONG,
            count: 1,
            bytes: (v as u32).to_le_bytes().to_vec(),
        },
    }
}

/// Offsets or byte counts: LONG in classic TIFF, LONG8 in BigTIFF.
fn offsets(tag: u16, v: &[u64], big: bool) -> Result<Entry> {
    let bytes = if big {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    } else {
        let mut b = Vec::with_capacity(v.len() * 4);
        for &x in v {
            let x = u32::try_from(x).map_err(|_| Error::InvalidParameter {
                name: "bigtiff",
                message: format!("offset {x} does not fit a classic TIFF; write BigTIFF"),
            })?;
            b.extend_from_slice(&x.to_le_bytes());
        }
        b
    };
    Ok(Entry {
        tag,
        field_type: if big { LONG8 } else { LONG },
        count: v.len() as u64,
        bytes,
    })
}

/// Writes `config`'s COG to `out` (positioned at its start, normally a new empty file), taking
/// every tile from `source` in COG order (smallest overview first, each level row-major).
/// `path` only names the file in errors.
pub fn write_cog<W: Write + Seek>(
    out: &mut W,
    path: &Path,
    config: &CogConfig,
    source: &mut impl TileSource,
) -> Result<CogSummary> {
    config.validate()?;
    let big = config.is_bigtiff();
    let levels = config.levels();
    let io = |e: std::io::Error| Error::Io {
        path: PathBuf::from(path),
        cause: e,
    };
    let grids: Vec<(usize, usize)> = levels
        .iter()
        .map(|&(w, h)| (w.div_ceil(config.tile), h.div_ceil(config.tile)))
        .collect();
    // Lay the directories out with zero offsets: their size does not depend on the values.
    let zeros: Vec<Vec<u64>> = grids.iter().map(|&(c, r)| vec![0; c * r]).collect();
    let head = header_len(big);
    let dirs = directories(config, &levels, &zeros, &zeros, big, head)?;
    let data_start = head + dirs.len() as u64;

    let start = out.stream_position().map_err(io)?;
    out.write_all(&vec![0u8; (data_start) as usize])
        .map_err(io)?;
    let mut pos = data_start;
    let mut offs = zeros.clone();
    let mut counts = zeros.clone();
    let mut tiles = 0usize;
    for level in (0..levels.len()).rev() {
        let (cols, rows) = grids[level];
        for row in 0..rows {
            for col in 0..cols {
                let bytes = source.tile(level, col, row)?;
                if bytes.is_empty() {
                    continue;
                }
                let len = u32::try_from(bytes.len()).map_err(|_| Error::InvalidParameter {
                    name: "blocksize",
                    message: format!("a tile of {} bytes is too large for TIFF", bytes.len()),
                })?;
                let mut trailer = [0u8; 4];
                let tail = &bytes[bytes.len().saturating_sub(4)..];
                trailer[..tail.len()].copy_from_slice(tail);
                out.write_all(&len.to_le_bytes()).map_err(io)?;
                out.write_all(&bytes).map_err(io)?;
                out.write_all(&trailer).map_err(io)?;
                offs[level][row * cols + col] = pos + 4;
                counts[level][row * cols + col] = u64::from(len);
                pos += u64::from(len) + 8;
                tiles += 1;
            }
        }
    }
    let dirs_final = directories(config, &levels, &offs, &counts, big, head)?;
    debug_assert_eq!(dirs_final.len(), dirs.len());
    out.seek(SeekFrom::Start(start)).map_err(io)?;
    out.write_all(&header(big, head)).map_err(io)?;
    out.write_all(&dirs_final).map_err(io)?;
    out.seek(SeekFrom::Start(start + pos)).map_err(io)?;
    out.flush().map_err(io)?;
    Ok(CogSummary {
        bytes: pos,
        bigtiff: big,
        levels: levels.len(),
        tiles,
    })
}

/// The size of the header plus the structural metadata, padded to an even offset.
fn header_len(big: bool) -> u64 {
    let size_line = format!(
        "GDAL_STRUCTURAL_METADATA_SIZE={:06} bytes\n",
        STRUCTURAL.len()
    );
    let n = if big { 16 } else { 8 } + size_line.len() + STRUCTURAL.len();
    (n + n % 2) as u64
}

/// The header and the structural metadata (the first IFD follows at `head`).
fn header(big: bool, head: u64) -> Vec<u8> {
    let mut h = Vec::with_capacity(head as usize);
    h.extend_from_slice(b"II");
    if big {
        h.extend_from_slice(&43u16.to_le_bytes());
        h.extend_from_slice(&8u16.to_le_bytes());
        h.extend_from_slice(&0u16.to_le_bytes());
        h.extend_from_slice(&head.to_le_bytes());
    } else {
        h.extend_from_slice(&42u16.to_le_bytes());
        h.extend_from_slice(&(head as u32).to_le_bytes());
    }
    h.extend_from_slice(
        format!(
            "GDAL_STRUCTURAL_METADATA_SIZE={:06} bytes\n",
            STRUCTURAL.len()
        )
        .as_bytes(),
    );
    h.extend_from_slice(STRUCTURAL.as_bytes());
    h.resize(head as usize, 0);
    h
}

/// Every IFD with its out-of-line values, laid out from file offset `at`.
fn directories(
    config: &CogConfig,
    levels: &[(usize, usize)],
    offs: &[Vec<u64>],
    counts: &[Vec<u64>],
    big: bool,
    at: u64,
) -> Result<Vec<u8>> {
    let mut buf = Vec::new();
    for (k, &(w, h)) in levels.iter().enumerate() {
        let entries = ifd_entries(config, k, w, h, &offs[k], &counts[k], big)?;
        let ifd_at = at + buf.len() as u64;
        let (entry_len, count_len, off_len) = if big { (20u64, 8u64, 8u64) } else { (12, 2, 4) };
        let ifd_len = count_len + entry_len * entries.len() as u64 + off_len;
        let mut extra_at = ifd_at + ifd_len;
        let mut extra: Vec<u8> = Vec::new();
        let mut ifd = Vec::with_capacity(ifd_len as usize);
        if big {
            ifd.extend_from_slice(&(entries.len() as u64).to_le_bytes());
        } else {
            ifd.extend_from_slice(&(entries.len() as u16).to_le_bytes());
        }
        for e in &entries {
            ifd.extend_from_slice(&e.tag.to_le_bytes());
            ifd.extend_from_slice(&e.field_type.to_le_bytes());
            let slot = off_len as usize;
            if big {
                ifd.extend_from_slice(&e.count.to_le_bytes());
            } else {
                ifd.extend_from_slice(&(e.count as u32).to_le_bytes());
            }
            if e.bytes.len() <= slot {
                let mut v = e.bytes.clone();
                v.resize(slot, 0);
                ifd.extend_from_slice(&v);
            } else {
                if big {
                    ifd.extend_from_slice(&extra_at.to_le_bytes());
                } else {
                    let o = u32::try_from(extra_at).map_err(|_| Error::InvalidParameter {
                        name: "bigtiff",
                        message: "directories past 4 GiB need BigTIFF".into(),
                    })?;
                    ifd.extend_from_slice(&o.to_le_bytes());
                }
                extra.extend_from_slice(&e.bytes);
                if extra.len() % 2 == 1 {
                    extra.push(0);
                }
                extra_at = ifd_at + ifd_len + extra.len() as u64;
            }
        }
        let next = if k + 1 < levels.len() {
            ifd_at + ifd_len + extra.len() as u64
        } else {
            0
        };
        if big {
            ifd.extend_from_slice(&next.to_le_bytes());
        } else {
            ifd.extend_from_slice(&(next as u32).to_le_bytes());
        }
        buf.extend_from_slice(&ifd);
        buf.extend_from_slice(&extra);
    }
    Ok(buf)
}

/// The entries of level `k`'s IFD, in increasing tag order.
fn ifd_entries(
    config: &CogConfig,
    k: usize,
    w: usize,
    h: usize,
    offs: &[u64],
    counts: &[u64],
    big: bool,
) -> Result<Vec<Entry>> {
    let nb = config.bands;
    let bits = (config.sample_type.bytes() * 8) as u16;
    let mut e = Vec::new();
    if k > 0 {
        e.push(Entry {
            tag: 254,
            field_type: LONG,
            count: 1,
            bytes: 1u32.to_le_bytes().to_vec(),
        });
    }
    e.push(dimension(256, w));
    e.push(dimension(257, h));
    e.push(shorts(258, &vec![bits; nb]));
    e.push(shorts(259, &[config.encoding.codec.tiff_code()]));
    e.push(shorts(262, &[if nb == 4 { 2 } else { 1 }]));
    e.push(shorts(277, &[nb as u16]));
    e.push(shorts(284, &[1]));
    let pred = config.encoding.predictor.tiff_code();
    if pred != 1 {
        e.push(shorts(317, &[pred]));
    }
    e.push(shorts(322, &[config.tile as u16]));
    e.push(shorts(323, &[config.tile as u16]));
    e.push(offsets(324, offs, big)?);
    e.push(offsets(325, counts, big)?);
    if nb == 4 {
        e.push(shorts(338, &[2]));
    }
    e.push(shorts(339, &vec![config.sample_type.sample_format(); nb]));
    for t in &config.geo.tags {
        if k == 0 || t.tag == TAG_NODATA {
            e.push(Entry {
                tag: t.tag,
                field_type: t.field_type,
                count: t.count,
                bytes: t.bytes.clone(),
            });
        }
    }
    e.sort_by_key(|x| x.tag);
    Ok(e)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_and_structural_metadata_are_gdals() {
        // GDAL 3.6's COG: the first IFD at 192 (classic); the text is 140 bytes.
        assert_eq!(STRUCTURAL.len(), 140);
        assert_eq!(header_len(false), 192);
        assert_eq!(header_len(true), 200);
        let h = header(false, 192);
        assert_eq!(&h[..8], &[0x49, 0x49, 42, 0, 192, 0, 0, 0]);
        assert!(h[8..]
            .starts_with(b"GDAL_STRUCTURAL_METADATA_SIZE=000140 bytes\nLAYOUT=IFDS_BEFORE_DATA\n"));
        assert_eq!(h.len(), 192);
    }

    #[test]
    fn bigtiff_only_when_the_bound_needs_it() {
        let small = CogConfig {
            width: 20_000,
            height: 20_000,
            ..Default::default()
        };
        assert!(!small.is_bigtiff());
        let f32_none = CogConfig {
            width: 40_000,
            height: 40_000,
            sample_type: SampleType::F32,
            encoding: TileEncoding {
                codec: Compression::None,
                level: None,
                predictor: super::super::Predictor::None,
            },
            ..Default::default()
        };
        assert!(f32_none.is_bigtiff());
        let forced = CogConfig {
            bigtiff: BigTiff::Yes,
            ..Default::default()
        };
        assert!(forced.is_bigtiff());
    }
}
