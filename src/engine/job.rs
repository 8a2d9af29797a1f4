//! What a render is asked to do: the job and its parameters' bounds, the region resolved
//! against the raster, the preview, and where the render's files go.

use std::path::PathBuf;
use std::time::Duration;

use crate::error::{Error, Result};
use crate::grid::Window;
use crate::io::cog::{finishing_path, staging_path};
use crate::io::journal;
use crate::io::sink::{CogOptions, OutputType, StagingCodec};
use crate::io::source::DemSource;
use crate::io::{guard, preview};
use crate::plan::Shard;
use crate::products::Product;

/// Which part of the raster to render.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[non_exhaustive]
pub enum Region {
    /// The whole raster.
    #[default]
    Whole,
    /// A window in cells (`--window col row w h`).
    Window(Window),
    /// A rectangle in map units (`--extent xmin ymin xmax ymax`), widened to whole cells.
    Extent {
        /// West edge.
        xmin: f64,
        /// South edge.
        ymin: f64,
        /// East edge.
        xmax: f64,
        /// North edge.
        ymax: f64,
    },
}

impl Region {
    /// Checks what can be checked without the raster: a window is not empty and its end
    /// (`col + width`, `row + height`) fits in a `usize` (wrapped, it could look inside the
    /// raster); an extent is finite with `xmin < xmax` and `ymin < ymax`.
    pub fn validate(&self) -> Result<()> {
        let why = match *self {
            Region::Whole => return Ok(()),
            Region::Window(win) => {
                if win.width == 0 || win.height == 0 {
                    " width and height must be > 0"
                } else if win.checked_col_end().is_none() || win.checked_row_end().is_none() {
                    " ends beyond the largest cell index"
                } else {
                    return Ok(());
                }
            }
            Region::Extent {
                xmin,
                ymin,
                xmax,
                ymax,
            } => {
                let finite = [xmin, ymin, xmax, ymax].iter().all(|v| v.is_finite());
                if finite && xmin < xmax && ymin < ymax {
                    return Ok(());
                }
                "; it must be finite XMIN YMIN XMAX YMAX with XMIN < XMAX and YMIN < YMAX"
            }
        };
        Err(self.refused(why))
    }

    /// The error of a region the raster or the bounds refuse: the flag (`window` or
    /// `extent`), the region as the user gave it (`col 1 row 2 size 3x4`, `XMIN YMIN XMAX
    /// YMAX`), then `why`.
    fn refused(&self, why: &str) -> Error {
        let (name, given) = match *self {
            Region::Whole => ("window", "the whole raster".to_string()),
            Region::Window(win) => ("window", win.to_string()),
            Region::Extent {
                xmin,
                ymin,
                xmax,
                ymax,
            } => ("extent", format!("{xmin} {ymin} {xmax} {ymax}")),
        };
        Error::InvalidParameter {
            name,
            message: format!("{given}{why}"),
        }
    }
}

/// How to treat an existing partial output.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
pub enum ResumeMode {
    /// Resume if the journal matches this render, else start over.
    #[default]
    Auto,
    /// Resume or fail (`--resume`): refuse if the journal is missing or from another render.
    Required,
}

/// The memory budget (`--memory`, MiB) of a render that names none, and of an assembly.
pub const DEFAULT_MEMORY_MIB: usize = 1024;

/// A validated `ao` job.
#[derive(Debug, Clone)]
pub struct RenderJob {
    /// Input DEM.
    pub input: PathBuf,
    /// Output file.
    pub output: PathBuf,
    /// Band of the input (1-based).
    pub band: usize,
    /// GDAL open options of the input (`NAME=VALUE`, `--oo`).
    pub open_options: Vec<String>,
    /// Elevation multiplier applied after unit conversion.
    pub zfactor: f64,
    /// What to render.
    pub product: Product,
    /// Output encoding.
    pub output_type: OutputType,
    /// The COG's creation options (codec, level, tile size, overviews).
    pub cog: CogOptions,
    /// Storage of the staging file.
    pub staging: StagingCodec,
    /// Worker threads (`None` = all cores).
    pub threads: Option<usize>,
    /// Block side in cells.
    pub block_size: usize,
    /// Memory budget in MiB.
    pub memory_mib: usize,
    /// What to render.
    pub region: Region,
    /// Resume policy.
    pub resume: ResumeMode,
    /// Time between commits of the staging file (each commit closes and reopens it).
    pub checkpoint: Duration,
    /// Render only this shard of the plan; `output` is then a directory shared by all shards.
    pub shard: Option<Shard>,
    /// A PNG preview of the finished output (not for shards), written under the render's
    /// lock once the COG is in place ([`crate::io::preview::write_preview`]), and checked
    /// with the render's own files before anything is written, so that it cannot be an input
    /// or the output.
    pub preview: Option<Preview>,
    /// The recipe file the product was read from (`render`), if any: checked with the
    /// inputs, so that neither the output nor the preview can replace it.
    pub recipe: Option<PathBuf>,
    /// Whether a fresh render builds its COG as the blocks come ([`crate::io::cog_stream`]),
    /// so that the finish only copies encoded tiles; else the finish uses the workers' tiles
    /// (`encode_on_workers`) or reads the staging file. The same bytes either way. Off by default:
    /// on a machine whose cores the kernel keeps busy the encodes only move into the kernel's
    /// time, and there cost more than they do after it (the exact path at radius 30 ran
    /// about 5 % longer in all, a cheap preset about 7 % shorter; docs/performance.md).
    pub stream_cog: bool,
    /// Whether the workers encode the COG's tiles of each block they compute, right after
    /// its kernel ([`crate::io::block_tiles`]): its base tiles, the overview tiles made of
    /// its cells alone, and every overview tile the tiles stored so far complete (the
    /// overviews built as the blocks arrive), so that the finish makes only the tiles of
    /// blocks a resume found done or all nodata (and those over them), and copies; else the
    /// finish makes every tile from the staging file. A shard's workers encode into its
    /// tile store (or, staged in a part file, its pack) likewise. At odd sizes (the first overview level not half the base) the
    /// workers encode only the base tiles, and the writer makes the overview tiles from the
    /// store's base tiles or the staging file's strips as the blocks complete them (when
    /// the feed fits in the writer's share of the memory budget; else the finish reads the
    /// staging file). The same bytes either way; only for block sizes that are multiples of
    /// the COG's tile size and a disk with room for the tiles (`stream_cog` wins when both
    /// are set). On by default: the work is the same, but the time after the last block
    /// shrinks to about 2 % of a render (docs/performance.md).
    pub encode_on_workers: bool,
    /// Whether a render whose workers make every tile it needs in the tile store (with
    /// `encode_on_workers` and without `stream_cog`: blocks of whole tiles, room for an
    /// encoder and, at odd sizes, for the overview feed; a shard always, its pack sealed
    /// from the store) is staged in its tile store alone, with no staging GeoTIFF (a
    /// shard: no part file). Off keeps the staging GeoTIFF beside the
    /// store: a measurement switch (the CLI's `TERRAIN_AO_WORKER_TILES=staged`), the same
    /// bytes either way.
    pub stage_in_tile_store: bool,
    /// Print a timestamped line per phase of the render to stderr, for measuring its fixed
    /// costs (`docs/performance.md`; the CLI sets it from `TERRAIN_AO_TIMINGS`).
    pub timings: bool,
}

/// A quick-look PNG of a render's output (`render --preview PNG --preview-size N`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Preview {
    /// The PNG file.
    pub path: PathBuf,
    /// Longer side in pixels.
    pub max_size: usize,
}

/// Smallest block side accepted (cells).
pub const MIN_BLOCK: usize = 16;
/// Largest block side accepted (cells).
pub const MAX_BLOCK: usize = 65536;
/// Default longer side of a preview (pixels).
pub const DEFAULT_PREVIEW_SIZE: usize = 1600;
/// Smallest and largest preview side accepted (pixels).
pub const PREVIEW_SIZES: std::ops::RangeInclusive<usize> = 16..=65536;

impl RenderJob {
    /// Checks every setting that can be checked without opening the DEM (the product's
    /// parameters are checked when it is bound to the raster, the memory budget's lower bound
    /// once the blocks are known); [`super::render_ao`] calls it first, the CLI before any
    /// I/O.
    pub fn validate(&self) -> Result<()> {
        let invalid = |name, message: String| Err(Error::InvalidParameter { name, message });
        crate::kernel::validate_zfactor(self.zfactor)?;
        crate::io::source::validate_open_options(&self.open_options)?;
        if self.band < 1 {
            return invalid("band", "bands are numbered from 1".into());
        }
        check_threads(self.threads)?;
        if !(MIN_BLOCK..=MAX_BLOCK).contains(&self.block_size) {
            return invalid(
                "block",
                format!(
                    "{}; it must be between {MIN_BLOCK} and {MAX_BLOCK} cells",
                    self.block_size
                ),
            );
        }
        super::memory::memory_budget_bytes(self.memory_mib)?;
        self.cog.validate()?;
        self.region.validate()?;
        if let Some(p) = &self.preview {
            if !PREVIEW_SIZES.contains(&p.max_size) {
                return invalid(
                    "preview-size",
                    format!(
                        "{}; it must be between {} and {}",
                        p.max_size,
                        PREVIEW_SIZES.start(),
                        PREVIEW_SIZES.end()
                    ),
                );
            }
        }
        Ok(())
    }

    /// A job with the defaults of the CLI for everything but the paths.
    pub fn new(input: impl Into<PathBuf>, output: impl Into<PathBuf>) -> Self {
        Self {
            input: input.into(),
            output: output.into(),
            band: 1,
            open_options: Vec::new(),
            zfactor: 1.0,
            product: Product::default(),
            output_type: OutputType::U8,
            cog: CogOptions::default(),
            staging: StagingCodec::Auto,
            threads: None,
            block_size: 1024,
            memory_mib: DEFAULT_MEMORY_MIB,
            region: Region::Whole,
            resume: ResumeMode::Auto,
            checkpoint: Duration::from_secs(5),
            shard: None,
            preview: None,
            recipe: None,
            stream_cog: false,
            encode_on_workers: true,
            stage_in_tile_store: true,
            timings: false,
        }
    }
}

/// Where a render's files go.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OutputPaths {
    /// The staging GeoTIFF.
    pub staging: PathBuf,
    /// The journal next to it.
    pub journal: PathBuf,
    /// The render's journaled tile store (`OUT.partial.tiles`: the tiles the workers
    /// encoded, [`crate::io::block_tiles::TilesAt::Journaled`]); a shard's is
    /// `part-I-of-N.partial.tiles`, sealed into its pack when its blocks are done.
    pub tiles: Option<PathBuf>,
    /// The finished COG, or `None` for a shard (assembled later).
    pub cog: Option<PathBuf>,
    /// The lock file held for the whole render ([`guard::OutputLock`]).
    pub lock: PathBuf,
}

/// File name stem of shard `s`'s part file in the shared output directory.
pub fn part_stem(s: Shard) -> String {
    format!("part-{:05}-of-{:05}", s.index, s.count)
}

impl OutputPaths {
    /// The paths of `job`: `OUT.partial.tif` + `OUT.partial.journal` (and the tile store
    /// `OUT.partial.tiles`) -> `OUT`, locked by `OUT.partial.lock`, or for a shard
    /// `OUTDIR/part-I-of-N.tif` + `.journal` (and `.partial.tiles`, sealed into the pack
    /// `.tiles`), locked by `.lock`.
    pub fn of(job: &RenderJob) -> Self {
        match job.shard {
            None => Self {
                staging: staging_path(&job.output),
                journal: journal::journal_path(&job.output),
                tiles: Some(tiles_path(&job.output)),
                cog: Some(job.output.clone()),
                lock: lock_path(&job.output),
            },
            Some(s) => Self {
                staging: job.output.join(format!("{}.tif", part_stem(s))),
                journal: job.output.join(format!("{}.journal", part_stem(s))),
                tiles: Some(job.output.join(format!("{}.partial.tiles", part_stem(s)))),
                cog: None,
                lock: job.output.join(format!("{}.lock", part_stem(s))),
            },
        }
    }

    /// Every file the render may create, replace or delete, with its role for messages: the
    /// output first.
    pub fn written_files(&self) -> Vec<(PathBuf, &'static str)> {
        match &self.cog {
            Some(cog) => {
                let mut files = cog_written_files(cog);
                files.extend([
                    (self.journal.clone(), "journal"),
                    (tiles_path(cog), "tile store"),
                    (
                        journal::temporary_path(&self.journal),
                        "journal's temporary file",
                    ),
                ]);
                files
            }
            None => vec![
                (self.staging.clone(), "part file"),
                (guard::aux_path(&self.staging), "side file"),
                (crate::assemble::pack_path(&self.staging), "tile pack"),
                (
                    crate::io::tile_store::pack_temporary_path(&crate::assemble::pack_path(
                        &self.staging,
                    )),
                    "tile pack's temporary file",
                ),
                (
                    self.tiles.clone().unwrap_or_else(|| self.staging.clone()),
                    "part tile store",
                ),
                (self.journal.clone(), "part journal"),
                (
                    journal::temporary_path(&self.journal),
                    "part journal's temporary file",
                ),
                (self.lock.clone(), "lock file"),
            ],
        }
    }
}

/// The files that making the COG `cog` from its staging file creates, replaces or deletes (a
/// render's or an assembly's), with their roles: the output first.
pub(crate) fn cog_written_files(cog: &std::path::Path) -> Vec<(PathBuf, &'static str)> {
    let staging = staging_path(cog);
    let fin = finishing_path(cog);
    vec![
        (cog.to_path_buf(), "output"),
        (guard::aux_path(cog), "side file"),
        (staging.clone(), "partial output"),
        (guard::aux_path(&staging), "side file"),
        (guard::aux_path(&fin), "side file"),
        (fin, "partial COG"),
        (lock_path(cog), "lock file"),
    ]
}

/// The journaled tile store of the render of `output` ([`OutputPaths::tiles`]).
pub fn tiles_path(output: &std::path::Path) -> PathBuf {
    let mut s = output.as_os_str().to_owned();
    s.push(".partial.tiles");
    PathBuf::from(s)
}

/// The lock file of the output `output` (a render's or an assembly's).
pub fn lock_path(output: &std::path::Path) -> PathBuf {
    let mut s = output.as_os_str().to_owned();
    s.push(".partial.lock");
    PathBuf::from(s)
}

/// Refuses, before anything is written, a render whose files (`paths`, and the preview the
/// caller will write) are not all absent or regular files, or include a file it reads: the
/// DEM and every file GDAL reads for it, the product's input rasters and theirs.
pub(crate) fn check_render_files(job: &RenderJob, paths: &OutputPaths) -> Result<()> {
    let mut reads = guard::Reads::default();
    reads.add_raster(&job.input, "input DEM");
    for mask in job.product.input_files() {
        reads.add_raster(&mask, "mask raster");
    }
    if let Some(recipe) = &job.recipe {
        reads.add(recipe, format!("the recipe {}", recipe.display()));
    }
    let written = paths.written_files();
    guard::check_writes(&written, &reads, "output")?;
    if let Some(p) = &job.preview {
        // The render's own files are as much out of bounds for the preview as the inputs.
        for (path, what) in &written {
            reads.add(path, format!("the {what} {}", path.display()));
        }
        guard::check_writes(&preview::written_files(&p.path), &reads, "preview")?;
    }
    Ok(())
}

/// Most worker threads a render may ask for: 4 per core the system makes available (1 where
/// it does not say). More only adds switching between threads (10000 threads on a 200 x 200
/// DEM took minutes and starved the machine) and memory for their stacks.
pub fn max_threads() -> usize {
    available_cores().saturating_mul(4)
}

/// Cores the system makes available to this process (1 where it does not say).
fn available_cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Checks `--threads` (`None`: one per core): 1 to [`max_threads`].
pub fn check_threads(threads: Option<usize>) -> Result<()> {
    let max = max_threads();
    match threads {
        Some(n) if n == 0 || n > max => Err(Error::InvalidParameter {
            name: "threads",
            message: format!(
                "{n}; it must be between 1 and {max} (4 x the {} cores available)",
                available_cores()
            ),
        }),
        _ => Ok(()),
    }
}

/// Longest time between commits of the staging file (seconds): a day. A longer one means
/// never committing, which `--resume` could not use.
pub const MAX_CHECKPOINT_SECS: f64 = 86_400.0;

/// The time between commits for `--checkpoint-secs`: 0 (commit after every block) to
/// [`MAX_CHECKPOINT_SECS`].
pub fn checkpoint_from_secs(secs: f64) -> Result<Duration> {
    Duration::try_from_secs_f64(secs)
        .ok()
        .filter(|_| secs <= MAX_CHECKPOINT_SECS)
        .ok_or_else(|| Error::InvalidParameter {
            name: "checkpoint-secs",
            message: format!("{secs:?}; it must be between 0 and {MAX_CHECKPOINT_SECS} seconds"),
        })
}

/// Resolves the region to a window of a `width x height` raster.
pub fn resolve_region(region: Region, src: &DemSource) -> Result<Window> {
    let (w, h) = (src.width(), src.height());
    region.validate()?;
    match region {
        Region::Whole => Ok(Window::new(0, 0, w, h)),
        Region::Window(win) => {
            if win.width == 0 || win.height == 0 || !Window::new(0, 0, w, h).contains(&win) {
                return Err(
                    region.refused(&format!(" is empty or not inside the raster ({w} x {h})"))
                );
            }
            Ok(win)
        }
        Region::Extent {
            xmin,
            ymin,
            xmax,
            ymax,
        } => {
            let g = src.georef().geotransform.0;
            let cols = [(xmin - g[0]) / g[1], (xmax - g[0]) / g[1]];
            let rows = [(ymin - g[3]) / g[5], (ymax - g[3]) / g[5]];
            let c0 = cols[0].min(cols[1]).floor().max(0.0);
            let c1 = cols[0].max(cols[1]).ceil().min(w as f64);
            let r0 = rows[0].min(rows[1]).floor().max(0.0);
            let r1 = rows[0].max(rows[1]).ceil().min(h as f64);
            // Non-finite quotients (huge extents, tiny cells) clamp to the raster's edges.
            if !(c1 > c0 && r1 > r0) {
                return Err(region.refused(" is empty or does not overlap the raster"));
            }
            Ok(Window::new(
                c0 as usize,
                r0 as usize,
                (c1 - c0) as usize,
                (r1 - r0) as usize,
            ))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_job_is_checked_whole_before_any_input_is_opened() {
        let job = || RenderJob::new("/nonexistent/dem.tif", "/nonexistent/out.tif");
        assert!(job().validate().is_ok());
        let refused = |j: RenderJob, flag: &str| {
            let e = j.validate().expect_err(flag).to_string();
            assert!(
                e.starts_with(&format!("invalid parameter --{flag}: ")),
                "{e}"
            );
            // The engine refuses it the same way, before it looks for the DEM.
            let r = crate::engine::render_ao(&j, &crate::engine::NoProgress);
            assert_eq!(r.map(|_| ()).unwrap_err().to_string(), e);
        };
        refused(RenderJob { band: 0, ..job() }, "band");
        refused(
            RenderJob {
                block_size: 8,
                ..job()
            },
            "block",
        );
        refused(
            RenderJob {
                block_size: MAX_BLOCK + 1,
                ..job()
            },
            "block",
        );
        refused(
            RenderJob {
                zfactor: f64::NAN,
                ..job()
            },
            "zfactor",
        );
        refused(
            RenderJob {
                threads: Some(0),
                ..job()
            },
            "threads",
        );
        refused(
            RenderJob {
                open_options: vec!["NOVALUE".into()],
                ..job()
            },
            "oo",
        );
        refused(
            RenderJob {
                preview: Some(Preview {
                    path: "/nonexistent/p.png".into(),
                    max_size: 1,
                }),
                ..job()
            },
            "preview-size",
        );
        let cog = |f: &dyn Fn(&mut CogOptions)| {
            let mut j = job();
            f(&mut j.cog);
            j
        };
        refused(cog(&|c| c.level = Some(13)), "level");
        refused(
            cog(&|c| {
                c.compression = crate::io::sink::Compression::Lzw;
                c.level = Some(1)
            }),
            "level",
        );
        refused(cog(&|c| c.block_size = 2048), "blocksize");
    }

    #[test]
    fn threads_checkpoints_and_regions_are_checked_in_the_library() {
        let max = max_threads();
        assert!(max >= 4);
        assert!(check_threads(None).is_ok());
        assert!(check_threads(Some(1)).is_ok() && check_threads(Some(max)).is_ok());
        for bad in [0, max + 1, usize::MAX] {
            assert!(check_threads(Some(bad)).is_err(), "{bad}");
        }
        assert_eq!(checkpoint_from_secs(0.0).unwrap(), Duration::ZERO);
        assert_eq!(
            checkpoint_from_secs(86_400.0).unwrap(),
            Duration::from_secs(86_400)
        );
        for bad in [86_400.5, 1e300, -1.0, f64::INFINITY, f64::NAN] {
            assert!(checkpoint_from_secs(bad).is_err(), "{bad}");
        }
        let window = |c, r, w, h| Region::Window(Window::new(c, r, w, h)).validate();
        assert!(window(5, 5, 10, 10).is_ok());
        assert!(window(usize::MAX - 10, 0, 10, 1).is_ok());
        assert!(window(usize::MAX - 49, 0, 80, 20).is_err());
        assert!(window(0, usize::MAX, 1, 2).is_err());
        assert!(window(0, 0, 0, 2).is_err());
        let extent = |xmin, ymin, xmax, ymax| {
            Region::Extent {
                xmin,
                ymin,
                xmax,
                ymax,
            }
            .validate()
        };
        assert!(extent(-f64::MAX, -f64::MAX, f64::MAX, f64::MAX).is_ok());
        assert!(extent(10.0, 0.0, 5.0, 1.0).is_err());
        assert!(extent(0.0, 10.0, 5.0, 1.0).is_err());
        assert!(extent(0.0, 0.0, f64::INFINITY, 1.0).is_err());
        assert!(extent(f64::NAN, 0.0, 1.0, 1.0).is_err());
    }
}
