//! Masks: per-cell weights in `[0, 1]` that confine a layer to part of the terrain (for
//! example AO only in valleys, or a hillshade faded out on flat ground).
//!
//! This module owns the raster helpers on masks, all pure and in place or allocation-only:
//! a NaN-aware separable Gaussian blur ([`gaussian_blur`]), inversion ([`invert`]) and a
//! linear ramp from a value range to `[0, 1]` ([`ramp`]); and [`MaskSource`], which only
//! *describes* what a mask is made from (reading it is the pipeline's job).
//!
//! Units: mask values are dimensionless in `[0, 1]`, NaN = nodata (kept as NaN); rasters are
//! row-major `width x height`; the blur's sigma is in cells; ramp bounds are in the units of
//! the source (metres for elevation, degrees for slope).

use std::fmt;
use std::path::PathBuf;

/// What a mask is computed from.
#[derive(Debug, Clone, PartialEq, Eq, Hash, serde::Serialize)]
#[non_exhaustive]
pub enum MaskSource {
    /// The DEM's elevation, metres.
    Elevation,
    /// The slope of the DEM in degrees (`kernel::shade::slope_rows`, Horn).
    SlopeDeg,
    /// Band 1 of another raster on the same grid, values as stored.
    Raster(PathBuf),
}

impl MaskSource {
    /// Reads a command-line value: `elevation`, `slope` (case-insensitive), or else a path to
    /// a raster. A file literally called `slope` can be given as `./slope`.
    pub fn from_arg(s: &str) -> MaskSource {
        match s.trim().to_ascii_lowercase().as_str() {
            "elevation" | "elev" | "z" => MaskSource::Elevation,
            "slope" | "slope-deg" | "slope_deg" => MaskSource::SlopeDeg,
            _ => MaskSource::Raster(PathBuf::from(s)),
        }
    }
}

impl fmt::Display for MaskSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            MaskSource::Elevation => f.write_str("elevation (m)"),
            MaskSource::SlopeDeg => f.write_str("slope (degrees)"),
            MaskSource::Raster(p) => write!(f, "raster {}", p.display()),
        }
    }
}

/// Gaussian weights for offsets `-r..=r`, `r = ceil(3 sigma)`; unnormalised (the blur
/// renormalises over valid cells).
fn weights(sigma_cells: f64) -> Vec<f64> {
    let r = (3.0 * sigma_cells).ceil() as isize;
    (-r..=r)
        .map(|o| {
            let o = o as f64;
            (-0.5 * o * o / (sigma_cells * sigma_cells)).exp()
        })
        .collect()
}

/// Gaussian blur of a row-major `width x height` raster with standard deviation
/// `sigma_cells` (cells), taps out to `ceil(3 sigma)`. Computed separably, in `f64`: indices
/// that leave the raster are clamped to its edge, and the weights are renormalised over the
/// valid (non-NaN) cells of the window (blurred numerator over blurred weight), which is the
/// renormalised 2-D blur exactly. NaN cells stay NaN. A sigma that is not finite and > 0
/// returns the values unchanged.
///
/// Panics if `values.len() != width * height` (a programming error).
pub fn gaussian_blur(values: &[f32], width: usize, height: usize, sigma_cells: f64) -> Vec<f32> {
    assert_eq!(values.len(), width * height, "raster has the wrong size");
    if !(sigma_cells.is_finite() && sigma_cells > 0.0) || values.is_empty() {
        return values.to_vec();
    }
    let w = weights(sigma_cells);
    let r = (w.len() / 2) as isize;
    let cx = |x: isize| x.clamp(0, width as isize - 1) as usize;
    let cy = |y: isize| y.clamp(0, height as isize - 1) as usize;
    // Horizontal pass: numerator and weight of valid cells.
    let mut hn = vec![0.0f64; width * height];
    let mut hd = vec![0.0f64; width * height];
    for y in 0..height {
        let row = &values[y * width..(y + 1) * width];
        for x in 0..width {
            let (mut n, mut d) = (0.0, 0.0);
            for (i, wi) in w.iter().enumerate() {
                let v = row[cx(x as isize + i as isize - r)];
                if !v.is_nan() {
                    n += wi * f64::from(v);
                    d += wi;
                }
            }
            hn[y * width + x] = n;
            hd[y * width + x] = d;
        }
    }
    // Vertical pass, a row at a time.
    let mut out = vec![f32::NAN; width * height];
    let mut n = vec![0.0f64; width];
    let mut d = vec![0.0f64; width];
    for y in 0..height {
        n.fill(0.0);
        d.fill(0.0);
        for (j, wj) in w.iter().enumerate() {
            let sy = cy(y as isize + j as isize - r);
            let (rn, rd) = (
                &hn[sy * width..(sy + 1) * width],
                &hd[sy * width..(sy + 1) * width],
            );
            for x in 0..width {
                n[x] += wj * rn[x];
                d[x] += wj * rd[x];
            }
        }
        for x in 0..width {
            if !values[y * width + x].is_nan() {
                out[y * width + x] = (n[x] / d[x]) as f32;
            }
        }
    }
    out
}

/// `v -> 1 - v` in place; NaN stays NaN.
pub fn invert(values: &mut [f32]) {
    for v in values {
        *v = 1.0 - *v;
    }
}

/// Maps values linearly from `[from, to]` onto `[0, 1]` in place, clamped: `from` gives 0,
/// `to` gives 1, and `from > to` makes a falling ramp. `from == to` is a step (1 at and above
/// it). NaN stays NaN.
pub fn ramp(values: &mut [f32], from: f32, to: f32) {
    for v in values {
        if v.is_nan() {
            continue;
        }
        *v = if from == to {
            if *v >= from {
                1.0
            } else {
                0.0
            }
        } else {
            ((*v - from) / (to - from)).clamp(0.0, 1.0)
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The blur written as the plain 2-D sum, for comparison.
    fn blur_2d(v: &[f32], w: usize, h: usize, sigma: f64) -> Vec<f32> {
        let k = weights(sigma);
        let r = (k.len() / 2) as isize;
        let mut out = vec![f32::NAN; w * h];
        for y in 0..h as isize {
            for x in 0..w as isize {
                if v[(y as usize) * w + x as usize].is_nan() {
                    continue;
                }
                let (mut n, mut d) = (0.0, 0.0);
                for j in -r..=r {
                    for i in -r..=r {
                        let yy = (y + j).clamp(0, h as isize - 1) as usize;
                        let xx = (x + i).clamp(0, w as isize - 1) as usize;
                        let z = v[yy * w + xx];
                        if !z.is_nan() {
                            let wt = k[(i + r) as usize] * k[(j + r) as usize];
                            n += wt * f64::from(z);
                            d += wt;
                        }
                    }
                }
                out[(y as usize) * w + x as usize] = (n / d) as f32;
            }
        }
        out
    }

    #[test]
    fn constant_stays_constant_and_mass_spreads() {
        let (w, h) = (9, 7);
        let c = vec![0.4f32; w * h];
        for v in gaussian_blur(&c, w, h, 1.5) {
            assert!((v - 0.4).abs() < 1e-6);
        }
        // A single bright cell spreads symmetrically and loses its peak.
        let mut z = vec![0.0f32; w * h];
        z[3 * w + 4] = 1.0;
        let b = gaussian_blur(&z, w, h, 1.0);
        assert!(b[3 * w + 4] < 1.0 && b[3 * w + 4] > 0.1);
        assert!((b[3 * w + 3] - b[3 * w + 5]).abs() < 1e-7);
        assert!((b[2 * w + 4] - b[4 * w + 4]).abs() < 1e-7);
        assert!(b[3 * w + 3] < b[3 * w + 4]);
        // Sigma 0 is the identity.
        assert_eq!(gaussian_blur(&z, w, h, 0.0), z);
    }

    #[test]
    fn separable_equals_2d_with_nan_and_edges() {
        let (w, h) = (13, 11);
        let mut z: Vec<f32> = (0..w * h)
            .map(|i| ((i * 37 % 101) as f32) / 100.0)
            .collect();
        for i in [0, 5, 40, 41, 42, 60, 142] {
            z[i] = f32::NAN;
        }
        for sigma in [0.7, 1.0, 2.5] {
            let a = gaussian_blur(&z, w, h, sigma);
            let b = blur_2d(&z, w, h, sigma);
            for (i, (x, y)) in a.iter().zip(&b).enumerate() {
                assert_eq!(x.is_nan(), y.is_nan(), "cell {i}");
                if !x.is_nan() {
                    assert!((x - y).abs() < 1e-6, "cell {i}: {x} vs {y}");
                }
            }
            assert!(a[40].is_nan() && a[0].is_nan());
        }
    }

    #[test]
    fn invert_and_ramp() {
        let mut v = vec![0.0f32, 0.25, 1.0, f32::NAN];
        invert(&mut v);
        assert_eq!(&v[..3], &[1.0, 0.75, 0.0]);
        assert!(v[3].is_nan());
        let mut s = vec![0.0f32, 10.0, 20.0, 45.0, f32::NAN];
        ramp(&mut s, 10.0, 30.0);
        assert_eq!(&s[..4], &[0.0, 0.0, 0.5, 1.0]);
        assert!(s[4].is_nan());
        let mut s = vec![0.0f32, 20.0, 40.0];
        ramp(&mut s, 40.0, 0.0);
        assert_eq!(s, vec![1.0, 0.5, 0.0]);
        let mut s = vec![1.0f32, 2.0, 3.0];
        ramp(&mut s, 2.0, 2.0);
        assert_eq!(s, vec![0.0, 1.0, 1.0]);
    }

    #[test]
    fn mask_sources_from_arguments() {
        assert_eq!(MaskSource::from_arg("Elevation"), MaskSource::Elevation);
        assert_eq!(MaskSource::from_arg("slope"), MaskSource::SlopeDeg);
        assert_eq!(
            MaskSource::from_arg("./slope"),
            MaskSource::Raster(PathBuf::from("./slope"))
        );
        assert_eq!(MaskSource::SlopeDeg.to_string(), "slope (degrees)");
    }
}
