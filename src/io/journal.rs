//! The resume journal: which blocks of a render are durably in the staging file, and the
//! render they belong to.
//!
//! `OUT.partial.journal` (a shard's: `part-I-of-N.journal`) is a text file next to the
//! staging file:
//!
//! ```text
//! terrain-ao journal 6
//! manifest 750                  (byte length of the TOML manifest that follows)
//! format = 6                    (the manifest, [`Manifest`], as `toml` writes it)
//! tool_version = "0.1.0"
//! output = "/abs/out.tif"
//!
//! [product.Ao.params]           (the product's canonical parameters)
//! radius_cells = 60.0
//! ...
//! [raster]                      (band, zfactor, open_options, geotransform, and the
//!                                CRS as WKT: `assemble` georeferences the COG with them)
//! [plan]                        (raster size, window, block_size, output_type)
//! [plan.cog]                    (the COG's creation options: compression, level,
//!                                block_size, overviews, resampling)
//!                                (and in [plan], `staged`: "geotiff" or "tiles", Staged)
//! [shard]                       (a part's: index, count, first_block, end_block)
//! [[inputs]]                    (one per input file)
//! path = "/abs/dem.tif"
//! size = 1541094
//! mtime = [1797488803, 534867630]
//! ctime = [1797488803, 534867630]
//! inode = "10010993"
//! done 0 9a3c5e...              (block index, checksum of its encoded tile: cog::LaneHash)
//! done 1 04f1b2...
//! tile 0 3 1 16 48213 77c1e0...  (a tile of the render's tile store: level, column, row,
//!                                offset, length, checksum of its bytes: cog::LaneHash)
//! ...
//! ```
//!
//! The first line names the format. A journal of another format (an older terrain-ao wrote
//! format 2, with description lines instead of a manifest; format 3, with the compression
//! alone for the output's options and a mask in the integer outputs' checksums; format
//! 4, without tile lines; and format 5, without the CRS) is not resumed: that render starts
//! over, and `--resume` refuses it.
//!
//! The manifest says what the render is: the identity of every input file (the DEM, every file
//! in GDAL's file list of it such as a VRT's sources, recursively, and every mask raster with
//! its file list: canonical path, size, modification and status-change times and inode, since
//! a modification time can be set back but a status-change time cannot; not the device
//! number, which each node of a cluster assigns to its own mounts, so a shard or a requeued
//! render on another node sees the same file under another device), the
//! product's canonical parameters (no diagnostics such as recipe line numbers or paths as
//! typed), band, z factor, open options, geotransform, CRS, block plan, output type, the COG's
//! creation options, output and shard. A journal whose manifest differs in anything is never resumed;
//! [`Manifest::changes`] names what differs.
//!
//! A `done` line is appended (and the journal fsynced) only after the staging file holding
//! that block has been closed and fsynced, and a `tile` line only after the render's tile
//! store `OUT.partial.tiles` (a shard's `part-I-of-N.partial.tiles`,
//! [`super::tile_store::TileFile::journaled`]) has been fsynced
//! with that tile in it, so the journal is never ahead of either file. A torn
//! last line (a kill during the append) is ignored. On resume every recorded block is read
//! back from the staging file and checked against its checksum; a block that does not match
//! (a commit the file system lost, a torn write) is computed again instead of trusted, its
//! window first written back to nodata (a block computed again as all nodata writes nothing).

use std::collections::BTreeMap;
use std::fmt::Display;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::io::guard;
use crate::io::sink::{CogOptions, OutputType, Provenance};
use crate::io::tile_store::StoredTile;

/// The journal format this build writes and resumes.
pub const FORMAT: u32 = 6;

const MAGIC: &str = "terrain-ao journal 6";

/// What a render is: everything a resume or an assembly must find unchanged.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// The journal format ([`FORMAT`]).
    pub format: u32,
    /// The terrain-ao version that wrote it.
    pub tool_version: String,
    /// The output: a render's final file, or the shards' shared directory (canonical).
    pub output: String,
    /// The product's canonical parameters ([`crate::products::Product::canonical_params`]).
    pub product: toml::Table,
    /// How the DEM is read.
    pub raster: RasterRead,
    /// The block plan and the encoding.
    pub plan: PlanRecord,
    /// The shard this journal is of, if any.
    pub shard: Option<ShardRecord>,
    /// Every file read: the DEM first, then what GDAL reads for it, then mask rasters.
    pub inputs: Vec<FileIdentity>,
}

/// How the DEM is read.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RasterRead {
    /// Band (1-based).
    pub band: usize,
    /// Elevation multiplier.
    pub zfactor: f64,
    /// GDAL open options (`NAME=VALUE`).
    pub open_options: Vec<String>,
    /// The raster's geotransform.
    pub geotransform: [f64; 6],
    /// The raster's CRS as WKT ("" for none), as the output carries it.
    pub projection_wkt: String,
}

/// The block plan and the encoding of the output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanRecord {
    /// Raster width (cells).
    pub raster_width: usize,
    /// Raster height (cells).
    pub raster_height: usize,
    /// The rendered window: column, row, width, height.
    pub window: [usize; 4],
    /// Block side (cells).
    pub block_size: usize,
    /// Output encoding.
    pub output_type: OutputType,
    /// The COG's creation options.
    pub cog: CogOptions,
    /// Where the blocks are kept until the finish.
    #[serde(default)]
    pub staged: Staged,
}

/// Where a render keeps its blocks until the finish: the staging GeoTIFF's cells (with the
/// workers' tiles, if any, journaled beside them), or the tile store alone (a render whose
/// workers encode every base tile of their blocks, the overview tiles made from them: no
/// staging GeoTIFF is written).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Staged {
    /// `OUT.partial.tif` (a shard's part file).
    #[default]
    GeoTiff,
    /// `OUT.partial.tiles` alone (a shard's `part-I-of-N.partial.tiles`, sealed into its
    /// pack).
    Tiles,
}

impl Display for Staged {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Staged::GeoTiff => "staging GeoTIFF",
            Staged::Tiles => "tile store",
        })
    }
}

/// Which blocks a shard owns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardRecord {
    /// Shard index (0-based).
    pub index: usize,
    /// Number of shards.
    pub count: usize,
    /// First block owned.
    pub first_block: usize,
    /// One past the last block owned.
    pub end_block: usize,
}

/// The identity of an input file. Times are `[seconds, nanoseconds]` since the epoch; the
/// inode is decimal text (it may not fit TOML's signed integers). A file that cannot be
/// examined (a `/vsi` path, say) has zeros. No device number: the same file on a shared file
/// system has another one on each node that mounts it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileIdentity {
    /// Canonical path (as given when it cannot be canonicalised).
    pub path: String,
    /// Size in bytes.
    pub size: u64,
    /// Modification time.
    pub mtime: [i64; 2],
    /// Status-change time (cannot be set back by `utime`).
    pub ctime: [i64; 2],
    /// Inode number.
    pub inode: String,
}

impl FileIdentity {
    /// The identity of `path` now.
    pub fn of(path: &Path) -> FileIdentity {
        use std::os::unix::fs::MetadataExt;
        let canonical = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
        let meta = std::fs::metadata(path).ok();
        FileIdentity {
            path: canonical.to_string_lossy().into_owned(),
            size: meta.as_ref().map_or(0, |m| m.len()),
            mtime: meta
                .as_ref()
                .map_or([0, 0], |m| [m.mtime(), m.mtime_nsec()]),
            ctime: meta
                .as_ref()
                .map_or([0, 0], |m| [m.ctime(), m.ctime_nsec()]),
            inode: meta.as_ref().map_or(0, |m| m.ino()).to_string(),
        }
    }

    /// The identities of the raster `path` and of every file GDAL reads for it.
    pub fn of_raster(path: &Path) -> Vec<FileIdentity> {
        std::iter::once(path.to_path_buf())
            .chain(guard::gdal_file_list(path))
            .map(|p| FileIdentity::of(&p))
            .collect()
    }

    /// The names of the fields in which `other` differs.
    fn changed_fields(&self, other: &FileIdentity) -> Vec<&'static str> {
        [
            ("size", self.size != other.size),
            ("mtime", self.mtime != other.mtime),
            ("ctime", self.ctime != other.ctime),
            ("inode", self.inode != other.inode),
        ]
        .into_iter()
        .filter(|(_, changed)| *changed)
        .map(|(name, _)| name)
        .collect()
    }
}

/// The input identities of a render: the DEM's and its GDAL file list, then each of
/// `extra` (mask rasters) with theirs; each file once, in that order.
pub fn input_identities(dem: &Path, extra: &[PathBuf]) -> Vec<FileIdentity> {
    let mut all: Vec<FileIdentity> = Vec::new();
    for f in std::iter::once(dem)
        .chain(extra.iter().map(PathBuf::as_path))
        .flat_map(FileIdentity::of_raster)
    {
        if !all.iter().any(|a| a.path == f.path) {
            all.push(f);
        }
    }
    all
}

/// The canonical form of an output path that may not exist yet: its directory canonicalised.
pub fn canonical_output(path: &Path) -> String {
    let canonical = std::fs::canonicalize(path).ok().or_else(|| {
        let name = path.file_name()?;
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        Some(std::fs::canonicalize(dir).ok()?.join(name))
    });
    canonical
        .unwrap_or_else(|| path.to_path_buf())
        .to_string_lossy()
        .into_owned()
}

/// A value of a manifest as the refusal prints it (whole floats without `.0`).
fn show(v: &toml::Value) -> String {
    match v {
        toml::Value::String(s) => s.clone(),
        toml::Value::Float(f) => format!("{f}"),
        other => other.to_string(),
    }
}

/// Equal values, floats by their bits (a NaN equals itself).
fn same_value(a: &toml::Value, b: &toml::Value) -> bool {
    match (a, b) {
        (toml::Value::Float(x), toml::Value::Float(y)) => x.to_bits() == y.to_bits(),
        (toml::Value::Array(x), toml::Value::Array(y)) => {
            x.len() == y.len() && x.iter().zip(y).all(|(a, b)| same_value(a, b))
        }
        (toml::Value::Table(x), toml::Value::Table(y)) => {
            x.len() == y.len()
                && x.iter()
                    .all(|(k, a)| y.get(k).is_some_and(|b| same_value(a, b)))
        }
        _ => a == b,
    }
}

/// A parameter's name for people: the field without its unit (`radius_cells` -> `radius`),
/// dashes for underscores as on the command line.
fn param_name(key: &str) -> String {
    let bare = ["_cells", "_deg"]
        .iter()
        .find_map(|s| key.strip_suffix(s))
        .unwrap_or(key);
    bare.replace('_', "-")
}

/// The changes from `a` to `b` of the product table at `name` (`layer N ` prefixed inside a
/// recipe's layers).
fn diff_params(prefix: &str, key: &str, a: &toml::Value, b: &toml::Value, out: &mut Vec<String>) {
    use toml::Value;
    match (a, b) {
        (Value::Table(x), Value::Table(y)) if same_keys_or_struct(x, y) => {
            let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
            for k in keys {
                let none = Value::String("none".into());
                let (va, vb) = (x.get(k).unwrap_or(&none), y.get(k).unwrap_or(&none));
                if !same_value(va, vb) {
                    diff_params(prefix, k, va, vb, out);
                }
            }
        }
        (Value::Array(x), Value::Array(y)) if key == "layers" && x.len() == y.len() => {
            for (i, (va, vb)) in x.iter().zip(y).enumerate() {
                if !same_value(va, vb) {
                    diff_params(&format!("{prefix}layer {} ", i + 1), "", va, vb, out);
                }
            }
        }
        _ => {
            let name = if key.is_empty() { "product" } else { key };
            out.push(format!(
                "{prefix}{} changed {} -> {}",
                param_name(name),
                show(a),
                show(b)
            ));
        }
    }
}

/// Whether two tables are the same struct (the same variant of an enum: a one-key table
/// whose key differs is another variant, named whole).
fn same_keys_or_struct(x: &toml::Table, y: &toml::Table) -> bool {
    !(x.len() == 1 && y.len() == 1 && x.keys().next() != y.keys().next())
}

/// An output type as the command line names it.
fn output_type_name(t: OutputType) -> String {
    match t {
        OutputType::U8 => "u8".into(),
        OutputType::U16 => "u16".into(),
        OutputType::F32 => "f32".into(),
        OutputType::Rgb {
            light: l,
            shadow: d,
        } => format!(
            "rgb (light {},{},{}, shadow {},{},{})",
            l[0], l[1], l[2], d[0], d[1], d[2]
        ),
    }
}

impl Manifest {
    /// What changed from `self` (the journal's render) to `now`, one short phrase per field:
    /// `radius changed 30 -> 40`, `input /x/tileA.tif changed (size, mtime)`. Empty if the
    /// same render.
    pub fn changes(&self, now: &Manifest) -> Vec<String> {
        let mut out = Vec::new();
        if self.raster.projection_wkt != now.raster.projection_wkt {
            // A WKT is long: named by its CRS's name (the first quoted string) and length.
            let crs = |w: &str| match w.split('"').nth(1) {
                Some(name) => format!("\"{name}\" ({} bytes of WKT)", w.len()),
                None => format!("{} bytes of WKT", w.len()),
            };
            let (a, b) = (
                crs(&self.raster.projection_wkt),
                crs(&now.raster.projection_wkt),
            );
            out.push(match a == b {
                true => format!("CRS changed {a}: the WKT differs"),
                false => format!("CRS changed {a} -> {b}"),
            });
        }
        // Fields are compared as they are shown, so a phrase never says `x changed x -> x`.
        let mut field = |name: &str, a: &dyn Display, b: &dyn Display| {
            let (a, b) = (a.to_string(), b.to_string());
            if a != b {
                out.push(format!("{name} changed {a} -> {b}"));
            }
        };
        field("journal format", &self.format, &now.format);
        field("tool version", &self.tool_version, &now.tool_version);
        field("output", &self.output, &now.output);
        field("band", &self.raster.band, &now.raster.band);
        if self.raster.zfactor.to_bits() != now.raster.zfactor.to_bits() {
            field("zfactor", &self.raster.zfactor, &now.raster.zfactor);
        }
        field(
            "open options",
            &format!("[{}]", self.raster.open_options.join(" ")),
            &format!("[{}]", now.raster.open_options.join(" ")),
        );
        let bits = |g: &[f64; 6]| g.map(f64::to_bits);
        if bits(&self.raster.geotransform) != bits(&now.raster.geotransform) {
            field(
                "geotransform",
                &format!("{:?}", self.raster.geotransform),
                &format!("{:?}", now.raster.geotransform),
            );
        }
        let (p, q) = (&self.plan, &now.plan);
        field(
            "raster size",
            &format!("{}x{}", p.raster_width, p.raster_height),
            &format!("{}x{}", q.raster_width, q.raster_height),
        );
        let win = |w: &[usize; 4]| format!("{},{} {}x{}", w[0], w[1], w[2], w[3]);
        field("window", &win(&p.window), &win(&q.window));
        field("block", &p.block_size, &q.block_size);
        field(
            "output type",
            &output_type_name(p.output_type),
            &output_type_name(q.output_type),
        );
        let (c, d) = (&p.cog, &q.cog);
        field("compress", &c.compression, &d.compression);
        let level = |l: Option<u32>| l.map_or("default".into(), |l| l.to_string());
        field("level", &level(c.level), &level(d.level));
        field("blocksize", &c.block_size, &d.block_size);
        field("overviews", &c.overviews, &d.overviews);
        field("resampling", &c.resampling, &d.resampling);
        // Not an option of its own: say what decides it.
        field(
            "staging (which follows --memory, --block and --blocksize)",
            &p.staged,
            &q.staged,
        );
        let shard = |s: &Option<ShardRecord>| match s {
            Some(s) => format!(
                "{}/{} (blocks {}..{})",
                s.index, s.count, s.first_block, s.end_block
            ),
            None => "none".into(),
        };
        field("shard", &shard(&self.shard), &shard(&now.shard));
        let (a, b) = (
            toml::Value::Table(self.product.clone()),
            toml::Value::Table(now.product.clone()),
        );
        if !same_value(&a, &b) {
            diff_params("", "", &a, &b, &mut out);
        }
        for old in &self.inputs {
            match now.inputs.iter().find(|n| n.path == old.path) {
                None => out.push(format!("input {} is no longer read", old.path)),
                Some(new) => {
                    let fields = old.changed_fields(new);
                    if !fields.is_empty() {
                        out.push(format!(
                            "input {} changed ({})",
                            old.path,
                            fields.join(", ")
                        ));
                    }
                }
            }
        }
        for new in &now.inputs {
            if !self.inputs.iter().any(|o| o.path == new.path) {
                out.push(format!("input {} is new", new.path));
            }
        }
        out
    }

    /// The changes as one short phrase: the first two, and how many more.
    pub fn describe_changes(changes: &[String]) -> String {
        match changes {
            [] => "nothing changed".into(),
            [one] => one.clone(),
            [a, b] => format!("{a}; {b}"),
            [a, b, rest @ ..] => format!("{a}; {b}; and {} more", rest.len()),
        }
    }

    /// What the output's metadata records of this render: its product, canonical
    /// parameters, how the DEM was read and the tool version.
    pub fn provenance(&self) -> Provenance {
        let r = &self.raster;
        let mut input = toml::Table::new();
        input.insert(
            "band".into(),
            toml::Value::Integer(i64::try_from(r.band).unwrap_or(i64::MAX)),
        );
        input.insert("zfactor".into(), toml::Value::Float(r.zfactor));
        input.insert(
            "open_options".into(),
            toml::Value::Array(
                r.open_options
                    .iter()
                    .map(|o| toml::Value::String(o.clone()))
                    .collect(),
            ),
        );
        Provenance::new(&self.product, &input, &self.tool_version)
    }

    /// The manifest as the journal's TOML header.
    pub fn to_toml(&self) -> std::result::Result<String, toml::ser::Error> {
        toml::to_string(self)
    }

    /// Parses a journal's TOML header.
    pub fn from_toml(text: &str) -> std::result::Result<Manifest, toml::de::Error> {
        toml::from_str(text)
    }
}

/// The journal path for an output path.
pub fn journal_path(output: &Path) -> PathBuf {
    let mut s = output.as_os_str().to_owned();
    s.push(".partial.journal");
    PathBuf::from(s)
}

/// The temporary file a new journal at `path` is written to before it is renamed into place.
pub fn temporary_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".tmp");
    PathBuf::from(s)
}

/// What an existing journal says.
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub enum Existing {
    /// No journal.
    None,
    /// A journal of the same render, with these blocks done and their checksums, and
    /// these tiles in its tile store.
    Matches(Vec<(usize, u64)>, Vec<StoredTile>),
    /// A journal of another render (parameters or input changed): what changed
    /// ([`Manifest::changes`], never empty).
    Differs(Vec<String>),
    /// An unreadable or foreign file, or a journal of another format.
    Corrupt,
}

/// The parsed content of a journal.
#[derive(Debug, Clone, PartialEq)]
pub struct Contents {
    /// The render the journal is of.
    pub manifest: Manifest,
    /// Blocks recorded as done, sorted, without duplicates.
    pub done: Vec<usize>,
    /// The checksum recorded with each done block (see `Tile::checksum`), by block.
    pub checksums: BTreeMap<usize, u64>,
    /// The tiles recorded in the render's tile store, in the order recorded.
    pub tiles: Vec<StoredTile>,
}

/// Reads the journal at `path`: `Ok(None)` if there is none, `Err` on I/O errors, and
/// `Ok(Some(Err(())))` for a file that is not a well-formed journal of this format.
pub fn read(path: &Path) -> Result<Option<std::result::Result<Contents, ()>>> {
    let bytes = match std::fs::read(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(cause) => {
            return Err(Error::Io {
                path: path.to_path_buf(),
                cause,
            })
        }
    };
    Ok(Some(parse(&bytes)))
}

/// Splits off the first line (without its newline) of `bytes`.
fn first_line(bytes: &[u8]) -> Option<(&[u8], &[u8])> {
    let i = bytes.iter().position(|&b| b == b'\n')?;
    Some((&bytes[..i], &bytes[i + 1..]))
}

/// Parses a journal's bytes: magic line, `manifest N`, N bytes of TOML, `done` records.
fn parse(bytes: &[u8]) -> std::result::Result<Contents, ()> {
    let (magic, rest) = first_line(bytes).ok_or(())?;
    if magic != MAGIC.as_bytes() {
        return Err(());
    }
    let (len_line, rest) = first_line(rest).ok_or(())?;
    let len: usize = std::str::from_utf8(len_line)
        .ok()
        .and_then(|l| l.strip_prefix("manifest "))
        .and_then(|n| n.parse().ok())
        .ok_or(())?;
    if len > rest.len() {
        return Err(());
    }
    let (header, records) = rest.split_at(len);
    let manifest = std::str::from_utf8(header)
        .ok()
        .and_then(|t| Manifest::from_toml(t).ok())
        .ok_or(())?;
    if manifest.format != FORMAT {
        return Err(());
    }
    let text = String::from_utf8_lossy(records);
    // Only complete lines count: a kill during an append leaves a torn last line.
    let complete = match text.rfind('\n') {
        Some(i) => &text[..i + 1],
        None => "",
    };
    let mut done = Vec::new();
    let mut checksums = BTreeMap::new();
    let mut tiles = Vec::new();
    for line in complete.lines() {
        if let Some(rest) = line.strip_prefix("tile ") {
            tiles.push(parse_tile(rest).ok_or(())?);
            continue;
        }
        let rest = line.strip_prefix("done ").ok_or(())?;
        let mut parts = rest.split_whitespace();
        let i = parts
            .next()
            .and_then(|i| i.parse::<usize>().ok())
            .ok_or(())?;
        done.push(i);
        if let Some(c) = parts.next() {
            checksums.insert(i, u64::from_str_radix(c, 16).map_err(|_| ())?);
        }
    }
    done.sort_unstable();
    done.dedup();
    Ok(Contents {
        manifest,
        done,
        checksums,
        tiles,
    })
}

/// A `tile` line after its keyword: `LEVEL COL ROW OFFSET LEN CHECKSUM` (the checksum hex).
fn parse_tile(rest: &str) -> Option<StoredTile> {
    let mut parts = rest.split_whitespace();
    let mut int = || parts.next()?.parse::<u64>().ok();
    let (level, col, row, offset, len) = (int()?, int()?, int()?, int()?, int()?);
    let checksum = u64::from_str_radix(parts.next()?, 16).ok()?;
    if parts.next().is_some() {
        return None;
    }
    let key = (
        usize::try_from(level).ok()?,
        usize::try_from(col).ok()?,
        usize::try_from(row).ok()?,
    );
    Some(StoredTile {
        key,
        offset,
        len,
        checksum,
    })
}

/// Reads the journal at `path` and compares it with the render `now`.
pub fn inspect(path: &Path, now: &Manifest) -> Result<Existing> {
    Ok(match read(path)? {
        None => Existing::None,
        Some(Err(())) => Existing::Corrupt,
        Some(Ok(c)) => {
            let changes = c.manifest.changes(now);
            if changes.is_empty() {
                Existing::Matches(c.checksums.into_iter().collect(), c.tiles)
            } else {
                Existing::Differs(changes)
            }
        }
    })
}

/// The length of the first `len` bytes of `file` up to and with its last newline (`len` if
/// it ends with one, 0 if it has none).
fn complete_lines_end(file: &File, len: u64) -> std::io::Result<u64> {
    use std::os::unix::fs::FileExt;
    let mut end = len;
    let mut buf = vec![0u8; 4096];
    while end > 0 {
        let start = end.saturating_sub(buf.len() as u64);
        let part = &mut buf[..(end - start) as usize];
        file.read_exact_at(part, start)?;
        if let Some(i) = part.iter().rposition(|&b| b == b'\n') {
            return Ok(start + i as u64 + 1);
        }
        end = start;
    }
    Ok(0)
}

/// An open journal, appended to at each checkpoint.
#[derive(Debug)]
pub struct Journal {
    path: PathBuf,
    file: File,
}

impl Journal {
    /// Starts a new journal (replacing any file at `path`) for the render `manifest`.
    pub fn create(path: &Path, manifest: &Manifest) -> Result<Self> {
        let io = |cause| Error::Io {
            path: path.to_path_buf(),
            cause,
        };
        let toml = manifest.to_toml().map_err(|e| Error::Write {
            path: path.to_path_buf(),
            message: format!("cannot record the render's manifest: {e}"),
        })?;
        let text = format!("{MAGIC}\nmanifest {}\n{toml}", toml.len());
        let tmp = temporary_path(path);
        {
            let mut f = File::create(&tmp).map_err(io)?;
            f.write_all(text.as_bytes()).map_err(io)?;
            f.sync_all().map_err(io)?;
        }
        std::fs::rename(&tmp, path).map_err(io)?;
        super::fsync_dir_of(path).map_err(io)?;
        Self::append_to(path)
    }

    /// Opens an existing journal for appending.
    pub fn append_to(path: &Path) -> Result<Self> {
        let io = |cause| Error::Io {
            path: path.to_path_buf(),
            cause,
        };
        let file = OpenOptions::new()
            .read(true)
            .append(true)
            .open(path)
            .map_err(io)?;
        // A kill or a full disk during an append can leave a torn last line, which reading
        // ignores; an append after it would run into it, and the journal would no longer
        // read: it goes first.
        let len = file.metadata().map_err(io)?.len();
        let keep = complete_lines_end(&file, len).map_err(io)?;
        if keep < len {
            file.set_len(keep).map_err(io)?;
            file.sync_data().map_err(io)?;
        }
        Ok(Self {
            path: path.to_path_buf(),
            file,
        })
    }

    /// Deletes the journal (the render is finished).
    pub fn remove(self) -> Result<()> {
        drop(self.file);
        std::fs::remove_file(&self.path).map_err(|cause| Error::Io {
            path: self.path.clone(),
            cause,
        })
    }

    /// Records `blocks` (index, tile checksum) as durably written in the staging file and
    /// `tiles` as durably in the tile store: append, then fsync.
    pub fn record(&mut self, blocks: &[(usize, u64)], tiles: &[StoredTile]) -> Result<()> {
        if blocks.is_empty() && tiles.is_empty() {
            return Ok(());
        }
        let mut text = String::with_capacity(blocks.len() * 26 + tiles.len() * 48);
        for t in tiles {
            let (l, c, r) = t.key;
            text.push_str(&format!(
                "tile {l} {c} {r} {} {} {:016x}\n",
                t.offset, t.len, t.checksum
            ));
        }
        for (b, c) in blocks {
            text.push_str(&format!("done {b} {c:016x}\n"));
        }
        let io = |cause| Error::Io {
            path: self.path.clone(),
            cause,
        };
        self.file.write_all(text.as_bytes()).map_err(io)?;
        self.file.sync_data().map_err(io)
    }
}

#[cfg(test)]
mod tests;
