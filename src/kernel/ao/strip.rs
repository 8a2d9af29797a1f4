//! The strip loop of the AO fast path ([`Job::strip`]): one strip of at most `LANES` cells of a
//! row through every ray and step, for the cells the interior sweep does not take (a core
//! narrower than a vector, the tail of a row, a halo clipped at extreme latitudes). Strips
//! whose samples leave the buffer gather their corners with positions clamped to the raster
//! (contract rule 4; [`Job::gather`], [`Job::gather_coarse`] for coarse levels), then run the
//! same arithmetic as the interior loops: [`bilinear_rel`] (elevation differences in metres),
//! [`flat_factor`] (contract rule 6) and [`finish_cells`] (`A = clamp(1 - WAO / N, 0, 1)`,
//! NaN for nodata), shared with [`super::sweep`] so that every path gives the same bits.

use super::job::{FlatConsts, Job};
use super::taps::RowTaps;
use super::EXIT_CHUNK;
use crate::kernel::prefilter::CoarseLevel;
use crate::kernel::simd::Lanes;
use crate::kernel::DemBlock;

impl Job<'_> {
    /// Computes cells `start .. start + lanes` of core row `r` into `out_row`.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    pub(super) fn strip<L: Lanes, const FLAT: bool>(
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
pub(super) fn bilinear_rel<L: Lanes>(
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
pub(super) fn flat_factor<L: Lanes>(
    g2: L::V,
    dn2: L::V,
    a_minus_1: L::V,
    one: L::V,
    weight: L::V,
) -> L::V {
    let w = L::min(L::sqrt(L::add(g2, dn2)), one);
    let f = L::add(L::mul(a_minus_1, L::sub(one, w)), one);
    L::div(weight, f)
}

/// Turns occlusion sums into A for cells `start ..` of core row `r`:
/// `A = clamp(1 - WAO / N, 0, 1)`, NaN where the centre cell is nodata.
#[inline(always)]
pub(super) fn finish_cells(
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
