//! Deterministic synthetic DEMs for benchmarks and tests: fractal mountains from hashed value
//! noise (no randomness from the environment, so every run sees the same terrain).

/// A `width x height` mountainous DEM in metres (about 0 to 3000 m), row-major, meant for
/// 10 m cells: ridges and valleys at scales from about 40 cells to the whole raster.
pub fn mountains(width: usize, height: usize, seed: u64) -> Vec<f32> {
    let mut z = vec![0.0f32; width * height];
    let octaves = [
        (1400.0f64, 800.0f64),
        (700.0, 350.0),
        (350.0, 160.0),
        (150.0, 70.0),
        (60.0, 30.0),
        (25.0, 12.0),
        (10.0, 5.0),
    ];
    for (row, line) in z.chunks_mut(width).enumerate() {
        for (col, v) in line.iter_mut().enumerate() {
            let mut h = 0.0;
            for (o, (amp, wavelength)) in octaves.iter().enumerate() {
                let n = value_noise(
                    col as f64 / wavelength,
                    row as f64 / wavelength,
                    seed + o as u64,
                );
                // Ridged for the large octaves (sharp crests), plain for the small ones.
                h += if o < 3 {
                    amp * (1.0 - (2.0 * n - 1.0).abs())
                } else {
                    amp * n
                };
            }
            *v = h as f32;
        }
    }
    z
}

fn hash(x: i64, y: i64, seed: u64) -> f64 {
    let mut h = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ seed.wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Smoothly interpolated lattice noise in [0, 1].
fn value_noise(x: f64, y: f64, seed: u64) -> f64 {
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let (ix, iy) = (x0 as i64, y0 as i64);
    let a = hash(ix, iy, seed);
    let b = hash(ix + 1, iy, seed);
    let c = hash(ix, iy + 1, seed);
    let d = hash(ix + 1, iy + 1, seed);
    let top = a + sx * (b - a);
    let bot = c + sx * (d - c);
    top + sy * (bot - top)
}

#[cfg(test)]
mod tests {
    #[test]
    fn deterministic_and_mountainous() {
        let a = super::mountains(64, 48, 7);
        let b = super::mountains(64, 48, 7);
        assert_eq!(a, b);
        let (lo, hi) = a
            .iter()
            .fold((f32::MAX, f32::MIN), |(l, h), &v| (l.min(v), h.max(v)));
        assert!(hi - lo > 100.0, "relief {lo}..{hi}");
    }
}
