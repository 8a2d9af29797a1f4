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

use std::ops::Range;

use super::prefilter::{self, CoarseLevel, LevelSpec, TileMax};
use super::simd::{Backend, Lanes, Scalar};
use super::{
    flat, split_offset, AoParams, DemBlock, FastOptions, FlatPlan, RayPlan, RowLoop, FLAT_HALO,
};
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

/// Per-band state of a sweep ([`Job::sweep`]), kept between rows to reuse its memory.
#[derive(Debug, Default)]
struct Sweep {
    /// Per cell of the band: the occlusion sum over the rays and steps taken so far.
    acc: Vec<f32>,
    /// Per cell of the band: the current ray's (doubled) horizon sine.
    s: Vec<f32>,
    /// Per pair of vectors of the band: whether the early exit stopped the current ray.
    stopped: Vec<bool>,
    /// Early-exit bounds of each group of cells ([`Job::exit_bounds`]), concatenated.
    bounds: Vec<f32>,
    /// Per pair of vectors of the band: its group in `bounds`.
    group: Vec<usize>,
}

/// One (ray, step) sample of a row, packed for the interior loop.
#[derive(Debug, Clone, Copy, Default)]
struct Tap {
    /// Offset of the top-left corner from the centre cell in the buffer (iy * width + ix).
    off: isize,
    /// Column and row fractions.
    fx: f32,
    fy: f32,
    /// Half the falloff weight, W(d_k) / 2 (the kernel tracks doubled sines).
    weight: f32,
    /// d_k^2 (square metres).
    d2: f32,
    /// (d_k / Dmax)^2, >= 1 where the flat reduction no longer applies.
    dn2: f32,
    /// Bit 0: fx > 0 (right column takes part); bit 1: fy > 0 (lower row takes part).
    kind: u8,
    /// Prefiltered level the sample reads.
    level: u8,
}

/// Per-row sample table: one entry ("tap") per (ray, step), ray-major.
#[derive(Debug, Clone, Default)]
struct RowTaps {
    /// Packed taps for the interior loop (offsets valid for `packed_width`).
    packed: Vec<Tap>,
    packed_width: usize,
    /// Column offset, integer part (cells).
    ix: Vec<isize>,
    /// Row offset, integer part (cells).
    iy: Vec<isize>,
    /// Column fraction in [0, 1).
    fx: Vec<f32>,
    /// Row fraction in [0, 1).
    fy: Vec<f32>,
    /// Half the falloff weight, W(d_k) / 2 (the kernel tracks doubled sines).
    weight: Vec<f32>,
    /// d_k^2 (square metres).
    d2: Vec<f32>,
    /// (d_k / Dmax)^2 for the flat reduction, or a value >= 1 where it no longer applies.
    dn2: Vec<f32>,
    /// Smallest ix, largest ix + (fx > 0), smallest iy, largest iy + (fy > 0).
    min_ix: isize,
    max_ix1: isize,
    min_iy: isize,
    max_iy1: isize,
    /// Level per tap.
    level: Vec<u8>,
    /// Row offset before splitting (cells, origin shift included), for coarse levels.
    oy: Vec<f64>,
    /// Taps that read a coarse level.
    coarse: Vec<usize>,
    /// Per tap, for the current row (coarse taps only): stored coarse row and fraction.
    crow: Vec<isize>,
    cfy: Vec<f32>,
    /// Whether every coarse tap of the current row reads stored coarse rows.
    coarse_ok: bool,
    /// Rays in the table (all rays, or one interleaved subset).
    rays: usize,
    /// Per ray, per chunk of [`EXIT_CHUNK`] taps: the chunk's `[min ix, max ix + 1, min iy,
    /// max iy + 1]`, the corners its samples can touch (for the early-exit bound).
    chunks: Vec<[isize; 4]>,
    /// The cell size, interleave phase and origin shift (bits) the table was built for.
    key: Option<(CellSize, usize, u64, u64)>,
}

impl RowTaps {
    /// Builds the table for rows of cell size `cell` using rays `j` with
    /// `j % interleave == phase` (all rays when `interleave` is 1).
    fn build(
        &mut self,
        plan: &RayPlan,
        cell: CellSize,
        buffer_width: usize,
        phase: usize,
        interleave: usize,
        shift: (f64, f64),
    ) {
        let key = (cell, phase, shift.0.to_bits(), shift.1.to_bits());
        if self.key == Some(key) && self.packed_width == buffer_width {
            return;
        }
        let n = plan.rays.len() * plan.steps.len();
        self.ix.clear();
        self.iy.clear();
        self.fx.clear();
        self.fy.clear();
        self.weight.clear();
        self.d2.clear();
        self.dn2.clear();
        self.level.clear();
        self.oy.clear();
        self.coarse.clear();
        self.chunks.clear();
        self.ix.reserve(n);
        self.rays = 0;
        let (mut min_ix, mut max_ix1, mut min_iy, mut max_iy1) = (0, 0, 0, 0);
        for (j, ray) in plan.rays.iter().enumerate() {
            if j % interleave != phase {
                continue;
            }
            self.rays += 1;
            for step in &plan.steps {
                let (ox, oy) = plan.offset(ray, step.d_m, cell);
                let (ix, fx) = split_offset(ox + shift.0);
                let (iy, fy) = split_offset(oy + shift.1);
                let (ix, iy) = (ix as isize, iy as isize);
                min_ix = min_ix.min(ix);
                max_ix1 = max_ix1.max(ix + (fx > 0.0) as isize);
                min_iy = min_iy.min(iy);
                max_iy1 = max_iy1.max(iy + (fy > 0.0) as isize);
                self.ix.push(ix);
                self.iy.push(iy);
                self.fx.push(fx as f32);
                self.fy.push(fy as f32);
                // Halved: the kernel tracks doubled sines (see `Lanes::sine2`).
                self.weight.push(step.weight as f32 * 0.5);
                self.d2.push((step.d_m * step.d_m) as f32);
                let dn = plan.flat.map_or(1.0, |f| (step.d_m / f.dmax_m).min(1.0));
                self.dn2.push((dn * dn) as f32);
                self.level.push(step.level as u8);
                self.oy.push(oy + shift.1);
                if step.level > 0 {
                    self.coarse.push(self.ix.len() - 1);
                }
            }
            let first = self.ix.len() - plan.steps.len();
            for c in (first..self.ix.len()).step_by(EXIT_CHUNK) {
                let end = (c + EXIT_CHUNK).min(self.ix.len());
                let mut b = [isize::MAX, isize::MIN, isize::MAX, isize::MIN];
                for t in c..end {
                    // A coarse sample averages cells up to 1.5 coarse cells (plus one cell of
                    // interpolation) from its position: widen its footprint by two.
                    let f = plan.levels[self.level[t] as usize];
                    let m = if f > 1 { 2 * f as isize + 2 } else { 0 };
                    b[0] = b[0].min(self.ix[t] - m);
                    b[1] = b[1].max(self.ix[t] + (self.fx[t] > 0.0) as isize + m);
                    b[2] = b[2].min(self.iy[t] - m);
                    b[3] = b[3].max(self.iy[t] + (self.fy[t] > 0.0) as isize + m);
                }
                self.chunks.push(b);
            }
        }
        let w = buffer_width as isize;
        self.packed = (0..self.ix.len())
            .map(|t| Tap {
                off: self.iy[t] * w + self.ix[t],
                fx: self.fx[t],
                fy: self.fy[t],
                weight: self.weight[t],
                d2: self.d2[t],
                dn2: self.dn2[t],
                kind: (self.fx[t] > 0.0) as u8 | (((self.fy[t] > 0.0) as u8) << 1),
                level: self.level[t],
            })
            .collect();
        self.packed_width = buffer_width;
        self.min_ix = min_ix;
        self.max_ix1 = max_ix1;
        self.min_iy = min_iy;
        self.max_iy1 = max_iy1;
        self.crow = vec![0; self.ix.len()];
        self.cfy = vec![0.0; self.ix.len()];
        self.coarse_ok = true;
        self.key = Some(key);
    }

    /// Points the coarse taps at buffer row `by` (raster row `gy`): the coarse rows around
    /// each sample and the packed offsets into the level's upsampled rows, so the interior
    /// loop reads `level + (by * width + bx) + off` as for the elevations.
    fn set_row(&mut self, levels: &[Level<'_>], by: isize, gy: isize) {
        let w = self.packed_width as isize;
        let mut ok = true;
        for &t in &self.coarse {
            let Some(c) = levels[self.level[t] as usize].coarse else {
                continue;
            };
            let (row, fy) = c.row_of(gy as f64 + self.oy[t]);
            self.crow[t] = row;
            self.cfy[t] = fy;
            let lower = (fy > 0.0) as isize;
            ok &= row >= 0 && row + lower < c.rows as isize;
            let p = &mut self.packed[t];
            p.off = (row - by) * w + self.ix[t];
            p.fy = fy;
            p.kind = (p.kind & 1) | ((lower as u8) << 1);
        }
        self.coarse_ok = ok;
    }
}

/// A level as the kernel reads it: the elevations (level 0) or a coarse level's upsampled
/// rows, both with the buffer's row length.
#[derive(Debug, Clone, Copy)]
struct Level<'a> {
    data: &'a [f32],
    coarse: Option<&'a CoarseLevel>,
}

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

/// Everything one call of the kernel works on.
struct Job<'a> {
    dem: &'a DemBlock,
    plan: &'a RayPlan,
    cells: &'a [CellSize],
    rows: Range<usize>,
    /// Gradient G per cell of `rows`, when the flat reduction is on.
    slope: Option<&'a [f32]>,
    /// Level 0 (the base elevations: the block's, or smoothed) and the coarse levels.
    levels: Vec<Level<'a>>,
    /// Tile maxima for the early exit (`None`: no early exit).
    tiles: Option<&'a TileMax>,
    /// Ray subsets taking turns row by row.
    interleave: usize,
    /// Ray origins per cell side (N x N per cell; 1 = the centre).
    antialias: usize,
    /// Sines from the unrefined reciprocal square root (`FastOptions::approx_sine`).
    approx: bool,
    /// Whether [`Job::sweep`] takes each pair through all its rays at once (short rays)
    /// rather than sweeping the band ray by ray.
    whole_rays: bool,
}

/// Flat-reduction constants as `f32` lanes inputs.
#[derive(Clone, Copy)]
struct FlatConsts {
    a_minus_1: f32,
    inv_gmax: f32,
}

const NO_FLAT: FlatConsts = FlatConsts {
    a_minus_1: 0.0,
    inv_gmax: 0.0,
};

impl From<FlatPlan> for FlatConsts {
    fn from(f: FlatPlan) -> Self {
        Self {
            a_minus_1: (f.a - 1.0) as f32,
            inv_gmax: (1.0 / f.gmax) as f32,
        }
    }
}

impl Job<'_> {
    #[inline(always)]
    fn run<L: Lanes>(&self, out: &mut [f32]) {
        let core = self.dem.core();
        let width = core.width;
        let subs = self.sub_origins();
        // One table per interleaved ray subset (tables depend on the subset, the origin shift
        // and the rows' cell size); with several origins one table is rebuilt as needed.
        let tables = if subs.len() == 1 { self.interleave } else { 1 };
        let mut tables: Vec<RowTaps> = (0..tables).map(|_| RowTaps::default()).collect();
        let flat = self.plan.flat.map(FlatConsts::from);
        let mut g = vec![0.0f32; BAND_ROWS * width];
        let mut z0 = vec![0.0f32; BAND_ROWS * width];
        let mut sub_out = vec![0.0f32; width];
        let mut sweep = Sweep::default();
        // Rows are taken in bands where consecutive rows share one table and nothing else
        // differs between them: one origin, every ray, level 0 only, no early exit (the
        // exact contract, with or without the flat reduction), and equal cell sizes.
        let banded = subs.len() == 1
            && self.interleave == 1
            && self.levels.len() == 1
            && self.tiles.is_none();
        let n_rows = self.rows.len();
        let mut ri = 0;
        while ri < n_rows {
            let r = self.rows.start + ri;
            let mut b = 1;
            while banded && b < BAND_ROWS && ri + b < n_rows && self.cells[r + b] == self.cells[r] {
                b += 1;
            }
            if b > 1 {
                let taps = &mut tables[0];
                taps.build(self.plan, self.cells[r], self.dem.width(), 0, 1, subs[0]);
                if taps.coarse.is_empty() {
                    for i in 0..b {
                        let band_row = i * width..(i + 1) * width;
                        self.gradient_row(ri + i, flat, &mut g[band_row.clone()]);
                        self.origin_row(r + i, subs[0], &mut z0[band_row]);
                    }
                    let out_band = &mut out[ri * width..(ri + b) * width];
                    let (z0b, gb) = (&z0[..b * width], &g[..b * width]);
                    self.band::<L>(taps, r, b, z0b, gb, flat, out_band, &mut sweep);
                    ri += b;
                    continue;
                }
            }
            let global_row = self.dem.core_in_raster().row + r;
            let out_row = &mut out[ri * width..(ri + 1) * width];
            self.gradient_row(ri, flat, &mut g[..width]);
            let phase = global_row % self.interleave;
            let n_tables = tables.len();
            let taps = &mut tables[phase % n_tables];
            for (si, &shift) in subs.iter().enumerate() {
                taps.build(
                    self.plan,
                    self.cells[r],
                    self.dem.width(),
                    phase,
                    self.interleave,
                    shift,
                );
                if !taps.coarse.is_empty() {
                    let by = (self.dem.core().row + r) as isize;
                    taps.set_row(&self.levels, by, global_row as isize);
                }
                self.origin_row(r, shift, &mut z0[..width]);
                let target: &mut [f32] = if si == 0 { out_row } else { &mut sub_out };
                let (z0r, gr) = (&z0[..width], &g[..width]);
                self.band::<L>(taps, r, 1, z0r, gr, flat, target, &mut sweep);
                if si > 0 {
                    for (o, v) in out_row.iter_mut().zip(&sub_out) {
                        *o += v;
                    }
                }
            }
            if subs.len() > 1 {
                let n = subs.len() as f32;
                for v in out_row.iter_mut() {
                    *v /= n;
                }
            }
            ri += 1;
        }
    }

    /// The normalised gradient squared, `g^2 = min(G / Gmax, 1)^2`, of the `ri`-th row of the
    /// job into `g` (left as it is without the flat reduction).
    fn gradient_row(&self, ri: usize, flat: Option<FlatConsts>, g: &mut [f32]) {
        if let (Some(slope), Some(f)) = (self.slope, flat) {
            let width = g.len();
            for (gi, s) in g.iter_mut().zip(&slope[ri * width..(ri + 1) * width]) {
                let v = (s * f.inv_gmax).min(1.0);
                *gi = v * v;
            }
        }
    }

    /// Ray origins within a cell, in cells from its centre: the centre, or an N x N grid
    /// (anti-aliasing).
    fn sub_origins(&self) -> Vec<(f64, f64)> {
        let n = self.antialias.max(1);
        if n == 1 {
            return vec![(0.0, 0.0)];
        }
        let at = |i: usize| (i as f64 + 0.5) / n as f64 - 0.5;
        (0..n)
            .flat_map(|j| (0..n).map(move |i| (at(i), at(j))))
            .collect()
    }

    /// Centre elevations of core row `r` for rays starting `shift` cells from the cell
    /// centres: the base level interpolated there (clamped to the raster; nodata corners take
    /// the cell's own value), or the base row itself without a shift.
    fn origin_row(&self, r: usize, shift: (f64, f64), z0_row: &mut [f32]) {
        let dem = self.dem;
        let core = dem.core();
        let w = dem.width();
        let base = self.levels[0].data;
        let by = core.row + r;
        if shift == (0.0, 0.0) {
            z0_row.copy_from_slice(&base[by * w + core.col..by * w + core.col + core.width]);
            return;
        }
        let ras = dem.raster();
        let (y, fy) = ((by as f64 + shift.1).floor(), (by as f64 + shift.1).fract());
        let (yi, fy) = (y as isize, fy as f32);
        let cy = |y: isize| y.clamp(ras.row as isize, ras.row_end() as isize - 1) as usize;
        let (y0, y1) = (cy(yi), cy(yi + 1));
        for (c, z0) in z0_row.iter_mut().enumerate() {
            let bx = core.col + c;
            let own = base[by * w + bx];
            let xf = bx as f64 + shift.0;
            let (xi, fx) = (xf.floor() as isize, xf.fract() as f32);
            let cx = |x: isize| x.clamp(ras.col as isize, ras.col_end() as isize - 1) as usize;
            let (x0, x1) = (cx(xi), cx(xi + 1));
            let v = |x: usize, y: usize| {
                let z = base[y * w + x];
                if z.is_nan() {
                    own
                } else {
                    z
                }
            };
            let top = v(x0, y0) + fx * (v(x1, y0) - v(x0, y0));
            let bot = v(x0, y1) + fx * (v(x1, y1) - v(x0, y1));
            *z0 = if own.is_nan() {
                f32::NAN
            } else {
                top + fy * (bot - top)
            };
        }
    }

    /// Core rows `r0 .. r0 + b` for one ray table (which must serve each of them: the same
    /// table with no per-row coarse offsets when `b > 1`), with their origin elevations `z0`
    /// and squared gradients `g` (`b` rows of the core's width each) into `out` (as many).
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn band<L: Lanes>(
        &self,
        taps: &RowTaps,
        r0: usize,
        b: usize,
        z0: &[f32],
        g: &[f32],
        flat: Option<FlatConsts>,
        out: &mut [f32],
        sweep: &mut Sweep,
    ) {
        let width = self.dem.core().width;
        assert!(z0.len() == b * width && g.len() == b * width && out.len() == b * width);
        debug_assert!(b == 1 || taps.coarse.is_empty());
        // The exact contract needs neither levels nor exit checks in its hot loop.
        let plain = self.levels.len() == 1 && self.tiles.is_none();
        // The leading pairs of vectors of row r where every sample stays inside the buffer.
        let pairs_of = |r: usize| {
            let mut pairs = 0;
            while (pairs + 1) * 2 * L::LANES <= width
                && self.is_interior(taps, r, pairs * 2 * L::LANES, 2 * L::LANES)
            {
                pairs += 1;
            }
            pairs
        };
        // One sweep over the band if its rows have as many interior pairs (all but the rows
        // next to a clipped halo), else one per row.
        let first = pairs_of(r0);
        let (sweeps, rows) = if (1..b).all(|i| pairs_of(r0 + i) == first) {
            (1, b)
        } else {
            (b, 1)
        };
        let mut tails = [0usize; BAND_ROWS];
        for k in 0..sweeps {
            let r = r0 + k * rows;
            let part = k * rows * width..(k + 1) * rows * width;
            let pairs = if sweeps == 1 { first } else { pairs_of(r) };
            for t in &mut tails[k * rows..(k + 1) * rows] {
                *t = pairs * 2 * L::LANES;
            }
            if pairs == 0 {
                continue;
            }
            let (t, s, o) = (taps, &mut *sweep, &mut out[part.clone()]);
            let (z0, g) = (&z0[part.clone()], &g[part]);
            match (flat, plain, self.approx) {
                (Some(f), true, false) => {
                    self.sweep::<L, true, false, false>(t, r, rows, pairs, z0, g, f, o, s)
                }
                (Some(f), true, true) => {
                    self.sweep::<L, true, false, true>(t, r, rows, pairs, z0, g, f, o, s)
                }
                (Some(f), false, false) => {
                    self.sweep::<L, true, true, false>(t, r, rows, pairs, z0, g, f, o, s)
                }
                (Some(f), false, true) => {
                    self.sweep::<L, true, true, true>(t, r, rows, pairs, z0, g, f, o, s)
                }
                (None, true, false) => {
                    self.sweep::<L, false, false, false>(t, r, rows, pairs, z0, g, NO_FLAT, o, s)
                }
                (None, true, true) => {
                    self.sweep::<L, false, false, true>(t, r, rows, pairs, z0, g, NO_FLAT, o, s)
                }
                (None, false, false) => {
                    self.sweep::<L, false, true, false>(t, r, rows, pairs, z0, g, NO_FLAT, o, s)
                }
                (None, false, true) => {
                    self.sweep::<L, false, true, true>(t, r, rows, pairs, z0, g, NO_FLAT, o, s)
                }
            }
        }
        // The rest of each row, strip by strip.
        for (i, &tail) in tails.iter().enumerate().take(b) {
            let r = r0 + i;
            let row = i * width..(i + 1) * width;
            let (z0_row, g_row, out_row) = (&z0[row.clone()], &g[row.clone()], &mut out[row]);
            let mut c0 = tail;
            while c0 < width {
                let (start, lanes) = if c0 + L::LANES <= width {
                    (c0, L::LANES)
                } else if width >= L::LANES {
                    // Last strip overlaps the previous one; cells are recomputed identically.
                    (width - L::LANES, L::LANES)
                } else {
                    (c0, width - c0)
                };
                match flat {
                    Some(f) => {
                        self.strip::<L, true>(taps, r, start, lanes, z0_row, g_row, f, out_row)
                    }
                    None => self
                        .strip::<L, false>(taps, r, start, lanes, z0_row, g_row, NO_FLAT, out_row),
                }
                c0 = start + lanes;
            }
        }
    }

    /// Whether every sample of cells `start .. start + n` of core row `r` lies in the buffer.
    #[inline(always)]
    fn is_interior(&self, taps: &RowTaps, r: usize, start: usize, n: usize) -> bool {
        let core = self.dem.core();
        let (w, h) = (self.dem.width() as isize, self.dem.height() as isize);
        let by = (core.row + r) as isize;
        let bx = (core.col + start) as isize;
        bx + taps.min_ix >= 0
            && bx + n as isize - 1 + taps.max_ix1 < w
            && by + taps.min_iy >= 0
            && by + taps.max_iy1 < h
            && taps.coarse_ok
    }

    /// Early-exit bounds for the cells `start .. start + n` of core row `r`, every ray of the
    /// table, concatenated (`per_ray + 1` values per ray): `out[j (per_ray + 1) + c]` is the
    /// highest elevation any sample of ray `j`'s chunks `c..` can reach (tile maxima over each
    /// chunk's footprint, widened for coarse samples), the last value of each ray -inf.
    /// Empty without early exit.
    fn exit_bounds(&self, taps: &RowTaps, r: usize, start: usize, n: usize, out: &mut Vec<f32>) {
        out.clear();
        let Some(tiles) = self.tiles else { return };
        let core = self.dem.core();
        let by = (core.row + r) as isize;
        let bx = (core.col + start) as isize;
        let per_ray = self.plan.steps.len().div_ceil(EXIT_CHUNK);
        out.resize(taps.rays * (per_ray + 1), f32::NEG_INFINITY);
        for (suffix, chunks) in out
            .chunks_exact_mut(per_ray + 1)
            .zip(taps.chunks.chunks_exact(per_ray))
        {
            for (c, b) in chunks.iter().enumerate().rev() {
                let top = tiles.max_in(bx + b[0], bx + n as isize - 1 + b[1], by + b[2], by + b[3]);
                suffix[c] = top.max(suffix[c + 1]);
            }
        }
    }

    /// `(H+)^2 (1 + eps)`: H+ bounds how far above the centres `z0` a sample can be, given the
    /// highest reachable elevation `top` (plus a margin for rounding, clamped at 0; NaN centres
    /// give 0 since `max` returns its second operand for NaN, so they never hold a strip back).
    #[inline(always)]
    fn exit_h2<L: Lanes>(top: f32, z0: L::V) -> L::V {
        if top == f32::NEG_INFINITY {
            return L::splat(0.0);
        }
        let slack = L::splat(1e-6 * (top.abs() + 1.0));
        let h = L::max(L::add(L::sub(L::splat(top), z0), slack), L::splat(0.0));
        L::mul(L::mul(h, h), L::splat(1.0 + 1e-5))
    }

    /// The factor that turns the tracked (doubled) horizon into the one the exit compares with
    /// the bound: 1/2, shrunk by the approximate sines' error bound when they are in use (a
    /// remaining approximate sine is at most the bound times `1 + APPROX_SINE_REL_ERR`), so
    /// the exit still never skips a sample that would raise the horizon.
    #[inline(always)]
    fn exit_half(approx: bool) -> f32 {
        if approx {
            0.5 / (1.0 + super::simd::APPROX_SINE_REL_ERR)
        } else {
            0.5
        }
    }

    /// Whether no remaining sample (distances >= sqrt(d2)) can raise any lane's horizon:
    /// `H^2 (1 - S^2) <= S^2 d^2` in every lane, i.e. `H / sqrt(H^2 + d^2) <= S`.
    #[inline(always)]
    fn can_stop<L: Lanes>(h2: L::V, s: L::V, d2: f32) -> bool {
        let s2 = L::mul(s, s);
        let lhs = L::sub(h2, L::mul(h2, s2));
        let rhs = L::mul(s2, L::splat(d2));
        !L::any_gt(lhs, rhs)
    }

    /// Computes cells `0 .. pairs * 2 LANES` of core rows `r0 .. r0 + rows` (`z0`, `g2` and
    /// `out` hold `rows` rows of the core's width), all of whose samples lie inside the
    /// buffer, ray by ray and [`SWEEP_STEPS`] steps at a time across the run of pairs, the
    /// rows of the band one after the other at each pair, each cell's horizon and sum kept in
    /// `sweep` between visits.
    ///
    /// Why this order: a pair of vectors reads a few cache lines per sample, and the next pair
    /// reads mostly the same lines one vector to the right, as does the row below one row
    /// down. Taking every ray and step of a pair before the next one puts all of a pair's
    /// samples between those reads, a working set that grows with rays x radius and leaves L2
    /// at large radii; sweeping a few steps of one ray along a band of rows keeps it to those
    /// steps' lines at any radius, and reads each line once for the whole band. Each cell still
    /// sees the same operations in the same order (rays in order, steps in order, its horizon
    /// reset per ray), only spilled to `sweep` and reloaded exactly between chunks, so the
    /// result is bit-identical to a pair computed in one go.
    ///
    /// Rays of at most the kernel's threshold of steps ([`AoKernel::pair_order_max_steps`],
    /// `whole_rays`) are computed in that one go, pair by pair through every ray
    /// ([`Job::whole_pairs`]): their few samples per ray do not pay for the spills, and a
    /// pair's samples over all rays are few enough to stay cached for the next pair.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn sweep<L: Lanes, const FLAT: bool, const FAST: bool, const APPROX: bool>(
        &self,
        taps: &RowTaps,
        r0: usize,
        rows: usize,
        pairs: usize,
        z0: &[f32],
        g2: &[f32],
        flat: FlatConsts,
        out: &mut [f32],
        sweep: &mut Sweep,
    ) {
        let dem = self.dem;
        let core = dem.core();
        let n = L::LANES;
        let cells = pairs * 2 * n;
        let width = core.width;
        let n_steps = self.plan.steps.len();
        let per_ray = n_steps.div_ceil(EXIT_CHUNK) + 1;
        let row_base = |i: usize| (core.row + r0 + i) * dem.width() + core.col;
        assert!(cells <= width && z0.len() == rows * width && g2.len() == rows * width);
        assert!(out.len() == rows * width);
        assert!(rows >= 1 && row_base(rows - 1) + cells <= self.levels[0].data.len());
        assert!(self
            .levels
            .iter()
            .all(|l| l.data.len() == l.coarse.map_or(dem.height(), |c| c.rows) * dem.width()));
        let Sweep {
            acc,
            s,
            stopped,
            bounds,
            group,
        } = sweep;
        // Per row i of the band: cells at `i * cells ..` of `acc` and `s`, pairs at
        // `i * pairs ..` of `stopped` and `group`.
        acc.clear();
        acc.resize(rows * cells, 0.0);
        s.clear();
        s.resize(rows * cells, 0.0);
        stopped.clear();
        stopped.resize(rows * pairs, false);
        // Early-exit bounds per group of EXIT_GROUP cells, as a pair-at-a-time walk along the
        // row would compute them (a group starts at the first pair that leaves the previous).
        bounds.clear();
        group.clear();
        let stride = taps.rays * per_ray;
        if FAST && self.tiles.is_some() {
            let mut one = Vec::new();
            for i in 0..rows {
                let mut end = 0;
                for p in 0..pairs {
                    let c0 = p * 2 * n;
                    if c0 + 2 * n > end {
                        let len = EXIT_GROUP.max(2 * n).min(width - c0);
                        self.exit_bounds(taps, r0 + i, c0, len, &mut one);
                        debug_assert_eq!(one.len(), stride);
                        bounds.extend_from_slice(&one);
                        end = c0 + len;
                    }
                    group.push(bounds.len() / stride.max(1) - 1);
                }
            }
        }
        let one = L::splat(1.0);
        let am1 = L::splat(flat.a_minus_1);
        if self.whole_rays {
            self.whole_pairs::<L, FLAT, FAST, APPROX>(taps, r0, rows, pairs, z0, g2, flat, sweep);
            self.finish_band(taps, r0, rows, cells, &sweep.acc, out);
            return;
        }
        for (j, ray) in taps.packed.chunks_exact(n_steps).enumerate() {
            s.fill(0.0);
            stopped.fill(false);
            for k0 in (0..n_steps).step_by(SWEEP_STEPS) {
                let chunk = &ray[k0..(k0 + SWEEP_STEPS).min(n_steps)];
                for p in 0..pairs {
                    let start = p * 2 * n;
                    for i in 0..rows {
                        if FAST && stopped[i * pairs + p] {
                            continue;
                        }
                        let suffix: &[f32] = if FAST && !bounds.is_empty() {
                            let g = group[i * pairs + p] * stride;
                            &bounds[g + j * per_ray..g + (j + 1) * per_ray]
                        } else {
                            &[]
                        };
                        let (row, cell) = (i * width + start, i * cells + start);
                        // SAFETY: `start + 2n <= cells <= width`, so `row + 2n` lies in `z0`
                        // and `g2` (`rows` rows of `width`, asserted above) and `cell + 2n`
                        // in `acc` and `s` (`rows * cells` each).
                        let (z0a, z0b, g2a, g2b, mut sa, mut sb, mut acca, mut accb) = unsafe {
                            (
                                L::load(z0.as_ptr().add(row)),
                                L::load(z0.as_ptr().add(row + n)),
                                L::load(g2.as_ptr().add(row)),
                                L::load(g2.as_ptr().add(row + n)),
                                L::load(s.as_ptr().add(cell)),
                                L::load(s.as_ptr().add(cell + n)),
                                L::load(acc.as_ptr().add(cell)),
                                L::load(acc.as_ptr().add(cell + n)),
                            )
                        };
                        let stop = self.pair_steps::<L, FLAT, FAST, APPROX>(
                            chunk,
                            k0,
                            row_base(i) + start,
                            suffix,
                            [z0a, z0b, g2a, g2b, am1, one],
                            [&mut sa, &mut sb, &mut acca, &mut accb],
                        );
                        // SAFETY: as for the loads.
                        unsafe {
                            L::store(s.as_mut_ptr().add(cell), sa);
                            L::store(s.as_mut_ptr().add(cell + n), sb);
                            L::store(acc.as_mut_ptr().add(cell), acca);
                            L::store(acc.as_mut_ptr().add(cell + n), accb);
                        }
                        if FAST {
                            stopped[i * pairs + p] = stop;
                        }
                    }
                }
            }
        }
        self.finish_band(taps, r0, rows, cells, acc, out);
    }

    /// [`Job::sweep`] for short rays: each pair of cells `0 .. pairs * 2 LANES` of core rows
    /// `r0 .. r0 + rows` through every ray and step in one go, row by row, its horizons and
    /// sums in registers (the same operations per cell as the band sweep, without the
    /// spills), the sums into `sweep.acc` (`pairs * 2 LANES` per row) with the early-exit
    /// bounds `sweep` holds.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn whole_pairs<L: Lanes, const FLAT: bool, const FAST: bool, const APPROX: bool>(
        &self,
        taps: &RowTaps,
        r0: usize,
        rows: usize,
        pairs: usize,
        z0: &[f32],
        g2: &[f32],
        flat: FlatConsts,
        sweep: &mut Sweep,
    ) {
        let dem = self.dem;
        let core = dem.core();
        let n = L::LANES;
        let cells = pairs * 2 * n;
        let width = core.width;
        let n_steps = self.plan.steps.len();
        let per_ray = n_steps.div_ceil(EXIT_CHUNK) + 1;
        let stride = taps.rays * per_ray;
        let row_base = |i: usize| (core.row + r0 + i) * dem.width() + core.col;
        let Sweep {
            acc, bounds, group, ..
        } = sweep;
        assert!(cells <= width && z0.len() == rows * width && g2.len() == rows * width);
        assert!(acc.len() == rows * cells);
        let one = L::splat(1.0);
        let am1 = L::splat(flat.a_minus_1);
        for i in 0..rows {
            for p in 0..pairs {
                let start = p * 2 * n;
                let (row, cell) = (i * width + start, i * cells + start);
                // SAFETY: `start + 2n <= cells <= width`, so `row + 2n` lies in `z0` and `g2`
                // (`rows` rows of `width`, asserted above).
                let (z0a, z0b, g2a, g2b) = unsafe {
                    (
                        L::load(z0.as_ptr().add(row)),
                        L::load(z0.as_ptr().add(row + n)),
                        L::load(g2.as_ptr().add(row)),
                        L::load(g2.as_ptr().add(row + n)),
                    )
                };
                let (mut acca, mut accb) = (L::splat(0.0), L::splat(0.0));
                for (j, ray) in taps.packed.chunks_exact(n_steps).enumerate() {
                    let suffix: &[f32] = if FAST && !bounds.is_empty() {
                        let g = group[i * pairs + p] * stride;
                        &bounds[g + j * per_ray..g + (j + 1) * per_ray]
                    } else {
                        &[]
                    };
                    let (mut sa, mut sb) = (L::splat(0.0), L::splat(0.0));
                    // A stop ends the ray, which is all a stop means here.
                    self.pair_steps::<L, FLAT, FAST, APPROX>(
                        ray,
                        0,
                        row_base(i) + start,
                        suffix,
                        [z0a, z0b, g2a, g2b, am1, one],
                        [&mut sa, &mut sb, &mut acca, &mut accb],
                    );
                }
                // SAFETY: `cell + 2n <= rows * cells`, the length of `acc` (asserted above).
                unsafe {
                    L::store(acc.as_mut_ptr().add(cell), acca);
                    L::store(acc.as_mut_ptr().add(cell + n), accb);
                }
            }
        }
    }

    /// Turns the sums `acc` of cells `0 .. cells` of core rows `r0 .. r0 + rows` (`cells`
    /// per row) into A in `out` (`rows` rows of the core's width).
    fn finish_band(
        &self,
        taps: &RowTaps,
        r0: usize,
        rows: usize,
        cells: usize,
        acc: &[f32],
        out: &mut [f32],
    ) {
        let width = self.dem.core().width;
        for i in 0..rows {
            let sums = &acc[i * cells..(i + 1) * cells];
            finish_cells(
                self.dem,
                r0 + i,
                0,
                sums,
                taps.rays,
                &mut out[i * width..(i + 1) * width],
            );
        }
    }

    /// Steps `k0 .. k0 + chunk.len()` of one ray for the pair of vectors whose first cell is
    /// buffer element `base`, all of whose samples lie inside the buffer (the caller checked
    /// with `is_interior`): `c` is `[z0a, z0b, g2a, g2b, a - 1, 1]`, `st` the horizons and sums
    /// `[sa, sb, acca, accb]`. Returns whether the early exit stopped the ray. Same arithmetic
    /// as [`Job::strip`].
    #[inline(always)]
    fn pair_steps<L: Lanes, const FLAT: bool, const FAST: bool, const APPROX: bool>(
        &self,
        chunk: &[Tap],
        k0: usize,
        base: usize,
        suffix: &[f32],
        c: [L::V; 6],
        st: [&mut L::V; 4],
    ) -> bool {
        let [z0a, z0b, g2a, g2b, am1, one] = c;
        let [sa, sb, acca, accb] = st;
        let n = L::LANES;
        let w = self.dem.width() as isize;
        let base_z = self.levels[0].data;
        for (i, tap) in chunk.iter().enumerate() {
            let k = k0 + i;
            if FAST && k.is_multiple_of(EXIT_CHUNK) && k > 0 && !suffix.is_empty() {
                let top = suffix[k / EXIT_CHUNK];
                let half = L::splat(Self::exit_half(APPROX));
                if Self::can_stop::<L>(Self::exit_h2::<L>(top, z0a), L::mul(*sa, half), tap.d2)
                    && Self::can_stop::<L>(Self::exit_h2::<L>(top, z0b), L::mul(*sb, half), tap.d2)
                {
                    return true;
                }
            }
            let off = base as isize + tap.off;
            let fx = L::splat(tap.fx);
            let fy = L::splat(tap.fy);
            let p = if FAST {
                self.levels[tap.level as usize].data.as_ptr()
            } else {
                base_z.as_ptr()
            };
            let (za, zb);
            // SAFETY: the caller checked with `is_interior` that rows by+iy .. by+iy+1
            // and columns bx+ix .. bx+2n+ix lie in the buffer for every tap of level 0,
            // and (`coarse_ok`) that every coarse tap's rows `row .. row + 1` are stored
            // rows of its level, whose rows have the buffer's width (asserted by the caller);
            // `off` points there (`RowTaps::set_row`), so each load reads n floats within
            // the level.
            // Degenerate corners skip the interpolation terms that would add exactly 0
            // (`bilinear_rel` with equal corners gives the same bits).
            unsafe {
                let q = p.offset(off);
                let (a0, a1) = (L::load(q), L::load(q.add(n)));
                match tap.kind {
                    0 => (za, zb) = (L::sub(a0, z0a), L::sub(a1, z0b)),
                    1 => {
                        za = L::mul_add(fx, L::sub(L::load(q.add(1)), a0), L::sub(a0, z0a));
                        zb = L::mul_add(fx, L::sub(L::load(q.add(n + 1)), a1), L::sub(a1, z0b));
                    }
                    2 => {
                        let ta = L::sub(a0, z0a);
                        let tb = L::sub(a1, z0b);
                        let ca = L::sub(L::load(q.offset(w)), z0a);
                        let cb = L::sub(L::load(q.offset(w).add(n)), z0b);
                        za = L::mul_add(fy, L::sub(ca, ta), ta);
                        zb = L::mul_add(fy, L::sub(cb, tb), tb);
                    }
                    _ => {
                        let b0 = L::load(q.add(1));
                        let b1 = L::load(q.add(n + 1));
                        let c0 = L::load(q.offset(w));
                        let c1 = L::load(q.offset(w).add(n));
                        let d0 = L::load(q.offset(w + 1));
                        let d1 = L::load(q.offset(w + 1).add(n));
                        za = bilinear_rel::<L>(a0, b0, c0, d0, z0a, fx, fy);
                        zb = bilinear_rel::<L>(a1, b1, c1, d1, z0b, fx, fy);
                    }
                }
            }
            let d2 = L::splat(tap.d2);
            let weight = L::splat(tap.weight);
            let (sina, sinb) = if APPROX {
                (
                    L::sine2_approx(za, L::mul_add(za, za, d2)),
                    L::sine2_approx(zb, L::mul_add(zb, zb, d2)),
                )
            } else {
                (
                    L::sine2(za, L::mul_add(za, za, d2)),
                    L::sine2(zb, L::mul_add(zb, zb, d2)),
                )
            };
            if FLAT && tap.dn2 < 1.0 {
                let dn2 = L::splat(tap.dn2);
                let fa = flat_factor::<L>(g2a, dn2, am1, one, weight);
                let fb = flat_factor::<L>(g2b, dn2, am1, one, weight);
                L::horizon_step(sa, acca, sina, fa);
                L::horizon_step(sb, accb, sinb, fb);
            } else {
                L::horizon_step(sa, acca, sina, weight);
                L::horizon_step(sb, accb, sinb, weight);
            }
        }
        false
    }

    /// Computes cells `start .. start + lanes` of core row `r` into `out_row`.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn strip<L: Lanes, const FLAT: bool>(
        &self,
        taps: &RowTaps,
        r: usize,
        start: usize,
        lanes: usize,
        z0_row: &[f32],
        g2: &[f32],
        flat: FlatConsts,
        out_row: &mut [f32],
    ) {
        let dem = self.dem;
        let core = dem.core();
        let w = dem.width() as isize;
        let by = (core.row + r) as isize;
        let bx = (core.col + start) as isize;
        let interior = lanes == L::LANES && self.is_interior(taps, r, start, L::LANES);
        let n_steps = self.plan.steps.len();
        let n_rays = taps.rays;
        let mut acc = L::splat(0.0);
        let base = (by * w + bx) as usize;
        let mut z0buf = [0.0f32; 16];
        let mut g2buf = [0.0f32; 16];
        let (z0, g2v) = if lanes == L::LANES {
            assert!(start + L::LANES <= z0_row.len() && start + L::LANES <= g2.len());
            // SAFETY: `start .. start + LANES` lies in `z0_row` and `g2` (asserted above).
            unsafe {
                (
                    L::load(z0_row.as_ptr().add(start)),
                    L::load(g2.as_ptr().add(start)),
                )
            }
        } else {
            for l in 0..L::LANES {
                let c = start + l.min(lanes - 1);
                z0buf[l] = z0_row[c];
                g2buf[l] = g2[c];
            }
            // SAFETY: the buffers hold 16 >= LANES floats.
            unsafe { (L::load(z0buf.as_ptr()), L::load(g2buf.as_ptr())) }
        };
        let mut corner = [[0.0f32; 16]; 6];
        let mut bounds = Vec::new();
        self.exit_bounds(taps, r, start, lanes, &mut bounds);
        let per_ray = n_steps.div_ceil(EXIT_CHUNK) + 1;
        assert!(self
            .levels
            .iter()
            .all(|l| l.data.len() == l.coarse.map_or(dem.height(), |c| c.rows) * dem.width()));
        for j in 0..n_rays {
            let suffix: &[f32] = if bounds.is_empty() {
                &[]
            } else {
                &bounds[j * per_ray..(j + 1) * per_ray]
            };
            let mut s = L::splat(0.0);
            for k in 0..n_steps {
                let t = j * n_steps + k;
                if k % EXIT_CHUNK == 0 && k > 0 && !suffix.is_empty() {
                    let h2 = Self::exit_h2::<L>(suffix[k / EXIT_CHUNK], z0);
                    let half = L::splat(Self::exit_half(self.approx));
                    if Self::can_stop::<L>(h2, L::mul(s, half), taps.d2[t]) {
                        break;
                    }
                }
                let level = self.levels[taps.level[t] as usize];
                let (a, b, c, d, fx, fy);
                if interior {
                    let tap = taps.packed[t];
                    let off = base as isize + tap.off;
                    let p = level.data.as_ptr();
                    let (hx, hy) = (tap.kind & 1 != 0, tap.kind & 2 != 0);
                    // SAFETY: `interior` guarantees that rows by+iy .. by+iy+hy and columns
                    // bx+ix .. bx+LANES-1+ix+hx lie inside the buffer (for a coarse tap: that
                    // its stored rows `row .. row + hy` exist, `off` pointing there), and each
                    // level's rows have the buffer's width (asserted before the loop), so
                    // every load below reads LANES floats within the level.
                    unsafe {
                        a = L::load(p.offset(off));
                        b = if hx { L::load(p.offset(off + 1)) } else { a };
                        c = if hy { L::load(p.offset(off + w)) } else { a };
                        d = match (hx, hy) {
                            (true, true) => L::load(p.offset(off + w + 1)),
                            (true, false) => b,
                            (false, _) => c,
                        };
                    }
                    fx = L::splat(tap.fx);
                    fy = L::splat(tap.fy);
                } else {
                    match level.coarse {
                        None => {
                            self.gather(level.data, taps, t, by, bx, lanes, L::LANES, &mut corner)
                        }
                        Some(c) => self.gather_coarse(c, taps, t, bx, lanes, L::LANES, &mut corner),
                    }
                    // SAFETY: each gathered buffer holds 16 >= LANES floats.
                    unsafe {
                        a = L::load(corner[0].as_ptr());
                        b = L::load(corner[1].as_ptr());
                        c = L::load(corner[2].as_ptr());
                        d = L::load(corner[3].as_ptr());
                        fx = L::load(corner[4].as_ptr());
                        fy = L::load(corner[5].as_ptr());
                    }
                }
                let dz = bilinear_rel::<L>(a, b, c, d, z0, fx, fy);
                let h = L::mul_add(dz, dz, L::splat(taps.d2[t]));
                let sin = if self.approx {
                    L::sine2_approx(dz, h)
                } else {
                    L::sine2(dz, h)
                };
                let weight = L::splat(taps.weight[t]);
                let factor = if FLAT && taps.dn2[t] < 1.0 {
                    flat_factor::<L>(
                        g2v,
                        L::splat(taps.dn2[t]),
                        L::splat(flat.a_minus_1),
                        L::splat(1.0),
                        weight,
                    )
                } else {
                    weight
                };
                L::horizon_step(&mut s, &mut acc, sin, factor);
            }
        }
        let mut accbuf = [0.0f32; 16];
        // SAFETY: `accbuf` holds 16 >= LANES floats.
        unsafe { L::store(accbuf.as_mut_ptr(), acc) };
        finish_cells(dem, r, start, &accbuf[..lanes], n_rays, out_row);
    }

    /// Gathers the four corner values and fractions of tap `t` for the lanes of a strip at
    /// buffer (bx, by), clamping each sample position to the raster (contract rule 4).
    /// Lanes past `lanes` repeat the last cell.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn gather(
        &self,
        z: &[f32],
        taps: &RowTaps,
        t: usize,
        by: isize,
        bx: isize,
        lanes: usize,
        vec_lanes: usize,
        corner: &mut [[f32; 16]; 6],
    ) {
        let dem = self.dem;
        let ras = dem.raster();
        let clamp_axis = |i: isize, f: f32, lo: usize, hi_excl: usize| -> (usize, usize, f32) {
            // Position i + f clamped to [lo, hi_excl - 1]; returns (i0, i1, fraction).
            let (lo, hi) = (lo as isize, hi_excl as isize - 1);
            if i < lo {
                (lo as usize, lo as usize, 0.0)
            } else if i > hi || (i == hi && f > 0.0) {
                (hi as usize, hi as usize, 0.0)
            } else if f > 0.0 {
                (i as usize, i as usize + 1, f)
            } else {
                (i as usize, i as usize, 0.0)
            }
        };
        let (y0, y1, fy) = clamp_axis(by + taps.iy[t], taps.fy[t], ras.row, ras.row_end());
        for l in 0..vec_lanes {
            let lx = bx + l.min(lanes - 1) as isize;
            let (x0, x1, fx) = clamp_axis(lx + taps.ix[t], taps.fx[t], ras.col, ras.col_end());
            let at = |x: usize, y: usize| z[y * dem.width() + x];
            let a = at(x0, y0);
            let b = if fx > 0.0 { at(x1, y0) } else { a };
            let c = if fy > 0.0 { at(x0, y1) } else { a };
            let d = match (fx > 0.0, fy > 0.0) {
                (true, true) => at(x1, y1),
                (true, false) => b,
                (false, _) => c,
            };
            for (slot, v) in corner.iter_mut().zip([a, b, c, d, fx, fy]) {
                slot[l] = v;
            }
        }
    }

    /// [`Job::gather`] for a coarse level: the same corners the interior loop loads (the
    /// level's rows along x at the samples' columns, the current row's coarse rows), taken
    /// from the coarse means with rows and columns clamped to the stored ones, which on the
    /// raster's edges is the edge replication (rows are clamped only on a side where the level
    /// stores every row the buffer touches: the reach its rows were cut to covers every
    /// sample). Lanes past `lanes` repeat the last cell.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn gather_coarse(
        &self,
        level: &CoarseLevel,
        taps: &RowTaps,
        t: usize,
        bx: isize,
        lanes: usize,
        vec_lanes: usize,
        corner: &mut [[f32; 16]; 6],
    ) {
        let last = level.rows as isize - 1;
        let (row, fy) = (taps.crow[t], taps.cfy[t]);
        debug_assert!(
            !((row < 0 && level.cut[0]) || (row + (fy > 0.0) as isize > last && level.cut[1])),
            "coarse row {row} beyond the rows its level kept"
        );
        let (r0, r1, fy) = if row < 0 {
            (0, 0, 0.0)
        } else if row > last || (row == last && fy > 0.0) {
            (last, last, 0.0)
        } else if fy > 0.0 {
            (row, row + 1, fy)
        } else {
            (row, row, 0.0)
        };
        let (r0, r1) = (r0 as usize, r1 as usize);
        let fx = taps.fx[t];
        for l in 0..vec_lanes {
            let gx = level.gx0 + bx + l.min(lanes - 1) as isize + taps.ix[t];
            let a = level.along_row(r0, gx);
            let b = if fx > 0.0 {
                level.along_row(r0, gx + 1)
            } else {
                a
            };
            let c = if fy > 0.0 { level.along_row(r1, gx) } else { a };
            let d = match (fx > 0.0, fy > 0.0) {
                (true, true) => level.along_row(r1, gx + 1),
                (true, false) => b,
                (false, _) => c,
            };
            for (slot, v) in corner.iter_mut().zip([a, b, c, d, fx, fy]) {
                slot[l] = v;
            }
        }
    }
}

/// Bilinear interpolation of corners a (top-left), b (top-right), c (bottom-left),
/// d (bottom-right) at fractions (fx, fy), minus the centre elevation `z0`: `z_k - z_0`.
///
/// The corners are taken relative to `z0` before they are weighted (`a - z0` and `b - a` are
/// exact or nearly so for nearby elevations), so the result keeps the local relief even at
/// 8,000 m elevations on decimetre cells, where interpolating absolute `f32` elevations would
/// lose half a millimetre per sample. With equal corners the terms vanish exactly, so the
/// degenerate cases (`fx = 0`, `fy = 0`) give the same bits as the shortened forms the interior
/// loop uses.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn bilinear_rel<L: Lanes>(
    a: L::V,
    b: L::V,
    c: L::V,
    d: L::V,
    z0: L::V,
    fx: L::V,
    fy: L::V,
) -> L::V {
    let top = L::mul_add(fx, L::sub(b, a), L::sub(a, z0));
    let bot = L::mul_add(fx, L::sub(d, c), L::sub(c, z0));
    L::mul_add(fy, L::sub(bot, top), top)
}

/// `W / f` with `f = a - (a - 1) w`, `w = min(sqrt(g^2 + dn^2), 1)` (contract rule 6),
/// computed as `1 + (a - 1)(1 - w)`: `1 - w` is exact for `w` near 1, where `a - (a - 1) w`
/// cancels (to 0 once `a - 1` rounds to `a`, making W / f infinite), and `f` is exactly 1 at
/// `w = 1`. Not fused, so that every back-end gives the same bits.
#[inline(always)]
fn flat_factor<L: Lanes>(g2: L::V, dn2: L::V, a_minus_1: L::V, one: L::V, weight: L::V) -> L::V {
    let w = L::min(L::sqrt(L::add(g2, dn2)), one);
    let f = L::add(L::mul(a_minus_1, L::sub(one, w)), one);
    L::div(weight, f)
}

/// Turns occlusion sums into A for cells `start ..` of core row `r`:
/// `A = clamp(1 - WAO / N, 0, 1)`, NaN where the centre cell is nodata.
#[inline(always)]
fn finish_cells(
    dem: &DemBlock,
    r: usize,
    start: usize,
    acc: &[f32],
    n_rays: usize,
    out_row: &mut [f32],
) {
    let core = dem.core();
    let n = n_rays as f32;
    for (l, wao) in acc.iter().enumerate() {
        let c = start + l;
        let z0 = dem.at(core.col + c, core.row + r);
        out_row[c] = if z0.is_nan() {
            f32::NAN
        } else {
            (1.0 - wao / n).clamp(0.0, 1.0)
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernel::simd::Scalar;
    use crate::kernel::MAX_FLAT;

    /// Bits of A for the core rows `rows` of a whole-raster block, computed `per` rows a call.
    fn rows_in_calls(k: &AoKernel, dem: &DemBlock, cells: &[CellSize], per: usize) -> Vec<u32> {
        let w = dem.core().width;
        let h = dem.core().height;
        let prep = k.prepare(dem, cells);
        let mut out = vec![0.0f32; w * h];
        for (i, chunk) in out.chunks_mut(per * w).enumerate() {
            let r0 = i * per;
            k.run_prepared(dem, &prep, cells, r0..r0 + chunk.len() / w, chunk)
                .unwrap();
        }
        out.iter().map(|v| v.to_bits()).collect()
    }

    #[test]
    fn bands_of_rows_give_the_bits_of_rows_taken_one_at_a_time() {
        // A band sweeps several rows per ray and chunk of steps; one row per call can only
        // sweep that row: every back-end, exact with and without the flat reduction (the
        // banded paths), a preset (single-row sweeps with early exit and coarse levels), radii
        // below and above one chunk of steps, and calls of 5 rows (bands cut short).
        let (w, h) = (61, 29);
        let z = crate::synth::mountains(w, h, 7);
        let cells = vec![CellSize { dx: 10.0, dy: 10.0 }; h];
        for backend in Backend::available() {
            for (radius, flat, fast) in [
                (12.0, 1.0, FastOptions::default()),
                (45.0, 3.0, FastOptions::default()),
                (45.0, 1.0, super::super::Quality::Fast.options()),
            ] {
                let params = AoParams {
                    radius_cells: radius,
                    flat,
                    ..AoParams::default()
                };
                let k = AoKernel::with_fast(&params, 10.0, Orientation::default(), fast)
                    .unwrap()
                    .with_backend(backend);
                let halo = k.halo_for(cells.iter().copied()).min(w.max(h) + 2);
                let dem = DemBlock::whole(&z, w, h, halo);
                let whole = rows_in_calls(&k, &dem, &cells, h);
                let single = rows_in_calls(&k, &dem, &cells, 1);
                let odd = rows_in_calls(&k, &dem, &cells, 5);
                assert!(
                    whole == single,
                    "{backend:?} r{radius} flat {flat}: bands vs rows"
                );
                assert!(
                    whole == odd,
                    "{backend:?} r{radius} flat {flat}: bands of 5"
                );
            }
        }
    }

    #[test]
    fn both_sides_of_the_pair_order_threshold_give_the_same_bits() {
        // The same kernel with every pair taken through all its rays at once and with the band
        // sweep, forced at each radius: every back-end, exact with and without the flat
        // reduction, a preset (early exit from 40 steps, coarse levels), rays shorter and
        // longer than one chunk of steps, blocks taken whole and in calls of 3 rows.
        let (w, h) = (67, 23);
        let z = crate::synth::mountains(w, h, 11);
        let cells = vec![CellSize { dx: 10.0, dy: 10.0 }; h];
        for backend in Backend::available() {
            for (radius, flat, fast) in [
                (5.0, 1.0, FastOptions::default()),
                (10.0, 3.0, FastOptions::default()),
                (20.0, 1.0, FastOptions::default()),
                (32.0, 1.0, FastOptions::default()),
                (33.0, 3.0, FastOptions::default()),
                (40.0, 1.0, FastOptions::default()),
                (45.0, 3.0, super::super::Quality::Fast.options()),
                (45.0, 1.0, super::super::Quality::Balanced.options()),
            ] {
                let params = AoParams {
                    radius_cells: radius,
                    flat,
                    ..AoParams::default()
                };
                let k = AoKernel::with_fast(&params, 10.0, Orientation::default(), fast)
                    .unwrap()
                    .with_backend(backend);
                let halo = k.halo_for(cells.iter().copied()).min(w.max(h) + 2);
                let dem = DemBlock::whole(&z, w, h, halo);
                let pairs = k.clone().with_pair_order_max_steps(usize::MAX);
                let bands = k.clone().with_pair_order_max_steps(0);
                assert!(
                    pairs.whole_rays() && !bands.whole_rays(),
                    "orders not forced"
                );
                for per in [h, 3] {
                    let a = rows_in_calls(&pairs, &dem, &cells, per);
                    let b = rows_in_calls(&bands, &dem, &cells, per);
                    assert!(
                        a == b,
                        "{backend:?} r{radius} flat {flat} calls of {per} rows: orders differ"
                    );
                    assert!(a.iter().any(|&v| f32::from_bits(v) < 1.0), "no occlusion");
                    let default = rows_in_calls(&k, &dem, &cells, per);
                    assert!(a == default, "{backend:?} r{radius}: default order differs");
                }
            }
        }
    }

    #[test]
    fn flat_factor_keeps_its_precision_up_to_the_largest_flat() {
        // W / f against f = 1 + (a - 1)(1 - w) in f64 for the same f32 inputs, at every w of
        // the last 4096 f32 steps below 1 (where `a - (a - 1) w` cancels) and across [0, 1].
        for a in [2.0, 37.5, 1e4, MAX_FLAT] {
            let c = FlatConsts::from(FlatPlan {
                a,
                gmax: 1.0,
                dmax_m: 1.0,
            });
            let near_one = (0..4096u32).map(|k| 1.0 - k as f32 * f32::EPSILON / 2.0);
            let across = (0..=1000u32).map(|k| k as f32 / 1000.0);
            for w_in in near_one.chain(across) {
                let g2 = w_in * w_in;
                let weight = 0.75f32;
                let got = flat_factor::<Scalar>(g2, 0.0, c.a_minus_1, 1.0, weight);
                let w = (g2 + 0.0f32).sqrt().min(1.0) as f64;
                let want = weight as f64 / (1.0 + (a - 1.0) * (1.0 - w));
                let rel = (got as f64 - want).abs() / want;
                assert!(rel <= 1e-6, "a {a:e}, w {w}: {got:e} vs {want:e} ({rel:e})");
            }
            let at_one = flat_factor::<Scalar>(1.0, 0.0, c.a_minus_1, 1.0, 0.75);
            assert_eq!(
                at_one.to_bits(),
                0.75f32.to_bits(),
                "a {a:e}: f(1) is not 1"
            );
        }
    }
}
