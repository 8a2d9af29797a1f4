//! The library's one error type. Every variant names what failed and where (path, window,
//! parameter), so the CLI can print a single line that a user can act on.

use std::path::PathBuf;

use crate::grid::Window;

/// Result alias used across the crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in terrain-ao.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The input path does not exist.
    #[error("input DEM not found: {path}")]
    InputNotFound {
        /// The path that was given.
        path: PathBuf,
    },
    /// GDAL could not open or identify the input.
    #[error("cannot open {path} as a raster: {message}")]
    Open {
        /// The input path.
        path: PathBuf,
        /// GDAL's message.
        message: String,
    },
    /// The requested band does not exist.
    #[error("band {band} out of range: {path} has {count} band(s)")]
    BandOutOfRange {
        /// The input path.
        path: PathBuf,
        /// Requested band (1-based).
        band: usize,
        /// Bands in the file.
        count: usize,
    },
    /// The geotransform has rotation or shear terms.
    #[error("{path}: rotated or sheared geotransform (terms {row_rotation}, {col_rotation}) is not supported; warp it north-up first (gdalwarp)")]
    RotatedGeoTransform {
        /// The input path.
        path: PathBuf,
        /// Geotransform term 2.
        row_rotation: f64,
        /// Geotransform term 4.
        col_rotation: f64,
    },
    /// A geotransform with a zero or non-finite pixel size.
    #[error("{path}: invalid pixel size ({dx} x {dy}) in the geotransform")]
    BadPixelSize {
        /// The input path.
        path: PathBuf,
        /// Pixel width in CRS units.
        dx: f64,
        /// Pixel height in CRS units.
        dy: f64,
    },
    /// The CRS is neither projected, geographic nor absent.
    #[error("{path}: unsupported coordinate reference system ({what})")]
    UnsupportedCrs {
        /// The input path.
        path: PathBuf,
        /// Why it is unsupported.
        what: String,
    },
    /// A band unit type we cannot convert to metres.
    #[error("{path}: unknown elevation unit {unit:?}; use --zfactor to convert to metres and strip the unit")]
    UnknownElevationUnit {
        /// The input path.
        path: PathBuf,
        /// The band's unit type.
        unit: String,
    },
    /// A parameter outside its valid range.
    #[error("invalid parameter --{name}: {message}")]
    InvalidParameter {
        /// Flag name without dashes.
        name: &'static str,
        /// What is wrong with it.
        message: String,
    },
    /// A read of a raster window failed.
    #[error("reading {path} window {window}: {message}")]
    Read {
        /// The input path.
        path: PathBuf,
        /// The window that failed.
        window: Window,
        /// GDAL's message.
        message: String,
    },
    /// The output could not be written.
    #[error("writing {path}: {message}")]
    Write {
        /// The output path.
        path: PathBuf,
        /// What failed.
        message: String,
    },
    /// A block given to a kernel does not carry the halo the kernel needs.
    #[error("block {core} has halo {have} cells but the kernel needs {need}")]
    HaloTooSmall {
        /// Core window of the block.
        core: Window,
        /// Halo the block carries (cells).
        have: usize,
        /// Halo the kernel needs (cells).
        need: usize,
    },
    /// An I/O error on a plain file.
    #[error("{path}: {cause}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error (in the message, not repeated as a source).
        cause: std::io::Error,
    },
    /// A file the run would write (create, replace or delete) is one it reads, or another
    /// file it writes: the same inode, or the same canonical path for files not there yet.
    #[error("the {what} {} is {other}; choose another {choose} name", .path.display())]
    SameFile {
        /// The role of the written file ("output", "partial output", "preview", ...).
        what: &'static str,
        /// The written file, as named.
        path: PathBuf,
        /// What it is besides, with its name ("the input DEM dem.tif", ...).
        other: String,
        /// Which name to change ("output" or "preview").
        choose: &'static str,
    },
    /// A file the run would write exists and is not a regular file (FIFO, device, socket).
    #[error("the {what} {} is a {kind}, not a regular file; terrain-ao writes only regular files", .path.display())]
    NotRegularFile {
        /// The role of the file ("output", "journal", "preview", ...).
        what: &'static str,
        /// The file, as named.
        path: PathBuf,
        /// What it is ("FIFO", "socket", "character device", ...).
        kind: &'static str,
    },
    /// Another process holds the lock of this output.
    #[error("another terrain-ao render is writing {} ({})", .output.display(), holder(.pid))]
    Locked {
        /// The output (or shard part) being written.
        output: PathBuf,
        /// The holder's process id, as it wrote it into the lock file.
        pid: Option<u32>,
    },
    /// An output name GDAL would take for another format than the one written.
    #[error("the {what} {} must end in {expected} ({why})", .path.display())]
    OutputExtension {
        /// The role of the file ("output" or "preview").
        what: &'static str,
        /// The file, as named.
        path: PathBuf,
        /// The accepted endings.
        expected: &'static str,
        /// What is written there.
        why: &'static str,
    },
    /// A shard's part file is gone while its journal is there.
    #[error("part file {} is missing: re-run shard {index}/{count}", .path.display())]
    MissingPart {
        /// The part file.
        path: PathBuf,
        /// The shard's index.
        index: usize,
        /// The number of shards.
        count: usize,
    },
}

/// "pid N" of a lock holder, or "pid unknown" when it had not written it yet.
fn holder(pid: &Option<u32>) -> String {
    match pid {
        Some(p) => format!("pid {p}"),
        None => "pid unknown".to_string(),
    }
}
