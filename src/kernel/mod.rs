//! Kernels: pure functions from a block of elevations to a block of results.
//!
//! A kernel never sees GDAL, files, threads or progress. It receives a [`DemBlock`] (elevations
//! in metres as `f32`, NaN for nodata, a core window plus a halo) and the cell sizes of the core
//! rows, and fills a row-major slice for (a range of) the core rows. The caller decides how to
//! split rows over threads; the result of a cell never depends on that split, nor on the block
//! layout, as long as the halo is at least [`AoKernel::halo_for`].
//!
//! - `ao` holds the fast `f32` AO path (data-parallel over the cells of a row, SIMD), whose
//!   public face is [`AoKernel`];
//! - `prefilter` the fast paths' block preparation: the smoothed base, the coarse levels
//!   that distant samples read, and the tile maxima of the early exit;
//! - `flat` the Gaussian blur and Shary gradient behind the flat-area reduction;
//! - [`reference`](mod@reference) the plain `f64` implementation of the contract, for tests
//!   and benchmarks;
//! - [`shade`] hillshade and slope (gdaldem's conventions);
//! - [`simd`] the vector back-ends (scalar, AVX2+FMA, AVX-512): only the choice, [`Backend`],
//!   is public; the caller makes it once, at run time, and the kernel checks it.
//!
//! `ao`, `prefilter` and `flat` are private to the crate: their tap tables, row loops and
//! levels are implementation details of [`AoKernel`].

/// Defines the names of a plain parameter enum in one place: `NAMES` (in order, for the
/// command line's possible values and for messages), `ACCEPTED` (the names, then the aliases a
/// recipe also takes), `name()`, [`FromStr`](std::str::FromStr) (names and aliases) and
/// `Display` (the name). The command line, recipes and messages all read these.
macro_rules! named_enum {
    ($ty:ident, $param:literal, {
        $($variant:ident => $name:literal $(| $alias:literal)*),+ $(,)?
    }) => {
        impl $ty {
            /// The names, in order: the values of the command-line flag and of the recipe key.
            pub const NAMES: &'static [&'static str] = &[$($name),+];
            /// The names, then the aliases a recipe also accepts.
            pub const ACCEPTED: &'static [&'static str] = &[$($name),+ $($(, $alias)*)+];
            /// The value's name (an element of [`Self::NAMES`]).
            pub fn name(self) -> &'static str {
                match self {
                    $($ty::$variant => $name),+
                }
            }
        }

        impl std::str::FromStr for $ty {
            type Err = crate::error::Error;

            /// A name of [`Self::NAMES`] or an alias of [`Self::ACCEPTED`]; anything else is
            /// refused naming the parameter and the names.
            fn from_str(text: &str) -> crate::error::Result<Self> {
                match text {
                    $($name $(| $alias)* => Ok($ty::$variant),)+
                    _ => Err(crate::kernel::unknown_name($param, text, Self::NAMES)),
                }
            }
        }

        impl std::fmt::Display for $ty {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.name())
            }
        }

        impl crate::kernel::NamedEnum for $ty {
            const NAMES: &'static [&'static str] = $ty::NAMES;
            const ACCEPTED: &'static [&'static str] = $ty::ACCEPTED;
        }
    };
}
pub(crate) use named_enum;

/// The lists of a [`named_enum!`] type, for code generic over them (a recipe's reader).
pub(crate) trait NamedEnum: std::str::FromStr<Err = Error> + Copy {
    /// The names, in order.
    const NAMES: &'static [&'static str];
    /// The names, then the aliases.
    const ACCEPTED: &'static [&'static str];
}

/// The refusal of an unknown name for the parameter `param`, listing the names.
pub(crate) fn unknown_name(param: &'static str, text: &str, names: &[&str]) -> Error {
    invalid(
        param,
        format!("{text:?}; it must be one of {}", names.join(", ")),
    )
}

pub(crate) mod ao;
pub(crate) mod flat;
pub(crate) mod prefilter;
pub mod reference;
pub mod shade;
pub mod simd;

use crate::error::{Error, Num, Result};
use crate::grid::{Block, CellSize, Orientation, Window};

pub use ao::AoKernel;
pub use simd::Backend;

/// How a block's preparation runs its independent loops over rows: one after the other
/// ([`Serial`]) or in parallel, as the caller chooses (the renderer passes a rayon-backed
/// one). Keeps threads out of the kernels.
pub trait RowLoop: Sync {
    /// Calls `f(i, chunk)` for the `i`-th piece of `chunk_len` elements of `data`, for every
    /// piece, in any order.
    fn for_chunks<T: Send>(
        &self,
        data: &mut [T],
        chunk_len: usize,
        f: &(dyn Fn(usize, &mut [T]) + Sync),
    );
}

/// [`RowLoop`] on the calling thread.
#[derive(Debug, Clone, Copy, Default)]
pub struct Serial;

impl RowLoop for Serial {
    fn for_chunks<T: Send>(
        &self,
        data: &mut [T],
        chunk_len: usize,
        f: &(dyn Fn(usize, &mut [T]) + Sync),
    ) {
        for (i, c) in data.chunks_mut(chunk_len.max(1)).enumerate() {
            f(i, c);
        }
    }
}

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
    /// error below [`simd::APPROX_SINE_REL_ERR`], so A moves by less than 1e-3; back-ends then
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

/// Largest sampling level: coarse cells of 2^6 = 64 cells.
const MAX_LEVEL_LOG2: u32 = 6;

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
fn falloff_weight(falloff: Falloff, d: f64, radius: f64) -> f64 {
    match falloff {
        Falloff::Quadratic => (1.0 - (d / radius).powi(2)).max(0.0),
        Falloff::None => 1.0,
    }
}

/// The refusal of a step whose every sample has weight 0 (a step equal to the radius with the
/// quadratic falloff): A would be 1 everywhere.
fn weightless_step(step_cells: f64, radius_cells: f64) -> Error {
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

fn invalid(name: &'static str, message: String) -> Error {
    Error::InvalidParameter { name, message }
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

/// `K = floor(R/s)`, samples per ray. A relative tolerance of 1e-9 absorbs the rounding of
/// `R/s` (so radius 3 with step 0.1 gives 30 samples, not 29).
pub(crate) fn samples_per_ray(radius_cells: f64, step_cells: f64) -> usize {
    let q = radius_cells / step_cells;
    (q * (1.0 + 1e-9)).floor().max(0.0) as usize
}

/// Offsets within this distance of an integer (in cells) are snapped to it, so a ray that runs
/// exactly along a row or column samples that row or column only (see the contract's rule 4).
pub(crate) const SNAP_CELLS: f64 = 1e-9;

/// Splits an offset in cells into its integer part and a fraction in `[0, 1)`, snapping
/// fractions within [`SNAP_CELLS`] of 0 or 1 to 0.
pub(crate) fn split_offset(o: f64) -> (i64, f64) {
    let i = o.floor();
    let f = o - i;
    if f < SNAP_CELLS {
        (i as i64, 0.0)
    } else if f > 1.0 - SNAP_CELLS {
        (i as i64 + 1, 0.0)
    } else {
        (i as i64, f)
    }
}

/// Flat-area reduction constants (contract rule 6), resolved to metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct FlatPlan {
    /// The knob `a` (> 1 when the reduction is on).
    pub a: f64,
    /// Gradient threshold `Gmax` (rise/run).
    pub gmax: f64,
    /// Distance threshold `Dmax` (metres).
    pub dmax_m: f64,
}

/// One ray direction: the unit vector on the ground (east, north components).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct RayDir {
    /// Azimuth theta of the ray, degrees clockwise from north.
    pub azimuth_deg: f64,
    /// sin(theta): eastward component.
    pub east: f64,
    /// cos(theta): northward component.
    pub north: f64,
}

/// One sample distance along every ray.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct StepDist {
    /// Ground distance `d_k = k s` (metres).
    pub d_m: f64,
    /// Falloff weight `W(d_k)`.
    pub weight: f64,
    /// Prefiltered level the sample reads (0 = the elevations themselves).
    pub level: usize,
}

/// The raster-wide ray geometry: directions, sample distances, falloff, flat constants.
/// Everything is in metres except where a name says cells.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct RayPlan {
    /// Ray directions.
    pub rays: Vec<RayDir>,
    /// Sample distances, shared by all rays.
    pub steps: Vec<StepDist>,
    /// `R` in metres.
    pub radius_m: f64,
    /// Flat-area constants, `None` when `a = 1`.
    pub flat: Option<FlatPlan>,
    /// Axis directions of the raster.
    pub orientation: Orientation,
    /// Coarse-cell side (cells, a power of two) of each sampling level; `levels[0] = 1` is
    /// the elevations themselves (see [`prefilter::CoarseLevel`]).
    pub levels: Vec<usize>,
}

impl RayPlan {
    /// Builds the exact plan from validated parameters and the reference cell size `c`.
    pub fn new(params: &AoParams, reference_cell_m: f64, orientation: Orientation) -> Result<Self> {
        Self::with_sampling(params, reference_cell_m, orientation, Sampling::Uniform)
    }

    /// Builds the plan with the given sample spacing.
    pub fn with_sampling(
        params: &AoParams,
        reference_cell_m: f64,
        orientation: Orientation,
        sampling: Sampling,
    ) -> Result<Self> {
        params.validate()?;
        if !(reference_cell_m.is_finite() && reference_cell_m > 0.0) {
            return Err(invalid(
                "radius",
                format!(
                    "reference cell size {} m is not positive",
                    Num(reference_cell_m)
                ),
            ));
        }
        let radius_m = params.radius_cells * reference_cell_m;
        let step_m = params.step_cells * reference_cell_m;
        let k = samples_per_ray(params.radius_cells, params.step_cells);
        let weight_at = |d_m: f64| falloff_weight(params.falloff, d_m, radius_m);
        let mut levels = vec![1usize];
        let steps: Vec<StepDist> = match sampling {
            Sampling::Uniform => (1..=k)
                .map(|i| {
                    let d_m = i as f64 * step_m;
                    StepDist {
                        d_m,
                        weight: weight_at(d_m),
                        level: 0,
                    }
                })
                .collect(),
            Sampling::Adaptive { near_cells, growth } => {
                let mut out = Vec::new();
                let near_m = near_cells.max(params.step_cells) * reference_cell_m;
                let mut d_m = step_m;
                // A 1e-9 relative tolerance, as in `samples_per_ray`.
                while d_m <= radius_m * (1.0 + 1e-9) {
                    let spacing = if d_m < near_m {
                        step_m
                    } else {
                        (growth * d_m).max(step_m)
                    };
                    // Coarse cells of about half the spacing, as a power of two, in reference
                    // cells (spacing under 4 cells reads the elevations themselves).
                    let half = spacing / reference_cell_m / 2.0;
                    let factor = if half >= 2.0 {
                        1usize << (half.log2().floor() as u32).min(MAX_LEVEL_LOG2)
                    } else {
                        1
                    };
                    let level = match levels.iter().position(|&f| f == factor) {
                        Some(l) => l,
                        None => {
                            levels.push(factor);
                            levels.len() - 1
                        }
                    };
                    out.push(StepDist {
                        d_m,
                        weight: weight_at(d_m),
                        level,
                    });
                    d_m += spacing;
                }
                out
            }
        };
        // In metres the first weight can round to 0 where it did not in cells.
        if steps.iter().all(|s| s.weight <= 0.0) {
            return Err(weightless_step(params.step_cells, params.radius_cells));
        }
        let n = params.rays;
        // Reduced first: on a huge azimuth (1e20 degrees has an ulp of 16384) the fan's offsets
        // would round away and every ray would point the same way.
        let azimuth_deg = params.azimuth_deg.rem_euclid(360.0);
        let rays = (0..n)
            .map(|j| {
                let theta = azimuth_deg + 180.0 - params.aperture_deg / 2.0
                    + (j as f64 + 0.5) * params.aperture_deg / n as f64;
                let t = theta.to_radians();
                RayDir {
                    azimuth_deg: theta.rem_euclid(360.0),
                    east: t.sin(),
                    north: t.cos(),
                }
            })
            .collect();
        let flat = (params.flat > 1.0).then(|| FlatPlan {
            a: params.flat,
            gmax: params
                .flat_gradient
                .unwrap_or_else(|| (2.0 * params.flat).atan()),
            dmax_m: params
                .flat_distance_cells
                .map_or(radius_m / 2.0, |d| d * reference_cell_m),
        });
        Ok(Self {
            rays,
            steps,
            radius_m,
            flat,
            orientation,
            levels,
        })
    }

    /// Largest coarse-cell side (cells) of the sampling levels (1: none).
    pub fn max_level_factor(&self) -> usize {
        self.levels.iter().copied().max().unwrap_or(1)
    }

    /// Sample offset in cells `(col, row)` of distance `d_m` along `ray`, for cells of size
    /// `cell`: `col + d sin(theta)/dx`, `row - d cos(theta)/dy` on a north-up raster.
    pub fn offset(&self, ray: &RayDir, d_m: f64, cell: CellSize) -> (f64, f64) {
        let sx = if self.orientation.cols_east {
            1.0
        } else {
            -1.0
        };
        let sy = if self.orientation.rows_south {
            -1.0
        } else {
            1.0
        };
        (
            sx * d_m * ray.east / cell.dx,
            sy * d_m * ray.north / cell.dy,
        )
    }

    /// The farthest a sample reaches from its cell, in cells, for cells of size `cell`.
    pub fn reach_cells(&self, cell: CellSize) -> f64 {
        let d = self.steps.last().map_or(0.0, |s| s.d_m);
        self.rays
            .iter()
            .map(|r| {
                let (ox, oy) = self.offset(r, d, cell);
                ox.abs().max(oy.abs())
            })
            .fold(0.0, f64::max)
    }
}

/// Cells of halo the flat-area gradient needs: 3 for the blur plus 1 for the 3x3 gradient.
pub(crate) const FLAT_HALO: usize = 4;

/// A block of elevations as the kernels see it.
///
/// `data` is a row-major `width x height` buffer of elevations in metres (NaN = nodata).
/// `core` is the part to compute, in buffer coordinates. `raster` is the part of the buffer
/// that holds real raster cells; every cell outside it holds the value of the nearest cell of
/// `raster` (edge replication), which is what the contract's clamping of positions to the
/// outermost cell centres amounts to. [`DemBlock::from_raster_part`] builds that padding, so
/// the invariant holds by construction.
#[derive(Debug, Clone)]
pub struct DemBlock {
    data: Vec<f32>,
    width: usize,
    height: usize,
    core: Window,
    raster: Window,
    edges: RasterEdges,
    /// The core's position in the whole raster.
    core_in_raster: Window,
}

/// Which sides of a block's raster window are the raster's own edges (where the contract
/// clamps samples), as opposed to cuts through a larger raster.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RasterEdges {
    /// The raster ends at the left of the window.
    pub left: bool,
    /// The raster ends at the top of the window.
    pub top: bool,
    /// The raster ends at the right of the window.
    pub right: bool,
    /// The raster ends at the bottom of the window.
    pub bottom: bool,
}

impl DemBlock {
    /// Builds the buffer of `block` (raster coordinates) of a raster of `raster_width x
    /// raster_height` cells from `part`: the cells of the raster that fall inside the block's
    /// window (core plus halo, clipped to the raster), row-major. Cells of the window outside
    /// the raster are filled by edge replication.
    ///
    /// Panics if `part` does not have the clipped window's size (a programming error).
    pub fn from_raster_part(
        block: &Block,
        raster_width: usize,
        raster_height: usize,
        part: &[f32],
    ) -> Self {
        Self::from_raster_part_with(block, raster_width, raster_height, part, &Serial)
    }

    /// [`DemBlock::from_raster_part`] with the buffer's rows filled by `rows`.
    pub fn from_raster_part_with(
        block: &Block,
        raster_width: usize,
        raster_height: usize,
        part: &[f32],
        rows: &impl RowLoop,
    ) -> Self {
        let data = vec![0.0; block.buffer_cells()];
        Self::from_raster_part_in(block, raster_width, raster_height, part, data, rows)
    }

    /// [`DemBlock::from_raster_part_with`] into `data`, a buffer of any contents and length
    /// (a reused one: every value is written; it is resized to the block's buffer).
    pub fn from_raster_part_in(
        block: &Block,
        raster_width: usize,
        raster_height: usize,
        part: &[f32],
        mut data: Vec<f32>,
        rows: &impl RowLoop,
    ) -> Self {
        let clip = clipped_window(block, raster_width, raster_height);
        assert_eq!(part.len(), clip.cells(), "raster part has the wrong size");
        let h = block.halo;
        let width = block.core.width + 2 * h;
        let height = block.core.height + 2 * h;
        data.resize(width * height, 0.0);
        // Buffer coordinate of raster cell (c, r) is (c + h - core.col, r + h - core.row).
        let raster = Window::new(
            clip.col + h - block.core.col,
            clip.row + h - block.core.row,
            clip.width,
            clip.height,
        );
        // Pieces of about 64k cells.
        let per = (65_536 / width.max(1)).max(1);
        rows.for_chunks(&mut data, per * width, &|piece, chunk| {
            for (k, dst) in chunk.chunks_exact_mut(width).enumerate() {
                let by = piece * per + k;
                let sy = by.clamp(raster.row, raster.row_end() - 1) - raster.row;
                let src = &part[sy * clip.width..(sy + 1) * clip.width];
                let left = raster.col;
                let right = raster.col_end();
                dst[..left].fill(src[0]);
                dst[left..right].copy_from_slice(src);
                dst[right..].fill(src[clip.width - 1]);
            }
        });
        Self {
            data,
            width,
            height,
            core: Window::new(h, h, block.core.width, block.core.height),
            raster,
            edges: RasterEdges {
                left: clip.col == 0,
                top: clip.row == 0,
                right: clip.col_end() == raster_width,
                bottom: clip.row_end() == raster_height,
            },
            core_in_raster: block.core,
        }
    }

    /// A whole raster as one block with `halo` cells of replicated padding.
    pub fn whole(raster: &[f32], width: usize, height: usize, halo: usize) -> Self {
        let block = Block {
            core: Window::new(0, 0, width, height),
            halo,
        };
        Self::from_raster_part(&block, width, height, raster)
    }

    /// The elevation buffer, for reuse.
    pub fn into_data(self) -> Vec<f32> {
        self.data
    }

    /// The elevation buffer (row-major, `width x height`).
    pub fn data(&self) -> &[f32] {
        &self.data
    }
    /// Buffer width in cells.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Buffer height in cells.
    pub fn height(&self) -> usize {
        self.height
    }
    /// The core window in buffer coordinates.
    pub fn core(&self) -> Window {
        self.core
    }
    /// The real raster cells in buffer coordinates.
    pub fn raster(&self) -> Window {
        self.raster
    }
    /// The core window in the whole raster's coordinates.
    pub fn core_in_raster(&self) -> Window {
        self.core_in_raster
    }
    /// The same block with its core grown by `cells` on every side (clamped to the buffer):
    /// for products that need values around the core, such as blurred masks.
    pub fn with_core_grown(&self, cells: usize) -> DemBlock {
        let c = self.core;
        let col = c.col.saturating_sub(cells);
        let row = c.row.saturating_sub(cells);
        let col_end = (c.col_end() + cells).min(self.width);
        let row_end = (c.row_end() + cells).min(self.height);
        let mut b = self.clone();
        b.core = Window::new(col, row, col_end - col, row_end - row);
        let dc = c.col - col;
        let dr = c.row - row;
        b.core_in_raster = Window::new(
            self.core_in_raster.col.saturating_sub(dc),
            self.core_in_raster.row.saturating_sub(dr),
            b.core.width,
            b.core.height,
        );
        b
    }
    /// Which sides of [`DemBlock::raster`] are edges of the whole raster.
    pub fn edges(&self) -> RasterEdges {
        self.edges
    }
    /// Halo of the block: the smallest margin between core and buffer edge (cells).
    pub fn halo(&self) -> usize {
        self.core
            .col
            .min(self.core.row)
            .min(self.width - self.core.col_end())
            .min(self.height - self.core.row_end())
    }
    /// Whether the block gives its core `need` cells of context on every side where the
    /// raster continues (sides where the raster ends need none: samples clamp there).
    pub fn has_context(&self, need: usize) -> bool {
        let c = self.core;
        (self.edges.left || c.col >= need)
            && (self.edges.top || c.row >= need)
            && (self.edges.right || self.width - c.col_end() >= need)
            && (self.edges.bottom || self.height - c.row_end() >= need)
    }
    /// Elevation at buffer cell (col, row).
    #[inline]
    pub fn at(&self, col: usize, row: usize) -> f32 {
        self.data[row * self.width + col]
    }
}

/// The block's window (core plus halo) clipped to the raster, in raster coordinates.
pub fn clipped_window(block: &Block, raster_width: usize, raster_height: usize) -> Window {
    let c0 = block.core.col.saturating_sub(block.halo);
    let r0 = block.core.row.saturating_sub(block.halo);
    let c1 = (block.core.col_end() + block.halo).min(raster_width);
    let r1 = (block.core.row_end() + block.halo).min(raster_height);
    Window::new(c0, r0, c1 - c0, r1 - r0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rays_follow_the_contract_formula() {
        let p = AoParams {
            rays: 4,
            aperture_deg: 360.0,
            azimuth_deg: 0.0,
            ..AoParams::default()
        };
        let plan = RayPlan::new(&p, 1.0, Orientation::default()).unwrap();
        let az: Vec<f64> = plan.rays.iter().map(|r| r.azimuth_deg).collect();
        // theta_j = 0 + 180 - 180 + (j + 0.5) 90
        assert_eq!(az, vec![45.0, 135.0, 225.0, 315.0]);
        let p = AoParams {
            rays: 3,
            aperture_deg: 90.0,
            azimuth_deg: 315.0,
            ..AoParams::default()
        };
        let plan = RayPlan::new(&p, 1.0, Orientation::default()).unwrap();
        let az: Vec<f64> = plan.rays.iter().map(|r| r.azimuth_deg).collect();
        // Fan around 135 (opposite the NW light): 90 + 15, +45, +75.
        for (a, e) in az.iter().zip([105.0, 135.0, 165.0]) {
            assert!((a - e).abs() < 1e-9, "{a} vs {e}");
        }
    }

    #[test]
    fn samples_per_ray_absorbs_rounding() {
        assert_eq!(samples_per_ray(30.0, 1.0), 30);
        assert_eq!(samples_per_ray(3.0, 0.1), 30);
        assert_eq!(samples_per_ray(30.0, 0.7), 42);
        assert_eq!(samples_per_ray(1.0, 1.0), 1);
    }

    #[test]
    fn split_offset_snaps_near_integers() {
        assert_eq!(split_offset(-2.4e-15), (0, 0.0));
        assert_eq!(split_offset(3.0 - 1e-12), (3, 0.0));
        assert_eq!(split_offset(-0.25), (-1, 0.75));
        let (i, f) = split_offset(2.5);
        assert_eq!((i, f), (2, 0.5));
    }

    #[test]
    fn padding_replicates_edges() {
        let raster: Vec<f32> = (0..6).map(|v| v as f32).collect(); // 3 x 2
        let b = DemBlock::whole(&raster, 3, 2, 2);
        assert_eq!(b.width(), 7);
        assert_eq!(b.height(), 6);
        assert_eq!(b.raster(), Window::new(2, 2, 3, 2));
        assert_eq!(b.at(0, 0), 0.0);
        assert_eq!(b.at(6, 0), 2.0);
        assert_eq!(b.at(0, 5), 3.0);
        assert_eq!(b.at(6, 5), 5.0);
        assert_eq!(b.at(3, 3), 4.0);
    }

    #[test]
    fn validation_names_the_flag() {
        let bad = [
            (
                AoParams {
                    radius_cells: 0.5,
                    ..Default::default()
                },
                "radius",
            ),
            (
                AoParams {
                    radius_cells: 20_000.0,
                    ..Default::default()
                },
                "radius",
            ),
            (
                AoParams {
                    rays: 0,
                    ..Default::default()
                },
                "rays",
            ),
            (
                AoParams {
                    aperture_deg: 0.0,
                    ..Default::default()
                },
                "aperture",
            ),
            (
                AoParams {
                    aperture_deg: 361.0,
                    ..Default::default()
                },
                "aperture",
            ),
            (
                AoParams {
                    step_cells: 0.0,
                    ..Default::default()
                },
                "step",
            ),
            (
                AoParams {
                    step_cells: -1.0,
                    ..Default::default()
                },
                "step",
            ),
            (
                AoParams {
                    flat: 0.5,
                    ..Default::default()
                },
                "flat",
            ),
        ];
        for (p, name) in bad {
            match p.validate() {
                Err(Error::InvalidParameter { name: n, .. }) => assert_eq!(n, name),
                other => panic!("{p:?}: expected an error for {name}, got {other:?}"),
            }
        }
        AoParams::default().validate().unwrap();
    }

    fn refusal(p: AoParams) -> (&'static str, String) {
        match p.validate() {
            Err(e @ Error::InvalidParameter { name, .. }) => (name, e.to_string()),
            other => panic!("{p:?}: expected a refusal, got {other:?}"),
        }
    }

    #[test]
    fn flat_is_bounded_and_the_message_prints_the_value_readably() {
        for flat in [MAX_FLAT.next_up(), 1e9, 3.5e38, f64::MAX] {
            let (name, m) = refusal(AoParams {
                flat,
                ..Default::default()
            });
            assert_eq!(name, "flat");
            // No 300-digit numbers.
            assert!(m.len() < 100, "{m}");
        }
        let (_, m) = refusal(AoParams {
            flat: 1e9,
            ..Default::default()
        });
        assert!(m.starts_with("invalid parameter --flat: 1e9; "), "{m}");
        AoParams {
            flat: MAX_FLAT,
            ..Default::default()
        }
        .validate()
        .unwrap();
    }

    #[test]
    fn a_step_whose_every_sample_weighs_nothing_is_refused() {
        // Quadratic falloff: the one sample, at d = R, has W = 0.
        for (r, s) in [(5.0, 5.0), (1.0, 1.0), (2.5, 2.5), (7.3, 7.3)] {
            let (name, m) = refusal(AoParams {
                radius_cells: r,
                step_cells: s,
                ..Default::default()
            });
            assert_eq!(name, "step", "{m}");
            assert!(
                m.starts_with(&format!("invalid parameter --step: {s} cells")),
                "{m}"
            );
        }
        // Without the falloff the sample counts; a step just below the radius keeps a weight.
        for p in [
            AoParams {
                radius_cells: 5.0,
                step_cells: 5.0,
                falloff: Falloff::None,
                ..Default::default()
            },
            AoParams {
                radius_cells: 5.0,
                step_cells: 4.9,
                ..Default::default()
            },
        ] {
            p.validate().unwrap();
            let plan = RayPlan::new(&p, 2.0, Orientation::default()).unwrap();
            assert!(plan.steps.iter().any(|s| s.weight > 0.0), "{p:?}");
        }
    }

    #[test]
    fn ray_azimuths_are_reduced_before_use() {
        for (big, residue) in [(1e20, 280.0), (-45.0, 315.0), (-1e20, 80.0)] {
            let plan = |azimuth_deg| {
                RayPlan::new(
                    &AoParams {
                        azimuth_deg,
                        aperture_deg: 90.0,
                        rays: 5,
                        ..Default::default()
                    },
                    1.0,
                    Orientation::default(),
                )
                .unwrap()
            };
            assert_eq!(plan(big).rays, plan(residue).rays, "{big:e} vs {residue}");
        }
    }

    #[test]
    fn names_parse_back_and_unknown_names_are_refused() {
        for name in Quality::NAMES {
            let q: Quality = name.parse().unwrap();
            assert_eq!(q.name(), *name);
            assert_eq!(q.to_string(), *name);
        }
        for name in Falloff::NAMES {
            assert_eq!(name.parse::<Falloff>().unwrap().name(), *name);
        }
        assert_eq!(Quality::default().name(), "exact");
        assert_eq!(Falloff::default().name(), "quadratic");
        let e = "Exact".parse::<Quality>().unwrap_err().to_string();
        assert_eq!(
            e,
            "invalid parameter --quality: \"Exact\"; it must be one of exact, high, balanced, fast, draft"
        );
        let e = "off".parse::<Falloff>().unwrap_err().to_string();
        assert!(e.starts_with("invalid parameter --falloff: \"off\""), "{e}");
    }

    #[test]
    fn a_preset_smooths_by_the_details_and_interleaves_no_more_than_the_rays() {
        let params = AoParams {
            rays: 2,
            radius_cells: 30.0,
            ..AoParams::default()
        };
        let fast = FastOptions::for_preset(Quality::Draft, 0.5, &params).unwrap();
        assert_eq!(fast.interleave, 2);
        assert_eq!(fast.smoothing_cells, 1.5);
        assert_eq!(fast.antialias, 1);
        assert_eq!(
            FastOptions::for_preset(Quality::Exact, DEFAULT_DETAILS, &AoParams::default()).unwrap(),
            FastOptions::default()
        );
        for bad in [-0.1, 1.5, f64::NAN, f64::INFINITY] {
            let e = FastOptions::for_preset(Quality::Fast, bad, &params).unwrap_err();
            assert!(
                e.to_string().starts_with("invalid parameter --details: "),
                "{e}"
            );
        }
    }

    #[test]
    fn antialias_is_bounded() {
        assert!(validate_antialias(1).is_ok());
        assert!(validate_antialias(MAX_ANTIALIAS).is_ok());
        for bad in [0, MAX_ANTIALIAS + 1, usize::MAX] {
            let e = validate_antialias(bad).unwrap_err().to_string();
            assert_eq!(
                e,
                format!("invalid parameter --antialias: {bad}; it must be between 1 and 8")
            );
        }
    }
}
