//! Everything that touches files: the DEM source (GDAL reads, units, nodata) and the output
//! sink (GeoTIFF/COG writing with nodata or masks, atomic rename). Nothing here knows the AO
//! algorithm.

pub mod sink;
pub mod source;

/// Turns a GDAL error into its message text.
pub(crate) fn gdal_message(e: gdal::errors::GdalError) -> String {
    e.to_string()
}
