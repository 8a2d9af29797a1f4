//! The AO parameters and their bounds: [`AoParams`] (radius, step and flat distance in cells,
//! angles in degrees clockwise from north, the flat knob `a` and gradient as rise/run), the
//! fast-path options ([`FastOptions`], [`Quality`] presets, [`Sampling`]), the falloff
//! `W(d)` ([`Falloff`]) and the checks every entry point shares ([`AoParams::validate`],
//! `validate_*`, the `MAX_*` bounds). Messages name the command-line flag.

use super::invalid;
use super::rays::samples_per_ray;
use crate::error::{Error, Num, Result};

/// Distance falloff `W(d)` applied to each rise of the horizon (`--falloff`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[non_exhaustive]
pub enum Falloff {
    /// `W(d) = 1 - (d/R)^2`.
    #[default]
    Quadratic,
    /// `W(d) = 1`: the result is the sky-view factor (Zaksek et al. 2011).
    None,
}

named_enum!(Falloff, "falloff", {
    Quadratic => "quadratic",
    None => "none",
});

/// Ambient-occlusion parameters, in the user's units (cells and degrees).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct AoParams {
    /// Scan radius in cells of the reference cell size (`--radius`).
    pub radius_cells: f64,
    /// Number of rays (`--rays`).
    pub rays: usize,
    /// Aperture of the fan of rays in degrees, 360 for a full circle (`--aperture`).
    pub aperture_deg: f64,
    /// Direction the light comes from, degrees, 0 = north, clockwise (`--azimuth`).
    /// Rays point around the opposite direction.
    pub azimuth_deg: f64,
    /// Distance between samples along a ray, in cells (`--step`).
    pub step_cells: f64,
    /// Flat-area attenuation knob `a` (`--flat`); 1 turns the reduction off.
    pub flat: f64,
    /// Gradient threshold `Gmax` as rise/run (`--flat-gradient`); default `arctan(2a)`.
    pub flat_gradient: Option<f64>,
    /// Distance threshold `Dmax` in cells (`--flat-distance`); default half the radius.
    pub flat_distance_cells: Option<f64>,
    /// Distance falloff.
    pub falloff: Falloff,
}

impl Default for AoParams {
    fn default() -> Self {
        Self {
            radius_cells: 30.0,
            rays: 20,
            aperture_deg: 360.0,
            azimuth_deg: 315.0,
            step_cells: 1.0,
            flat: 1.0,
            flat_gradient: None,
            flat_distance_cells: None,
            falloff: Falloff::Quadratic,
        }
    }
}

/// How samples are spaced along a ray.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
#[non_exhaustive]
pub enum Sampling {
    /// The contract: `d_k = k s` up to the radius.
    #[default]
    Uniform,
    /// Uniform steps up to `near_cells`, then each step `growth` times the distance so far
    /// (at least one step), read from a coarse level whose cells match the spacing:
    /// cost grows with log(radius) instead of radius.
    Adaptive {
        /// Distance (cells) up to which steps stay uniform.
        near_cells: f64,
        /// Relative step growth beyond `near_cells` (e.g. 0.1 = 10 % of the distance).
        growth: f64,
    },
}

/// The speed-for-accuracy options. `FastOptions::default()` is the exact contract.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FastOptions {
    /// Stop a ray once no remaining sample can raise its horizon (bound: the maximum elevation
    /// the strip's samples can reach). Preserves the result up to float rounding.
    pub early_exit: bool,
    /// Sample spacing along rays.
    pub sampling: Sampling,
    /// Each row uses every `interleave`-th ray only, rows taking turns (1 = all rays).
    pub interleave: usize,
    /// Pre-smoothing of the DEM before AO, Gaussian sigma in cells (0 = full detail):
    /// Eduard's "amount of terrain details", see `docs/fast-paths.md`.
    pub smoothing_cells: f64,
    /// Anti-aliasing: rays start from an N x N grid of points inside each cell and A is their
    /// mean (1 = from the centre only, the contract). Costs N^2.
    pub antialias: usize,
    /// Sines from the CPU's reciprocal-square-root estimate without refinement (relative
    /// error below [`simd::APPROX_SINE_REL_ERR`](super::simd::APPROX_SINE_REL_ERR), so A moves by less than 1e-3; back-ends then
    /// differ by that much). About a quarter of the per-sample work.
    pub approx_sine: bool,
}

impl Default for FastOptions {
    fn default() -> Self {
        Self {
            early_exit: false,
            sampling: Sampling::Uniform,
            interleave: 1,
            smoothing_cells: 0.0,
            antialias: 1,
            approx_sine: false,
        }
    }
}

/// Quality presets (`--quality`), from the exact contract to a quick draft.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[non_exhaustive]
pub enum Quality {
    /// The contract, every sample.
    #[default]
    Exact,
    /// Exact early exit and gently growing steps.
    High,
    /// Early exit and moderately growing steps.
    Balanced,
    /// Early exit, fast-growing steps and half the rays per row (rows interleaved).
    Fast,
    /// Early exit, very sparse steps and a quarter of the rays per row.
    Draft,
}

named_enum!(Quality, "quality", {
    Exact => "exact",
    High => "high",
    Balanced => "balanced",
    Fast => "fast",
    Draft => "draft",
});

impl Quality {
    /// The fast-path options of the preset.
    pub fn options(self) -> FastOptions {
        let adaptive = |near_cells, growth| Sampling::Adaptive { near_cells, growth };
        match self {
            Quality::Exact => FastOptions::default(),
            Quality::High => FastOptions {
                early_exit: true,
                sampling: adaptive(24.0, 0.03),
                ..FastOptions::default()
            },
            Quality::Balanced => FastOptions {
                early_exit: true,
                sampling: adaptive(12.0, 0.06),
                ..FastOptions::default()
            },
            Quality::Fast => FastOptions {
                early_exit: true,
                sampling: adaptive(3.0, 0.35),
                interleave: 2,
                approx_sine: true,
                ..FastOptions::default()
            },
            Quality::Draft => FastOptions {
                early_exit: true,
                sampling: adaptive(3.0, 0.5),
                interleave: 4,
                approx_sine: true,
                ..FastOptions::default()
            },
        }
    }
}

impl FastOptions {
    /// The fast-path options of a quality preset for `params`, with the pre-smoothing of
    /// `details` (`--details`, a recipe's `details`): sigma `(1 - details) radius / 10` cells,
    /// and no more interleaved ray sets than rays. Anti-aliasing stays off (see
    /// [`validate_antialias`]). The one mapping behind the command line and recipes.
    pub fn for_preset(quality: Quality, details: f64, params: &AoParams) -> Result<FastOptions> {
        validate_details(details)?;
        let mut fast = quality.options();
        fast.smoothing_cells = (1.0 - details) * params.radius_cells / 10.0;
        fast.interleave = fast.interleave.min(params.rays);
        Ok(fast)
    }
}

/// Default amount of terrain detail (`--details`, a recipe's `details`): all of it.
pub const DEFAULT_DETAILS: f64 = 1.0;
/// Largest anti-aliasing factor accepted (`--antialias`): N x N ray origins per cell cost N^2.
pub const MAX_ANTIALIAS: usize = 8;

/// Checks an amount of terrain detail (`--details`, a recipe's `details`): finite, in
/// `[0, 1]`.
pub fn validate_details(details: f64) -> Result<()> {
    if details.is_finite() && (0.0..=1.0).contains(&details) {
        Ok(())
    } else {
        Err(invalid(
            "details",
            format!("{}; it must be in [0, 1] (1 = all detail)", details),
        ))
    }
}

/// Checks an anti-aliasing factor (`--antialias`): between 1 and [`MAX_ANTIALIAS`].
pub fn validate_antialias(antialias: usize) -> Result<()> {
    if (1..=MAX_ANTIALIAS).contains(&antialias) {
        Ok(())
    } else {
        Err(invalid(
            "antialias",
            format!("{antialias}; it must be between 1 and {MAX_ANTIALIAS}"),
        ))
    }
}

/// Largest radius accepted, in cells.
pub const MAX_RADIUS_CELLS: f64 = 10_000.0;
/// Largest number of rays accepted.
pub const MAX_RAYS: usize = 3600;
/// Largest number of samples per ray accepted (radius / step).
pub const MAX_SAMPLES_PER_RAY: usize = 100_000;
/// Largest flat-area knob `a` accepted (`--flat`): the attenuation `1/a` of the flattest,
/// nearest samples is already one millionth, and the `f32` kernel keeps its precision
/// against the reference up to there.
pub const MAX_FLAT: f64 = 1e6;
/// Largest accepted `--zfactor` (and a hillshade layer's `zfactor`): a million-fold
/// exaggeration of Everest stays far inside the elevation bound of the DEM source and the `f32`
/// range of squared differences.
pub const MAX_ZFACTOR: f64 = 1e6;

/// Checks a z-factor (`--zfactor`, a hillshade layer's `zfactor`): finite, between 0 and
/// [`MAX_ZFACTOR`]. The one check behind the command line, recipes and [`crate::io::source`].
pub fn validate_zfactor(zfactor: f64) -> Result<()> {
    if zfactor.is_finite() && (0.0..=MAX_ZFACTOR).contains(&zfactor) {
        Ok(())
    } else {
        Err(invalid(
            "zfactor",
            format!(
                "{}; it must be between 0 and {}",
                Num(zfactor),
                Num(MAX_ZFACTOR)
            ),
        ))
    }
}

/// `W(d)` of `falloff` for a sample at distance `d` on a ray of radius `radius` (any unit).
pub(super) fn falloff_weight(falloff: Falloff, d: f64, radius: f64) -> f64 {
    match falloff {
        Falloff::Quadratic => (1.0 - (d / radius).powi(2)).max(0.0),
        Falloff::None => 1.0,
    }
}

/// The refusal of a step whose every sample has weight 0 (a step equal to the radius with the
/// quadratic falloff): A would be 1 everywhere.
pub(super) fn weightless_step(step_cells: f64, radius_cells: f64) -> Error {
    invalid(
        "step",
        format!(
            "{} cells equals the radius ({}): with the quadratic falloff its only sample has \
             weight 0 and A would be 1 everywhere; use a smaller step or --falloff none",
            Num(step_cells),
            Num(radius_cells)
        ),
    )
}

impl AoParams {
    /// Checks every parameter against its valid range; the message names the flag.
    pub fn validate(&self) -> Result<()> {
        let r = self.radius_cells;
        if !r.is_finite() || r < 1.0 {
            return Err(invalid(
                "radius",
                format!("{} cells; it must be at least 1", Num(r)),
            ));
        }
        if r > MAX_RADIUS_CELLS {
            return Err(invalid(
                "radius",
                format!(
                    "{} cells is absurd; the maximum is {}",
                    Num(r),
                    Num(MAX_RADIUS_CELLS)
                ),
            ));
        }
        if self.rays < 1 || self.rays > MAX_RAYS {
            return Err(invalid(
                "rays",
                format!("{}; it must be between 1 and {MAX_RAYS}", self.rays),
            ));
        }
        let a = self.aperture_deg;
        if !(a.is_finite() && a > 0.0 && a <= 360.0) {
            return Err(invalid(
                "aperture",
                format!("{} degrees; it must be in (0, 360]", Num(a)),
            ));
        }
        if !self.azimuth_deg.is_finite() {
            return Err(invalid(
                "azimuth",
                format!(
                    "{}; it must be a finite number of degrees",
                    Num(self.azimuth_deg)
                ),
            ));
        }
        let s = self.step_cells;
        if !s.is_finite() || s <= 0.0 {
            return Err(invalid("step", format!("{} cells; it must be > 0", Num(s))));
        }
        if s > r {
            return Err(invalid(
                "step",
                format!(
                    "{} cells is larger than the radius ({}); a ray would have no samples",
                    Num(s),
                    Num(r)
                ),
            ));
        }
        // The first sample, at d = s, weighs the most.
        if falloff_weight(self.falloff, s, r) <= 0.0 {
            return Err(weightless_step(s, r));
        }
        if samples_per_ray(r, s) > MAX_SAMPLES_PER_RAY {
            return Err(invalid(
                "step",
                format!(
                    "radius/step = {} samples per ray; the maximum is {MAX_SAMPLES_PER_RAY}",
                    Num(r / s)
                ),
            ));
        }
        let f = self.flat;
        if !(f.is_finite() && (1.0..=MAX_FLAT).contains(&f)) {
            return Err(invalid(
                "flat",
                format!(
                    "{}; it must be between 1 (off) and {}",
                    Num(f),
                    Num(MAX_FLAT)
                ),
            ));
        }
        if let Some(g) = self.flat_gradient {
            if !g.is_finite() || g <= 0.0 {
                return Err(invalid(
                    "flat-gradient",
                    format!("{}; it must be > 0", Num(g)),
                ));
            }
        }
        if let Some(d) = self.flat_distance_cells {
            if !d.is_finite() || d <= 0.0 {
                return Err(invalid(
                    "flat-distance",
                    format!("{} cells; it must be > 0", Num(d)),
                ));
            }
        }
        Ok(())
    }
}
