//! The fast AO path: `f32`, data-parallel over the cells of a row.
//!
//! For a fixed ray direction and distance, the sample offset in cells is the same for every
//! cell of a row (for every cell of the raster on a projected CRS), so the bilinear weights are
//! shared and a row of samples is four shifted contiguous loads and three FMAs. The kernel
//! computes pairs of `LANES`-cell strips: it sweeps a band of rows (or one row) ray by ray, a
//! chunk of steps at a time, across every pair, keeping a pair's horizon sine `S` and occlusion
//! sum in registers through a chunk and in a per-band array between chunks, so that the cache
//! lines one pair reads are still cached when the next pair and the next row read them
//! ([`Job::sweep`]). Short rays (at most [`AoKernel::pair_order_max_steps`] samples) are taken
//! a pair at a time through every ray instead, `S` and the sum staying in registers: a pair's
//! samples over all rays stay cached for the next pair, and the spills would cost more than
//! they save. The order
//! of the operations on each cell is fixed (rays in order, steps in order), whatever the
//! order, band, chunk or strip, so every loop order gives the same bits.
//!
//! Strips whose samples all fall inside the buffer (the usual case: the halo covers the ray
//! reach) load directly. Other strips (a core narrower than a vector, a halo clipped at extreme
//! latitudes) gather their corner values with positions clamped to the raster, then run the
//! same arithmetic, so both ways give bit-identical results for a cell.
//!
//! Per-sample arithmetic, in this order (the contract's rules 4 to 7):
//! `dz = bilinear(corners - z0)`, `sin = dz / sqrt(dz^2 + d^2)`, and where `sin > S`:
//! `WAO += W(d) (sin - S) / f`, `S = sin`; finally `A = clamp(1 - WAO / N, 0, 1)`. The loop
//! carries doubled sines and halved weights (`(2 sin - 2 S) W/2` is exactly `(sin - S) W`),
//! which saves a multiply in the refined reciprocal square root.
//!
//! This module holds the public face, [`AoKernel`] (construction, block preparation, the halo,
//! and the choice of back-end whose `#[target_feature]` entry points are here), and the loop
//! constants; `taps` builds the per-row sample tables, `job` runs the rows of one call,
//! `sweep` the interior loops (with a `#[target_feature]` entry of their own per back-end,
//! so that the hot loop is compiled apart from the rest) and `strip` the remaining strips
//! and the arithmetic they share.

mod job;
mod strip;
mod sweep;
mod taps;
#[cfg(test)]
mod tests;

use std::ops::Range;

use self::job::Job;
use self::taps::Level;
use super::prefilter::{self, CoarseLevel, LevelSpec, TileMax};
use super::simd::{Backend, Scalar};
use super::{flat, AoParams, DemBlock, FastOptions, RayPlan, RowLoop, FLAT_HALO};
use crate::error::{Error, Result};
use crate::grid::{CellSize, Orientation};

/// Taps per early-exit check: a ray may stop at every multiple of this many samples.
const EXIT_CHUNK: usize = 8;

/// Samples per ray from which the early exit is used at all.
const MIN_EXIT_STEPS: usize = 40;

/// Cells of a row that share one set of early-exit bounds (computed over the group's
/// footprint, so conservative for each strip in it): fewer tile-maxima lookups per sample.
const EXIT_GROUP: usize = 128;

/// Steps of one ray that a row sweep takes for every pair of vectors before the next steps
/// (see [`Job::sweep`]): a multiple of [`EXIT_CHUNK`], and few enough that the cache lines
/// those steps read for one pair are still in L1 when the next pair reads them again.
const SWEEP_STEPS: usize = 32;

/// Rows of a band that a sweep takes together (see [`Job::sweep`]): the rows below share most
/// of the cache lines a row reads, one row down.
const BAND_ROWS: usize = 8;

/// Steps per ray up to which [`Job::sweep`] takes each pair of vectors through all its rays
/// at once (sums and horizons in registers) instead of sweeping the band ray by ray: a ray
/// that fits in one chunk of the sweep has too few samples to pay for saving and reloading
/// every cell's sum and horizon per ray (the band's arrays do not stay in L1 from one ray to
/// the next), and a pair's samples over all its rays are few enough to stay cached for the
/// next pair. The break-even is measured in `docs/performance.md` ("The small-radius
/// regression of the band sweep").
const PAIR_ORDER_MAX_STEPS: usize = SWEEP_STEPS;

/// The AO kernel for one raster: the ray plan, the fast-path options and the vector back-end.
#[derive(Debug, Clone)]
pub struct AoKernel {
    plan: RayPlan,
    fast: FastOptions,
    backend: Backend,
    /// Rays of at most this many steps are taken pair by pair, all rays at once
    /// ([`Job::sweep`]).
    pair_order_max_steps: usize,
}

/// What a block needs besides its elevations for the chosen fast paths (see
/// [`AoKernel::prepare`]): smoothed base elevations, coarse levels and tile maxima.
#[derive(Debug, Clone, Default)]
pub(crate) struct Prepared {
    /// Smoothed elevations (details < full), else `None`: the block's own.
    base: Option<Vec<f32>>,
    /// Levels 1.. (coarse means of the base), in the plan's order.
    levels: Vec<CoarseLevel>,
    /// What each level was built to serve (rows it reaches beyond the core's).
    specs: Vec<LevelSpec>,
    /// Tile maxima of the block's elevations, for the early exit.
    tiles: Option<TileMax>,
}

impl AoKernel {
    /// A kernel for `params` on a raster whose reference cell size (contract rule 2) is
    /// `reference_cell_m` metres, using the best vector back-end of this CPU
    /// ([`Backend::best`]; the environment is not read: pass another choice, such as
    /// [`Backend::detect`]'s, with [`AoKernel::with_backend`]).
    pub fn new(params: &AoParams, reference_cell_m: f64, orientation: Orientation) -> Result<Self> {
        Ok(Self {
            plan: RayPlan::new(params, reference_cell_m, orientation)?,
            fast: FastOptions::default(),
            backend: Backend::best(),
            pair_order_max_steps: PAIR_ORDER_MAX_STEPS,
        })
    }

    /// A kernel with fast-path options (`FastOptions::default()` is the exact contract), on
    /// the best back-end of this CPU, as [`AoKernel::new`].
    pub fn with_fast(
        params: &AoParams,
        reference_cell_m: f64,
        orientation: Orientation,
        fast: FastOptions,
    ) -> Result<Self> {
        if fast.interleave < 1 || fast.interleave > params.rays {
            return Err(Error::InvalidParameter {
                name: "quality",
                message: format!(
                    "interleaving {} ray sets needs at least as many rays (have {})",
                    fast.interleave, params.rays
                ),
            });
        }
        if fast.antialias < 1 || fast.antialias > 8 {
            return Err(Error::InvalidParameter {
                name: "antialias",
                message: format!("{}; it must be between 1 and 8", fast.antialias),
            });
        }
        if !(fast.smoothing_cells.is_finite() && fast.smoothing_cells >= 0.0) {
            return Err(Error::InvalidParameter {
                name: "details",
                message: format!("smoothing of {} cells", fast.smoothing_cells),
            });
        }
        Ok(Self {
            plan: RayPlan::with_sampling(params, reference_cell_m, orientation, fast.sampling)?,
            fast,
            backend: Backend::best(),
            pair_order_max_steps: PAIR_ORDER_MAX_STEPS,
        })
    }

    /// The fast-path options.
    pub fn fast(&self) -> FastOptions {
        self.fast
    }

    /// Cells of halo the pre-smoothing reads around a sample.
    fn smoothing_radius(&self) -> usize {
        if self.fast.smoothing_cells > 0.0 {
            (3.0 * self.fast.smoothing_cells).ceil().max(1.0) as usize
        } else {
            0
        }
    }

    /// Builds what `dem` needs for the chosen fast paths (nothing for the exact contract),
    /// on the calling thread. `cells[r]` is the cell size of core row `r`, as for
    /// [`AoKernel::run_rows`] (panics if there are fewer cell sizes than core rows).
    pub(crate) fn prepare(&self, dem: &DemBlock, cells: &[CellSize]) -> Prepared {
        self.prepare_with(dem, cells, &super::Serial)
    }

    /// [`AoKernel::prepare`] with the row loops of the coarse levels run by `rows`.
    pub(crate) fn prepare_with(
        &self,
        dem: &DemBlock,
        cells: &[CellSize],
        rows: &impl RowLoop,
    ) -> Prepared {
        let base = (self.fast.smoothing_cells > 0.0).then(|| {
            let mut b = prefilter::gaussian(dem, self.fast.smoothing_cells);
            prefilter::replicate_padding(dem, &mut b);
            b
        });
        let z = base.as_deref().unwrap_or(dem.data());
        let height = dem.core().height;
        assert!(cells.len() >= height, "a cell size per core row");
        let specs = self.level_specs(&cells[..height]);
        let levels = prefilter::coarse_levels(dem, z, &specs, rows);
        // Checking has a cost; below MIN_EXIT_STEPS samples per ray a ray rarely gets far
        // enough for a stop to pay for it (it pays at large radii: docs/fast-paths.md).
        // Every level's value is a mean of base cells, so the base's maxima bound them all
        // (the footprints of coarse samples are widened accordingly, see `RowTaps::build`).
        let tiles = (self.fast.early_exit && self.plan.steps.len() >= MIN_EXIT_STEPS)
            .then(|| TileMax::new(z, dem.width(), dem.height()));
        Prepared {
            base,
            levels,
            specs,
            tiles,
        }
    }

    /// Per coarse level (the plan's levels 1..): its factor and how many raster rows beyond
    /// rows of these cell sizes its samples reach (rounded up, plus one cell, which covers the
    /// anti-aliasing origin shift of under half a cell); every row if there are no cells or a
    /// cell size is unusable.
    fn level_specs(&self, cells: &[CellSize]) -> Vec<LevelSpec> {
        let min_dy = cells.iter().map(|c| c.dy).fold(f64::INFINITY, f64::min);
        let plan = &self.plan;
        plan.levels
            .iter()
            .enumerate()
            .skip(1)
            .map(|(l, &factor)| {
                let d = plan
                    .steps
                    .iter()
                    .filter(|s| s.level == l)
                    .map(|s| s.d_m)
                    .fold(0.0, f64::max);
                let cell = CellSize {
                    dx: 1.0,
                    dy: min_dy,
                };
                let reach = plan
                    .rays
                    .iter()
                    .map(|r| plan.offset(r, d, cell).1.abs())
                    .fold(0.0, f64::max);
                let reach_rows = if min_dy > 0.0 && min_dy.is_finite() && reach < 1e9 {
                    reach.ceil() as usize + 1
                } else {
                    usize::MAX
                };
                LevelSpec { factor, reach_rows }
            })
            .collect()
    }

    /// Bytes of scratch per buffer cell that [`AoKernel::prepare`] allocates for a block (the
    /// smoothed copy, the coarse levels and their construction), an upper bound.
    pub(crate) fn scratch_bytes_per_cell(&self) -> usize {
        let smoothing = if self.fast.smoothing_cells > 0.0 {
            4 + 16
        } else {
            0
        };
        // Pyramid sums + counts (16 bytes per coarse cell from factor 4 on, a sixteenth of the
        // cells, kept while the next factor is built: under 2 bytes per cell), means (under 2
        // bytes per cell over all factors) and upsampled rows (at most 4 bytes per cell over
        // all levels); factor 2's sums are made a row at a time.
        let levels = if self.plan.levels.len() > 1 {
            2 + 2 + 4
        } else {
            0
        };
        smoothing + levels
    }

    /// The same kernel on another back-end (falls back to scalar if the CPU lacks it: check
    /// [`AoKernel::backend`] for the one that runs).
    pub fn with_backend(mut self, backend: Backend) -> Self {
        self.backend = if backend.is_supported() {
            backend
        } else {
            Backend::Scalar
        };
        self
    }

    /// The same kernel with another loop order threshold: rays of at most `steps` samples
    /// are taken a pair of vectors at a time through all rays, longer ones by the band sweep
    /// (see [`AoKernel::pair_order_max_steps`]). Any value is valid (0: always the band sweep,
    /// as every ray has a sample; `usize::MAX`: never) and the outputs are bit-identical
    /// whatever it is, only the speed changes. For benchmarks and tests: the default is the
    /// measured one.
    pub fn with_pair_order_max_steps(mut self, steps: usize) -> Self {
        self.pair_order_max_steps = steps;
        self
    }

    /// The loop order threshold, in samples per ray (see
    /// [`AoKernel::with_pair_order_max_steps`]).
    pub fn pair_order_max_steps(&self) -> usize {
        self.pair_order_max_steps
    }

    /// Whether this kernel's rays are short enough to be taken a pair at a time through all
    /// rays (see [`AoKernel::with_pair_order_max_steps`]).
    fn whole_rays(&self) -> bool {
        self.plan.steps.len() <= self.pair_order_max_steps
    }

    /// The back-end in use.
    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// The ray plan.
    pub(crate) fn plan(&self) -> &RayPlan {
        &self.plan
    }

    /// Halo (cells) a block needs so that no sample of its core cells leaves the buffer:
    /// the ray reach over the given rows' cell sizes, plus one cell for bilinear interpolation
    /// and one of margin, and at least what the flat-area gradient needs.
    pub fn halo_for(&self, cells: impl IntoIterator<Item = CellSize>) -> usize {
        let reach = cells
            .into_iter()
            .map(|c| self.plan.reach_cells(c))
            .fold(0.0, f64::max);
        let aa = (self.fast.antialias > 1) as usize;
        // A coarse sample reads coarse cells up to 1.5 of them away; those must lie wholly in
        // the buffer.
        let f = self.plan.max_level_factor();
        let coarse = if f > 1 { 2 * f + 2 } else { 0 };
        (reach.ceil() as usize + 2 + aa + coarse + self.smoothing_radius()).max(FLAT_HALO)
    }

    /// Computes A for the core rows `rows` of `dem` into `out` (row-major,
    /// `rows.len() x core.width`). `cells[r]` is the cell size of core row `r`. NaN marks
    /// nodata.
    ///
    /// On every side where the raster continues beyond the buffer, the block must carry at
    /// least [`AoKernel::halo_for`] the rows' cell sizes, else [`Error::HaloTooSmall`]. Where
    /// the raster ends inside the buffer, samples clamp to it (the edge rule), so a halo
    /// clipped there (e.g. capped at the raster size near the poles) is fine.
    pub fn run_rows(
        &self,
        dem: &DemBlock,
        cells: &[CellSize],
        rows: Range<usize>,
        out: &mut [f32],
    ) -> Result<()> {
        self.run_prepared(dem, &self.prepare(dem, cells), cells, rows, out)
    }

    /// [`AoKernel::run_rows`] with the block's preparation done once by the caller (so that
    /// several row ranges of a block share it). Panics if `prep` was made for other cell
    /// sizes than `cells` (its coarse levels keep only the rows those reach).
    pub(crate) fn run_prepared(
        &self,
        dem: &DemBlock,
        prep: &Prepared,
        cells: &[CellSize],
        rows: Range<usize>,
        out: &mut [f32],
    ) -> Result<()> {
        let core = dem.core();
        assert_eq!(out.len(), rows.len() * core.width, "output slice size");
        assert!(
            rows.end <= core.height && cells.len() >= core.height,
            "rows out of the core"
        );
        // Every sample must come from the buffer or clamp at a true raster edge.
        let need = self.halo_for(rows.clone().map(|r| cells[r]));
        if !dem.has_context(need) {
            return Err(Error::HaloTooSmall {
                core,
                have: dem.halo(),
                need,
            });
        }
        // The levels store only the rows their samples reach from rows of the cell sizes
        // they were prepared for; these rows must not reach farther.
        assert!(
            self.level_specs(&cells[rows.clone()])
                .iter()
                .zip(&prep.specs)
                .all(|(need, have)| need.reach_rows <= have.reach_rows),
            "prepared for other cell sizes"
        );
        let slope = self
            .plan
            .flat
            .map(|_| flat::gradient_rows(dem, cells, rows.clone()));
        let base = prep.base.as_deref().unwrap_or(dem.data());
        let mut levels = vec![Level {
            data: base,
            coarse: None,
        }];
        levels.extend(prep.levels.iter().map(|l| {
            // The kernel indexes a level's rows with the buffer's row length.
            debug_assert_eq!(l.width, dem.width(), "a level's rows span the buffer");
            Level {
                data: &l.upsampled,
                coarse: Some(l),
            }
        }));
        let job = Job {
            dem,
            plan: &self.plan,
            cells,
            rows,
            slope: slope.as_deref(),
            levels,
            tiles: prep.tiles.as_ref(),
            interleave: self.fast.interleave,
            antialias: self.fast.antialias,
            approx: self.fast.approx_sine,
            whole_rays: self.whole_rays(),
        };
        match self.backend {
            Backend::Scalar => job.run::<Scalar>(out),
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `self.backend` is Avx2 only if the CPU supports AVX2 and FMA: the
            // constructors take `Backend::best()` and `with_backend` checks `is_supported`.
            Backend::Avx2 => unsafe { run_avx2(&job, out) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `self.backend` is Avx512 only if the CPU supports AVX-512F.
            Backend::Avx512 => unsafe { run_avx512(&job, out) },
            #[cfg(not(target_arch = "x86_64"))]
            _ => job.run::<Scalar>(out),
        }
        Ok(())
    }
}

/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn run_avx2(job: &Job<'_>, out: &mut [f32]) {
    job.run::<super::simd::Avx2>(out)
}

/// # Safety
/// The CPU must support AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn run_avx512(job: &Job<'_>, out: &mut [f32]) {
    job.run::<super::simd::Avx512>(out)
}
