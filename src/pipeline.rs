//! The streaming engine: DEMs of any size through a block product (AO, hillshade, a recipe)
//! with bounded memory.
//!
//! ```text
//!  reader thread ──(bounded)──► compute (rayon pool, 4+ blocks) ──(bounded, tiles)──► writer
//!  own DemSource                 kernel per block                                    thread
//!  recycled buffers              encode (u8/u16)                                     Staging + Journal
//! ```
//!
//! - The [`BlockPlan`] splits the rendered window into blocks; blocks already in the journal
//!   (resume) are skipped, blocks whose core is all nodata are journaled without computing.
//! - One reader thread owns its own GDAL dataset, reads each block's window (core plus halo,
//!   clipped to the raster) into a reusable buffer and pads it by edge replication into a
//!   recycled block buffer ([`crate::buffers`]).
//! - The compute stage runs up to [`COMPUTE_BLOCKS`] blocks (threads + 2 on larger machines,
//!   as the budget allows) at a time as tasks on the pool. With at least threads + 2 blocks
//!   in compute each task computes its block whole on one thread ([`Split::Serial`]): a
//!   thread whose block is done or waiting for the writer has other blocks to start, and
//!   no task splitting, stealing or waiting happens inside a block. Otherwise, and for the
//!   render's last blocks, a block splits its rows over every worker ([`Split::Rows`]), so
//!   a one-block render uses every core too. Each task then encodes its tile and hands it
//!   to the writer; meanwhile the reader prefetches the next blocks.
//! - Exactly one writer thread owns the output: staging GeoTIFF, periodic commits (close,
//!   fsync, reopen) followed by journal appends, and finally the COG. Its queue holds encoded
//!   tiles (many per block slot of memory), so the workers ride through a commit.
//!
//! **Memory bound** (`--memory`): GDAL's block cache gets a quarter of the budget (16 to
//! 256 MiB); the rest, less a fixed 48 MiB for code, rayon stacks and small buffers, pays for
//! blocks in flight: each costs its padded input (4 bytes per cell), the reader's raw window
//! (4 bytes per cell), the A values of its core (4 bytes) and the encoded tile (up to 5 bytes
//! per core cell), plus the product's scratch (the fast paths' coarse levels: 8 bytes per
//! cell; the pre-smoothed copy: 20). One block is being read, up to [`COMPUTE_BLOCKS`] (or
//! threads + 2) computed (as many as fit, at least 2) and one written; the queues between
//! the stages get what remains (at most 8 blocks, at least one each; the writer's share as
//! encoded tiles, up to 64). A budget that cannot hold that is an error naming what the
//! fixed part (GDAL's cache and the overhead) takes and the smallest budget that holds the
//! blocks, or a smaller `--block`; budgets whose bytes would not fit a `usize` are refused. Recycled buffers never outnumber those once in use at the same time
//! ([`crate::buffers`]). Not covered: GDAL's own overhead outside its cache (drivers, VRT
//! source handles) and the COG driver's temporary overview file, which lives on disk.

use std::path::PathBuf;
use std::time::{Duration, Instant, UNIX_EPOCH};

use crossbeam_channel::{bounded, Receiver, Sender};

use crate::buffers::RenderBuffers;
use crate::error::{Error, Result};
use crate::grid::{CellSize, Window};
use crate::io::cog::{finishing_path, staging_path, Staging, Tile};
use crate::io::journal::{self, Existing, Fingerprint, Journal};
use crate::io::sink::{self, Compression, OutputSpec, OutputType, StagingCodec};
use crate::io::source::DemSource;
use crate::io::{guard, preview};
use crate::kernel::{clipped_window, Backend, DemBlock, Serial};
use crate::plan::{shard_range, BlockPlan, PlannedBlock, Shard, TILE_SIZE};
use crate::products::{BlockKernel, Product};
use crate::render::{Progress, Split};

/// Which part of the raster to render.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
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
        match *self {
            Region::Whole => Ok(()),
            Region::Window(win) => {
                let message = if win.width == 0 || win.height == 0 {
                    "width and height must be > 0"
                } else if win.checked_col_end().is_none() || win.checked_row_end().is_none() {
                    "ends beyond the largest cell index"
                } else {
                    return Ok(());
                };
                Err(Error::InvalidParameter {
                    name: "window",
                    message: format!("{win} {message}"),
                })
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
                Err(Error::InvalidParameter {
                    name: "extent",
                    message: format!(
                        "{xmin} {ymin} {xmax} {ymax}; it must be finite XMIN YMIN XMAX YMAX with \
                         XMIN < XMAX and YMIN < YMAX"
                    ),
                })
            }
        }
    }
}

/// How to treat an existing partial output.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ResumeMode {
    /// Resume if the journal matches this render, else start over.
    #[default]
    Auto,
    /// Resume or fail (`--resume`): refuse if the journal is missing or from another render.
    Required,
}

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
    /// Output compression.
    pub compression: Compression,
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
}

/// A quick-look PNG of a render's output (`render --preview PNG --preview-size N`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Preview {
    /// The PNG file.
    pub path: PathBuf,
    /// Longer side in pixels.
    pub max_size: usize,
}

impl RenderJob {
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
            compression: Compression::Deflate,
            staging: StagingCodec::Auto,
            threads: None,
            block_size: 1024,
            memory_mib: 1024,
            region: Region::Whole,
            resume: ResumeMode::Auto,
            checkpoint: Duration::from_secs(5),
            shard: None,
            preview: None,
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
    /// The paths of `job`: `OUT.partial.tif` + `OUT.partial.journal` -> `OUT`, locked by
    /// `OUT.partial.lock`, or for a shard `OUTDIR/part-I-of-N.tif` + `.journal`, locked by
    /// `.lock`.
    pub fn of(job: &RenderJob) -> Self {
        match job.shard {
            None => Self {
                staging: staging_path(&job.output),
                journal: journal::journal_path(&job.output),
                cog: Some(job.output.clone()),
                lock: lock_path(&job.output),
            },
            Some(s) => Self {
                staging: job.output.join(format!("{}.tif", part_stem(s))),
                journal: job.output.join(format!("{}.journal", part_stem(s))),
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

/// The lock file of the output `output` (a render's or an assembly's).
pub fn lock_path(output: &std::path::Path) -> PathBuf {
    let mut s = output.as_os_str().to_owned();
    s.push(".partial.lock");
    PathBuf::from(s)
}

/// Refuses, before anything is written, a render whose files (`paths`, and the preview the
/// caller will write) are not all absent or regular files, or include a file it reads: the
/// DEM and every file GDAL reads for it, the product's input rasters and theirs.
fn check_render_files(job: &RenderJob, paths: &OutputPaths) -> Result<()> {
    let mut reads = guard::Reads::default();
    reads.add_raster(&job.input, "input DEM");
    for mask in job.product.input_files() {
        reads.add_raster(&mask, "mask raster");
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

/// What a render did.
#[derive(Debug, Clone, Default)]
pub struct RenderReport {
    /// Output width in cells.
    pub width: usize,
    /// Output height in cells.
    pub height: usize,
    /// Blocks in the plan.
    pub blocks: usize,
    /// Blocks computed by this run.
    pub computed: usize,
    /// Blocks skipped because their core is all nodata.
    pub empty: usize,
    /// Blocks found done in the journal.
    pub resumed: usize,
    /// Wall time during which the kernel ran on at least one block (compute stage). Sharing
    /// the cores with reader and writer stretches it: see `kernel_cpu` for the kernel's work.
    pub kernel_time: Duration,
    /// CPU time the kernel used: the worker pool's CPU time over the compute stage minus the
    /// time its tasks spent encoding tiles and handing them to the writer (Linux; includes
    /// the pool's own scheduling and any spinning while idle, which is small).
    pub kernel_cpu: Option<Duration>,
    /// CPU time the pool's tasks spent encoding tiles and handing them to the writer.
    pub encode_cpu: Option<Duration>,
    /// Worker threads in the pool.
    pub threads: usize,
    /// Time spent turning the staging file into the COG.
    pub finish_time: Duration,
    /// Total wall time.
    pub total_time: Duration,
    /// Ray samples evaluated (cells x rays x samples per ray).
    pub samples: u64,
    /// CPU time of the reader thread (reading and decoding the input, padding blocks), where
    /// the platform reports it (Linux).
    pub reader_cpu: Option<Duration>,
    /// CPU time of the writer thread in the AO phase (staging writes, commits, journal; not
    /// the COG), where reported.
    pub writer_cpu: Option<Duration>,
}

/// CPU time (user + system) of the calling thread so far: from `/proc/thread-self/schedstat`
/// (nanoseconds) where the kernel has it, else from `/proc/thread-self/stat` (clock ticks of
/// 1/100 s, Linux's USER_HZ); `None` where neither is available.
fn thread_cpu() -> Option<Duration> {
    if let Some(ns) = std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<u64>().ok())
    {
        return Some(Duration::from_nanos(ns));
    }
    let stat = std::fs::read_to_string("/proc/thread-self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are the 12th and 13th.
    let rest = stat.rsplit_once(')')?.1;
    let mut fields = rest.split_whitespace().skip(11);
    let utime: u64 = fields.next()?.parse().ok()?;
    let stime: u64 = fields.next()?.parse().ok()?;
    Some(Duration::from_millis((utime + stime) * 10))
}

/// CPU time of every thread of `pool` so far (summed), if reported for all of them.
fn pool_cpu(pool: &rayon::ThreadPool) -> Option<Duration> {
    pool.broadcast(|_| thread_cpu()).into_iter().sum()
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

/// Cells written between flushes of the staging file when blocks do not align with tiles.
const FLUSH_CELLS: usize = 8 << 20;

/// Memory set aside for everything but blocks and GDAL's cache.
const FIXED_OVERHEAD_MIB: usize = 48;

/// Queue depths and cache size derived from the memory budget.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MemoryPlan {
    /// GDAL block cache (bytes).
    pub gdal_cache: usize,
    /// Blocks waiting between reader and compute.
    pub read_queue: usize,
    /// Encoded tiles waiting between compute and writer.
    pub write_queue: usize,
    /// Blocks the compute stage works on at once (2 to [`COMPUTE_BLOCKS`], or threads + 2).
    pub compute_blocks: usize,
}

/// What the memory plan needs to know of a render.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlanSizes {
    /// Cells of the largest block buffer (core and halo).
    pub buffer_cells: usize,
    /// Cells of the largest block core.
    pub core_cells: usize,
    /// Scratch bytes per buffer cell the product's computation allocates besides.
    pub scratch_per_cell: usize,
    /// Bytes per core cell of an encoded tile (samples and mask).
    pub tile_bytes_per_cell: usize,
    /// Worker threads.
    pub threads: usize,
    /// Block side (cells), to name in the message of a budget that cannot hold the blocks.
    pub block_size: usize,
}

/// Most encoded tiles the writer's queue holds, whatever the budget.
const MAX_WRITE_QUEUE: usize = 64;

/// Largest memory budget (MiB): 1 PiB, beyond any machine, and small enough that the budget
/// in bytes and the sums made of it fit in a 64-bit `usize`.
pub const MAX_MEMORY_MIB: usize = 1 << 30;

/// The budget of `--memory` in bytes, checked: beyond [`MAX_MEMORY_MIB`] it is refused, not
/// wrapped (2^44 MiB shifted into bytes is 0). Renders and `assemble` share it; what a
/// render needs at least depends on its blocks ([`MemoryPlan::new`] says how much).
pub fn memory_budget_bytes(memory_mib: usize) -> Result<usize> {
    memory_mib
        .checked_mul(1 << 20)
        .filter(|_| memory_mib <= MAX_MEMORY_MIB)
        .ok_or_else(|| Error::InvalidParameter {
            name: "memory",
            message: format!("{memory_mib} MiB; it must be at most {MAX_MEMORY_MIB} MiB (1 PiB)"),
        })
}

/// GDAL's block cache for a budget of `budget` bytes: a quarter of it, 16 to 256 MiB.
pub fn gdal_cache_bytes(budget: usize) -> usize {
    (budget / 4).clamp(16 << 20, 256 << 20)
}

impl MemoryPlan {
    /// Splits `memory_mib` for a render of these `sizes`.
    pub fn new(memory_mib: usize, sizes: PlanSizes) -> Result<Self> {
        let PlanSizes {
            buffer_cells,
            core_cells,
            scratch_per_cell,
            threads,
            ..
        } = sizes;
        let budget = memory_budget_bytes(memory_mib)?;
        let gdal_cache = gdal_cache_bytes(budget);
        // Saturating: a sum too large for a usize cannot fit in any budget either.
        let per_block = buffer_cells
            .saturating_mul(8)
            .saturating_add(core_cells.saturating_mul(9));
        let scratch_each = buffer_cells.saturating_mul(scratch_per_cell);
        // With `compute_blocks` in compute, the blocks left for the queues if there is at
        // least one for each (as many blocks in compute as fit, at least MIN_COMPUTE_BLOCKS).
        let fits = |budget: usize, compute_blocks: usize| {
            // Only the blocks being computed hold the product's scratch.
            let scratch = compute_blocks.saturating_mul(scratch_each);
            let taken = gdal_cache_bytes(budget)
                .saturating_add(FIXED_OVERHEAD_MIB << 20)
                .saturating_add(scratch);
            let rest = budget.saturating_sub(taken);
            let fixed = fixed_blocks(compute_blocks);
            let in_flight = rest / per_block.max(1);
            // At least one block in each queue besides.
            (in_flight >= fixed + 2).then(|| in_flight - fixed)
        };
        let Some((compute_blocks, spare)) = (MIN_COMPUTE_BLOCKS..=max_compute_blocks(threads))
            .rev()
            .find_map(|n| fits(budget, n).map(|spare| (n, spare)))
        else {
            let mib = |bytes: usize| bytes as f64 / (1 << 20) as f64;
            let left = budget.saturating_sub(gdal_cache + (FIXED_OVERHEAD_MIB << 20));
            let scratch = if scratch_each > 0 {
                format!(
                    " and {MIN_COMPUTE_BLOCKS} x {:.1} MiB of scratch",
                    mib(scratch_each)
                )
            } else {
                String::new()
            };
            // The smallest budget that fits: what is left grows with the budget.
            let fits_mib = |m: usize| fits(m << 20, MIN_COMPUTE_BLOCKS).is_some();
            let block = sizes.block_size;
            let need = if fits_mib(MAX_MEMORY_MIB) {
                let (mut lo, mut hi) = (memory_mib, MAX_MEMORY_MIB);
                while hi - lo > 1 {
                    let mid = lo + (hi - lo) / 2;
                    if fits_mib(mid) {
                        hi = mid;
                    } else {
                        lo = mid;
                    }
                }
                format!("at least {hi} MiB is needed at --block {block}, or lower --block")
            } else {
                format!("no budget up to {MAX_MEMORY_MIB} MiB holds them at --block {block}; lower --block")
            };
            return Err(Error::InvalidParameter {
                name: "memory",
                message: format!(
                    "{memory_mib} MiB; the fixed part (GDAL cache {} MiB + {FIXED_OVERHEAD_MIB} MiB \
                     overhead) leaves {} MiB for {} blocks in flight of {:.1} MiB{scratch}; {need}",
                    gdal_cache >> 20,
                    left >> 20,
                    fixed_blocks(MIN_COMPUTE_BLOCKS) + 2,
                    mib(per_block),
                ),
            });
        };
        let queues = spare.min(8);
        let read_queue = (queues / 2).max(1);
        // The writer's queue holds encoded tiles, a fraction of a block's memory each (u8: 2
        // of the 17 bytes a block slot is charged per core cell), so the same memory holds
        // several times more of them: enough to ride through a commit (0.1-0.4 s of closing
        // and fsyncing the staging file, while the workers go on at radius 5 finishing a
        // block every ~13 ms; measured, 3 alternating pairs: AO phase 4 % shorter with 36
        // tiles than with 4).
        let write_slots = (queues - read_queue).max(1);
        let tile_bytes = (sizes.core_cells * sizes.tile_bytes_per_cell).max(1);
        let write_queue =
            (write_slots * per_block / tile_bytes).clamp(write_slots, MAX_WRITE_QUEUE);
        Ok(Self {
            gdal_cache,
            read_queue,
            write_queue,
            compute_blocks,
        })
    }
}

/// Blocks held outside the queues with `compute_blocks` in compute: one being read, one
/// received and waiting for a compute slot, the compute blocks, one being written.
fn fixed_blocks(compute_blocks: usize) -> usize {
    compute_blocks + 3
}

/// Resolves the region to a window of a `width x height` raster.
pub fn resolve_region(region: Region, src: &DemSource) -> Result<Window> {
    let (w, h) = (src.width(), src.height());
    let bad = |message: String| Error::InvalidParameter {
        name: "window",
        message,
    };
    region.validate()?;
    match region {
        Region::Whole => Ok(Window::new(0, 0, w, h)),
        Region::Window(win) => {
            if win.width == 0 || win.height == 0 || !Window::new(0, 0, w, h).contains(&win) {
                return Err(bad(format!(
                    "{win} is empty or not inside the raster ({w} x {h})"
                )));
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
                return Err(Error::InvalidParameter {
                    name: "extent",
                    message: format!(
                        "{xmin} {ymin} {xmax} {ymax} is empty or does not overlap the raster"
                    ),
                });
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

/// The fingerprint of a render: input identity and every parameter that changes the output.
pub fn fingerprint(job: &RenderJob, src: &DemSource, plan: &BlockPlan) -> Fingerprint {
    let meta = std::fs::metadata(&job.input).ok();
    let size = meta.as_ref().map_or(0, |m| m.len());
    let mtime = meta
        .and_then(|m| m.modified().ok())
        .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_nanos());
    let input = std::fs::canonicalize(&job.input).unwrap_or_else(|_| job.input.clone());
    let g = src.georef().geotransform.0;
    Fingerprint {
        lines: vec![
            format!("version {}", env!("CARGO_PKG_VERSION")),
            format!(
                "input {} size={size} mtime={mtime} raster={}x{} band={} gt={:?} crs_len={}",
                input.display(),
                src.width(),
                src.height(),
                job.band,
                g,
                src.projection_wkt().len()
            ),
            format!("product {} zfactor={}", job.product.describe(), job.zfactor),
            plan_line(plan, job.output_type, job.compression),
        ]
        .into_iter()
        // Open options can change what is read; only renders that use them carry the line,
        // so journals of renders without them resume as before.
        .chain(
            (!job.open_options.is_empty())
                .then(|| format!("open-options {}", job.open_options.join(" "))),
        )
        .collect(),
    }
}

/// The machine-readable plan line of a journal (assemble rebuilds the plan from it).
fn plan_line(plan: &BlockPlan, t: OutputType, c: Compression) -> String {
    let w = plan.window;
    format!(
        "plan raster={},{} window={},{},{},{} block={} type={} compress={}",
        plan.raster_width,
        plan.raster_height,
        w.col,
        w.row,
        w.width,
        w.height,
        plan.block_size,
        match t {
            OutputType::U8 => "u8".to_string(),
            OutputType::U16 => "u16".to_string(),
            OutputType::F32 => "f32".to_string(),
            OutputType::Rgb {
                light: l,
                shadow: d,
            } => format!("rgb:{},{},{}:{},{},{}", l[0], l[1], l[2], d[0], d[1], d[2]),
        },
        match c {
            Compression::Deflate => "deflate",
            Compression::Zstd => "zstd",
            Compression::None => "none",
        }
    )
}

/// The shard line of a part's journal: which blocks the shard owns.
pub fn shard_line(shard: Shard, blocks: &std::ops::Range<usize>) -> String {
    format!(
        "shard {}/{} blocks {}..{}",
        shard.index, shard.count, blocks.start, blocks.end
    )
}

/// What the reader hands to the compute stage.
enum ReadMsg {
    /// A block to compute.
    Block(PlannedBlock, DemBlock),
    /// A block whose core is all nodata.
    Empty(PlannedBlock),
}

/// What the compute stage hands to the writer.
enum WriteMsg {
    /// A finished tile of block `index`.
    Tile(usize, Tile),
    /// Block `index` (output window) needs no writing (all nodata): only journal it.
    Skip(usize, Window),
    /// Every block was handed over: finish the output. Without it (an error elsewhere) the
    /// writer only commits what it has, for a later resume.
    Done,
}

/// Renders the AO of `job.input` into `job.output` through the block pipeline.
pub fn render_ao(job: &RenderJob, progress: &dyn Progress) -> Result<RenderReport> {
    let t0 = Instant::now();
    let paths = OutputPaths::of(job);
    if let Some(p) = &job.preview {
        if job.shard.is_some() {
            return Err(Error::InvalidParameter {
                name: "preview",
                message: "a shard has no finished output to preview; preview the assembled COG"
                    .into(),
            });
        }
        guard::check_png_name(&p.path)?;
    }
    match job.shard {
        None => sink::check_output_path(&job.output)?,
        Some(_) => {
            if job.output.exists() && !job.output.is_dir() {
                return Err(Error::Write {
                    path: job.output.clone(),
                    message: "with --shard the output must be a directory shared by all shards"
                        .into(),
                });
            }
        }
    }
    let src = DemSource::open_with_options(&job.input, job.band, job.zfactor, &job.open_options)?;
    let (rw, rh) = (src.width(), src.height());
    let georef = *src.georef();
    let kernel = job.product.bind(
        &georef,
        src.origin_m(),
        (rw, rh),
        src.projection_wkt(),
        Backend::detect(),
    )?;
    let window = resolve_region(job.region, &src)?;
    let plan = BlockPlan::new(rw, rh, window, job.block_size, |rows| {
        kernel
            .halo_for(&mut rows.map(|r| georef.cell_size(r)))
            .min(rw.max(rh) + 2)
    })?;
    let max_core = plan
        .blocks
        .iter()
        .map(|b| b.block.core.cells())
        .max()
        .unwrap_or(0);
    check_threads(job.threads)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(job.threads.unwrap_or(0))
        .thread_name(|i| format!("ao-worker-{i}"))
        .build()
        .map_err(|e| Error::InvalidParameter {
            name: "threads",
            message: e.to_string(),
        })?;
    let mem = MemoryPlan::new(
        job.memory_mib,
        PlanSizes {
            buffer_cells: plan.max_buffer_cells(),
            core_cells: max_core,
            scratch_per_cell: kernel.scratch_bytes_per_cell(),
            tile_bytes_per_cell: job.output_type.tile_bytes_per_cell(),
            threads: pool.current_num_threads(),
            block_size: job.block_size,
        },
    )?;
    crate::io::set_gdal_cache_bytes(mem.gdal_cache);

    // The blocks this run owns: all of them, or the shard's contiguous, weight-balanced run.
    let owned = match job.shard {
        None => 0..plan.len(),
        Some(shard) => {
            shard.check_blocks(plan.len())?;
            let weights = plan
                .blocks
                .iter()
                .map(|b| src.estimate_valid_cells(b.block.core))
                .collect::<Result<Vec<u64>>>()?;
            shard_range(&weights, shard)
        }
    };

    // Nothing is written before this point; from here on, only files checked here, and only
    // under the lock (which a second render to the same output finds taken).
    check_render_files(job, &paths)?;
    if job.shard.is_some() {
        // The shards' shared directory holds the lock, so it comes first.
        std::fs::create_dir_all(&job.output).map_err(|cause| Error::Io {
            path: job.output.clone(),
            cause,
        })?;
    }
    let _lock =
        guard::OutputLock::acquire(&paths.lock, paths.cog.as_ref().unwrap_or(&paths.staging))?;

    let spec = OutputSpec {
        path: job.output.clone(),
        width: window.width,
        height: window.height,
        geotransform: georef.geotransform.for_window(&window),
        projection_wkt: src.projection_wkt().to_string(),
        output_type: job.output_type,
        compression: job.compression,
        staging: job.staging,
    };
    let mut fp = fingerprint(job, &src, &plan);
    if let Some(shard) = job.shard {
        fp.lines.push(shard_line(shard, &owned));
    }
    let (staging, journal, done) =
        open_output(job, &paths, &spec, &fp, &plan, owned.len(), progress)?;
    let pending: Vec<PlannedBlock> = {
        let mut is_done = vec![false; plan.len()];
        for &d in &done {
            if d < is_done.len() {
                is_done[d] = true;
            }
        }
        plan.blocks[owned.clone()]
            .iter()
            .filter(|b| !is_done[b.index])
            .copied()
            .collect()
    };
    let mut report = RenderReport {
        width: window.width,
        height: window.height,
        blocks: owned.len(),
        resumed: owned.len() - pending.len(),
        ..Default::default()
    };

    let samples_per_cell = kernel.samples_per_cell();

    // The reader's own dataset, with the derived parameters (the elevation origin) of this one.
    let reader_src = src.reopen()?;
    progress.start("ambient occlusion", pending.len() as u64, "blocks");
    // Every block buffer in flight may come back for reuse.
    let buffers = RenderBuffers::new(mem.read_queue + mem.compute_blocks + mem.write_queue);
    let outcome = std::thread::scope(|scope| {
        // The channels live in this closure: if a stage cannot start, returning drops them
        // and a stage already running sees its peer gone and ends.
        let (read_tx, read_rx) = bounded::<Result<ReadMsg>>(mem.read_queue);
        let (write_tx, write_rx) = bounded::<WriteMsg>(mem.write_queue);
        let spawn_failed = |what: &str, cause: std::io::Error| Error::Io {
            path: PathBuf::from(format!("({what} thread)")),
            cause,
        };
        let pending = &pending;
        let buffers = &buffers;
        let reader = std::thread::Builder::new()
            .name("ao-reader".into())
            .spawn_scoped(scope, move || {
                let r = read_blocks(reader_src, rw, rh, pending, read_tx, buffers);
                (r, thread_cpu())
            })
            .map_err(|e| spawn_failed("reader", e))?;
        let paths = &paths;
        let writer = std::thread::Builder::new()
            .name("ao-writer".into())
            .spawn_scoped(scope, move || {
                write_tiles(
                    staging,
                    journal,
                    write_rx,
                    buffers,
                    job.checkpoint,
                    paths.cog.as_deref(),
                    job.output_type,
                    job.block_size.is_multiple_of(TILE_SIZE),
                    progress,
                )
            })
            .map_err(|e| spawn_failed("writer", e))?;
        let computed = compute_stage(
            kernel.as_ref(),
            &georef,
            window,
            job.output_type,
            &pool,
            &read_rx,
            &write_tx,
            &mut report,
            samples_per_cell,
            pending.len(),
            mem.compute_blocks,
            buffers,
            progress,
        );
        drop(write_tx);
        drop(read_rx);
        let (read_result, reader_cpu) = reader
            .join()
            .unwrap_or_else(|_| (Err(panicked("reader")), None));
        let write_result = writer.join().unwrap_or_else(|_| Err(panicked("writer")));
        report.reader_cpu = reader_cpu;
        report.writer_cpu = write_result.as_ref().ok().copied().flatten();
        let write_result = write_result.map(|_| ());
        // The first real cause wins: a writer failure makes the compute stage's send fail.
        write_result.and(computed).and(read_result)
    });
    outcome?;
    progress.finish();
    // Still under the lock, so two renders sharing a preview cannot interleave its writes.
    if let (Some(p), Some(cog)) = (&job.preview, &paths.cog) {
        preview::write_preview(cog, &p.path, p.max_size)?;
    }
    report.total_time = t0.elapsed();
    Ok(report)
}

fn panicked(what: &str) -> Error {
    Error::Write {
        path: PathBuf::from(what),
        message: format!("the {what} thread panicked"),
    }
}

/// Decides between resuming and starting over, and opens staging file and journal.
#[allow(clippy::too_many_arguments)]
fn open_output(
    job: &RenderJob,
    paths: &OutputPaths,
    spec: &OutputSpec,
    fp: &Fingerprint,
    plan: &BlockPlan,
    n_blocks: usize,
    progress: &dyn Progress,
) -> Result<(Staging, Journal, Vec<usize>)> {
    let jpath = &paths.journal;
    let existing = journal::inspect(jpath, fp)?;
    let refuse = |why: String| Error::Write {
        path: job.output.clone(),
        message: format!("cannot resume: {why}"),
    };
    let staged = paths.staging.exists();
    match existing {
        Existing::Matches(done) if staged => {
            match Staging::reopen(spec, &paths.staging) {
                Ok(mut staging) => {
                    // Trust nothing: read every recorded block back and check its checksum.
                    let mut verified = Vec::with_capacity(done.len());
                    for &(index, crc) in &done {
                        let Some(pb) = plan.blocks.get(index) else {
                            continue;
                        };
                        let ok = staging
                            .read_back(pb.output_window(&plan.window))
                            .is_ok_and(|t| t.checksum() == crc);
                        if ok {
                            verified.push(index);
                        }
                    }
                    let bad = done.len() - verified.len();
                    progress.note(&format!(
                    "resuming: {} of {n_blocks} blocks already done{}",
                    verified.len(),
                    if bad > 0 {
                        format!("; {bad} recorded block(s) failed verification and are computed again")
                    } else {
                        String::new()
                    }
                ));
                    let cleared = staging.clear_unreadable(&unverified_tiles(plan, &verified))?;
                    if cleared > 0 {
                        progress.note(&format!(
                            "cleared {cleared} damaged tile(s) of the partial output that no \
                             finished block is in"
                        ));
                    }
                    let journal = Journal::append_to(jpath)?;
                    return Ok((staging, journal, verified));
                }
                // A kill during a write can leave the staging file unreadable; the journal's
                // render is still the same, so even --resume starts over rather than fail.
                Err(e) => progress.note(&format!(
                    "the partial output is unreadable ({e}); starting over"
                )),
            }
        }
        Existing::Matches(_) if job.resume == ResumeMode::Required => {
            return Err(refuse("the partial output file is missing".into()))
        }
        Existing::Differs(lines) if job.resume == ResumeMode::Required => {
            let changed = fp
                .lines
                .iter()
                .zip(&lines)
                .find(|(a, b)| a != b)
                .map_or_else(
                    || "the render description".to_string(),
                    |(a, b)| format!("was `{b}`, now `{a}`"),
                );
            return Err(refuse(format!(
                "the input or parameters changed: {changed}"
            )));
        }
        Existing::Corrupt if job.resume == ResumeMode::Required => {
            return Err(refuse(format!(
                "{} is not a journal this terrain-ao can resume (damaged, foreign, or \
                 written by a version with another journal format)",
                jpath.display()
            )))
        }
        Existing::None if job.resume == ResumeMode::Required => {
            return Err(refuse(format!(
                "no journal {} to resume from",
                jpath.display()
            )))
        }
        Existing::Differs(_) => {
            progress.note("the partial output is from another render; starting over")
        }
        _ => {}
    }
    let staging = Staging::create(spec, &paths.staging)?;
    let journal = Journal::create(jpath, fp)?;
    Ok((staging, journal, Vec::new()))
}

/// The output tiles (whole 512 x 512 tiles, cut at the window's edge) that blocks other than
/// `verified` write into and no verified block does: on a resume, what may hold the damage of
/// an interrupted write that no journal entry vouches for.
fn unverified_tiles(plan: &BlockPlan, verified: &[usize]) -> Vec<Window> {
    use std::collections::BTreeSet;
    /// A tile's place in the output's tile grid (ordered row-major).
    #[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
    struct TileIndex {
        row: usize,
        col: usize,
    }
    let (w, h) = (plan.window.width, plan.window.height);
    let tiles_of = |b: &PlannedBlock| {
        let o = b.output_window(&plan.window);
        let cols = o.col / TILE_SIZE..=(o.col_end() - 1) / TILE_SIZE;
        let rows = o.row / TILE_SIZE..=(o.row_end() - 1) / TILE_SIZE;
        rows.flat_map(move |row| cols.clone().map(move |col| TileIndex { row, col }))
    };
    let mut is_verified = vec![false; plan.len()];
    for &i in verified {
        if let Some(v) = is_verified.get_mut(i) {
            *v = true;
        }
    }
    let vouched: BTreeSet<TileIndex> = plan
        .blocks
        .iter()
        .filter(|b| is_verified[b.index])
        .flat_map(tiles_of)
        .collect();
    let rest: BTreeSet<TileIndex> = plan
        .blocks
        .iter()
        .filter(|b| !is_verified[b.index])
        .flat_map(tiles_of)
        .filter(|t| !vouched.contains(t))
        .collect();
    rest.into_iter()
        .map(|t| {
            let (c, r) = (t.col * TILE_SIZE, t.row * TILE_SIZE);
            Window::new(c, r, TILE_SIZE.min(w - c), TILE_SIZE.min(h - r))
        })
        .collect()
}

/// Reader stage: its own dataset, one reusable raw buffer, blocks in plan order.
fn read_blocks(
    src: DemSource,
    rw: usize,
    rh: usize,
    pending: &[PlannedBlock],
    tx: Sender<Result<ReadMsg>>,
    buffers: &RenderBuffers,
) -> Result<()> {
    let mut raw: Vec<f32> = Vec::new();
    for pb in pending {
        let clip = clipped_window(&pb.block, rw, rh);
        raw.resize(clip.cells(), 0.0);
        if let Err(e) = src.read_window_into(clip, &mut raw) {
            let _ = tx.send(Err(e));
            return Ok(());
        }
        let core = pb.block.core;
        let (dc, dr) = (core.col - clip.col, core.row - clip.row);
        let all_nodata = (0..core.height).all(|r| {
            let s = (dr + r) * clip.width + dc;
            raw[s..s + core.width].iter().all(|v| v.is_nan())
        });
        let msg = if all_nodata {
            ReadMsg::Empty(*pb)
        } else {
            let data = buffers.dem.take(pb.block.buffer_cells(), 0.0);
            ReadMsg::Block(
                *pb,
                DemBlock::from_raster_part_in(&pb.block, rw, rh, &raw, data, &Serial),
            )
        };
        if tx.send(Ok(msg)).is_err() {
            break; // the compute stage stopped (an error elsewhere)
        }
    }
    Ok(())
}

/// Most blocks the compute stage works on at once for up to 2 threads; more threads allow
/// threads + 2 (`max_compute_blocks`); the memory plan may allow fewer, never under 2.
/// While a block is encoded and handed to the writer, the others keep every worker busy.
/// With 2, a worker often found nothing to take (one block encoding, the other's last rows
/// taken) and slept; measured on the memory bench's DEM (radius 5, `--shard 0/1`, 3
/// alternating pairs, rows split over the pool): idle CPU 18 % -> 13 %, AO phase 24.4-27.3 s
/// -> 22.3-23.7 s with 4; 3 to 8 gave about the same. With threads + 2 blocks each thread
/// computes whole blocks (`serial_blocks`), which cut the AO phase again by about 9 %.
pub const COMPUTE_BLOCKS: usize = 4;

/// Fewest blocks the compute stage works on at once; a budget that cannot hold them is refused.
const MIN_COMPUTE_BLOCKS: usize = 2;

/// Most blocks in compute for `threads` threads: [`COMPUTE_BLOCKS`], or enough for every
/// thread to compute a whole block of its own with two to spare ([`serial_blocks`]).
fn max_compute_blocks(threads: usize) -> usize {
    COMPUTE_BLOCKS.max(threads + 2)
}

/// Whether `compute_blocks` blocks in compute let each of `threads` threads run whole blocks
/// ([`Split::Serial`]): a block that finishes or waits to be handed over leaves its thread
/// another block to start. Otherwise every block splits its rows over the pool.
fn serial_blocks(compute_blocks: usize, threads: usize) -> bool {
    compute_blocks >= threads + 2
}

/// What one block's compute task reports back.
struct Computed {
    started: Instant,
    ended: Instant,
    samples: u64,
    /// CPU time spent encoding the tile and handing it to the writer, if reported.
    handover_cpu: Option<Duration>,
}

/// Compute stage (calling thread): up to `compute_blocks` blocks at a time as tasks on the
/// pool (the kernel's row tasks nest inside), each encoded and handed to the writer.
#[allow(clippy::too_many_arguments)]
fn compute_stage(
    kernel: &dyn BlockKernel,
    georef: &crate::units::Georef,
    window: Window,
    output_type: OutputType,
    pool: &rayon::ThreadPool,
    rx: &Receiver<Result<ReadMsg>>,
    tx: &Sender<WriteMsg>,
    report: &mut RenderReport,
    samples_per_cell: u64,
    expected: usize,
    compute_blocks: usize,
    buffers: &RenderBuffers,
    progress: &dyn Progress,
) -> Result<()> {
    let writer_gone = || Error::Write {
        path: PathBuf::from("writer"),
        message: "the writer stopped".into(),
    };
    // A place for every task in flight: a finished task never waits to report.
    let (done_tx, done_rx) = bounded::<Result<Computed>>(compute_blocks);
    let mut spans: Vec<(Instant, Instant)> = Vec::new();
    let mut in_flight = 0;
    let mut handled = 0;
    let pool_cpu_start = pool_cpu(pool);
    let threads = pool.current_num_threads();
    let serial = serial_blocks(compute_blocks, threads);
    let mut handover_cpu = Some(Duration::ZERO);
    let mut collect = |r: Result<Computed>, report: &mut RenderReport| -> Result<()> {
        let c = r?;
        report.computed += 1;
        report.samples += c.samples;
        spans.push((c.started, c.ended));
        handover_cpu = handover_cpu.zip(c.handover_cpu).map(|(a, b)| a + b);
        Ok(())
    };
    let outcome = pool.in_place_scope(|scope| -> Result<()> {
        for msg in rx {
            handled += 1;
            match msg? {
                ReadMsg::Empty(pb) => {
                    report.empty += 1;
                    tx.send(WriteMsg::Skip(pb.index, pb.output_window(&window)))
                        .map_err(|_| writer_gone())?;
                    progress.advance(1, pb.block.core.cells() as u64);
                }
                ReadMsg::Block(pb, dem) => {
                    if in_flight == compute_blocks {
                        let r = done_rx.recv().map_err(|_| panicked("compute task"))?;
                        in_flight -= 1;
                        collect(r, report)?;
                    }
                    in_flight += 1;
                    // The last blocks split their rows, so the render's tail uses every thread.
                    let split = if serial && expected - handled >= threads {
                        Split::Serial
                    } else {
                        Split::Rows
                    };
                    let done_tx = done_tx.clone();
                    scope.spawn(move |_| {
                        let run = || -> Result<Computed> {
                            let core = pb.block.core;
                            let cells: Vec<CellSize> = (core.row..core.row_end())
                                .map(|r| georef.cell_size(r))
                                .collect();
                            // The kernel writes every core cell.
                            let mut a = buffers.values.take(core.cells(), 0.0);
                            let started = Instant::now();
                            kernel.compute(&dem, &cells, &mut a, split)?;
                            let ended = Instant::now();
                            buffers.dem.give(dem.into_data());
                            // Encoding and sending run on this thread alone (no pool tasks
                            // are taken meanwhile), so its CPU clock measures them.
                            let cpu0 = thread_cpu();
                            let tile =
                                Tile::encode_in(pb.output_window(&window), a, output_type, buffers);
                            tx.send(WriteMsg::Tile(pb.index, tile))
                                .map_err(|_| writer_gone())?;
                            let handover_cpu = cpu0.zip(thread_cpu()).map(|(a, b)| b - a);
                            progress.advance(1, core.cells() as u64);
                            Ok(Computed {
                                started,
                                ended,
                                samples: core.cells() as u64 * samples_per_cell,
                                handover_cpu,
                            })
                        };
                        // A panic must reach the stage as an error, not leave its slot taken.
                        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(run))
                            .unwrap_or_else(|_| Err(panicked("compute task")));
                        let _ = done_tx.send(result);
                    });
                }
            }
        }
        Ok(())
    });
    // Every spawned task has ended (the scope waits); collect what they reported.
    drop(done_tx);
    let mut first_error = outcome.err();
    for r in done_rx.iter() {
        if let Err(e) = collect(r, report) {
            first_error.get_or_insert(e);
        }
    }
    report.kernel_time += busy_time(&mut spans);
    report.threads = pool.current_num_threads();
    report.encode_cpu = handover_cpu;
    report.kernel_cpu = match (pool_cpu_start, pool_cpu(pool), handover_cpu) {
        (Some(a), Some(b), Some(h)) => Some(b.saturating_sub(a).saturating_sub(h)),
        _ => None,
    };
    if let Some(e) = first_error {
        return Err(e);
    }
    if handled != expected {
        return Err(Error::Write {
            path: PathBuf::from("reader"),
            message: format!("the reader stopped after {handled} of {expected} blocks"),
        });
    }
    tx.send(WriteMsg::Done).map_err(|_| writer_gone())?;
    Ok(())
}

/// Wall time covered by at least one of the (possibly overlapping) intervals.
fn busy_time(spans: &mut [(Instant, Instant)]) -> Duration {
    spans.sort_by_key(|s| s.0);
    let mut total = Duration::ZERO;
    let mut current: Option<(Instant, Instant)> = None;
    for &(a, b) in spans.iter() {
        match current {
            Some((ca, cb)) if a <= cb => current = Some((ca, cb.max(b))),
            Some((ca, cb)) => {
                total += cb - ca;
                current = Some((a, b));
            }
            None => current = Some((a, b)),
        }
    }
    if let Some((ca, cb)) = current {
        total += cb - ca;
    }
    total
}

/// Writer stage: owns staging file and journal; commits every `checkpoint`; then the COG.
/// Returns the thread's CPU time up to the end of the AO phase (before the COG), if reported.
#[allow(clippy::too_many_arguments)]
fn write_tiles(
    mut staging: Staging,
    mut journal: Journal,
    rx: Receiver<WriteMsg>,
    buffers: &RenderBuffers,
    checkpoint: Duration,
    cog: Option<&std::path::Path>,
    output_type: OutputType,
    aligned: bool,
    progress: &dyn Progress,
) -> Result<Option<Duration>> {
    let mut pending: Vec<(usize, u64)> = Vec::new();
    let mut last = Instant::now();
    let mut unflushed = 0usize;
    let mut complete = false;
    for msg in rx {
        match msg {
            WriteMsg::Tile(index, tile) => {
                let crc = tile.checksum();
                let cells = tile.window.cells();
                staging.write(tile)?.recycle(buffers);
                pending.push((index, crc));
                // Compress as we go, not all at the next commit. Blocks aligned to the 512
                // tiles complete their tiles, so flushing after each is free; otherwise flush
                // now and then, since a flushed partial tile is written again later.
                unflushed += cells;
                if aligned || unflushed >= FLUSH_CELLS {
                    staging.flush()?;
                    unflushed = 0;
                }
            }
            WriteMsg::Skip(index, window) => {
                let empty = Tile::encode(window, vec![f32::NAN; window.cells()], output_type);
                pending.push((index, empty.checksum()));
            }
            WriteMsg::Done => {
                complete = true;
                break;
            }
        }
        if last.elapsed() >= checkpoint {
            staging.commit()?;
            journal.record(&pending)?;
            pending.clear();
            last = Instant::now();
        }
    }
    // Every tile is in (or the render failed): the idle buffers go before the COG phase.
    buffers.clear();
    // Keep what was written, finished or not: a resume starts from here.
    staging.commit()?;
    journal.record(&pending)?;
    let ao_cpu = thread_cpu();
    if !complete {
        return Ok(ao_cpu);
    }
    progress.finish();
    if cog.is_none() {
        // A shard: its part file and journal stay for `assemble`.
        return Ok(ao_cpu);
    }
    finish_cog(staging, progress)?;
    journal.remove()?;
    Ok(ao_cpu)
}

/// Turns a complete staging file into the COG, as a progress phase of its own.
pub(crate) fn finish_cog(staging: Staging, progress: &dyn Progress) -> Result<()> {
    progress.start("writing COG", 1000, "permille");
    let mut done = 0u64;
    staging.finish(&mut |f| {
        let now = (f.clamp(0.0, 1.0) * 1000.0) as u64;
        if now > done {
            progress.advance(now - done, 0);
            done = now;
        }
    })?;
    progress.finish();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memory_plan_fits_blocks_scratch_tiles_and_threads_into_the_budget() {
        let (buf, core) = (1200 * 1200, 1024 * 1024);
        let sizes = |scratch_per_cell, threads| PlanSizes {
            buffer_cells: buf,
            core_cells: core,
            scratch_per_cell,
            tile_bytes_per_cell: 2,
            threads,
            block_size: 1024,
        };
        let plain = MemoryPlan::new(1024, sizes(0, 2)).unwrap();
        let fast = MemoryPlan::new(1024, sizes(12, 2)).unwrap();
        // Scratch for the compute blocks (4 x 17 MB) costs a few queue slots here.
        assert_eq!((plain.compute_blocks, fast.compute_blocks), (4, 4));
        assert!(fast.read_queue + fast.write_queue >= plain.read_queue + plain.write_queue - 4);
        assert!(fast.read_queue >= 1 && fast.write_queue >= 1);
        // The writer's queue counts encoded tiles in the memory of its block slots (4 here):
        // an 8-bit tile and its mask take 2 of the 17 bytes per cell a slot is charged.
        assert_eq!(plain.write_queue, 4 * (buf * 8 + core * 9) / (core * 2));
        let f32_tiles = MemoryPlan::new(
            1024,
            PlanSizes {
                tile_bytes_per_cell: 4,
                ..sizes(0, 2)
            },
        )
        .unwrap();
        assert!(f32_tiles.write_queue < plain.write_queue && f32_tiles.write_queue >= 4);
        // Two threads compute whole blocks each; sixteen get more blocks in compute where
        // the budget allows (then whole blocks too), else split every block's rows.
        assert!(serial_blocks(plain.compute_blocks, 2));
        let wide = MemoryPlan::new(1024, sizes(0, 16)).unwrap();
        assert_eq!(wide.compute_blocks, 18);
        assert!(serial_blocks(wide.compute_blocks, 16));
        let tight = MemoryPlan::new(512, sizes(0, 16)).unwrap();
        assert!(tight.compute_blocks < 18, "{tight:?}");
        assert!(!serial_blocks(tight.compute_blocks, 16));
        // A small budget computes fewer blocks at once before it refuses.
        let small = MemoryPlan::new(300, sizes(0, 2)).unwrap();
        assert!(
            small.compute_blocks >= 2 && small.compute_blocks < 4,
            "{small:?}"
        );
        // A budget that cannot hold the fixed blocks plus a slot per queue is refused.
        let tiny = FIXED_OVERHEAD_MIB + 16 + 1;
        match MemoryPlan::new(tiny, sizes(12, 2)) {
            Err(Error::InvalidParameter { name, .. }) => assert_eq!(name, "memory"),
            other => panic!("expected a memory error, got {other:?}"),
        }
    }

    #[test]
    fn a_refused_budget_names_the_fixed_part_and_the_real_minimum() {
        for (buf, core, scratch, threads) in [
            (1200 * 1200, 1024 * 1024, 0, 2),
            (1200 * 1200, 1024 * 1024, 20, 16),
            (300 * 300, 256 * 256, 8, 2),
            (80 * 80, 16 * 16, 0, 1),
        ] {
            let sizes = PlanSizes {
                buffer_cells: buf,
                core_cells: core,
                scratch_per_cell: scratch,
                tile_bytes_per_cell: 2,
                threads,
                block_size: 1024,
            };
            let message = |mib: usize| match MemoryPlan::new(mib, sizes) {
                Err(Error::InvalidParameter { name, message }) => {
                    assert_eq!(name, "memory");
                    message
                }
                other => panic!("{mib} MiB: expected a memory error, got {other:?}"),
            };
            let m = message(64);
            assert!(
                m.starts_with(
                    "64 MiB; the fixed part (GDAL cache 16 MiB + 48 MiB overhead) leaves 0 MiB"
                ),
                "{m}"
            );
            let min: usize = m
                .split("at least ")
                .nth(1)
                .and_then(|s| s.split(" MiB is needed at --block 1024").next())
                .and_then(|s| s.parse().ok())
                .unwrap_or_else(|| panic!("no minimum in {m}"));
            assert!(MemoryPlan::new(min, sizes).is_ok(), "{min} MiB");
            assert!(message(min - 1).contains(&format!("at least {min} MiB")));
        }
        // Budgets whose bytes overflow are refused, not wrapped to nothing.
        for mib in [MAX_MEMORY_MIB + 1, 1 << 44, usize::MAX] {
            assert!(memory_budget_bytes(mib).is_err(), "{mib}");
            let sizes = PlanSizes {
                buffer_cells: 100,
                core_cells: 100,
                scratch_per_cell: 0,
                tile_bytes_per_cell: 1,
                threads: 1,
                block_size: 16,
            };
            match MemoryPlan::new(mib, sizes) {
                Err(Error::InvalidParameter { message, .. }) => {
                    assert!(message.contains("it must be at most"), "{message}")
                }
                other => panic!("{mib}: {other:?}"),
            }
        }
        assert_eq!(memory_budget_bytes(MAX_MEMORY_MIB).unwrap(), 1 << 50);
        assert_eq!(
            gdal_cache_bytes(memory_budget_bytes(1 << 20).unwrap()),
            256 << 20
        );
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

    #[test]
    fn unverified_tiles_are_those_no_verified_block_touches() {
        let window = Window::new(0, 0, 1197, 643);
        let plan = BlockPlan::new(1197, 643, window, 128, |_| 4).unwrap();
        // Blocks 0-2 (columns 0-383 of the first row of blocks) vouch for tile (0, 0) only.
        let tiles = unverified_tiles(&plan, &[0, 1, 2]);
        let want = vec![
            Window::new(512, 0, 512, 512),
            Window::new(1024, 0, 173, 512),
            Window::new(0, 512, 512, 131),
            Window::new(512, 512, 512, 131),
            Window::new(1024, 512, 173, 131),
        ];
        assert_eq!(tiles, want);
        // Nothing verified: every tile; everything verified: none.
        assert_eq!(unverified_tiles(&plan, &[]).len(), 6);
        let all: Vec<usize> = (0..plan.len()).collect();
        assert!(unverified_tiles(&plan, &all).is_empty());
    }

    #[test]
    #[cfg(target_os = "linux")]
    fn thread_cpu_counts_this_threads_work_only() {
        let before = thread_cpu().expect("Linux reports thread CPU time");
        // A thread that only sleeps gains (almost) no CPU time...
        let idle = std::thread::spawn(|| {
            let a = thread_cpu().unwrap();
            std::thread::sleep(Duration::from_millis(200));
            thread_cpu().unwrap() - a
        })
        .join()
        .unwrap();
        assert!(
            idle < Duration::from_millis(50),
            "sleeping thread used {idle:?}"
        );
        // ...while spinning for 300 ms of wall time shows here.
        let t = Instant::now();
        let mut x = 0u64;
        while t.elapsed() < Duration::from_millis(300) {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
        }
        std::hint::black_box(x);
        let spent = thread_cpu().unwrap() - before;
        assert!(
            spent >= Duration::from_millis(100),
            "spinning used only {spent:?}"
        );
    }

    #[test]
    fn busy_time_merges_overlapping_spans() {
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let mut spans = vec![(at(50), at(70)), (at(0), at(30)), (at(20), at(40))];
        assert_eq!(busy_time(&mut spans), Duration::from_millis(60));
        assert_eq!(busy_time(&mut []), Duration::ZERO);
    }
}
