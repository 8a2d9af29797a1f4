//! The per-row sample tables of the AO fast path ([`RowTaps`]): for every (ray, step) of a
//! row, the sample's offset from the centre cell in cells (integer part and a fraction in
//! `[0, 1)` per axis), half its falloff weight `W(d) / 2`, `d^2` (square metres), the flat
//! reduction's `(d / Dmax)^2` and the prefiltered level it reads, packed as one [`Tap`] for the
//! interior loops; the footprints of each chunk of taps for the early exit; and [`Level`], an
//! elevation level as the loops read it (rows of the buffer's width). A table depends on the
//! row's cell size, the interleaved ray subset and the origin shift, nothing else.

use super::EXIT_CHUNK;
use crate::grid::CellSize;
use crate::kernel::prefilter::CoarseLevel;
use crate::kernel::{split_offset, RayPlan};

/// One (ray, step) sample of a row, packed for the interior loop.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Tap {
    /// Offset of the top-left corner from the centre cell in the buffer (iy * width + ix).
    pub(super) off: isize,
    /// Column and row fractions.
    pub(super) fx: f32,
    pub(super) fy: f32,
    /// Half the falloff weight, W(d_k) / 2 (the kernel tracks doubled sines).
    pub(super) weight: f32,
    /// d_k^2 (square metres).
    pub(super) d2: f32,
    /// (d_k / Dmax)^2, >= 1 where the flat reduction no longer applies.
    pub(super) dn2: f32,
    /// Bit 0: fx > 0 (right column takes part); bit 1: fy > 0 (lower row takes part).
    pub(super) kind: u8,
    /// Prefiltered level the sample reads.
    pub(super) level: u8,
}

/// Per-row sample table: one entry ("tap") per (ray, step), ray-major.
#[derive(Debug, Clone, Default)]
pub(super) struct RowTaps {
    /// Packed taps for the interior loop (offsets valid for `packed_width`).
    pub(super) packed: Vec<Tap>,
    packed_width: usize,
    /// Column offset, integer part (cells).
    pub(super) ix: Vec<isize>,
    /// Row offset, integer part (cells).
    pub(super) iy: Vec<isize>,
    /// Column fraction in [0, 1).
    pub(super) fx: Vec<f32>,
    /// Row fraction in [0, 1).
    pub(super) fy: Vec<f32>,
    /// Half the falloff weight, W(d_k) / 2 (the kernel tracks doubled sines).
    pub(super) weight: Vec<f32>,
    /// d_k^2 (square metres).
    pub(super) d2: Vec<f32>,
    /// (d_k / Dmax)^2 for the flat reduction, or a value >= 1 where it no longer applies.
    pub(super) dn2: Vec<f32>,
    /// Smallest ix, largest ix + (fx > 0), smallest iy, largest iy + (fy > 0).
    pub(super) min_ix: isize,
    pub(super) max_ix1: isize,
    pub(super) min_iy: isize,
    pub(super) max_iy1: isize,
    /// Level per tap.
    pub(super) level: Vec<u8>,
    /// Row offset before splitting (cells, origin shift included), for coarse levels.
    oy: Vec<f64>,
    /// Taps that read a coarse level.
    pub(super) coarse: Vec<usize>,
    /// Per tap, for the current row (coarse taps only): stored coarse row and fraction.
    pub(super) crow: Vec<isize>,
    pub(super) cfy: Vec<f32>,
    /// Whether every coarse tap of the current row reads stored coarse rows.
    pub(super) coarse_ok: bool,
    /// Rays in the table (all rays, or one interleaved subset).
    pub(super) rays: usize,
    /// Per ray, per chunk of [`EXIT_CHUNK`] taps: the chunk's `[min ix, max ix + 1, min iy,
    /// max iy + 1]`, the corners its samples can touch (for the early-exit bound).
    pub(super) chunks: Vec<[isize; 4]>,
    /// The cell size, interleave phase and origin shift (bits) the table was built for.
    key: Option<(CellSize, usize, u64, u64)>,
}

impl RowTaps {
    /// Builds the table for rows of cell size `cell` using rays `j` with
    /// `j % interleave == phase` (all rays when `interleave` is 1).
    pub(super) fn build(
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
    pub(super) fn set_row(&mut self, levels: &[Level<'_>], by: isize, gy: isize) {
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
pub(super) struct Level<'a> {
    pub(super) data: &'a [f32],
    pub(super) coarse: Option<&'a CoarseLevel>,
}
