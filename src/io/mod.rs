//! Everything that touches files, and GDAL's messages and settings:
//!
//! - [`source`]: the DEM (GDAL reads, units, nodata, scale, the elevation origin, open options);
//! - [`sink`]: what an output holds: the encodings of a product's values `A` in [0, 1] (u8,
//!   u16, f32, RGB), compression, the output's description and name checks;
//! - [`cog`]: the staging GeoTIFF, encoded tiles and their checksums, the COG finish and its
//!   atomic rename;
//! - [`cog_stream`]: a fresh render's COG built as its blocks arrive (tiles encoded on the
//!   pool while the kernel runs), so that the finish is a copy;
//! - [`block_tiles`], [`tile_store`]: the COG tiles the workers encode, appended once each
//!   to the render's tile store (journaled, kept by a resume), and shards' tile packs;
//! - [`journal`]: the resume journal beside the staging file;
//! - [`guard`]: file identity, the inputs a run reads, special files, the output lock;
//! - [`preview`]: quick-look PNGs of finished outputs.
//!
//! Nothing here computes a product: the encodings take values in [0, 1] and know nothing of
//! how they were made.

pub mod block_tiles;
pub mod cog;
pub mod cog_stream;
mod finish;
pub mod guard;
pub mod journal;
pub(crate) mod overview_feed;
pub mod preview;
pub mod sink;
pub mod source;
pub(crate) mod staged_cells;
#[doc(hidden)]
pub mod tiff;
pub mod tile_store;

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

/// A rayon pool of `threads` threads named `name-i`, for work whose threads a memory bound
/// counts (the tiles a finish, a shard's pack or `assemble` makes, a COG builder's encodes).
pub(crate) fn bounded_pool(threads: usize, name: &'static str) -> crate::Result<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .thread_name(move |i| format!("{name}-{i}"))
        .build()
        .map_err(|e| crate::Error::Internal {
            stage: name,
            message: format!("no pool of {threads} threads: {e}"),
        })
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

thread_local! {
    static GDAL_ERRORS: std::cell::RefCell<Vec<String>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Routes GDAL's messages: failures go into a per-thread buffer instead of stderr, so that
/// errors can carry every message GDAL gave (e.g. "No space left on device" before libtiff's
/// "Write error"), not only the last one; warnings go to stderr, each distinct message once
/// (a warning repeated for every block would bury the progress); debug messages (which GDAL
/// emits only when `CPL_DEBUG` is on, from the environment or `--config`) go to stderr as they
/// come. Call once, before any GDAL work; the CLI does.
pub fn capture_gdal_errors() {
    use gdal::errors::CplErrType;
    static WARNED: std::sync::Mutex<Option<std::collections::HashSet<String>>> =
        std::sync::Mutex::new(None);
    gdal::config::set_error_handler(|class, _code, msg| match class {
        CplErrType::Failure | CplErrType::Fatal => GDAL_ERRORS.with(|e| {
            let mut e = e.borrow_mut();
            if e.len() >= 16 {
                e.remove(0);
            }
            e.push(msg.trim().to_string());
        }),
        CplErrType::Warning => {
            let first = WARNED
                .lock()
                .map(|mut w| {
                    w.get_or_insert_with(Default::default)
                        .insert(msg.to_string())
                })
                .unwrap_or(true);
            if first {
                eprintln!("terrain-ao: GDAL warning: {}", msg.trim());
            }
        }
        CplErrType::Debug => eprintln!("terrain-ao: GDAL debug: {}", msg.trim()),
        CplErrType::None => {}
    });
}

/// Sets a GDAL configuration option (`--config KEY VALUE`), as GDAL's own tools do.
pub fn set_gdal_config(key: &str, value: &str) -> crate::Result<()> {
    if key.is_empty() || key.contains('=') {
        return Err(crate::Error::InvalidParameter {
            name: "config",
            message: format!("{key:?} is not a GDAL configuration option name"),
        });
    }
    gdal::config::set_config_option(key, value).map_err(|e| crate::Error::InvalidParameter {
        name: "config",
        message: format!("{key} {value}: {}", gdal_message(e)),
    })
}

/// Takes the GDAL error messages captured on this thread since the last call.
pub(crate) fn take_gdal_errors() -> Vec<String> {
    GDAL_ERRORS.with(|e| std::mem::take(&mut *e.borrow_mut()))
}
