//! The finish of an output: its staging file (or, for an assembly, the shards' tiles alone)
//! becomes the COG `OUT`, written to `OUT.partial.cog.tif` ([`super::cog::finishing_path`])
//! by terrain-ao's writer (from tiles already encoded, [`WriteEncoded`]: a stream's, the
//! workers' or the shards'; or from the staging file's rows)
//! or, when that writer's rows do not fit in the memory budget (bytes), by GDAL's COG driver
//! ([`FinishedBy`]), then fsynced and renamed into place, so that `OUT` only ever appears
//! complete. Before the copy an uncompressed COG is checked against the free space of its
//! file system (bytes, as GDAL reports it); a copy that fails on a full disk is reported as
//! such. On any failure the finishing file is removed and the staging file and journal are
//! left for a re-run. Also the output's metadata as the COG records it (georeferencing,
//! provenance, nodata, colour interpretation: [`cog_tags_for`]).

use std::ffi::{c_int, c_void, CString};
use std::io::Write;
use std::path::Path;

use gdal::{Dataset, DriverManager, Metadata};

use super::cog::{finishing_path, staging_bytes_per_cell};
use super::cog_stream::build_options;
use super::sink::{CogOptions, Compression, OutputSpec, OutputType, Overviews};
use super::tiff::builder::BuildOptions;
use super::tiff::cog::GeoTags;
use super::tiff::from_staging::{
    memory_bytes, staging_geo, write_cog_from_staging, StagingCogOptions,
};
use super::tiff::SampleType;
use super::{fsync_dir_of, fsync_path, gdal_message};
use crate::error::{Error, Result};

/// Writes a COG of tiles already encoded into the new file `out` (named `fin`), telling
/// `progress` the fraction written: a [`CogStream`](super::cog_stream::CogStream)'s, the workers' tiles
/// ([`super::block_tiles`]), or an assembly's from the shards' tiles.
pub type WriteEncoded<'a> = dyn FnOnce(&mut std::io::BufWriter<std::fs::File>, &Path, &mut dyn FnMut(f64)) -> Result<()>
    + 'a;

/// The georeferencing, provenance and nodata tags of a COG, and its nodata value
/// ([`cog_tags_for`]).
pub type CogTags = (GeoTags, Option<f64>);

/// The COG of `spec` (from `encoded` tiles, else from the staging file at `staging`, with
/// `tags` if already made, else read from that file), fsynced and renamed into place: the work of
/// [`Staging::finish`](super::cog::Staging::finish) and [`finish_encoded`].
pub(super) fn make_cog(
    spec: &OutputSpec,
    staging: &Path,
    (room, threads): (usize, usize),
    encoded: Option<Box<WriteEncoded<'_>>>,
    tags: Option<CogTags>,
    progress: &mut dyn FnMut(f64),
) -> Result<FinishedBy> {
    let out = spec.path.clone();
    let fin = finishing_path(&out);
    let werr = |message: String| Error::Write {
        path: out.clone(),
        message,
    };
    let _ = std::fs::remove_file(&fin);
    // Room for the COG: an uncompressed one takes its samples' bytes; a compressed one's
    // size is only known once written, so that copy is tried and a failure on a short
    // disk is named for what it is. The staging file (and a render's journal) stay
    // either way: a re-run with room finishes.
    let upper = cog_bytes(spec);
    let free = free_space(&fin);
    let mib = |b: u64| b as f64 / (1u64 << 20) as f64;
    let kept = "free some space and run the same command again (the rendered blocks are kept)";
    let no_space = |detail: String| Error::NoSpace {
        path: out.clone(),
        detail,
    };
    if let Some(free) = free {
        if spec.cog.compression == Compression::None && upper > free {
            return Err(no_space(format!(
                "the COG needs at least {:.1} MiB, {:.1} MiB are free; {kept}",
                mib(upper),
                mib(free)
            )));
        }
    }
    // terrain-ao's writer holds a few tile rows of the full width, and a codec's state per
    // thread that encodes: at most `threads` (the render's), as many as fit in `room`
    // beside the rows. When the rows and one state do not fit (outputs very wide for their
    // `--memory`, or a ZSTD level of large state), GDAL's COG driver makes the file within
    // its block cache instead, at its (slower) pace, on as many threads as their codec
    // states fit in `room`.
    let threads = threads.max(1);
    let state = spec.cog.encoder_state_bytes();
    let rows = memory_bytes(
        spec.width,
        spec.output_type.tile_bytes_per_cell(),
        spec.cog.block_size,
    );
    let encoders = match room.checked_sub(rows) {
        Some(left) if state > 0 => (left / state).min(threads),
        Some(_) => threads,
        None => 0,
    };
    let by = if encoded.is_some() {
        FinishedBy::Streamed
    } else if encoders > 0 {
        FinishedBy::TerrainAo
    } else {
        FinishedBy::Gdal
    };
    let result = match encoded {
        Some(write) => write_new_file(&fin, |out| write(out, &fin, progress)),
        None => {
            let src = Dataset::open(staging).map_err(|e| werr(gdal_message(e)))?;
            let _ = super::take_gdal_errors();
            match by {
                FinishedBy::Gdal => {
                    let gdal_threads = (room / state.max(1)).clamp(1, threads);
                    let options = spec.cog.gdal_options_on(gdal_threads);
                    create_copy_with_progress("COG", &src, &fin, &options, progress).map_err(werr)
                }
                _ => write_finishing(&src, &fin, (&spec.cog, encoders), tags, progress),
            }
        }
    };
    if let Err(e) = result {
        let _ = std::fs::remove_file(&fin);
        // GDAL's last message is often a consequence (a directory or block it could not
        // read back); the cause is among the earlier ones (errno's text), or shows as a
        // disk that had less room than the COG might take.
        let said_full = match &e {
            Error::Io { cause, .. } => cause.kind() == std::io::ErrorKind::StorageFull,
            e => super::take_gdal_errors()
                .iter()
                .chain([&e.to_string()])
                .any(|m| m.contains("No space left on device")),
        };
        if said_full || free.is_some_and(|f| f < upper) {
            return Err(no_space(format!(
                "{} MiB were free for a COG of up to {:.1} MiB; {kept}",
                free.map_or("?".to_string(), |f| format!("{:.1}", mib(f))),
                mib(upper)
            )));
        }
        return Err(e);
    }
    let io_err = |what: &str, e: std::io::Error| {
        if e.kind() == std::io::ErrorKind::StorageFull {
            no_space(format!("{what}: {e}; {kept}"))
        } else {
            werr(format!("{what}: {e}"))
        }
    };
    fsync_path(&fin).map_err(|e| {
        let _ = std::fs::remove_file(&fin);
        io_err("fsync", e)
    })?;
    std::fs::rename(&fin, &out).map_err(|e| {
        let _ = std::fs::remove_file(&fin);
        io_err("renaming the finished file into place", e)
    })?;
    fsync_dir_of(&out).map_err(|e| werr(format!("fsync of the directory: {e}")))?;
    Ok(by)
}

/// Makes the COG of `spec` with `write` alone, from tiles already encoded (an assembly's,
/// which keeps no staging file): fsynced and renamed into place.
pub fn finish_encoded(
    spec: &OutputSpec,
    write: Box<WriteEncoded<'_>>,
    progress: &mut dyn FnMut(f64),
) -> Result<FinishedBy> {
    make_cog(spec, Path::new(""), (0, 1), Some(write), None, progress)
}

/// Sets the georeferencing, provenance, nodata and colour interpretation of `spec` on a new
/// staging dataset (or on the stand-in of [`cog_tags_for`]).
pub(super) fn set_output_metadata(
    ds: &mut Dataset,
    spec: &OutputSpec,
) -> std::result::Result<(), gdal::errors::GdalError> {
    ds.set_geo_transform(&spec.geotransform.0)?;
    if !spec.projection_wkt.is_empty() {
        ds.set_projection(&spec.projection_wkt)?;
    }
    for (key, value) in spec.provenance.items() {
        ds.set_metadata_item(key, value, "")?;
    }
    match spec.output_type {
        OutputType::Rgb { .. } => {
            use gdal::raster::ColorInterpretation as Ci;
            for (b, ci) in [
                (1, Ci::RedBand),
                (2, Ci::GreenBand),
                (3, Ci::BlueBand),
                (4, Ci::AlphaBand),
            ] {
                ds.rasterband(b)?.set_color_interpretation(ci)?;
            }
        }
        OutputType::F32 => ds.rasterband(1)?.set_no_data_value(Some(f64::NAN))?,
        _ => ds.rasterband(1)?.set_no_data_value(Some(0.0))?,
    }
    Ok(())
}

/// The COG tags of `spec` and its nodata value, as
/// [`Staging::cog_tags`](super::cog::Staging::cog_tags) reads them from a
/// staging file, without one: from a 1 x 1 stand-in in GDAL's memory file system with the
/// same metadata (so the CRS makes the same round trip through GeoTIFF keys).
pub fn cog_tags_for(spec: &OutputSpec) -> Result<CogTags> {
    static NEXT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let name = format!(
        "/vsimem/terrain-ao-tags-{}-{}.tif",
        std::process::id(),
        NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    );
    let werr = |e: gdal::errors::GdalError| Error::Write {
        path: spec.path.clone(),
        message: format!("recording the georeferencing: {}", gdal_message(e)),
    };
    let driver = DriverManager::get_driver_by_name("GTiff").map_err(werr)?;
    let bands = spec.output_type.bands();
    let result = (|| {
        let mut ds = match spec.output_type {
            OutputType::U8 | OutputType::Rgb { .. } => {
                driver.create_with_band_type::<u8, _>(&name, 1, 1, bands)
            }
            OutputType::U16 => driver.create_with_band_type::<u16, _>(&name, 1, 1, 1),
            OutputType::F32 => driver.create_with_band_type::<f32, _>(&name, 1, 1, 1),
        }
        .map_err(werr)?;
        set_output_metadata(&mut ds, spec).map_err(werr)?;
        ds.flush_cache().map_err(werr)?;
        drop(ds);
        let ds = Dataset::open(&name).map_err(werr)?;
        staging_geo(&ds, sample_type_of(spec.output_type), dataset_metadata(&ds))
    })();
    if let Ok(c) = CString::new(name) {
        // SAFETY: VSIUnlink takes a NUL-terminated path and only removes that in-memory file.
        unsafe { gdal_sys::VSIUnlink(c.as_ptr()) };
    }
    result
}

/// Which writer made a finished COG.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum FinishedBy {
    /// terrain-ao's own, from tiles encoded while the blocks came ([`CogStream`](super::cog_stream::CogStream)): the finish
    /// only copied them.
    Streamed,
    /// terrain-ao's own, from the tiles the workers encoded as the blocks came (base tiles
    /// and the overview tiles the blocks completed, [`super::block_tiles`]) and the rest made
    /// from those and the staging file.
    WorkerTiles,
    /// terrain-ao's own ([`super::tiff`]) from the staging file: tiles encoded in parallel,
    /// overviews from a pyramid.
    TerrainAo,
    /// GDAL's COG driver: when the own writer's rows would not fit in the memory budget.
    Gdal,
}

/// Writes the COG of the staging dataset `src` to `fin` with terrain-ao's own writer
/// ([`super::tiff`]): tiles read once, overviews built from them, every tile encoded on the
/// rayon pool, then laid out in COG order. The staging file's metadata items (the
/// provenance) go into the COG.
fn write_finishing(
    src: &Dataset,
    fin: &Path,
    (cog, encoders): (&CogOptions, usize),
    tags: Option<CogTags>,
    progress: &mut dyn FnMut(f64),
) -> Result<()> {
    let options = StagingCogOptions {
        build: BuildOptions {
            encode_threads: Some(encoders),
            ..build_options(cog)
        },
        metadata: dataset_metadata(src),
        tags,
    };
    write_new_file(fin, |out| {
        write_cog_from_staging(src, out, fin, &options, progress).map(|_| ())
    })
}

/// Creates `fin` (which must not exist), has `write` fill it through a buffer, and flushes it.
fn write_new_file(
    fin: &Path,
    write: impl FnOnce(&mut std::io::BufWriter<std::fs::File>) -> Result<()>,
) -> Result<()> {
    let io = |cause| Error::Io {
        path: fin.to_path_buf(),
        cause,
    };
    let file = std::fs::OpenOptions::new()
        .write(true)
        .read(true)
        .create_new(true)
        .open(fin)
        .map_err(io)?;
    let mut out = std::io::BufWriter::with_capacity(1 << 20, file);
    write(&mut out)?;
    out.flush().map_err(io)
}

/// The metadata items of `ds`'s default domain (the provenance), as the COG records them.
pub(super) fn dataset_metadata(ds: &Dataset) -> Vec<(String, String)> {
    ds.metadata_domain("")
        .unwrap_or_default()
        .iter()
        .filter_map(|item| item.split_once('='))
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect()
}

/// The TIFF sample type of an output type's samples.
pub(super) fn sample_type_of(t: OutputType) -> SampleType {
    match t {
        OutputType::U8 | OutputType::Rgb { .. } => SampleType::U8,
        OutputType::U16 => SampleType::U16,
        OutputType::F32 => SampleType::F32,
    }
}

/// Whether the disk under `spec.path` has room for the workers' encoded base tiles
/// ([`super::block_tiles`]) besides what the render needs without them: the staging file
/// and the COG, each counted uncompressed, and the tiles (at most the COG's size) once
/// more. The tiles only save time; on a disk without that room they would take space the
/// staging file needs, so the finish then makes every tile from the staging file. Unknown
/// free space means no room.
pub fn room_for_worker_tiles(spec: &OutputSpec) -> bool {
    let staging = (spec.width as u64)
        .saturating_mul(spec.height as u64)
        .saturating_mul(staging_bytes_per_cell(spec.output_type));
    let need = staging.saturating_add(cog_bytes(spec).saturating_mul(2));
    free_space(&spec.path).is_some_and(|free| free >= need)
}

/// Bytes of an uncompressed COG of `spec`: whole tiles of the COG's side at the full
/// resolution and, with overviews, at each overview (halving until a level fits in one tile,
/// as OVERVIEWS=AUTO makes them), every band's samples.
fn cog_bytes(spec: &OutputSpec) -> u64 {
    let per_cell = staging_bytes_per_cell(spec.output_type);
    let tile = spec.cog.block_size as u64;
    let (mut w, mut h) = (spec.width as u64, spec.height as u64);
    let mut total = 0u64;
    loop {
        let tiles = w.div_ceil(tile).saturating_mul(h.div_ceil(tile));
        total = total.saturating_add(tiles.saturating_mul(tile * tile * per_cell));
        if (w <= tile && h <= tile) || spec.cog.overviews == Overviews::None {
            return total;
        }
        w = w.div_ceil(2);
        h = h.div_ceil(2);
    }
}

/// Free bytes on the file system of `path`'s directory, where GDAL can tell.
fn free_space(path: &Path) -> Option<u64> {
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let c = CString::new(dir.as_os_str().as_encoded_bytes()).ok()?;
    // SAFETY: `c` is a valid NUL-terminated string that outlives the call; the function only
    // reads it and returns a number (negative when unknown).
    let free = unsafe { gdal_sys::VSIGetDiskFreeSpace(c.as_ptr()) };
    u64::try_from(free).ok()
}

/// GDALCreateCopy with a progress callback (the `gdal` crate's `create_copy` has none).
fn create_copy_with_progress(
    driver: &str,
    src: &Dataset,
    dst: &Path,
    options: &[String],
    progress: &mut dyn FnMut(f64),
) -> std::result::Result<(), String> {
    let driver = DriverManager::get_driver_by_name(driver).map_err(gdal_message)?;
    let c_dst = CString::new(dst.to_string_lossy().as_bytes()).map_err(|e| e.to_string())?;
    let c_opts: Vec<CString> = options
        .iter()
        .map(|o| CString::new(o.as_str()).map_err(|e| e.to_string()))
        .collect::<std::result::Result<_, _>>()?;
    let mut ptrs: Vec<*mut std::ffi::c_char> =
        c_opts.iter().map(|c| c.as_ptr() as *mut _).collect();
    ptrs.push(std::ptr::null_mut());

    unsafe extern "C" fn on_progress(
        complete: f64,
        _message: *const std::ffi::c_char,
        arg: *mut c_void,
    ) -> c_int {
        // SAFETY: `arg` is the `&mut &mut dyn FnMut(f64)` passed below, alive for the whole
        // GDALCreateCopy call that invokes this callback, on the same thread.
        let f = unsafe { &mut *(arg as *mut &mut dyn FnMut(f64)) };
        f(complete);
        1
    }
    let mut progress_ref: &mut dyn FnMut(f64) = progress;
    // SAFETY: all pointers are valid for the call: the driver and source handles come from
    // live `gdal` objects, `c_dst` and `ptrs` (a NULL-terminated list of C strings owned by
    // `c_opts`) outlive it, and the progress argument points at `progress_ref` (see above).
    let handle = unsafe {
        gdal_sys::GDALCreateCopy(
            driver.c_driver(),
            c_dst.as_ptr(),
            src.c_dataset(),
            0,
            ptrs.as_mut_ptr(),
            Some(on_progress),
            &mut progress_ref as *mut &mut dyn FnMut(f64) as *mut c_void,
        )
    };
    if handle.is_null() {
        // SAFETY: CPLGetLastErrorMsg returns a pointer to a thread-local, NUL-terminated
        // string owned by GDAL, valid until the next GDAL call on this thread.
        let msg = unsafe { std::ffi::CStr::from_ptr(gdal_sys::CPLGetLastErrorMsg()) }
            .to_string_lossy()
            .into_owned();
        return Err(if msg.is_empty() {
            "GDAL could not create the COG".into()
        } else {
            msg
        });
    }
    // SAFETY: `handle` is a dataset GDALCreateCopy just returned; closing it once is how its
    // ownership ends. GDALClose flushes and reports errors through CPLGetLastErrorType.
    let err = unsafe {
        gdal_sys::CPLErrorReset();
        gdal_sys::GDALClose(handle);
        gdal_sys::CPLGetLastErrorType()
    };
    if err == gdal_sys::CPLErr::CE_Failure || err == gdal_sys::CPLErr::CE_Fatal {
        return Err("GDAL failed while closing the COG".into());
    }
    Ok(())
}
