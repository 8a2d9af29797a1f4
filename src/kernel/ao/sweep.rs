//! The interior loops of the AO fast path, for the pairs of `LANES`-cell vectors all of whose
//! samples lie inside the buffer: the band sweep ([`Job::sweep`], ray by ray and a chunk of
//! steps at a time across every pair and row of a band, horizons and sums spilled to
//! [`Sweep`] between chunks), its short-ray order ([`Job::whole_pairs`], a pair at a time
//! through every ray) and the per-sample arithmetic both share ([`Job::pair_steps`]: direct
//! loads, doubled sines, halved weights, the early exit). Each cell sees the same operations
//! in the same order (rays in order, steps in order) in either order, so both give the same
//! bits as [`Job::strip`]. Each back-end's sweep is a function of its own ([`SweepLanes`],
//! its `#[target_feature]` entry points beside the kernel's in `super`'s rule).

use super::job::{FlatConsts, Job};
use super::strip::{bilinear_rel, finish_cells, flat_factor};
use super::taps::{RowTaps, Tap};
use super::{EXIT_CHUNK, EXIT_GROUP, SWEEP_STEPS};
use crate::kernel::simd::{Lanes, Scalar};

/// A back-end's band sweep ([`Job::sweep`]) compiled as a function of its own, one per
/// back-end and variant, rather than inlined with the rest of the kernel into the
/// back-end's entry point. Why: the hot loop needs nearly every vector register, and in
/// one function of the whole kernel (every variant of the sweep, the strips, the row set-up)
/// the register allocator's choices for it moved with unrelated code: a change elsewhere in
/// the crate once made it keep a horizon in memory across steps, a store and reload on the
/// loop's critical path that slowed the kernel by a quarter. On its own, the loop's
/// allocation depends on the loop alone.
pub(super) trait SweepLanes: Lanes {
    /// [`Job::sweep`] with this back-end.
    #[allow(clippy::too_many_arguments)]
    fn sweep_band<const FLAT: bool, const FAST: bool, const APPROX: bool>(
        job: &Job<'_>,
        taps: &RowTaps,
        band: (usize, usize, usize),
        z0: &[f32],
        g2: &[f32],
        flat: FlatConsts,
        out: &mut [f32],
        sweep: &mut Sweep,
    );
}

impl SweepLanes for Scalar {
    #[inline(never)]
    fn sweep_band<const FLAT: bool, const FAST: bool, const APPROX: bool>(
        job: &Job<'_>,
        taps: &RowTaps,
        (r0, rows, pairs): (usize, usize, usize),
        z0: &[f32],
        g2: &[f32],
        flat: FlatConsts,
        out: &mut [f32],
        sweep: &mut Sweep,
    ) {
        job.sweep::<Self, FLAT, FAST, APPROX>(taps, r0, rows, pairs, z0, g2, flat, out, sweep)
    }
}

/// A vector back-end's band sweep: its `#[target_feature]` function and its [`SweepLanes`]
/// impl, which calls it. Arguments: the function's name, the back-end, its features, and
/// the back-end's entry point in `super` (the only code its lanes run in).
#[cfg(target_arch = "x86_64")]
macro_rules! sweep_entry {
    ($entry:ident, $lanes:ty, $features:literal, $via:literal) => {
        #[doc = concat!(
            "[`Job::sweep`] with `", stringify!($lanes), "`, reached only from `", $via, "`."
        )]
        ///
        /// # Safety
        #[doc = concat!("The CPU must support ", $features, ".")]
        #[target_feature(enable = $features)]
        #[inline(never)]
        #[allow(clippy::too_many_arguments)]
        unsafe fn $entry<const FLAT: bool, const FAST: bool, const APPROX: bool>(
            job: &Job<'_>,
            taps: &RowTaps,
            (r0, rows, pairs): (usize, usize, usize),
            z0: &[f32],
            g2: &[f32],
            flat: FlatConsts,
            out: &mut [f32],
            sweep: &mut Sweep,
        ) {
            job.sweep::<$lanes, FLAT, FAST, APPROX>(taps, r0, rows, pairs, z0, g2, flat, out, sweep)
        }

        impl SweepLanes for $lanes {
            #[inline(always)]
            fn sweep_band<const FLAT: bool, const FAST: bool, const APPROX: bool>(
                job: &Job<'_>,
                taps: &RowTaps,
                band: (usize, usize, usize),
                z0: &[f32],
                g2: &[f32],
                flat: FlatConsts,
                out: &mut [f32],
                sweep: &mut Sweep,
            ) {
                // SAFETY: this back-end's code runs only inside its entry point in `super`
                // (`run_avx2` or `run_avx512`, named by the invocation), compiled for the
                // same features and called only after the CPU was found to support them
                // (the rule of `crate::kernel::simd`): the one caller of `Job::run` with
                // this back-end, which is how this is reached.
                unsafe { $entry::<FLAT, FAST, APPROX>(job, taps, band, z0, g2, flat, out, sweep) }
            }
        }
    };
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{FlatConsts, Job, RowTaps, Sweep, SweepLanes};
    use crate::kernel::simd::{Avx2, Avx512};

    sweep_entry!(sweep_avx2, Avx2, "avx2,fma", "run_avx2");
    sweep_entry!(sweep_avx512, Avx512, "avx512f", "run_avx512");
}

/// Per-band state of a sweep ([`Job::sweep`]), kept between rows to reuse its memory.
#[derive(Debug, Default)]
pub(super) struct Sweep {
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

impl Job<'_> {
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
    /// Rays of at most the kernel's threshold of steps
    /// ([`AoKernel::pair_order_max_steps`](super::AoKernel::pair_order_max_steps),
    /// `whole_rays`) are computed in that one go, pair by pair through every ray
    /// ([`Job::whole_pairs`]): their few samples per ray do not pay for the spills, and a
    /// pair's samples over all rays are few enough to stay cached for the next pair.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    pub(super) fn sweep<L: Lanes, const FLAT: bool, const FAST: bool, const APPROX: bool>(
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
}
