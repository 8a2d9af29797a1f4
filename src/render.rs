//! Running the AO kernel over a block (rows split over the current rayon pool), progress
//! events, and the in-memory whole-raster case used by tests and benchmarks. The streaming
//! engine ([`crate::pipeline`]) calls [`compute_block`] for every block.

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::grid::{Block, CellSize, Window};
use crate::kernel::{AoKernel, DemBlock, RowLoop};

/// Receives progress events. Implementations must be cheap and thread-safe.
pub trait Progress: Sync {
    /// A phase starts with `total` units of work (`unit` names them, e.g. "blocks").
    fn start(&self, _phase: &'static str, _total: u64, _unit: &'static str) {}
    /// `n` more units are done, covering `cells` raster cells (0 if not meaningful).
    fn advance(&self, _n: u64, _cells: u64) {}
    /// The current phase is finished.
    fn finish(&self) {}
    /// A note for the user (e.g. "resuming: 40 of 120 blocks already done").
    fn note(&self, _message: &str) {}
}

/// Progress sink that ignores everything.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoProgress;
impl Progress for NoProgress {}

/// [`RowLoop`] on the current rayon pool.
struct Parallel;

impl RowLoop for Parallel {
    fn for_chunks<T: Send>(
        &self,
        data: &mut [T],
        chunk_len: usize,
        f: &(dyn Fn(usize, &mut [T]) + Sync),
    ) {
        data.par_chunks_mut(chunk_len.max(1))
            .enumerate()
            .for_each(|(i, c)| f(i, c));
    }
}

/// Rows per unit of parallel work inside a block.
const ROWS_PER_TASK: usize = 16;

/// Computes A for the whole core of `dem` into `out` (row-major, core sized), splitting rows
/// over the current rayon pool. `cells[r]` is the cell size of core row `r`.
pub fn compute_block(
    kernel: &AoKernel,
    dem: &DemBlock,
    cells: &[CellSize],
    out: &mut [f32],
) -> Result<()> {
    let width = dem.core().width;
    let prep = kernel.prepare_with(dem, cells, &Parallel);
    out.par_chunks_mut(ROWS_PER_TASK * width)
        .enumerate()
        .try_for_each(|(i, chunk)| {
            let r0 = i * ROWS_PER_TASK;
            kernel.run_prepared(dem, &prep, cells, r0..r0 + chunk.len() / width, chunk)
        })
}

/// The halo for a block of this raster: the kernel's reach over `cells`, capped where more
/// padding would only replicate the edge (beyond the raster's size, clamping gives the same
/// samples).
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

/// Runs the AO kernel over a whole raster held in memory as a single block. `cells[r]` is the
/// cell size of row `r`. Returns row-major A values (NaN = nodata) and the halo used.
pub fn ao_in_memory(
    kernel: &AoKernel,
    z: &[f32],
    width: usize,
    height: usize,
    cells: &[CellSize],
    progress: &dyn Progress,
) -> Result<(Vec<f32>, usize)> {
    let halo = halo_for_raster(kernel, cells, width, height);
    let block = Block {
        core: Window::new(0, 0, width, height),
        halo,
    };
    let dem = DemBlock::from_raster_part_with(&block, width, height, z, &Parallel);
    let mut out = vec![0.0f32; width * height];
    compute_block(kernel, &dem, cells, &mut out)?;
    progress.advance(height as u64, (width * height) as u64);
    Ok::<_, Error>((out, halo))
}
