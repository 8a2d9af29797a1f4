//! The DEM source: opens any GDAL-readable raster, checks it, works out its units and reads
//! windows of elevations in metres as `f32`, with every kind of nodata mapped to NaN.
//!
//! Nodata comes from the band's nodata value, from NaN cells, and from a GDAL mask band or
//! alpha band when the file has one (a mask value of 0 is nodata). Elevations are scaled to
//! metres (band scale/offset, then the unit rule of [`crate::units`], then the z-factor).
//! A `Dataset` is not `Sync`: open one `DemSource` per reader thread. Opening an elevation
//! band computes GDAL's approximate range (the elevation origin's statistics pass) on a second
//! dataset in a helper thread while the first reads the CRS (PROJ's set-up on first use) and the
//! band's metadata; the range, hence the origin, is the one a single dataset gives.

use std::path::{Path, PathBuf};

use gdal::raster::GdalDataType;
use gdal::{Dataset, DatasetOptions, GdalOpenFlags};

use super::gdal_message;
use crate::error::{Error, Result};
use crate::grid::{GeoTransform, Window};
use crate::kernel::validate_zfactor;
pub use crate::kernel::MAX_ZFACTOR;
use crate::units::{elevation_unit_metres, Georef, HorizontalUnits};

mod weights;

/// Elevations (metres, after z-factor and origin) beyond this magnitude are nodata: they are
/// undeclared sentinels such as -3.4e38 or infinities, and their squares would overflow `f32`.
pub const MAX_ABS_ELEVATION_M: f64 = 1e15;

/// Elevations (metres) up to this magnitude are plausible terrain: the elevation origin is
/// taken from the ends of the band's range that lie within it, so that an undeclared sentinel
/// at one end does not become the origin.
const PLAUSIBLE_ELEVATION_M: f64 = 1e7;

/// Side (cells) of the nearest-neighbour sample the origin is taken from when neither end of
/// the band's range is plausible.
const ORIGIN_SAMPLE: usize = 64;

/// An opened DEM band with its georeferencing resolved.
pub struct DemSource {
    path: PathBuf,
    dataset: Dataset,
    band: usize,
    width: usize,
    height: usize,
    georef: Georef,
    projection_wkt: String,
    nodata: Option<f64>,
    use_mask: bool,
    /// Raw value to kernel elevation: `z = raw * raw_scale + raw_offset - origin`.
    raw_scale: f64,
    raw_offset: f64,
    /// Raster-wide elevation origin (metres) subtracted before the `f32` conversion.
    origin_m: f64,
    data_type: GdalDataType,
    /// GDAL open options (`NAME=VALUE`, `--oo`), kept for [`DemSource::reopen`].
    open_options: Vec<String>,
}

/// Raw band value to kernel elevation, `z = raw * scale + offset` (offset includes the
/// origin), as `f32`; nodata, NaN and |z| > [`MAX_ABS_ELEVATION_M`] become NaN.
#[derive(Debug, Clone, Copy)]
struct RawToElevation {
    scale: f64,
    offset: f64,
    nodata: Option<f64>,
}

impl RawToElevation {
    /// The definition, in f64 (used for raw types f32 cannot hold exactly).
    fn convert(&self, raw: f64) -> f32 {
        self.convert_hit(raw, self.nodata == Some(raw))
    }

    /// The definition, with the nodata comparison made by the caller.
    fn convert_hit(&self, raw: f64, nodata_hit: bool) -> f32 {
        let z = raw * self.scale + self.offset;
        if nodata_hit || raw.is_nan() || z.abs() > MAX_ABS_ELEVATION_M {
            f32::NAN
        } else {
            z as f32
        }
    }

    /// [`RawToElevation::convert`] of every value of an f32 band (a reader's hot loop),
    /// comparing the nodata value as the f32 GDAL converted it to; the results are those of
    /// the definition bit for bit, with the loop written to vectorise:
    /// - the magnitude test is a range of raw values ([`RawToElevation::f32_range`]): `z` is
    ///   monotonic in `raw`, so the raws that pass form an interval;
    /// - with scale 1 and an offset that f32 holds (every unscaled DEM: the origin is a
    ///   multiple of 1000), `raw + offset` in f32 equals the f64 sum rounded to f32 (f64 has
    ///   more than 2 x 24 + 2 bits, so rounding twice is the same as once), which halves the
    ///   reader's conversion time against the f64 arithmetic.
    fn convert_f32_in_place(&self, buf: &mut [f32]) {
        let nd32 = self.nodata.map_or(f32::NAN, |v| v as f32);
        let Some((lo, hi)) = self.f32_range() else {
            for v in buf.iter_mut() {
                *v = self.convert_hit(*v as f64, *v == nd32);
            }
            return;
        };
        let off32 = self.offset as f32;
        if self.scale == 1.0 && off32 as f64 == self.offset {
            for v in buf.iter_mut() {
                let raw = *v;
                let ok = (raw >= lo) & (raw <= hi) & (raw != nd32);
                *v = if ok { raw + off32 } else { f32::NAN };
            }
        } else {
            let (scale, offset) = (self.scale, self.offset);
            for v in buf.iter_mut() {
                let raw = *v;
                let ok = (raw >= lo) & (raw <= hi) & (raw != nd32);
                let z = (raw as f64 * scale + offset) as f32;
                *v = if ok { z } else { f32::NAN };
            }
        }
    }

    /// The f32 raws whose `z` passes the magnitude test, `[lo, hi]`; `None` unless the scale
    /// is positive and finite (then `z` increases with `raw`).
    fn f32_range(&self) -> Option<(f32, f32)> {
        if !(self.scale > 0.0 && self.scale.is_finite() && self.offset.is_finite()) {
            return None;
        }
        let ok = |x: f32| (x as f64 * self.scale + self.offset).abs() <= MAX_ABS_ELEVATION_M;
        // Start from the rounded bound and walk the few ulps to the exact one.
        let mut lo = ((-MAX_ABS_ELEVATION_M - self.offset) / self.scale) as f32;
        while !ok(lo) && lo < f32::MAX {
            lo = lo.next_up();
        }
        while ok(lo.next_down()) {
            lo = lo.next_down();
        }
        let mut hi = ((MAX_ABS_ELEVATION_M - self.offset) / self.scale) as f32;
        while !ok(hi) && hi > -f32::MAX {
            hi = hi.next_down();
        }
        while ok(hi.next_up()) {
            hi = hi.next_up();
        }
        (ok(lo) && ok(hi)).then_some((lo, hi))
    }
}

impl std::fmt::Debug for DemSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DemSource")
            .field("path", &self.path)
            .field("band", &self.band)
            .field("width", &self.width)
            .field("height", &self.height)
            .field("georef", &self.georef)
            .finish()
    }
}

/// Checks GDAL open options (`--oo NAME=VALUE`): each has a non-empty name and a value.
pub fn validate_open_options(options: &[String]) -> Result<()> {
    for o in options {
        if o.split_once('=').is_none_or(|(k, _)| k.trim().is_empty()) {
            return Err(Error::InvalidParameter {
                name: "oo",
                message: format!("{o:?}; an open option is NAME=VALUE"),
            });
        }
    }
    Ok(())
}

/// Opens `path` read-only as a raster with GDAL open options (`NAME=VALUE`), GDAL's messages
/// kept (an option the driver does not know is GDAL's warning, as with its own tools).
fn open_read_only(path: &Path, open_options: &[String]) -> Result<Dataset> {
    let oo: Vec<&str> = open_options.iter().map(String::as_str).collect();
    let options = DatasetOptions {
        open_flags: GdalOpenFlags::GDAL_OF_RASTER
            | GdalOpenFlags::GDAL_OF_READONLY
            | GdalOpenFlags::GDAL_OF_VERBOSE_ERROR,
        open_options: (!oo.is_empty()).then_some(&oo[..]),
        ..Default::default()
    };
    Dataset::open_ex(path, options).map_err(|e| Error::Open {
        path: path.to_path_buf(),
        message: gdal_message(e),
    })
}

impl DemSource {
    /// Opens band `band` (1-based) of `path`; `zfactor` multiplies elevations after the unit
    /// conversion to metres.
    pub fn open(path: &Path, band: usize, zfactor: f64) -> Result<Self> {
        Self::open_with_options(path, band, zfactor, &[])
    }

    /// [`DemSource::open`] with GDAL open options (`NAME=VALUE`, as `gdalinfo -oo`).
    pub fn open_with_options(
        path: &Path,
        band: usize,
        zfactor: f64,
        open_options: &[String],
    ) -> Result<Self> {
        Self::open_as(path, band, zfactor, open_options, false)
    }

    /// Band 1 of a raster of plain values co-registered with a DEM (a recipe's mask raster),
    /// read with the DEM's rules for nodata, NaN, mask bands, band scale and offset, but
    /// neither converted to metres nor shifted by an elevation origin: a reader thread reads
    /// it block by block beside the DEM ([`crate::engine`]).
    pub fn open_values(path: &Path) -> Result<Self> {
        Self::open_as(path, 1, 1.0, &[], true)
    }

    /// The opening shared by elevations and plain values (`values`).
    fn open_as(
        path: &Path,
        band: usize,
        zfactor: f64,
        open_options: &[String],
        values: bool,
    ) -> Result<Self> {
        validate_open_options(open_options)?;
        let path_buf = path.to_path_buf();
        // GDAL also opens things that are not files (/vsi paths, connection strings); only
        // call a plain path "not found" when it looks like one.
        let is_virtual =
            path.to_string_lossy().starts_with("/vsi") || path.to_string_lossy().contains(':');
        if !is_virtual && !path.exists() {
            return Err(Error::InputNotFound { path: path_buf });
        }
        if path.is_dir() && !is_virtual {
            return Err(Error::Open {
                path: path_buf,
                message: "is a directory, not a raster".into(),
            });
        }
        let dataset = open_read_only(&path_buf, open_options)?;
        let count = dataset.raster_count();
        if count == 0 {
            return Err(Error::Open {
                path: path_buf,
                message: "the file has no raster bands".into(),
            });
        }
        if band < 1 || band > count {
            return Err(Error::BandOutOfRange {
                path: path_buf,
                band,
                count,
            });
        }
        // GDAL's approximate range (the elevation origin's statistics pass, which decodes part
        // of the raster) is computed on a dataset of its own in a helper thread while this one
        // reads the georeferencing (the CRS costs PROJ's set-up) and the band's metadata: the
        // same call on the same band of the same file, hence the same range as one after the
        // other.
        let (described, range_beside) = std::thread::scope(|scope| {
            let beside = (!values)
                .then(|| {
                    std::thread::Builder::new()
                        .name("ao-range".into())
                        .spawn_scoped(scope, || {
                            let ds = open_read_only(path, open_options).ok()?;
                            let rb = ds.rasterband(band).ok()?;
                            Some(approximate_range(&rb))
                        })
                        .ok()
                })
                .flatten();
            let described = Self::describe(&dataset, path, band, zfactor, values);
            // `None`: the helper could not start or open its dataset; the range then comes
            // from this dataset, below.
            (described, beside.and_then(|h| h.join().ok().flatten()))
        });
        let Described {
            width,
            height,
            georef,
            projection_wkt,
            nodata,
            use_mask,
            raw_scale,
            raw_offset,
            data_type,
        } = described?;
        let range = match range_beside {
            _ if values => None,
            Some(range) => range,
            None => dataset
                .rasterband(band)
                .ok()
                .and_then(|rb| approximate_range(&rb)),
        };
        // A raster-wide origin keeps f32 elevations small (1e5 m offsets lose centimetres in
        // f32 otherwise): the midpoint of GDAL's approximate range, rounded to 1000 m so that
        // it is the same for every reader of the file. Results depend only on differences.
        // An undeclared sentinel (say -3.4e38) must not become the origin: use the plausible
        // end(s) of the range only.
        let plausible_ends: Vec<f64> = match range {
            Some((min, max)) => [min, max]
                .iter()
                .map(|v| v * raw_scale + raw_offset)
                .filter(|v| v.abs() <= PLAUSIBLE_ELEVATION_M)
                .collect(),
            None => Vec::new(),
        };
        let mut source = Self {
            path: path_buf,
            dataset,
            band,
            width,
            height,
            georef,
            projection_wkt,
            nodata,
            use_mask,
            raw_scale,
            raw_offset,
            origin_m: 0.0,
            data_type,
            open_options: open_options.to_vec(),
        };
        // With no plausible end (every elevation far beyond 1e7 m, or sentinels at both ends),
        // the data themselves say where the elevations are: the valid cells of a sample.
        let mid = if values {
            0.0
        } else if plausible_ends.is_empty() {
            source.sampled_mid_range()?
        } else {
            plausible_ends.iter().sum::<f64>() / plausible_ends.len() as f64
        };
        let origin_m = if mid.abs() >= 1000.0 {
            (mid / 1000.0).round() * 1000.0
        } else {
            0.0
        };
        source.origin_m = origin_m;
        source.raw_offset = raw_offset - origin_m;
        Ok(source)
    }

    /// Everything [`DemSource::open_as`] reads from `dataset` but the elevation origin: size,
    /// georeferencing and CRS, the band's unit, scaling, nodata and mask use.
    fn describe(
        dataset: &Dataset,
        path: &Path,
        band: usize,
        zfactor: f64,
        values: bool,
    ) -> Result<Described> {
        let path_buf = path.to_path_buf();
        let (width, height) = dataset.raster_size();
        let gt = match dataset.geo_transform() {
            Ok(g) => GeoTransform(g),
            // No geotransform: pixel coordinates, 1 x 1 "metre" cells, north-up.
            Err(_) => GeoTransform([0.0, 1.0, 0.0, 0.0, 0.0, -1.0]),
        };
        if !gt.is_north_up() {
            return Err(Error::RotatedGeoTransform {
                path: path_buf,
                row_rotation: gt.0[2],
                col_rotation: gt.0[4],
            });
        }
        let (pw, ph) = (gt.0[1], gt.0[5]);
        if !(pw.is_finite() && ph.is_finite() && pw != 0.0 && ph != 0.0) {
            return Err(Error::BadPixelSize {
                path: path_buf,
                dx: pw,
                dy: ph,
            });
        }
        let projection_wkt = dataset.projection();
        let units = horizontal_units(dataset, &path_buf)?;
        let georef = Georef {
            geotransform: gt,
            units,
            height,
        };
        if let Some((row, latitude_deg)) = georef.row_beyond_pole() {
            return Err(Error::LatitudeBeyondPole {
                path: path_buf,
                row,
                latitude_deg,
            });
        }
        let rb = dataset.rasterband(band).map_err(|e| Error::Open {
            path: path_buf.clone(),
            message: gdal_message(e),
        })?;
        let unit = rb.unit();
        let metres = if values {
            1.0
        } else if unit.trim().is_empty() {
            match units {
                HorizontalUnits::Projected { metres_per_unit } => metres_per_unit,
                _ => 1.0,
            }
        } else {
            elevation_unit_metres(&unit).ok_or_else(|| Error::UnknownElevationUnit {
                path: path_buf.clone(),
                unit: unit.clone(),
            })?
        };
        validate_zfactor(zfactor)?;
        let scale = rb.scale().unwrap_or(1.0);
        let offset = rb.offset().unwrap_or(0.0);
        for (what, value) in [("scale", scale), ("offset", offset)] {
            if !value.is_finite() {
                return Err(Error::BadBandScaling {
                    path: path_buf,
                    band,
                    what,
                    value,
                });
            }
        }
        let nodata = rb.no_data_value();
        let flags = rb.mask_flags().map_err(|e| Error::Open {
            path: path_buf.clone(),
            message: gdal_message(e),
        })?;
        let use_mask = !flags.is_all_valid() && !flags.is_nodata();
        let data_type = rb.band_type();
        let raw_scale = scale * metres * zfactor;
        let raw_offset = offset * metres * zfactor;
        Ok(Described {
            width,
            height,
            georef,
            projection_wkt,
            nodata,
            use_mask,
            raw_scale,
            raw_offset,
            data_type,
        })
    }

    /// Midpoint of the valid elevations (metres, before any origin) of a nearest-neighbour
    /// sample of at most [`ORIGIN_SAMPLE`] x [`ORIGIN_SAMPLE`] cells, 0 when none is valid.
    /// Values beyond [`MAX_ABS_ELEVATION_M`] are nodata there as everywhere.
    fn sampled_mid_range(&self) -> Result<f64> {
        let whole = Window::new(0, 0, self.width, self.height);
        let size = (
            self.width.min(ORIGIN_SAMPLE),
            self.height.min(ORIGIN_SAMPLE),
        );
        let mut buf = vec![0.0f32; size.0 * size.1];
        self.read_resampled(whole, size, &mut buf)?;
        let (lo, hi) = buf
            .iter()
            .filter(|v| v.is_finite())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
                (lo.min(v as f64), hi.max(v as f64))
            });
        Ok(if lo <= hi { (lo + hi) / 2.0 } else { 0.0 })
    }

    /// The same band opened again with a dataset of its own (a GDAL dataset serves one
    /// thread at a time: one per reader), keeping what [`DemSource::open`] derived (units,
    /// scaling, nodata, mask use and the elevation origin) instead of deriving it again. The
    /// origin in particular costs a pass of GDAL's approximate statistics (decoding part of
    /// the DEM), which would otherwise delay a reader's first block.
    pub fn reopen(&self) -> Result<Self> {
        let dataset = open_read_only(&self.path, &self.open_options)?;
        if dataset.raster_size() != (self.width, self.height) {
            return Err(Error::Open {
                path: self.path.clone(),
                message: format!(
                    "changed while open: now {:?}, was {} x {}",
                    dataset.raster_size(),
                    self.width,
                    self.height
                ),
            });
        }
        Ok(Self {
            path: self.path.clone(),
            dataset,
            band: self.band,
            width: self.width,
            height: self.height,
            georef: self.georef,
            projection_wkt: self.projection_wkt.clone(),
            nodata: self.nodata,
            use_mask: self.use_mask,
            raw_scale: self.raw_scale,
            raw_offset: self.raw_offset,
            origin_m: self.origin_m,
            data_type: self.data_type,
            open_options: self.open_options.clone(),
        })
    }

    /// The input path.
    pub fn path(&self) -> &Path {
        &self.path
    }
    /// Width in cells.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Height in cells.
    pub fn height(&self) -> usize {
        self.height
    }
    /// Georeferencing (cell sizes in metres per row, orientation).
    pub fn georef(&self) -> &Georef {
        &self.georef
    }
    /// The CRS as WKT (empty when the file has none).
    pub fn projection_wkt(&self) -> &str {
        &self.projection_wkt
    }
    /// The band's declared nodata value, if any.
    pub fn nodata(&self) -> Option<f64> {
        self.nodata
    }
    /// The elevation origin (metres) subtracted from every elevation before the `f32`
    /// conversion.
    pub fn origin_m(&self) -> f64 {
        self.origin_m
    }
    /// The band's storage type.
    pub fn data_type(&self) -> GdalDataType {
        self.data_type
    }

    /// Rows of the band's storage blocks (tiles or strips), at least 1.
    pub fn block_rows(&self) -> usize {
        self.dataset
            .rasterband(self.band)
            .map_or(1, |rb| rb.block_size().1.max(1))
    }

    /// Whether reading a window in parts gives the values of reading it whole: true for
    /// drivers that return the stored cells of a full-resolution request (GeoTIFF and the raw
    /// and text grids), not for those that compute cells per request (a warped VRT's
    /// approximate transformer, say, depends on the request's window).
    pub fn reads_stored_cells(&self) -> bool {
        matches!(
            self.dataset.driver().short_name().as_str(),
            "GTiff" | "COG" | "SRTMHGT" | "EHdr" | "ENVI" | "AAIGrid"
        )
    }

    /// Reads `window` (must lie inside the raster) as elevations in metres, row-major,
    /// NaN for nodata.
    pub fn read_window(&self, window: Window) -> Result<Vec<f32>> {
        let mut buf = vec![0.0f32; window.cells()];
        self.read_window_into(window, &mut buf)?;
        Ok(buf)
    }

    /// Like [`DemSource::read_window`], into a caller's buffer of `window.cells()` values.
    pub fn read_window_into(&self, window: Window, buf: &mut [f32]) -> Result<()> {
        self.read_resampled(window, (window.width, window.height), buf)
    }

    /// Reads `window` into a buffer of `size` cells (nearest-neighbour when smaller).
    fn read_resampled(&self, window: Window, size: (usize, usize), buf: &mut [f32]) -> Result<()> {
        let err = |message: String| Error::Read {
            path: self.path.clone(),
            window,
            message,
        };
        let rb = self
            .dataset
            .rasterband(self.band)
            .map_err(|e| err(gdal_message(e)))?;
        let pos = (window.col as isize, window.row as isize);
        let wsize = (window.width, window.height);
        let cells = size.0 * size.1;
        // Read as f64 when f32 cannot hold the raw values exactly (Int32/UInt32/Float64), so a
        // nodata sentinel is compared before it is rounded.
        let wide = matches!(
            self.data_type,
            GdalDataType::Int32
                | GdalDataType::UInt32
                | GdalDataType::Float64
                | GdalDataType::Int64
                | GdalDataType::UInt64
        );
        let conv = RawToElevation {
            scale: self.raw_scale,
            offset: self.raw_offset,
            nodata: self.nodata,
        };
        if wide {
            let mut raw = vec![0.0f64; cells];
            rb.read_into_slice::<f64>(pos, wsize, size, &mut raw, None)
                .map_err(|e| err(gdal_message(e)))?;
            for (o, &r) in buf.iter_mut().zip(&raw) {
                *o = conv.convert(r);
            }
        } else {
            rb.read_into_slice::<f32>(pos, wsize, size, buf, None)
                .map_err(|e| err(gdal_message(e)))?;
            conv.convert_f32_in_place(buf);
        }
        if self.use_mask {
            let mask = rb.open_mask_band().map_err(|e| err(gdal_message(e)))?;
            let mut m = vec![0u8; cells];
            mask.read_into_slice::<u8>(pos, wsize, size, &mut m, None)
                .map_err(|e| err(gdal_message(e)))?;
            for (v, m) in buf.iter_mut().zip(&m) {
                if *m == 0 {
                    *v = f32::NAN;
                }
            }
        }
        Ok(())
    }
}

/// What [`DemSource::open`] reads from a dataset besides the elevation origin.
struct Described {
    width: usize,
    height: usize,
    georef: Georef,
    projection_wkt: String,
    nodata: Option<f64>,
    use_mask: bool,
    raw_scale: f64,
    raw_offset: f64,
    data_type: GdalDataType,
}

/// GDAL's approximate range (raw values) of a band, `None` when GDAL gives none.
fn approximate_range(rb: &gdal::raster::RasterBand) -> Option<(f64, f64)> {
    rb.compute_raster_min_max(true)
        .ok()
        .map(|mm| (mm.min, mm.max))
}

fn horizontal_units(dataset: &Dataset, path: &Path) -> Result<HorizontalUnits> {
    if dataset.projection().trim().is_empty() {
        return Ok(HorizontalUnits::Unknown);
    }
    let srs = dataset.spatial_ref().map_err(|e| Error::UnsupportedCrs {
        path: path.to_path_buf(),
        what: gdal_message(e),
    })?;
    if srs.is_projected() || srs.is_local() {
        let m = srs.linear_units();
        if !(m.is_finite() && m > 0.0) {
            return Err(Error::UnsupportedCrs {
                path: path.to_path_buf(),
                what: format!("linear unit of {m} metres"),
            });
        }
        Ok(HorizontalUnits::Projected { metres_per_unit: m })
    } else if srs.is_geographic() {
        let r = srs.angular_units();
        if !(r.is_finite() && r > 0.0) {
            return Err(Error::UnsupportedCrs {
                path: path.to_path_buf(),
                what: format!("angular unit of {r} radians"),
            });
        }
        Ok(HorizontalUnits::Geographic {
            radians_per_unit: r,
        })
    } else {
        Err(Error::UnsupportedCrs {
            path: path.to_path_buf(),
            what: format!(
                "{} is neither projected nor geographic",
                srs.name().unwrap_or_else(|| "the CRS".into())
            ),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_conversion_matches_the_f64_definition_bit_for_bit() {
        // Raws: a sweep of all f32 bit patterns (NaNs, infinities, subnormals, huge values),
        // the neighbourhood of every magnitude bound, and typical elevations.
        let cases = [
            (1.0, -3000.0, Some(-9999.0)), // unscaled, origin 3000 m: the f32 arithmetic
            (1.0, 0.0, None),              // no origin, no nodata
            (1.0, -1234.56789, Some(-32768.0)), // an offset f32 cannot hold: f64 arithmetic
            (0.3048, -1000.0, Some(-3.4028234663852886e38)), // US feet
            (1e6, 5.0, Some(0.1)),         // a huge z-factor; nodata not an f32
            (0.0, 1.0, None),              // a degenerate scale: the per-cell definition
            (-2.0, 0.0, None),             // a negative scale: the per-cell definition
        ];
        for (scale, offset, nodata) in cases {
            let conv = RawToElevation {
                scale,
                offset,
                nodata,
            };
            let mut raws: Vec<f32> = (0..=u32::MAX).step_by(65_521).map(f32::from_bits).collect();
            for b in [MAX_ABS_ELEVATION_M, -MAX_ABS_ELEVATION_M] {
                let c = ((b - offset) / scale.abs().max(1e-300)) as f32;
                for d in -40i32..=40 {
                    let x = f32::from_bits((c.to_bits() as i32).wrapping_add(d) as u32);
                    raws.extend([x, -x]);
                }
            }
            raws.extend([
                0.0,
                -0.0,
                1.0,
                8848.86,
                -430.5,
                -9999.0,
                -32768.0,
                f32::MAX,
                0.1,
            ]);
            raws.extend(nodata.map(|v| v as f32));
            let nd32 = nodata.map_or(f32::NAN, |v| v as f32);
            let mut got = raws.clone();
            conv.convert_f32_in_place(&mut got);
            for (&raw, &g) in raws.iter().zip(&got) {
                let want = conv.convert_hit(raw as f64, raw == nd32);
                assert_eq!(
                    g.to_bits(),
                    want.to_bits(),
                    "raw {raw:e} (scale {scale}, offset {offset}): {g:e} vs {want:e}"
                );
            }
        }
    }

    #[test]
    fn reopen_reads_what_open_reads_with_the_same_origin() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/bigtujunga_30m.tif");
        let a = DemSource::open(&path, 1, 2.0).expect("open");
        assert!(
            a.origin_m() != 0.0,
            "the bundled DEM has an origin to carry over"
        );
        let b = a.reopen().expect("reopen");
        assert_eq!(b.origin_m().to_bits(), a.origin_m().to_bits());
        assert_eq!((b.width(), b.height()), (a.width(), a.height()));
        assert_eq!(b.projection_wkt(), a.projection_wkt());
        // From another thread, as the pipeline's reader uses it.
        let w = Window::new(100, 50, 300, 200);
        let from_b = std::thread::spawn(move || b.read_window(w).expect("read"))
            .join()
            .unwrap();
        let from_a = a.read_window(w).expect("read");
        assert!(from_a
            .iter()
            .zip(&from_b)
            .all(|(x, y)| x.to_bits() == y.to_bits()));
    }
}
