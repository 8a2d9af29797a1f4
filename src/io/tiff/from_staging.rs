//! A COG from a finished staging GeoTIFF, without GDAL's COG driver: the staging file's rows
//! are read through GDAL in strips of one tile row, fed to the [`Pyramid`] (base tiles and
//! overviews at once), the tiles each strip completes are encoded on the rayon pool while the
//! next strip is read, and [`write_cog`] lays the file out. The engine's finish
//! ([`crate::io::cog::Staging::finish`]) when these rows fit in its memory budget.
//!
//! Input: one band of u8, u16 or f32 (its nodata value, if any, is the output's), or four u8
//! bands, the fourth being alpha (RGBA). CRS and geotransform come from the staging dataset.
//!
//! Memory: the pyramid's bound ([`Pyramid::memory_bound_bytes`]), one strip of samples (a
//! tile row of the base, `tile * W * bands` samples), the raw and encoded tiles of the strip
//! being encoded, and 16 bytes of index per tile. The COG puts the smallest overview first,
//! and its last tile is known only after the last base row, so encoded tiles are appended to
//! an unnamed spill file beside the output (`O_TMPFILE`: no name that could meet an input,
//! gone with the process whatever happens) and copied from there, undecoded, into the COG.
//! Disk: the spill holds the compressed output once more until the COG is written.

use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use gdal::raster::{GdalDataType, GdalType};
use gdal::Dataset;
use rayon::prelude::*;

use super::cog::{write_cog, BigTiff, CogConfig, CogSummary, GeoTags, Georeferencing};
use super::encode::{encode_tile, TileEncoding};
use super::overview::{LevelTile, Pyramid, PyramidConfig, Sample};
use super::{Compression, Resampling};
use crate::error::{Error, Result};
use crate::grid::Window;
use crate::io::gdal_message;

/// How the COG is made from the staging file.
#[derive(Debug, Clone, PartialEq)]
pub struct StagingCogOptions {
    /// Tile size: 256, 512 or 1024.
    pub tile: usize,
    /// Compression.
    pub codec: Compression,
    /// Compression level (`None`: GDAL's default for the codec).
    pub level: Option<u32>,
    /// Whether to use GDAL's predictor for the sample type (ignored without compression).
    pub predictor: bool,
    /// Whether to build overviews.
    pub overviews: bool,
    /// Overview resampling.
    pub resampling: Resampling,
    /// BigTIFF or not.
    pub bigtiff: BigTiff,
    /// Dataset metadata items written into the COG (e.g. the provenance items).
    pub metadata: Vec<(String, String)>,
}

impl Default for StagingCogOptions {
    /// 512 tiles, DEFLATE at level 6 with the predictor, AVERAGE overviews: what the engine's
    /// finish asks GDAL's COG driver for.
    fn default() -> Self {
        Self {
            tile: 512,
            codec: Compression::Deflate,
            level: None,
            predictor: true,
            overviews: true,
            resampling: Resampling::Average,
            bigtiff: BigTiff::Auto,
            metadata: Vec::new(),
        }
    }
}

/// Bytes [`write_cog_from_staging`] holds to make a COG `width` cells wide of `bytes_per_cell`
/// (all bands) with `tile`-sided tiles: the strip read from the staging file and its
/// interleaved copy (a tile row each), the strip's raw tiles and their encoded bytes being
/// handed to the encoder (at most a tile row each, the overviews' adding under a half), and
/// the pyramid's bands (under `width * (2 tile + 10)` cells, [`super::overview`]).
pub fn memory_bytes(width: usize, bytes_per_cell: usize, tile: usize) -> usize {
    let row = width.saturating_mul(bytes_per_cell);
    row.saturating_mul(tile.saturating_mul(6).saturating_add(10))
}

/// Writes the COG of `staging` to `out` (`out_path` names it in errors). `progress` gets the
/// fraction of rows read so far, in [0, 1].
pub fn write_cog_from_staging<W: Write + Seek>(
    staging: &Dataset,
    out: &mut W,
    out_path: &Path,
    options: &StagingCogOptions,
    progress: &mut dyn FnMut(f64),
) -> Result<CogSummary> {
    let bands = staging.raster_count();
    let band_type = staging
        .rasterband(1)
        .map_err(|e| read_error(staging, None, e))?
        .band_type();
    match (bands, band_type) {
        (1, GdalDataType::UInt8) | (4, GdalDataType::UInt8) => {
            run::<u8, W>(staging, out, out_path, options, progress)
        }
        (1, GdalDataType::UInt16) => run::<u16, W>(staging, out, out_path, options, progress),
        (1, GdalDataType::Float32) => run::<f32, W>(staging, out, out_path, options, progress),
        (n, t) => Err(Error::Write {
            path: out_path.to_path_buf(),
            message: format!(
                "a staging file of {n} {t:?} band(s) cannot be written as a COG here: one band of u8, u16 or f32, or u8 RGBA"
            ),
        }),
    }
}

fn staging_path(staging: &Dataset) -> PathBuf {
    use gdal::Metadata;
    PathBuf::from(staging.description().unwrap_or_default())
}

fn read_error(staging: &Dataset, window: Option<Window>, e: gdal::errors::GdalError) -> Error {
    Error::Read {
        path: staging_path(staging),
        window: window.unwrap_or(Window::new(0, 0, 0, 0)),
        message: gdal_message(e),
    }
}

/// The key of a tile: level, column, row.
type Key = (usize, usize, usize);

/// Encoded tiles waiting for the COG: appended to an unnamed file, found by their key.
struct Spill {
    file: std::io::BufWriter<std::fs::File>,
    /// Where each tile's bytes start in the file, and how many there are.
    index: std::collections::HashMap<Key, (u64, usize)>,
    end: u64,
}

impl Spill {
    fn append(&mut self, key: Key, bytes: &[u8], dir: &Path) -> Result<()> {
        self.file.write_all(bytes).map_err(|cause| Error::Io {
            path: dir.to_path_buf(),
            cause,
        })?;
        self.index.insert(key, (self.end, bytes.len()));
        self.end += bytes.len() as u64;
        Ok(())
    }
}

fn run<T: Sample + GdalType, W: Write + Seek>(
    staging: &Dataset,
    out: &mut W,
    out_path: &Path,
    options: &StagingCogOptions,
    progress: &mut dyn FnMut(f64),
) -> Result<CogSummary> {
    let (width, height) = staging.raster_size();
    let nb = staging.raster_count();
    let nodata = if nb == 1 {
        staging
            .rasterband(1)
            .map_err(|e| read_error(staging, None, e))?
            .no_data_value()
    } else {
        None
    };
    let st = T::TYPE;
    let encoding = TileEncoding {
        level: options.level,
        ..if options.predictor {
            TileEncoding::gdal(options.codec, st)
        } else {
            TileEncoding {
                codec: options.codec,
                level: None,
                predictor: super::Predictor::None,
            }
        }
    };
    encoding.validate(st)?;
    let tile = options.tile;
    let mut pyramid = Pyramid::<T>::new(PyramidConfig {
        width,
        height,
        tile,
        bands: nb,
        nodata,
        resampling: options.resampling,
        overviews: options.overviews,
        emit_base: true,
    })?;
    let geo = GeoTags::from_gdal(
        &Georeferencing {
            srs: staging.spatial_ref().ok().and_then(|s| s.to_wkt().ok()),
            geotransform: staging.geo_transform().ok(),
            nodata,
            metadata: options.metadata.clone(),
        },
        st,
        nb,
    )?;

    let spill_dir = match out_path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let spill = tempfile::tempfile_in(&spill_dir).map_err(|cause| Error::Io {
        path: spill_dir.clone(),
        cause,
    })?;
    let encoded: Mutex<Spill> = Mutex::new(Spill {
        file: std::io::BufWriter::with_capacity(1 << 20, spill),
        index: std::collections::HashMap::new(),
        end: 0,
    });
    let failed: Mutex<Option<Error>> = Mutex::default();
    let encode_batch = |batch: Vec<LevelTile<T>>| {
        let done: Vec<(Key, Result<Vec<u8>>)> = batch
            .into_par_iter()
            .map(|t| {
                let bytes = encode_tile(T::as_samples(&t.samples), tile, nb, &encoding);
                ((t.level, t.col, t.row), bytes)
            })
            .collect();
        let mut spill = encoded.lock().unwrap_or_else(|p| p.into_inner());
        for (k, r) in done {
            match r.and_then(|b| spill.append(k, &b, &spill_dir)) {
                Ok(()) => {}
                Err(e) => {
                    let mut f = failed.lock().unwrap_or_else(|p| p.into_inner());
                    f.get_or_insert(e);
                }
            }
        }
    };

    let mut pending: Vec<LevelTile<T>> = Vec::new();
    let mut strip = vec![T::from_mean(0.0); tile * width];
    let mut rows = vec![T::from_mean(0.0); tile * width * nb];
    let mut row0 = 0;
    while row0 < height || !pending.is_empty() {
        let batch = std::mem::take(&mut pending);
        let read: Result<()> = rayon::in_place_scope(|s| {
            s.spawn(|_| encode_batch(batch));
            if row0 >= height {
                return Ok(());
            }
            let h = tile.min(height - row0);
            let window = Window::new(0, row0, width, h);
            for b in 0..nb {
                let band = staging
                    .rasterband(b + 1)
                    .map_err(|e| read_error(staging, Some(window), e))?;
                let buf = &mut strip[..h * width];
                band.read_into_slice::<T>((0, row0 as isize), (width, h), (width, h), buf, None)
                    .map_err(|e| read_error(staging, Some(window), e))?;
                if nb == 1 {
                    rows[..h * width].copy_from_slice(buf);
                } else {
                    for (i, v) in buf.iter().enumerate() {
                        rows[i * nb + b] = *v;
                    }
                }
            }
            for r in rows[..h * width * nb].chunks_exact(width * nb) {
                pyramid.push_row(r, &mut |t| {
                    pending.push(t);
                    Ok::<(), Error>(())
                })?;
            }
            Ok(())
        });
        read?;
        if let Some(e) = failed.lock().unwrap_or_else(|p| p.into_inner()).take() {
            return Err(e);
        }
        row0 = (row0 + tile).min(height);
        progress(row0 as f64 / height as f64);
    }
    let mut spill = encoded.into_inner().unwrap_or_else(|p| p.into_inner());
    let spill_io = |cause| Error::Io {
        path: spill_dir.clone(),
        cause,
    };
    let mut file = spill
        .file
        .into_inner()
        .map_err(|e| spill_io(e.into_error()))?;
    let config = CogConfig {
        width,
        height,
        tile,
        sample_type: st,
        bands: nb,
        encoding,
        overviews: options.overviews,
        bigtiff: options.bigtiff,
        geo,
    };
    write_cog(
        out,
        out_path,
        &config,
        &mut |l: usize, c: usize, r: usize| {
            let (at, len) = spill.index.remove(&(l, c, r)).ok_or_else(|| Error::Write {
                path: out_path.to_path_buf(),
                message: format!("tile {c},{r} of level {l} was never encoded"),
            })?;
            let mut bytes = vec![0u8; len];
            file.seek(SeekFrom::Start(at)).map_err(spill_io)?;
            file.read_exact(&mut bytes).map_err(spill_io)?;
            Ok(bytes)
        },
    )
}
