//! Block-level preparation for the fast paths: the prefiltered elevation levels that
//! distance-adaptive sampling reads, the detail-reducing pre-smoothing, and the tile maxima
//! behind the exact early exit. Pure functions over a [`DemBlock`]'s buffer.
//!
//! All filters work at full resolution (same buffer layout as the block, so the kernel's
//! shared-offset loads still apply), clamp indices to the raster window (the edge rule), skip
//! nodata cells and renormalise, and give NaN wherever the centre cell is nodata. Sums are
//! accumulated in `f64` in a fixed order, so a cell's value does not depend on the block layout.

use super::DemBlock;

/// Mean over the `(2r+1) x (2r+1)` box around every buffer cell of `z` (a buffer of the
/// block's size), indices clamped to the block's raster window, nodata skipped; NaN where `z`
/// is nodata. Running sums in `f64`: exact for elevation data (sums of `f32` values far from
/// 2^53 ulps), so the result equals direct summation and does not depend on the block layout.
pub fn box_mean(dem: &DemBlock, z: &[f32], r: usize) -> Vec<f32> {
    let (w, h) = (dem.width(), dem.height());
    let ras = dem.raster();
    let (x0, x1) = (ras.col as isize, ras.col_end() as isize - 1);
    let (y0, y1) = (ras.row as isize, ras.row_end() as isize - 1);
    let ri = r as isize;
    let span = 2 * r + 1;
    // Without nodata every window holds (2r+1)^2 cells (clamping repeats edge cells), so the
    // counts are not needed.
    let any_nan = z.iter().any(|v| v.is_nan());
    // Horizontal pass: running sums (and counts) along each row over a copy of the row padded
    // by clamping; rows go in groups of four so the four dependency chains overlap.
    let mut hs = vec![0.0f64; w * h];
    let mut hc = if any_nan {
        vec![0.0f64; w * h]
    } else {
        Vec::new()
    };
    const G: usize = 4;
    let pw = w + span;
    let mut pv = vec![0.0f64; G * pw];
    let mut pc = vec![0.0f64; if any_nan { G * pw } else { 0 }];
    for y0g in (0..h).step_by(G) {
        let rows = G.min(h - y0g);
        for g in 0..rows {
            let row = &z[(y0g + g) * w..(y0g + g + 1) * w];
            for i in 0..pw {
                let e = row[(i as isize - ri).clamp(x0, x1) as usize];
                let nan = e.is_nan();
                pv[g * pw + i] = if nan { 0.0 } else { e as f64 };
                if any_nan {
                    pc[g * pw + i] = if nan { 0.0 } else { 1.0 };
                }
            }
        }
        let mut s = [0.0f64; G];
        let mut c = [0.0f64; G];
        for g in 0..rows {
            for i in 0..span {
                s[g] += pv[g * pw + i];
                if any_nan {
                    c[g] += pc[g * pw + i];
                }
            }
        }
        for x in 0..w {
            for g in 0..rows {
                let o = (y0g + g) * w + x;
                hs[o] = s[g];
                s[g] += pv[g * pw + x + span] - pv[g * pw + x];
                if any_nan {
                    hc[o] = c[g];
                    c[g] += pc[g * pw + x + span] - pc[g * pw + x];
                }
            }
        }
    }
    // Vertical pass over the row sums, running along each column, all columns at once.
    let mut out = vec![f32::NAN; w * h];
    let row_of = |y: isize| y.clamp(y0, y1) as usize * w;
    let mut s = vec![0.0f64; w];
    let mut c = vec![0.0f64; if any_nan { w } else { 0 }];
    for dy in -ri..=ri {
        let o = row_of(dy);
        for x in 0..w {
            s[x] += hs[o + x];
        }
        if any_nan {
            for x in 0..w {
                c[x] += hc[o + x];
            }
        }
    }
    let full = (span * span) as f64;
    for y in 0..h as isize {
        let o = y as usize * w;
        let (oin, oout) = (row_of(y + ri + 1), row_of(y - ri));
        for x in 0..w {
            if !z[o + x].is_nan() {
                let n = if any_nan { c[x].max(1.0) } else { full };
                out[o + x] = (s[x] / n) as f32;
            }
            s[x] += hs[oin + x] - hs[oout + x];
        }
        if any_nan {
            for x in 0..w {
                c[x] += hc[oin + x] - hc[oout + x];
            }
        }
    }
    out
}

/// Gaussian smoothing of the block's elevations with `sigma` cells (taps to 3 sigma),
/// clamped to the raster window, renormalised over valid cells; NaN at nodata cells.
pub fn gaussian(dem: &DemBlock, sigma: f64) -> Vec<f32> {
    let (w, h) = (dem.width(), dem.height());
    let z = dem.data();
    let ras = dem.raster();
    let (x0, x1) = (ras.col as isize, ras.col_end() as isize - 1);
    let (y0, y1) = (ras.row as isize, ras.row_end() as isize - 1);
    let r = (3.0 * sigma).ceil().max(1.0) as isize;
    let wts: Vec<f64> = (-r..=r)
        .map(|o| (-0.5 * (o as f64 / sigma).powi(2)).exp())
        .collect();
    let mut hn = vec![0.0f64; w * h];
    let mut hd = vec![0.0f64; w * h];
    for y in 0..h {
        let row = &z[y * w..(y + 1) * w];
        for x in 0..w as isize {
            let (mut n, mut d) = (0.0, 0.0);
            for (k, wt) in wts.iter().enumerate() {
                let v = row[(x + k as isize - r).clamp(x0, x1) as usize];
                if !v.is_nan() {
                    n += wt * v as f64;
                    d += wt;
                }
            }
            hn[y * w + x as usize] = n;
            hd[y * w + x as usize] = d;
        }
    }
    let mut out = vec![f32::NAN; w * h];
    for y in 0..h as isize {
        for x in 0..w {
            if z[y as usize * w + x].is_nan() {
                continue;
            }
            let (mut n, mut d) = (0.0, 0.0);
            for (k, wt) in wts.iter().enumerate() {
                let i = (y + k as isize - r).clamp(y0, y1) as usize * w + x;
                n += wt * hn[i];
                d += wt * hd[i];
            }
            out[y as usize * w + x] = (n / d) as f32;
        }
    }
    out
}

/// Overwrites every cell of `z` (a buffer of the block's size) outside the block's raster
/// window with the nearest cell inside it: the same edge replication the block's elevations
/// carry, so that a filtered level read in the padding equals the level at the clamped
/// position (the contract's edge rule), whichever way the kernel reads it.
pub fn replicate_padding(dem: &DemBlock, z: &mut [f32]) {
    let (w, h) = (dem.width(), dem.height());
    let ras = dem.raster();
    for y in 0..h {
        let sy = y.clamp(ras.row, ras.row_end() - 1);
        for x in 0..w {
            let sx = x.clamp(ras.col, ras.col_end() - 1);
            if (sx, sy) != (x, y) {
                z[y * w + x] = z[sy * w + sx];
            }
        }
    }
}

/// Side of the square tiles of [`TileMax`], in cells.
pub const TILE: usize = 16;

/// Maximum elevation of every `TILE x TILE` tile of a buffer (nodata ignored; -inf for an
/// all-nodata tile): a conservative bound on every sample any filtered level can produce.
#[derive(Debug, Clone)]
pub struct TileMax {
    cols: usize,
    rows: usize,
    max: Vec<f32>,
}

impl TileMax {
    /// Tile maxima of a `width x height` buffer.
    pub fn new(z: &[f32], width: usize, height: usize) -> Self {
        let cols = width.div_ceil(TILE);
        let rows = height.div_ceil(TILE);
        let mut max = vec![f32::NEG_INFINITY; cols * rows];
        for y in 0..height {
            let tr = y / TILE;
            for (x, &v) in z[y * width..(y + 1) * width].iter().enumerate() {
                let m = &mut max[tr * cols + x / TILE];
                if v > *m {
                    *m = v;
                }
            }
        }
        Self { cols, rows, max }
    }

    /// Maximum over the buffer rectangle `[x0, x1] x [y0, y1]` (inclusive, clamped to the
    /// buffer), rounded up to whole tiles.
    pub fn max_in(&self, x0: isize, x1: isize, y0: isize, y1: isize) -> f32 {
        let c0 = (x0.max(0) as usize / TILE).min(self.cols - 1);
        let c1 = (x1.max(0) as usize / TILE).min(self.cols - 1);
        let r0 = (y0.max(0) as usize / TILE).min(self.rows - 1);
        let r1 = (y1.max(0) as usize / TILE).min(self.rows - 1);
        let mut m = f32::NEG_INFINITY;
        for r in r0..=r1 {
            for v in &self.max[r * self.cols + c0..=r * self.cols + c1] {
                m = m.max(*v);
            }
        }
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_mean_and_tile_max() {
        let z: Vec<f32> = (0..36).map(|v| v as f32).collect(); // 6 x 6
        let b = DemBlock::whole(&z, 6, 6, 0);
        let m = box_mean(&b, b.data(), 1);
        // Interior cell (2, 2) = mean of 3x3 around 14.
        assert!((m[2 * 6 + 2] - 14.0).abs() < 1e-6);
        // Corner (0, 0): clamped window {0,0,1;0,0,1;6,6,7} mean = 21/9.
        assert!((m[0] - 21.0 / 9.0).abs() < 1e-6);
        let t = TileMax::new(&z, 6, 6);
        assert_eq!(t.max_in(0, 5, 0, 5), 35.0);
        let g = gaussian(&b, 1.0);
        assert!((g[2 * 6 + 2] - 14.0).abs() < 0.6);
    }
}
