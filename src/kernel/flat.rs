//! The terrain gradient behind the flat-area reduction (contract rule 6, seed appendix A).
//!
//! 1. Blur the elevations with a Gaussian, sigma = 1 cell, 7 x 7 taps (radius 3). Indices that
//!    leave the raster are clamped to its edge; the weights are renormalised over the valid
//!    (non-NaN) cells of the window. The blur is computed separably, as a blurred numerator
//!    (weights times valid elevations) over a blurred denominator (weights of valid cells),
//!    which is exactly the renormalised 2-D blur.
//! 2. At each valid centre cell, the gradient of the blurred surface by Shary et al. (2002):
//!    `p = (z3+z6+z9-z1-z4-z7)/(6 dx)`, `q = (z1+z2+z3-z7-z8-z9)/(6 dy)`, `G = sqrt(p^2+q^2)`
//!    (rise over run), `z1..z9` the 3 x 3 window row by row from the north-west, window cells
//!    clamped to the raster, nodata window cells replaced by the centre's blurred value.
//!
//! Distances: `dx`, `dy` in metres of the centre cell's row. The result is NaN at nodata cells.

use std::ops::Range;

use super::DemBlock;
use crate::grid::CellSize;

/// Gaussian weights for offsets -3..=3 (sigma 1 cell); unnormalised, the blur renormalises.
pub fn gaussian_weights() -> [f64; 7] {
    let mut w = [0.0; 7];
    for (i, wi) in w.iter_mut().enumerate() {
        let o = i as f64 - 3.0;
        *wi = (-0.5 * o * o).exp();
    }
    w
}

/// Gradient `G` (rise/run) of the blurred DEM for the core rows `rows` of `dem`, row-major
/// `rows.len() x core.width`. `cells[r]` is the cell size of core row `r`.
pub fn gradient_rows(dem: &DemBlock, cells: &[CellSize], rows: Range<usize>) -> Vec<f32> {
    let core = dem.core();
    let ras = dem.raster();
    let w = gaussian_weights();
    let (rx0, rx1) = (ras.col as isize, ras.col_end() as isize - 1);
    let (ry0, ry1) = (ras.row as isize, ras.row_end() as isize - 1);
    let cx = |x: isize| x.clamp(rx0, rx1) as usize;
    let cy = |y: isize| y.clamp(ry0, ry1) as usize;

    // Blurred values are needed on core rows rows.start-1 .. rows.end+1 and core columns
    // -1 .. width+1, each clamped to the raster.
    let bx0 = core.col as isize - 1;
    let bw = core.width + 2;
    let by0 = (core.row + rows.start) as isize - 1;
    let bh = rows.len() + 2;
    // Source rows for the vertical pass.
    let sy0 = by0 - 3;
    let sh = bh + 6;
    // Horizontal pass: numerator and denominator for each source row and blurred column.
    let mut hn = vec![0.0f64; sh * bw];
    let mut hd = vec![0.0f64; sh * bw];
    for sr in 0..sh {
        let y = cy(sy0 + sr as isize);
        let row = &dem.data()[y * dem.width()..(y + 1) * dem.width()];
        for bc in 0..bw {
            let x = cx(bx0 + bc as isize) as isize;
            let (mut n, mut d) = (0.0, 0.0);
            for (i, wi) in w.iter().enumerate() {
                let z = row[cx(x + i as isize - 3)];
                if !z.is_nan() {
                    n += wi * z as f64;
                    d += wi;
                }
            }
            hn[sr * bw + bc] = n;
            hd[sr * bw + bc] = d;
        }
    }
    // Vertical pass: blurred value at (blurred row br, column bc), NaN at nodata cells.
    let mut blur = vec![f64::NAN; bh * bw];
    for br in 0..bh {
        let y = cy(by0 + br as isize) as isize;
        for bc in 0..bw {
            let x = cx(bx0 + bc as isize);
            if dem.at(x, y as usize).is_nan() {
                continue;
            }
            let (mut n, mut d) = (0.0, 0.0);
            for (j, wj) in w.iter().enumerate() {
                // Source row index of clamped y + j - 3.
                let sr = (cy(y + j as isize - 3) as isize - sy0) as usize;
                n += wj * hn[sr * bw + bc];
                d += wj * hd[sr * bw + bc];
            }
            blur[br * bw + bc] = n / d;
        }
    }
    // Gradient at each core cell of `rows`.
    let mut out = vec![f32::NAN; rows.len() * core.width];
    // Row/column of the blurred grid holding the clamped neighbour of buffer (x, y).
    let brow = |y: isize| (cy(y) as isize - by0) as usize;
    let bcol = |x: isize| (cx(x) as isize - bx0) as usize;
    for (ri, r) in rows.clone().enumerate() {
        let y = (core.row + r) as isize;
        let cell = cells[r];
        for c in 0..core.width {
            let x = (core.col + c) as isize;
            let centre = blur[brow(y) * bw + bcol(x)];
            if centre.is_nan() {
                continue;
            }
            let z = |dxo: isize, dyo: isize| {
                let v = blur[brow(y + dyo) * bw + bcol(x + dxo)];
                if v.is_nan() {
                    centre
                } else {
                    v
                }
            };
            let (z1, z2, z3) = (z(-1, -1), z(0, -1), z(1, -1));
            let (z4, z6) = (z(-1, 0), z(1, 0));
            let (z7, z8, z9) = (z(-1, 1), z(0, 1), z(1, 1));
            let p = (z3 + z6 + z9 - z1 - z4 - z7) / (6.0 * cell.dx);
            let q = (z1 + z2 + z3 - z7 - z8 - z9) / (6.0 * cell.dy);
            out[ri * core.width + c] = (p * p + q * q).sqrt() as f32;
        }
    }
    out
}
