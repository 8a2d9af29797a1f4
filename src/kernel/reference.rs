//! The plain `f64` implementation of the AO contract, one cell at a time, with no tricks.
//!
//! It exists to be obviously right: tests check the fast path against it, and the accuracy
//! benchmark measures every fast option against it. It works on a whole raster (no blocks):
//! positions are clamped to the outermost cell centres exactly as rule 4 says.

use super::flat::gaussian_weights;
use super::{split_offset, AoParams, RayPlan};
use crate::error::Result;
use crate::grid::{CellSize, Orientation};

/// A whole raster for the reference: row-major elevations in metres, NaN = nodata.
#[derive(Debug, Clone, Copy)]
pub struct RasterRef<'a> {
    /// Elevations.
    pub z: &'a [f32],
    /// Width in cells.
    pub width: usize,
    /// Height in cells.
    pub height: usize,
    /// Cell size of each row (metres).
    pub cells: &'a [CellSize],
    /// Axis directions.
    pub orientation: Orientation,
    /// Reference cell size `c` (metres), normally `dy` of the middle row.
    pub reference_cell_m: f64,
}

impl RasterRef<'_> {
    fn get(&self, col: usize, row: usize) -> f64 {
        self.z[row * self.width + col] as f64
    }
}

/// A(cell) for every cell of the raster (NaN at nodata cells).
pub fn ambient_occlusion(raster: &RasterRef<'_>, params: &AoParams) -> Result<Vec<f64>> {
    let plan = RayPlan::new(params, raster.reference_cell_m, raster.orientation)?;
    let blurred = plan.flat.map(|_| blur(raster));
    let mut out = vec![f64::NAN; raster.width * raster.height];
    for row in 0..raster.height {
        for col in 0..raster.width {
            let g = match (&blurred, plan.flat) {
                (Some(b), Some(f)) => (gradient(raster, b, col, row) / f.gmax).min(1.0),
                _ => 0.0,
            };
            out[row * raster.width + col] = cell_ao(raster, &plan, col, row, g);
        }
    }
    Ok(out)
}

/// A at one cell; `g` is the normalised gradient min(G/Gmax, 1) (unused without flat).
pub(crate) fn cell_ao(
    raster: &RasterRef<'_>,
    plan: &RayPlan,
    col: usize,
    row: usize,
    g: f64,
) -> f64 {
    let z0 = raster.get(col, row);
    if z0.is_nan() {
        return f64::NAN;
    }
    let cell = raster.cells[row];
    let mut wao = 0.0;
    for ray in &plan.rays {
        let mut s = 0.0f64;
        for step in &plan.steps {
            let (ox, oy) = plan.offset(ray, step.d_m, cell);
            let Some(zk) = sample(raster, col, row, ox, oy) else {
                continue; // a nodata corner: neither occludes nor moves the horizon
            };
            let dz = zk - z0;
            let sin = dz / (dz * dz + step.d_m * step.d_m).sqrt();
            if sin > s {
                let f = match plan.flat {
                    Some(fp) => {
                        let d = (step.d_m / fp.dmax_m).min(1.0);
                        let w = (g * g + d * d).sqrt().min(1.0);
                        // max(a - (a - 1) w, 1) for w <= 1, without the cancellation.
                        1.0 + (fp.a - 1.0) * (1.0 - w)
                    }
                    None => 1.0,
                };
                wao += step.weight * (sin - s) / f;
                s = sin;
            }
        }
    }
    (1.0 - wao / plan.rays.len() as f64).clamp(0.0, 1.0)
}

/// Bilinear sample at (col + ox, row + oy), clamped to the outermost cell centres; `None` if a
/// cell that takes part (non-zero weight) is nodata.
fn sample(raster: &RasterRef<'_>, col: usize, row: usize, ox: f64, oy: f64) -> Option<f64> {
    let axis = |c: usize, o: f64, n: usize| -> (usize, usize, f64) {
        let (i, f) = split_offset(o);
        let p = c as i64 + i;
        if p < 0 {
            (0, 0, 0.0)
        } else if p > n as i64 - 1 || (p == n as i64 - 1 && f > 0.0) {
            (n - 1, n - 1, 0.0)
        } else if f > 0.0 {
            (p as usize, p as usize + 1, f)
        } else {
            (p as usize, p as usize, 0.0)
        }
    };
    let (x0, x1, fx) = axis(col, ox, raster.width);
    let (y0, y1, fy) = axis(row, oy, raster.height);
    let (a, b, c, d) = (
        raster.get(x0, y0),
        raster.get(x1, y0),
        raster.get(x0, y1),
        raster.get(x1, y1),
    );
    if a.is_nan() || b.is_nan() || c.is_nan() || d.is_nan() {
        return None;
    }
    Some((1.0 - fy) * ((1.0 - fx) * a + fx * b) + fy * ((1.0 - fx) * c + fx * d))
}

/// The 7 x 7 Gaussian blur with clamped edges, renormalised over valid cells, done in 2-D.
/// NaN at nodata cells.
pub(crate) fn blur(raster: &RasterRef<'_>) -> Vec<f64> {
    let w = gaussian_weights();
    let (wd, ht) = (raster.width as i64, raster.height as i64);
    let mut out = vec![f64::NAN; raster.width * raster.height];
    for row in 0..ht {
        for col in 0..wd {
            if raster.get(col as usize, row as usize).is_nan() {
                continue;
            }
            let (mut n, mut d) = (0.0, 0.0);
            for (j, wj) in w.iter().enumerate() {
                let y = (row + j as i64 - 3).clamp(0, ht - 1) as usize;
                for (i, wi) in w.iter().enumerate() {
                    let x = (col + i as i64 - 3).clamp(0, wd - 1) as usize;
                    let z = raster.get(x, y);
                    if !z.is_nan() {
                        n += wi * wj * z;
                        d += wi * wj;
                    }
                }
            }
            out[(row * wd + col) as usize] = n / d;
        }
    }
    out
}

/// Shary gradient G (rise/run) of the blurred surface at a cell; NaN at a nodata cell.
pub(crate) fn gradient(raster: &RasterRef<'_>, blurred: &[f64], col: usize, row: usize) -> f64 {
    let (wd, ht) = (raster.width as i64, raster.height as i64);
    let at = |dc: i64, dr: i64| {
        let x = (col as i64 + dc).clamp(0, wd - 1);
        let y = (row as i64 + dr).clamp(0, ht - 1);
        blurred[(y * wd + x) as usize]
    };
    let centre = at(0, 0);
    if centre.is_nan() {
        return f64::NAN;
    }
    let z = |dc, dr| {
        let v = at(dc, dr);
        if v.is_nan() {
            centre
        } else {
            v
        }
    };
    let cell = raster.cells[row];
    let p = (z(1, -1) + z(1, 0) + z(1, 1) - z(-1, -1) - z(-1, 0) - z(-1, 1)) / (6.0 * cell.dx);
    let q = (z(-1, -1) + z(0, -1) + z(1, -1) - z(-1, 1) - z(0, 1) - z(1, 1)) / (6.0 * cell.dy);
    (p * p + q * q).sqrt()
}
