//! One call of the AO kernel ([`Job`]): what it works on (the block, the plan, the rows'
//! cell sizes, the levels, the flat-reduction gradients) and its row loop ([`Job::run`]),
//! which takes rows in bands sharing one ray table, builds each row's origin elevations
//! (metres, the base level, interpolated at anti-aliasing origins) and normalised squared
//! gradients, and hands each band to the interior sweep ([`super::sweep`]) and its remaining
//! cells to the strip loop ([`super::strip`]). Also the early-exit bounds: tile maxima over
//! each chunk's footprint, compared with the horizon sine (doubled, as the loops carry it).

use std::ops::Range;

use super::sweep::{Sweep, SweepLanes};
use super::taps::{Level, RowTaps};
use super::{BAND_ROWS, EXIT_CHUNK};
use crate::grid::CellSize;
use crate::kernel::prefilter::TileMax;
use crate::kernel::simd::Lanes;
use crate::kernel::{DemBlock, FlatPlan, RayPlan};

/// Everything one call of the kernel works on.
pub(super) struct Job<'a> {
    pub(super) dem: &'a DemBlock,
    pub(super) plan: &'a RayPlan,
    pub(super) cells: &'a [CellSize],
    pub(super) rows: Range<usize>,
    /// Gradient G per cell of `rows`, when the flat reduction is on.
    pub(super) slope: Option<&'a [f32]>,
    /// Level 0 (the base elevations: the block's, or smoothed) and the coarse levels.
    pub(super) levels: Vec<Level<'a>>,
    /// Tile maxima for the early exit (`None`: no early exit).
    pub(super) tiles: Option<&'a TileMax>,
    /// Ray subsets taking turns row by row.
    pub(super) interleave: usize,
    /// Ray origins per cell side (N x N per cell; 1 = the centre).
    pub(super) antialias: usize,
    /// Sines from the unrefined reciprocal square root (`FastOptions::approx_sine`).
    pub(super) approx: bool,
    /// Whether [`Job::sweep`] takes each pair through all its rays at once (short rays)
    /// rather than sweeping the band ray by ray.
    pub(super) whole_rays: bool,
}

/// Flat-reduction constants as `f32` lanes inputs.
#[derive(Clone, Copy)]
pub(super) struct FlatConsts {
    pub(super) a_minus_1: f32,
    pub(super) inv_gmax: f32,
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
    pub(super) fn run<L: SweepLanes>(&self, out: &mut [f32]) {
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
    fn band<L: SweepLanes>(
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
                    L::sweep_band::<true, false, false>(self, t, (r, rows, pairs), z0, g, f, o, s)
                }
                (Some(f), true, true) => {
                    L::sweep_band::<true, false, true>(self, t, (r, rows, pairs), z0, g, f, o, s)
                }
                (Some(f), false, false) => {
                    L::sweep_band::<true, true, false>(self, t, (r, rows, pairs), z0, g, f, o, s)
                }
                (Some(f), false, true) => {
                    L::sweep_band::<true, true, true>(self, t, (r, rows, pairs), z0, g, f, o, s)
                }
                (None, true, false) => L::sweep_band::<false, false, false>(
                    self,
                    t,
                    (r, rows, pairs),
                    z0,
                    g,
                    NO_FLAT,
                    o,
                    s,
                ),
                (None, true, true) => L::sweep_band::<false, false, true>(
                    self,
                    t,
                    (r, rows, pairs),
                    z0,
                    g,
                    NO_FLAT,
                    o,
                    s,
                ),
                (None, false, false) => L::sweep_band::<false, true, false>(
                    self,
                    t,
                    (r, rows, pairs),
                    z0,
                    g,
                    NO_FLAT,
                    o,
                    s,
                ),
                (None, false, true) => L::sweep_band::<false, true, true>(
                    self,
                    t,
                    (r, rows, pairs),
                    z0,
                    g,
                    NO_FLAT,
                    o,
                    s,
                ),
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
    pub(super) fn is_interior(&self, taps: &RowTaps, r: usize, start: usize, n: usize) -> bool {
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
    pub(super) fn exit_bounds(
        &self,
        taps: &RowTaps,
        r: usize,
        start: usize,
        n: usize,
        out: &mut Vec<f32>,
    ) {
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
    pub(super) fn exit_h2<L: Lanes>(top: f32, z0: L::V) -> L::V {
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
    pub(super) fn exit_half(approx: bool) -> f32 {
        if approx {
            0.5 / (1.0 + crate::kernel::simd::APPROX_SINE_REL_ERR)
        } else {
            0.5
        }
    }

    /// Whether no remaining sample (distances >= sqrt(d2)) can raise any lane's horizon:
    /// `H^2 (1 - S^2) <= S^2 d^2` in every lane, i.e. `H / sqrt(H^2 + d^2) <= S`.
    #[inline(always)]
    pub(super) fn can_stop<L: Lanes>(h2: L::V, s: L::V, d2: f32) -> bool {
        let s2 = L::mul(s, s);
        let lhs = L::sub(h2, L::mul(h2, s2));
        let rhs = L::mul(s2, L::splat(d2));
        !L::any_gt(lhs, rhs)
    }
}
