//! Rendering a DEM file to an AO file: open, plan the block, read, run the kernel over rows on
//! a thread pool, write. This is the one-block case of the block engine: the whole raster is a
//! single block whose halo is the kernel's reach, padded by edge replication.
//!
//! Progress is reported through the [`Progress`] trait; the library never draws anything.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::grid::{CellSize, Window};
use crate::io::sink::{self, Compression, OutputSpec, OutputType};
use crate::io::source::DemSource;
use crate::kernel::{AoKernel, AoParams, DemBlock};

/// Receives progress events. Implementations must be cheap and thread-safe.
pub trait Progress: Sync {
    /// A phase starts with `total` units of work.
    fn start(&self, _phase: &'static str, _total: u64) {}
    /// `n` more units are done.
    fn advance(&self, _n: u64) {}
    /// The current phase is finished.
    fn finish(&self) {}
}

/// Progress sink that ignores everything.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoProgress;
impl Progress for NoProgress {}

/// A validated `ao` job.
#[derive(Debug, Clone)]
pub struct AoJob {
    /// Input DEM.
    pub input: PathBuf,
    /// Output file.
    pub output: PathBuf,
    /// Band of the input (1-based).
    pub band: usize,
    /// Elevation multiplier applied after unit conversion.
    pub zfactor: f64,
    /// AO parameters.
    pub params: AoParams,
    /// Output encoding.
    pub output_type: OutputType,
    /// Output compression.
    pub compression: Compression,
    /// Worker threads (`None` = all cores).
    pub threads: Option<usize>,
}

/// What a render did.
#[derive(Debug, Clone)]
pub struct RenderReport {
    /// Raster width in cells.
    pub width: usize,
    /// Raster height in cells.
    pub height: usize,
    /// Halo used (cells).
    pub halo: usize,
    /// Time spent in the kernel.
    pub kernel_time: Duration,
    /// Total wall time.
    pub total_time: Duration,
    /// Ray samples evaluated (cells x rays x samples per ray).
    pub samples: u64,
}

/// Rows per unit of parallel work.
const ROWS_PER_TASK: usize = 16;

/// Runs the AO kernel over a whole raster held in memory. `cells[r]` is the cell size of row
/// `r`. Returns row-major A values (NaN = nodata). This is what [`render_ao`] does between
/// reading and writing; tests and benchmarks call it directly.
pub fn ao_in_memory(
    kernel: &AoKernel,
    z: &[f32],
    width: usize,
    height: usize,
    cells: &[CellSize],
    progress: &dyn Progress,
) -> Result<(Vec<f32>, usize)> {
    let halo = halo_for_raster(kernel, cells, width, height);
    let dem = DemBlock::whole(z, width, height, halo);
    let mut out = vec![0.0f32; width * height];
    out.par_chunks_mut(ROWS_PER_TASK * width)
        .enumerate()
        .try_for_each(|(i, chunk)| {
            let r0 = i * ROWS_PER_TASK;
            let rows = r0..r0 + chunk.len() / width;
            let n = rows.len() as u64;
            kernel.run_rows(&dem, cells, rows, chunk)?;
            progress.advance(n);
            Ok::<(), Error>(())
        })?;
    Ok((out, halo))
}

/// The halo for a block of this raster: the kernel's reach, capped where more padding would
/// only replicate the edge (beyond the raster's size, clamping gives the same samples).
pub fn halo_for_raster(
    kernel: &AoKernel,
    cells: &[CellSize],
    width: usize,
    height: usize,
) -> usize {
    kernel
        .halo_for(cells.iter().copied())
        .min(width.max(height) + 2)
}

/// Renders the AO of `job.input` into `job.output`.
pub fn render_ao(job: &AoJob, progress: &dyn Progress) -> Result<RenderReport> {
    let t0 = Instant::now();
    sink::check_output_path(&job.output)?;
    let src = DemSource::open(&job.input, job.band, job.zfactor)?;
    let (width, height) = (src.width(), src.height());
    let georef = *src.georef();
    let kernel = AoKernel::new(&job.params, georef.reference_cell_m(), georef.orientation())?;
    let cells: Vec<CellSize> = (0..height).map(|r| georef.cell_size(r)).collect();
    let z = src.read_window(Window::new(0, 0, width, height))?;

    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(job.threads.unwrap_or(0))
        .build()
        .map_err(|e| Error::InvalidParameter {
            name: "threads",
            message: e.to_string(),
        })?;
    progress.start("ambient occlusion", height as u64);
    let tk = Instant::now();
    let (out, halo) =
        pool.install(|| ao_in_memory(&kernel, &z, width, height, &cells, progress))?;
    let kernel_time = tk.elapsed();
    progress.finish();
    drop(z);

    progress.start("writing COG", 1);
    let spec = OutputSpec {
        path: job.output.clone(),
        width,
        height,
        geotransform: georef.geotransform,
        projection_wkt: src.projection_wkt().to_string(),
        output_type: job.output_type,
        compression: job.compression,
    };
    sink::write_cog(&spec, &out)?;
    progress.advance(1);
    progress.finish();
    let samples = (width * height) as u64
        * kernel.plan().rays.len() as u64
        * kernel.plan().steps.len() as u64;
    Ok(RenderReport {
        width,
        height,
        halo,
        kernel_time,
        total_time: t0.elapsed(),
        samples,
    })
}
