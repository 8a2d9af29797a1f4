//! A COG from a finished staging GeoTIFF, without GDAL's COG driver: the staging file's rows
//! are read through GDAL in strips of one tile row and pushed to a [`CogBuilder`], which
//! encodes each strip's tiles (base and overviews) in the background while the next strip is
//! read, then lays the file out. The engine's finish when its blocks did not build the COG as
//! they came ([`crate::io::cog::Staging::finish`]: a resumed render) and these rows fit in its
//! memory budget.
//!
//! Input: one band of u8, u16 or f32 (its nodata value, if any, is the output's), or four u8
//! bands, the fourth being alpha (RGBA). CRS and geotransform come from the staging dataset.
//!
//! Memory: the builder's ([`CogBuilder::memory_bytes`]) and one strip of samples read and
//! interleaved (two tile rows of the base, [`memory_bytes`]). Disk: the builder's spill.

use std::io::{Seek, Write};
use std::path::{Path, PathBuf};

use gdal::raster::{GdalDataType, GdalType};
use gdal::Dataset;

use super::builder::{BuildOptions, CogBuilder};
use super::cog::{CogSummary, GeoTags, Georeferencing};
use super::overview::Sample;
use super::SampleType;
use crate::error::{Error, Result};
use crate::grid::Window;
use crate::io::gdal_message;

/// How the COG is made from the staging file: the builder's options (by default 512 tiles,
/// DEFLATE at level 6 with the predictor, AVERAGE overviews, what the engine's finish asks
/// GDAL's COG driver for) and the metadata items to write.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StagingCogOptions {
    /// Layout and encoding.
    pub build: BuildOptions,
    /// Dataset metadata items written into the COG (e.g. the provenance items).
    pub metadata: Vec<(String, String)>,
    /// The georeferencing tags and nodata value, when already known (made while the blocks
    /// were computed, [`crate::io::cog::cog_tags_for`]); else read from the staging file.
    pub tags: Option<(GeoTags, Option<f64>)>,
}

/// Bytes [`write_cog_from_staging`] holds to make a COG `width` cells wide of `bytes_per_cell`
/// (all bands) with `tile`-sided tiles: the strip read from the staging file and its
/// interleaved copy (a tile row each) and the builder's ([`CogBuilder::memory_bytes`]).
pub fn memory_bytes(width: usize, bytes_per_cell: usize, tile: usize) -> usize {
    let strips = width
        .saturating_mul(bytes_per_cell)
        .saturating_mul(tile.saturating_mul(2));
    strips.saturating_add(CogBuilder::<u8>::memory_bytes(width, bytes_per_cell, tile))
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

/// The georeferencing, nodata and metadata tags of `staging` for its COG, and its nodata
/// value (one band only).
pub fn staging_geo(
    staging: &Dataset,
    sample_type: SampleType,
    metadata: Vec<(String, String)>,
) -> Result<(GeoTags, Option<f64>)> {
    let nb = staging.raster_count();
    let nodata = if nb == 1 {
        staging
            .rasterband(1)
            .map_err(|e| read_error(staging, None, e))?
            .no_data_value()
    } else {
        None
    };
    let geo = GeoTags::from_gdal(
        &Georeferencing {
            srs: staging.spatial_ref().ok().and_then(|s| s.to_wkt().ok()),
            geotransform: staging.geo_transform().ok(),
            nodata,
            metadata,
        },
        sample_type,
        nb,
    )?;
    Ok((geo, nodata))
}

/// The directory an output's spill goes to: the output's own.
pub fn spill_dir_of(out_path: &Path) -> PathBuf {
    match out_path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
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
    let (geo, nodata) = match &options.tags {
        Some(tags) => tags.clone(),
        None => staging_geo(staging, T::TYPE, options.metadata.clone())?,
    };
    let tile = options.build.tile;
    let mut builder = CogBuilder::<T>::new(
        (width, height),
        nb,
        nodata,
        geo,
        &options.build,
        &spill_dir_of(out_path),
    )?;
    let mut strip = StripBuffers::new(width, nb, tile);
    let mut row0 = 0;
    while row0 < height {
        let h = tile.min(height - row0);
        let rows = strip.read(staging, row0, h)?;
        // The builder encodes this strip's tiles in the background while the next is read.
        builder.push_rows(rows)?;
        row0 += h;
        // Reading is most of the work; the copy of the encoded tiles is the last tenth.
        progress(0.9 * row0 as f64 / height as f64);
    }
    builder.write(out, out_path, &mut |f| progress(0.9 + 0.1 * f))
}

/// The buffers of a strip of whole rows read from a staging dataset: one band's samples as
/// GDAL reads them, and every band's pixel-interleaved (a one-band strip is read in place).
pub(crate) struct StripBuffers<T> {
    width: usize,
    bands: usize,
    band: Vec<T>,
    rows: Vec<T>,
}

impl<T: Sample + GdalType> StripBuffers<T> {
    /// Buffers for strips of up to `max_rows` rows of a `width`-wide image of `bands` bands.
    pub(crate) fn new(width: usize, bands: usize, max_rows: usize) -> Self {
        let fill = T::from_mean(0.0);
        Self {
            width,
            bands,
            band: if bands == 1 {
                Vec::new()
            } else {
                vec![fill; max_rows * width]
            },
            rows: vec![fill; max_rows * width * bands],
        }
    }

    /// Bytes the buffers hold.
    #[cfg(test)]
    pub(crate) fn bytes(&self) -> usize {
        (self.band.len() + self.rows.len()) * std::mem::size_of::<T>()
    }

    /// Reads rows `row0 .. row0 + h` of every band of `staging`, pixel-interleaved.
    pub(crate) fn read(&mut self, staging: &Dataset, row0: usize, h: usize) -> Result<&[T]> {
        let (width, nb) = (self.width, self.bands);
        let n = h * width;
        if n * nb > self.rows.len() {
            return Err(Error::Internal {
                stage: "staging rows",
                message: format!("{h} rows do not fit buffers of {} samples", self.rows.len()),
            });
        }
        let window = Window::new(0, row0, width, h);
        for b in 0..nb {
            let band = staging
                .rasterband(b + 1)
                .map_err(|e| read_error(staging, Some(window), e))?;
            let buf = if nb == 1 {
                &mut self.rows[..n]
            } else {
                &mut self.band[..n]
            };
            band.read_into_slice::<T>((0, row0 as isize), (width, h), (width, h), buf, None)
                .map_err(|e| read_error(staging, Some(window), e))?;
            if nb > 1 {
                for (i, v) in self.band[..n].iter().enumerate() {
                    self.rows[i * nb + b] = *v;
                }
            }
        }
        Ok(&self.rows[..n * nb])
    }
}
