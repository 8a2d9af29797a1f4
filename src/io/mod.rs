//! Everything that touches files: the DEM source (GDAL reads, units, nodata) and the output
//! sink (GeoTIFF/COG writing with nodata or masks, atomic rename). Nothing here knows the AO
//! algorithm.

pub mod cog;
pub mod journal;
pub mod sink;
pub mod source;

use gdal::errors::GdalError;

/// Turns a GDAL error into its message text (GDAL's own words where it gave some).
pub(crate) fn gdal_message(e: GdalError) -> String {
    match e {
        GdalError::NullPointer { msg, .. } | GdalError::CplError { msg, .. }
            if !msg.trim().is_empty() =>
        {
            msg.trim().to_string()
        }
        other => other.to_string(),
    }
}

/// Flushes a file's data and metadata to disk (the commit point of a checkpoint).
pub(crate) fn fsync_path(path: &std::path::Path) -> std::io::Result<()> {
    std::fs::File::open(path)?.sync_all()
}

/// Flushes a directory entry change (a rename or a new file) to disk.
pub(crate) fn fsync_dir_of(path: &std::path::Path) -> std::io::Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(std::path::Path::new("."));
    std::fs::File::open(dir)?.sync_all()
}

/// Sets the size of GDAL's block cache (bytes); it bounds the memory GDAL uses for reads and
/// writes.
pub fn set_gdal_cache_bytes(bytes: usize) {
    // SAFETY: GDALSetCacheMax64 only sets a global size limit; it is safe to call at any time.
    unsafe { gdal_sys::GDALSetCacheMax64(bytes as i64) };
}
