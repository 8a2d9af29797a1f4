//! Shaded relief and slope: the formulas of `gdaldem hillshade` and `gdaldem slope` (GDAL 3.6,
//! `apps/gdaldem_lib.cpp`), as pure kernels over a [`DemBlock`].
//!
//! This module owns the 3 x 3 gradients (Horn, Zevenbergen-Thorne), the three shading modes of
//! `gdaldem hillshade` (single light, `-multidirectional`, `-combined`), the byte mapping of the
//! shade to gdaldem's `u8` output, and the slope in degrees.
//!
//! Units and conventions:
//! - elevations in metres (the block's values, NaN = nodata), times [`HillshadeParams::zfactor`];
//! - cell sizes `dx`, `dy` in metres, those of the centre cell's row (`cells[r]`); they replace
//!   gdaldem's geotransform resolution and `-s` scale, so geographic rasters shade correctly;
//! - azimuth in degrees, 0 = north, clockwise, where the light comes **from**; altitude in
//!   degrees above the horizon;
//! - the shade is GDAL's `cang` in `[0, 1]` (0 = no direct light, 1 = surface facing the light),
//!   before the byte mapping [`shade_to_byte`]; slope in degrees.
//!
//! Window rule: the 3 x 3 window `z0..z8` (row by row from the top-left of the buffer) is
//! clamped to the block's raster window (edge replication, as `kernel::flat` does), and a
//! nodata cell of the window takes the centre's value (gdaldem's `-compute_edges` rule for
//! nodata). A nodata centre gives NaN. gdaldem without `-compute_edges` writes nodata on the
//! raster's outer ring and wherever the window touches nodata; everywhere else the two agree.
//!
//! gdaldem's formulas, with `X`, `Y` the gradient components as gdaldem defines them
//! (Horn: `X = z (z0 + 2 z3 + z6 - z2 - 2 z5 - z8) / (8 ewres)`,
//! `Y = z (z6 + 2 z7 + z8 - z0 - 2 z1 - z2) / (8 nsres)`; Zevenbergen-Thorne:
//! `X = z (z3 - z5) / (2 ewres)`, `Y = z (z7 - z1) / (2 nsres)`; `ewres = +dx` when columns run
//! east, `nsres = -dy` when rows run south, i.e. the signed pixel size of a north-up raster):
//! - single: `cang = (sin alt - (Y cos az - X sin az) cos alt) / sqrt(1 + X^2 + Y^2)`, negative
//!   values clamped to 0;
//! - multidirectional (azimuth ignored, as in gdaldem): the single shade for lights at 225, 270,
//!   315 and 360 degrees, each clamped at 0, weighted by `w225 = (X^2+Y^2)/2 - XY`,
//!   `w270 = X^2`, `w315 = (X^2+Y^2)/2 + XY`, `w360 = Y^2` and halved (the weights sum to
//!   `2 (X^2+Y^2)`); a flat cell gets `sin alt`;
//! - combined: `cang = 1 - acos(c) atan(sqrt(X^2+Y^2)) / (pi/2)^2` with `c` the single shade
//!   before clamping, then clamped at 0 (flat ground is 1, white).
//!
//! The one deliberate difference in arithmetic: gdaldem divides by an approximate square root
//! (SSE `rsqrt` plus one Newton step, about 1e-7 relative) and sums float elevations in `f32`;
//! here everything is `f64` with an exact square root. The bytes agree to within one grey level
//! (see `tests/shade.rs`).

use std::ops::Range;

use super::{validate_zfactor, DemBlock};
use crate::error::{Error, Num, Result};
use crate::grid::{CellSize, Orientation};

/// Halo the shading and slope kernels need: the 3 x 3 window reaches one cell.
pub const SHADE_HALO: usize = 1;

/// The 3 x 3 gradient estimator (`gdaldem -alg`, `--alg`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[non_exhaustive]
pub enum GradientAlg {
    /// Horn (1981), third-order finite difference weighting all eight neighbours
    /// (gdaldem's default); smoother, better on rough terrain.
    #[default]
    Horn,
    /// Zevenbergen and Thorne (1987), second-order central differences of the four direct
    /// neighbours; sharper, better on smooth terrain.
    ZevenbergenThorne,
}

super::named_enum!(GradientAlg, "alg", {
    Horn => "horn",
    ZevenbergenThorne => "zevenbergen" | "zevenbergenthorne" | "zevenbergen-thorne",
});

impl GradientAlg {
    /// Divisor of the raw window difference: 8 for Horn, 2 for Zevenbergen-Thorne.
    fn divisor(self) -> f64 {
        match self {
            GradientAlg::Horn => 8.0,
            GradientAlg::ZevenbergenThorne => 2.0,
        }
    }
}

/// How the light is combined (`gdaldem hillshade` without a flag, `-multidirectional`,
/// `-combined`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[non_exhaustive]
pub enum ShadeMode {
    /// One light from the azimuth and altitude (Lambertian reflectance).
    #[default]
    Single,
    /// Four lights (225, 270, 315, 360 degrees) weighted by the aspect, after Mark (1992,
    /// USGS OF 92-422), GDAL's formula. The azimuth is ignored.
    Multidirectional,
    /// gdaldem's combined shading: the angle between the normal and the light times the slope
    /// darkens the cell, so flat ground is white and steep slopes facing away are black.
    Combined,
}

super::named_enum!(ShadeMode, "mode", {
    Single => "single",
    Multidirectional => "multidirectional",
    Combined => "combined",
});

/// Hillshade parameters, in degrees and metres; [`Default`] is gdaldem's defaults.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct HillshadeParams {
    /// Direction the light comes from, degrees, 0 = north, clockwise (gdaldem `-az`, 315).
    pub azimuth_deg: f64,
    /// Height of the light above the horizon, degrees (gdaldem `-alt`, 45).
    pub altitude_deg: f64,
    /// Vertical exaggeration applied on top of the block's metres (gdaldem `-z`, 1).
    pub zfactor: f64,
    /// Gradient estimator (gdaldem `-alg`, Horn).
    pub alg: GradientAlg,
    /// Shading mode.
    pub mode: ShadeMode,
    /// Which way the raster's axes point (gdaldem reads this from the signs of the pixel size);
    /// north-up by default.
    // Set from the raster when bound (its geotransform is in the resume manifest).
    #[serde(skip)]
    pub orientation: Orientation,
}

impl Default for HillshadeParams {
    fn default() -> Self {
        Self {
            azimuth_deg: 315.0,
            altitude_deg: 45.0,
            zfactor: 1.0,
            alg: GradientAlg::Horn,
            mode: ShadeMode::Single,
            orientation: Orientation::default(),
        }
    }
}

impl HillshadeParams {
    /// Checks every parameter against its valid range; the error names the parameter.
    pub fn validate(&self) -> Result<()> {
        if !self.azimuth_deg.is_finite() {
            return Err(Error::InvalidParameter {
                name: "azimuth",
                message: format!(
                    "{}; it must be a finite number of degrees",
                    Num(self.azimuth_deg)
                ),
            });
        }
        let alt = self.altitude_deg;
        if !(alt.is_finite() && (0.0..=90.0).contains(&alt)) {
            return Err(Error::InvalidParameter {
                name: "altitude",
                message: format!("{} degrees; it must be in [0, 90]", Num(alt)),
            });
        }
        let z = self.zfactor;
        validate_zfactor(z)?;
        // Zero shades every cell of the layer the same grey, which no recipe means.
        if z == 0.0 {
            return Err(Error::InvalidParameter {
                name: "zfactor",
                message: format!(
                    "0 shades every cell the same grey; it must be > 0 and at most {}",
                    Num(super::MAX_ZFACTOR)
                ),
            });
        }
        Ok(())
    }
}

/// Signs of gdaldem's resolutions: `ewres` is the signed pixel width, `nsres` the signed pixel
/// height (negative on a north-up raster).
fn axis_signs(o: Orientation) -> (f64, f64) {
    let sx = if o.cols_east { 1.0 } else { -1.0 };
    let sy = if o.rows_south { -1.0 } else { 1.0 };
    (sx, sy)
}

/// Raw window differences `(X, Y)` before the division by resolution and divisor, in gdaldem's
/// sign convention (left minus right; bottom minus top).
#[inline]
fn raw_gradient(alg: GradientAlg, w: &[f64; 9]) -> (f64, f64) {
    match alg {
        GradientAlg::Horn => (
            (w[0] + w[3] + w[3] + w[6]) - (w[2] + w[5] + w[5] + w[8]),
            (w[6] + w[7] + w[7] + w[8]) - (w[0] + w[1] + w[1] + w[2]),
        ),
        GradientAlg::ZevenbergenThorne => (w[3] - w[5], w[7] - w[1]),
    }
}

/// Calls `f(core_row_index_in_rows, core_col, window)` for every valid centre cell of the core
/// rows `rows`, with the 3 x 3 window clamped to the raster and nodata neighbours replaced by
/// the centre. Cells with a nodata centre are skipped.
fn for_each_window(
    dem: &DemBlock,
    rows: Range<usize>,
    mut f: impl FnMut(usize, usize, usize, &[f64; 9]),
) {
    let core = dem.core();
    let ras = dem.raster();
    let (rx0, rx1) = (ras.col, ras.col_end() - 1);
    let (ry0, ry1) = (ras.row, ras.row_end() - 1);
    let width = dem.width();
    let data = dem.data();
    for (ri, r) in rows.enumerate() {
        let y = core.row + r;
        let ys = [
            y.saturating_sub(1).clamp(ry0, ry1),
            y.clamp(ry0, ry1),
            (y + 1).clamp(ry0, ry1),
        ];
        let lines = ys.map(|yy| &data[yy * width..(yy + 1) * width]);
        for c in 0..core.width {
            let x = core.col + c;
            let xs = [
                x.saturating_sub(1).clamp(rx0, rx1),
                x.clamp(rx0, rx1),
                (x + 1).clamp(rx0, rx1),
            ];
            let centre = lines[1][xs[1]];
            if centre.is_nan() {
                continue;
            }
            let mut w = [0.0f64; 9];
            for (j, line) in lines.iter().enumerate() {
                for (i, &xx) in xs.iter().enumerate() {
                    let v = line[xx];
                    w[3 * j + i] = f64::from(if v.is_nan() { centre } else { v });
                }
            }
            f(ri, r, c, &w);
        }
    }
}

/// Shade in `[0, 1]` for the core rows `rows` of `dem`, written row-major into `out`
/// (`rows.len() x core.width`); NaN where the centre cell is nodata. `cells[r]` is the cell
/// size of core row `r`. `p` should have passed [`HillshadeParams::validate`]; the block needs
/// [`SHADE_HALO`] cells of context where the raster continues ([`DemBlock::has_context`]).
///
/// Panics if `out` has the wrong length or `cells` is shorter than the core (programming
/// errors).
pub fn hillshade_rows(
    dem: &DemBlock,
    cells: &[CellSize],
    rows: Range<usize>,
    p: &HillshadeParams,
    out: &mut [f32],
) {
    let core = dem.core();
    assert_eq!(
        out.len(),
        rows.len() * core.width,
        "hillshade output has the wrong size"
    );
    assert!(cells.len() >= rows.end, "cell sizes missing for core rows");
    debug_assert!(dem.has_context(SHADE_HALO), "block halo too small");
    out.fill(f32::NAN);

    let (sx, sy) = axis_signs(p.orientation);
    let zf = p.zfactor / p.alg.divisor();
    let alt = p.altitude_deg.to_radians();
    // Reduced first: radians of a huge azimuth keep none of its residue modulo 360.
    let az = p.azimuth_deg.rem_euclid(360.0).to_radians();
    let (sin_alt, cos_alt) = alt.sin_cos();
    let (sin_az, cos_az) = az.sin_cos();
    let cos225 = 225f64.to_radians().cos();
    let width = core.width;
    let alg = p.alg;
    let mode = p.mode;

    for_each_window(dem, rows, |ri, r, c, w| {
        let cell = cells[r];
        let (rx, ry) = raw_gradient(alg, w);
        // gdaldem's x, y times z / divisor.
        let x = rx / (sx * cell.dx) * zf;
        let y = ry / (sy * cell.dy) * zf;
        let xx_plus_yy = x * x + y * y;
        let v = match mode {
            ShadeMode::Single => {
                let cang =
                    (sin_alt - (y * cos_az - x * sin_az) * cos_alt) / (1.0 + xx_plus_yy).sqrt();
                cang.max(0.0)
            }
            ShadeMode::Combined => {
                let c = (sin_alt - (y * cos_az - x * sin_az) * cos_alt) / (1.0 + xx_plus_yy).sqrt();
                let cang = 1.0
                    - c.clamp(-1.0, 1.0).acos() * xx_plus_yy.sqrt().atan()
                        / (std::f64::consts::FRAC_PI_2 * std::f64::consts::FRAC_PI_2);
                cang.max(0.0)
            }
            ShadeMode::Multidirectional => {
                if xx_plus_yy == 0.0 {
                    sin_alt
                } else {
                    let v225 = (sin_alt + (x - y) * cos225 * cos_alt).max(0.0);
                    let v270 = (sin_alt - x * cos_alt).max(0.0);
                    let v315 = (sin_alt + (x + y) * cos225 * cos_alt).max(0.0);
                    let v360 = (sin_alt - y * cos_alt).max(0.0);
                    let w225 = 0.5 * xx_plus_yy - x * y;
                    let w270 = x * x;
                    let w315 = xx_plus_yy - w225;
                    let w360 = y * y;
                    0.5 * (w225 * v225 + w270 * v270 + w315 * v315 + w360 * v360)
                        / xx_plus_yy
                        / (1.0 + xx_plus_yy).sqrt()
                }
            }
        };
        out[ri * width + c] = v.min(1.0) as f32;
    });
}

/// The shade `v` in `[0, 1]` as gdaldem writes it to its `u8` output: `1 + 254 v` rounded half
/// up (GDAL's float-to-byte copy adds 0.5 in `f32` and truncates, saturating at 255), so that
/// 0 stays free for nodata. NaN (nodata) gives 0; values outside `[0, 1]` are clamped.
pub fn shade_to_byte(v: f32) -> u8 {
    if v.is_nan() {
        return 0;
    }
    let f = (1.0 + 254.0 * f64::from(v.clamp(0.0, 1.0))) as f32;
    (f + 0.5).clamp(0.5, 255.0) as u8
}

/// Slope in degrees (`gdaldem slope`, degrees, scale 1: `atan(sqrt(X^2 + Y^2))` with `X`, `Y`
/// the metric gradient of `alg`, no z-factor) for the core rows `rows` of `dem`, written
/// row-major into `out` (`rows.len() x core.width`); NaN where the centre cell is nodata.
/// Same window rule and cell sizes as [`hillshade_rows`].
///
/// Panics if `out` has the wrong length or `cells` is shorter than the core.
pub fn slope_rows(
    dem: &DemBlock,
    cells: &[CellSize],
    rows: Range<usize>,
    alg: GradientAlg,
    out: &mut [f32],
) {
    let core = dem.core();
    assert_eq!(
        out.len(),
        rows.len() * core.width,
        "slope output has the wrong size"
    );
    assert!(cells.len() >= rows.end, "cell sizes missing for core rows");
    debug_assert!(dem.has_context(SHADE_HALO), "block halo too small");
    out.fill(f32::NAN);
    let div = alg.divisor();
    let width = core.width;
    for_each_window(dem, rows, |ri, r, c, w| {
        let cell = cells[r];
        let (rx, ry) = raw_gradient(alg, w);
        let x = rx / cell.dx;
        let y = ry / cell.dy;
        let key = x * x + y * y;
        out[ri * width + c] = (key.sqrt() / div).atan().to_degrees() as f32;
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cells(n: usize, d: f64) -> Vec<CellSize> {
        vec![CellSize { dx: d, dy: d }; n]
    }

    /// A plane `z = a col + b row` (metres) on 10 m cells, 5 x 5.
    fn plane(a: f32, b: f32) -> DemBlock {
        let z: Vec<f32> = (0..25)
            .map(|i| a * (i % 5) as f32 + b * (i / 5) as f32)
            .collect();
        DemBlock::whole(&z, 5, 5, SHADE_HALO)
    }

    fn shade_at_centre(dem: &DemBlock, p: &HillshadeParams) -> f32 {
        let mut out = vec![0.0; 5];
        hillshade_rows(dem, &cells(5, 10.0), 2..3, p, &mut out);
        out[2]
    }

    #[test]
    fn flat_ground_gets_sin_altitude() {
        let dem = plane(0.0, 0.0);
        let p = HillshadeParams::default();
        let v = shade_at_centre(&dem, &p);
        assert!((v - 45f32.to_radians().sin()).abs() < 1e-6);
        assert_eq!(shade_to_byte(v), 181); // gdaldem's 1 + 254 sin 45 = 180.6
        let m = HillshadeParams {
            mode: ShadeMode::Multidirectional,
            ..p
        };
        assert_eq!(shade_at_centre(&dem, &m), v);
        let c = HillshadeParams {
            mode: ShadeMode::Combined,
            ..p
        };
        assert_eq!(shade_at_centre(&dem, &c), 1.0);
    }

    #[test]
    fn slope_facing_the_light_is_lit() {
        // Rising to the east at 45 degrees (10 m per 10 m cell) faces west: a light from the
        // west at altitude 45 hits it at right angles, one from the east grazes it.
        let dem = plane(10.0, 0.0);
        let from = |azimuth_deg| HillshadeParams {
            azimuth_deg,
            ..Default::default()
        };
        assert!((shade_at_centre(&dem, &from(270.0)) - 1.0).abs() < 1e-6);
        assert!(shade_at_centre(&dem, &from(90.0)).abs() < 1e-6);
        let mut s = vec![0.0; 5];
        slope_rows(&dem, &cells(5, 10.0), 2..3, GradientAlg::Horn, &mut s);
        assert!((s[2] - 45.0).abs() < 1e-4);
        // Rising to the north (z falls with the row index on a north-up raster) faces south.
        let north = plane(0.0, -10.0);
        assert!((shade_at_centre(&north, &from(180.0)) - 1.0).abs() < 1e-6);
        assert!(shade_at_centre(&north, &from(0.0)).abs() < 1e-6);
    }

    #[test]
    fn flipped_rows_flip_the_light() {
        // Rows increasing northwards: the same array now rises to the south, facing north.
        let dem = plane(0.0, -10.0);
        let p = HillshadeParams {
            azimuth_deg: 0.0,
            orientation: Orientation {
                cols_east: true,
                rows_south: false,
            },
            ..Default::default()
        };
        assert!((shade_at_centre(&dem, &p) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn nodata_centre_is_nan_and_neighbours_take_the_centre() {
        let mut z = vec![5.0f32; 9];
        z[4] = f32::NAN;
        let dem = DemBlock::whole(&z, 3, 3, 1);
        let mut out = vec![0.0; 9];
        hillshade_rows(
            &dem,
            &cells(3, 1.0),
            0..3,
            &HillshadeParams::default(),
            &mut out,
        );
        assert!(out[4].is_nan());
        assert_eq!(shade_to_byte(out[4]), 0);
        for (i, v) in out.iter().enumerate() {
            if i != 4 {
                assert!((v - 45f32.to_radians().sin()).abs() < 1e-6, "cell {i}: {v}");
            }
        }
    }

    #[test]
    fn byte_mapping_matches_gdal() {
        assert_eq!(shade_to_byte(0.0), 1);
        assert_eq!(shade_to_byte(1.0), 255);
        assert_eq!(shade_to_byte(2.0), 255);
        assert_eq!(shade_to_byte(-1.0), 1);
        assert_eq!(shade_to_byte(f32::NAN), 0);
        // 1 + 254 v = 128.5 rounds up.
        assert_eq!(shade_to_byte(127.5 / 254.0), 129);
        assert_eq!(shade_to_byte(127.4 / 254.0), 128);
    }

    #[test]
    fn validation_names_the_parameter() {
        let bad = [
            (
                HillshadeParams {
                    altitude_deg: 91.0,
                    ..Default::default()
                },
                "altitude",
            ),
            (
                HillshadeParams {
                    azimuth_deg: f64::NAN,
                    ..Default::default()
                },
                "azimuth",
            ),
            (
                HillshadeParams {
                    zfactor: 0.0,
                    ..Default::default()
                },
                "zfactor",
            ),
        ];
        for (p, name) in bad {
            match p.validate() {
                Err(Error::InvalidParameter { name: n, .. }) => assert_eq!(n, name),
                other => panic!("{p:?}: expected an error for {name}, got {other:?}"),
            }
        }
        HillshadeParams::default().validate().unwrap();
    }

    #[test]
    fn zfactor_has_the_engine_bound_and_prints_readably() {
        for z in [1e300, 1.5e6, f64::INFINITY] {
            let p = HillshadeParams {
                zfactor: z,
                ..Default::default()
            };
            match p.validate() {
                Err(
                    e @ Error::InvalidParameter {
                        name: "zfactor", ..
                    },
                ) => {
                    let m = e.to_string();
                    assert!(m.len() < 120 && !m.contains("00000000"), "{m}");
                }
                other => panic!("zfactor {z:e}: expected a refusal, got {other:?}"),
            }
        }
        let p = HillshadeParams {
            zfactor: 1e300,
            ..Default::default()
        };
        let m = p.validate().unwrap_err().to_string();
        assert!(m.starts_with("invalid parameter --zfactor: 1e300; "), "{m}");
        HillshadeParams {
            zfactor: 1e6,
            ..Default::default()
        }
        .validate()
        .unwrap();
    }

    #[test]
    fn azimuths_are_reduced_modulo_360_before_use() {
        let (w, h) = (12, 9);
        let z: Vec<f32> = (0..w * h)
            .map(|i| {
                let (c, r) = ((i % w) as f32, (i / w) as f32);
                30.0 * (c * 0.7).sin() * (r * 0.4).cos() + 3.0 * c
            })
            .collect();
        let dem = DemBlock::whole(&z, w, h, SHADE_HALO);
        let shade = |azimuth_deg, mode| {
            let mut out = vec![0.0f32; w * h];
            let p = HillshadeParams {
                azimuth_deg,
                mode,
                ..Default::default()
            };
            hillshade_rows(&dem, &cells(h, 10.0), 0..h, &p, &mut out);
            out.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        };
        for mode in [ShadeMode::Single, ShadeMode::Combined] {
            for (big, residue) in [(1e20, 280.0), (-45.0, 315.0), (-1e20, 80.0)] {
                assert_eq!(
                    shade(big, mode),
                    shade(residue, mode),
                    "{mode:?}: azimuth {big:e} vs {residue}"
                );
            }
        }
    }

    #[test]
    fn gradient_and_mode_names_parse_back_with_the_aliases() {
        for name in GradientAlg::NAMES {
            assert_eq!(name.parse::<GradientAlg>().unwrap().name(), *name);
        }
        for alias in ["zevenbergenthorne", "zevenbergen-thorne"] {
            assert_eq!(
                alias.parse::<GradientAlg>().unwrap(),
                GradientAlg::ZevenbergenThorne
            );
        }
        for name in ShadeMode::NAMES {
            assert_eq!(name.parse::<ShadeMode>().unwrap().name(), *name);
        }
        let e = "sobel".parse::<GradientAlg>().unwrap_err().to_string();
        assert_eq!(
            e,
            "invalid parameter --alg: \"sobel\"; it must be one of horn, zevenbergen"
        );
    }
}
