//! The library's one error type. Every variant names what failed and where (path, window,
//! parameter), so the CLI can print a single line that a user can act on.

use std::path::PathBuf;

use crate::grid::Window;

/// Result alias used across the crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// An `f64` as messages print it: `{}` for ordinary magnitudes, `{:e}` from 1e6 up and below
/// 1e-4, so that `--zfactor 1e300` reads `1e300` and not 301 digits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Num(pub f64);

impl std::fmt::Display for Num {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let a = self.0.abs();
        if a.is_finite() && a != 0.0 && !(1e-4..1e6).contains(&a) {
            write!(f, "{:e}", self.0)
        } else {
            write!(f, "{}", self.0)
        }
    }
}

/// Everything that can go wrong in terrain-ao.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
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
    /// A recipe's mask raster cannot be used: missing, unreadable or not on the DEM's grid.
    #[error("mask raster {}{}: {message}", .path.display(), given_at(.location))]
    MaskRaster {
        /// The mask raster's path (resolved against the recipe's directory).
        path: PathBuf,
        /// Where the recipe gives it ("r.toml line 12, key `path` in \[layer.mask\] of
        /// \[\[layer\]\] 2"), when it comes from a recipe file.
        location: Option<String>,
        /// What is wrong with it.
        message: String,
    },
    /// A geographic raster whose cell centres lie beyond a pole: its geotransform is wrong,
    /// and no cell size can be derived there.
    #[error("{path}: latitude {} of row {row} is beyond the poles (+-90 degrees); check the geotransform or the CRS", Num(*.latitude_deg))]
    LatitudeBeyondPole {
        /// The input path.
        path: PathBuf,
        /// The row (0-based) whose centre is out of range.
        row: usize,
        /// Its latitude in degrees.
        latitude_deg: f64,
    },
    /// A band scale or offset that is not a finite number: every elevation would be NaN.
    #[error("{path}: band {band} has a {what} of {}; it must be a finite number", Num(*.value))]
    BadBandScaling {
        /// The input path.
        path: PathBuf,
        /// The band (1-based).
        band: usize,
        /// `"scale"` or `"offset"`.
        what: &'static str,
        /// The value GDAL reports.
        value: f64,
    },
    /// The output's file system is full (or too full for the finished file): said plainly,
    /// not as the read or directory errors GDAL reports when its writes fail.
    #[error("No space left on device while writing {path}: {detail}")]
    NoSpace {
        /// The output being written.
        path: PathBuf,
        /// How much was needed and free, and what was kept.
        detail: String,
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
    /// The tile pack of a shard staged in its tile store alone (which leaves no part file)
    /// is gone, damaged or made under another journal.
    #[error(
        "tile pack {} is missing or not the one its journal made: re-run shard {index}/{count}",
        .path.display()
    )]
    MissingPack {
        /// The tile pack.
        path: PathBuf,
        /// The shard's index.
        index: usize,
        /// The number of shards.
        count: usize,
    },
    /// A stage of the engine stopped or panicked without an error of its own: a bug, not
    /// a problem with the input or the output.
    #[error("internal error in the {stage}: {message}")]
    Internal {
        /// The stage or thread ("reader", "writer", "compute task", ...).
        stage: &'static str,
        /// What happened.
        message: String,
    },
    /// A render asked to resume (`--resume`) that cannot: no journal, a missing or foreign
    /// partial output, or another input or parameters.
    #[error("cannot resume {}: {reason}", .output.display())]
    Resume {
        /// The output (or shard directory) to resume.
        output: PathBuf,
        /// Why not.
        reason: String,
    },
    /// GDAL refused a configuration option the engine sets.
    #[error("cannot set GDAL configuration option {option}: {message}")]
    Config {
        /// The option's name.
        option: &'static str,
        /// GDAL's message.
        message: String,
    },
    /// The part files and journals of a shard directory do not make one output (missing,
    /// foreign, damaged or from different renders). The message keeps the words of a write
    /// error, as `assemble` has always said it.
    #[error("writing {}: {reason}", .dir.display())]
    Assemble {
        /// The shard directory.
        dir: PathBuf,
        /// What does not fit.
        reason: String,
    },
    /// A recipe that cannot be used. The recipe error, with its file, line and key, is the
    /// source (printed after this one by `{:#}` and error reporters, as the CLI does).
    #[error("invalid parameter --recipe")]
    Recipe(#[source] Box<crate::compose::recipe::RecipeError>),
}

/// "pid N" of a lock holder, or "pid unknown" when it had not written it yet.
fn holder(pid: &Option<u32>) -> String {
    match pid {
        Some(p) => format!("pid {p}"),
        None => "pid unknown".to_string(),
    }
}

/// " (LOCATION)" or nothing.
fn given_at(location: &Option<String>) -> String {
    location
        .as_ref()
        .map_or_else(String::new, |l| format!(" ({l})"))
}

#[cfg(test)]
mod tests {
    use super::Num;

    #[test]
    fn numbers_print_readably() {
        let shown = |v: f64| Num(v).to_string();
        assert_eq!(shown(1e300), "1e300");
        assert_eq!(shown(-2.5e-7), "-2.5e-7");
        assert_eq!(shown(1e6), "1e6");
        assert_eq!(shown(1000001.0), "1.000001e6");
        assert_eq!(shown(999999.0), "999999");
        assert_eq!(shown(30.0), "30");
        assert_eq!(shown(0.7), "0.7");
        assert_eq!(shown(0.0), "0");
        assert_eq!(shown(f64::NAN), "NaN");
        assert_eq!(shown(f64::NEG_INFINITY), "-inf");
    }
}
