//! Running a kernel over one block (its rows split over the current rayon pool, or not:
//! [`Split`]), and the in-memory whole-raster case used by tests and benchmarks.

use rayon::prelude::*;

use crate::engine::progress::Progress;
use crate::error::{Error, Result};
use crate::grid::{Block, CellSize, Window};
use crate::kernel::{AoKernel, DemBlock, RowLoop};

/// How the rows of one block are spread over threads.
///
/// The result does not depend on it: every row is computed the same way wherever it runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
pub enum Split {
    /// Rows in tasks over the current rayon pool: one block keeps every thread busy (a
    /// single block, or fewer blocks at once than threads).
    #[default]
    Rows,
    /// Every row on the calling thread: blocks are the unit of parallelism (the streaming
    /// engine with more blocks in compute than threads). No task splitting, stealing or
    /// waiting inside a block, which costs kernel CPU time (docs/performance.md).
    Serial,
}

impl Split {
    /// Calls `f(i, chunk)` for every `chunk_len`-element piece of `data`, stopping at the
    /// first error (with [`Split::Rows`], pieces already started still finish).
    pub fn try_for_chunks<T: Send, E: Send>(
        self,
        data: &mut [T],
        chunk_len: usize,
        f: impl Fn(usize, &mut [T]) -> std::result::Result<(), E> + Sync,
    ) -> std::result::Result<(), E> {
        match self {
            Split::Rows => data
                .par_chunks_mut(chunk_len.max(1))
                .enumerate()
                .try_for_each(|(i, c)| f(i, c)),
            Split::Serial => data
                .chunks_mut(chunk_len.max(1))
                .enumerate()
                .try_for_each(|(i, c)| f(i, c)),
        }
    }
}

impl RowLoop for Split {
    fn for_chunks<T: Send>(
        &self,
        data: &mut [T],
        chunk_len: usize,
        f: &(dyn Fn(usize, &mut [T]) + Sync),
    ) {
        let _ = self.try_for_chunks(data, chunk_len, |i, c| {
            f(i, c);
            Ok::<(), ()>(())
        });
    }
}

/// Rows per unit of parallel work inside a block.
const ROWS_PER_TASK: usize = 16;

/// Computes A for the whole core of `dem` into `out` (row-major, core sized), its rows spread
/// as `split` says. `cells[r]` is the cell size of core row `r`.
pub fn compute_block(
    kernel: &AoKernel,
    dem: &DemBlock,
    cells: &[CellSize],
    out: &mut [f32],
    split: Split,
) -> Result<()> {
    let width = dem.core().width;
    let prep = kernel.prepare_with(dem, cells, &split);
    split.try_for_chunks(out, ROWS_PER_TASK * width, |i, chunk| {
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
    let dem = DemBlock::from_raster_part_with(&block, width, height, z, &Split::Rows);
    let mut out = vec![0.0f32; width * height];
    compute_block(kernel, &dem, cells, &mut out, Split::Rows)?;
    progress.advance(height as u64, (width * height) as u64);
    Ok::<_, Error>((out, halo))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::Orientation;
    use crate::kernel::{AoParams, Quality};

    #[test]
    fn a_block_computed_whole_on_one_thread_equals_its_rows_split_over_the_pool() {
        let n = 200;
        let z = crate::synth::mountains(n, n, 3);
        let cells = vec![CellSize { dx: 10.0, dy: 10.0 }; n];
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        // A block in the middle of the raster and one at its corner, for every preset.
        for quality in [Quality::Exact, Quality::Balanced, Quality::Draft] {
            let params = AoParams {
                radius_cells: 12.0,
                ..AoParams::default()
            };
            let k = AoKernel::with_fast(&params, 10.0, Orientation::default(), quality.options())
                .unwrap();
            let halo = halo_for_raster(&k, &cells, n, n);
            for core in [Window::new(60, 50, 90, 70), Window::new(0, 0, 64, 64)] {
                let block = Block { core, halo };
                let clip = crate::kernel::clipped_window(&block, n, n);
                let part: Vec<f32> = (clip.row..clip.row_end())
                    .flat_map(|r| z[r * n + clip.col..r * n + clip.col_end()].iter().copied())
                    .collect();
                let dem = DemBlock::from_raster_part(&block, n, n, &part);
                let rows = &cells[core.row..core.row_end()];
                let mut split = vec![0.0f32; core.cells()];
                let mut whole = vec![1.0f32; core.cells()];
                pool.install(|| {
                    compute_block(&k, &dem, rows, &mut split, Split::Rows).unwrap();
                    compute_block(&k, &dem, rows, &mut whole, Split::Serial).unwrap();
                });
                let same = split
                    .iter()
                    .zip(&whole)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{quality:?} at {core}");
            }
        }
    }
}
