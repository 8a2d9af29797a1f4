//! The output sink: writes a finished AO raster as a Cloud-Optimized GeoTIFF with the input's
//! size, geotransform and CRS.
//!
//! Encodings (`--output-type`):
//! - `u8`: `round(255 A)`; nodata cells are 0 **and** masked out by an internal per-dataset
//!   mask band (GDAL, QGIS and rasterio honour it), because 0 is also a valid value (A = 0);
//! - `u16`: `round(65535 A)`, with the same mask;
//! - `f32`: A itself, NaN at nodata cells, with the nodata tag set to NaN.
//!
//! The file is written as `OUT.partial.tif` next to `OUT` and renamed only when complete, so a
//! failed or killed run never leaves a file under the final name that looks finished.
//! Overviews use AVERAGE resampling (CUBIC would overshoot [0, 1]).

use std::path::{Path, PathBuf};

use gdal::raster::{Buffer, GdalType, RasterCreationOptions};
use gdal::{Dataset, DriverManager};

use super::gdal_message;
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

/// Writes `values` (row-major A values, NaN = nodata) as a COG at `spec.path`.
pub fn write_cog(spec: &OutputSpec, values: &[f32]) -> Result<()> {
    assert_eq!(values.len(), spec.width * spec.height, "values size");
    check_output_path(&spec.path)?;
    let werr = |message: String| Error::Write {
        path: spec.path.clone(),
        message,
    };
    let mem = DriverManager::get_driver_by_name("MEM").map_err(|e| werr(gdal_message(e)))?;
    let ds = match spec.output_type {
        OutputType::U8 => stage::<u8>(&mem, spec, values, 255.0)?,
        OutputType::U16 => stage::<u16>(&mem, spec, values, 65535.0)?,
        OutputType::F32 => stage::<f32>(&mem, spec, values, 1.0)?,
    };
    let cog = DriverManager::get_driver_by_name("COG").map_err(|e| werr(gdal_message(e)))?;
    let mut opts = RasterCreationOptions::new();
    let compress = match spec.compression {
        Compression::Deflate => "DEFLATE",
        Compression::Zstd => "ZSTD",
        Compression::None => "NONE",
    };
    for (k, v) in [
        ("COMPRESS", compress),
        ("PREDICTOR", "YES"),
        ("BLOCKSIZE", "512"),
        ("RESAMPLING", "AVERAGE"),
        ("OVERVIEWS", "AUTO"),
        ("BIGTIFF", "IF_SAFER"),
        ("NUM_THREADS", "ALL_CPUS"),
    ] {
        if spec.compression == Compression::None && k == "PREDICTOR" {
            continue;
        }
        opts.add_name_value(k, v)
            .map_err(|e| werr(gdal_message(e)))?;
    }
    let partial = partial_path(&spec.path);
    let _ = std::fs::remove_file(&partial);
    let result = ds
        .create_copy(&cog, &partial, &opts)
        .map_err(|e| werr(gdal_message(e)))
        .and_then(|out| out.close().map_err(|e| werr(gdal_message(e))));
    if let Err(e) = result {
        let _ = std::fs::remove_file(&partial);
        return Err(e);
    }
    std::fs::rename(&partial, &spec.path).map_err(|e| {
        let _ = std::fs::remove_file(&partial);
        werr(format!("renaming the finished file into place: {e}"))
    })
}

/// Builds the in-memory dataset the COG is copied from.
fn stage<T: GdalType + Copy + Default + FromF32>(
    mem: &gdal::Driver,
    spec: &OutputSpec,
    values: &[f32],
    max: f32,
) -> Result<Dataset> {
    let werr = |message: String| Error::Write {
        path: spec.path.clone(),
        message,
    };
    let mut ds = mem
        .create_with_band_type::<T, _>("", spec.width, spec.height, 1)
        .map_err(|e| werr(gdal_message(e)))?;
    ds.set_geo_transform(&spec.geotransform.0)
        .map_err(|e| werr(gdal_message(e)))?;
    if !spec.projection_wkt.is_empty() {
        ds.set_projection(&spec.projection_wkt)
            .map_err(|e| werr(gdal_message(e)))?;
    }
    let is_float = spec.output_type == OutputType::F32;
    {
        let mut band = ds.rasterband(1).map_err(|e| werr(gdal_message(e)))?;
        if is_float {
            band.set_no_data_value(Some(f64::NAN))
                .map_err(|e| werr(gdal_message(e)))?;
        }
        for_row_chunks(spec, |row, rows| {
            let src = &values[row * spec.width..(row + rows) * spec.width];
            let data: Vec<T> = src
                .iter()
                .map(|&a| {
                    if is_float {
                        T::from_f32(a)
                    } else if a.is_nan() {
                        T::default()
                    } else {
                        T::from_f32(quantise(a, max))
                    }
                })
                .collect();
            let mut buf = Buffer::new((spec.width, rows), data);
            band.write((0, row as isize), (spec.width, rows), &mut buf)
                .map_err(|e| werr(gdal_message(e)))
        })?;
        if !is_float {
            band.create_mask_band(true)
                .map_err(|e| werr(gdal_message(e)))?;
        }
    }
    if !is_float {
        let band = ds.rasterband(1).map_err(|e| werr(gdal_message(e)))?;
        let mask = band.open_mask_band().map_err(|e| werr(gdal_message(e)))?;
        let mut mask = mask;
        for_row_chunks(spec, |row, rows| {
            let src = &values[row * spec.width..(row + rows) * spec.width];
            let data: Vec<u8> = src
                .iter()
                .map(|a| if a.is_nan() { 0 } else { 255 })
                .collect();
            let mut buf = Buffer::new((spec.width, rows), data);
            mask.write((0, row as isize), (spec.width, rows), &mut buf)
                .map_err(|e| werr(gdal_message(e)))
        })?;
    }
    Ok(ds)
}

fn for_row_chunks(spec: &OutputSpec, mut f: impl FnMut(usize, usize) -> Result<()>) -> Result<()> {
    const CHUNK: usize = 256;
    let mut row = 0;
    while row < spec.height {
        let rows = CHUNK.min(spec.height - row);
        f(row, rows)?;
        row += rows;
    }
    Ok(())
}

/// Conversion from an already quantised `f32` to a sample type.
pub trait FromF32 {
    /// The conversion.
    fn from_f32(v: f32) -> Self;
}
impl FromF32 for u8 {
    fn from_f32(v: f32) -> Self {
        v as u8
    }
}
impl FromF32 for u16 {
    fn from_f32(v: f32) -> Self {
        v as u16
    }
}
impl FromF32 for f32 {
    fn from_f32(v: f32) -> Self {
        v
    }
}
