//! Ray planning ([`RayPlan`]): the raster-wide directions (azimuths in degrees clockwise from
//! north, unit ground vectors east and north), the sample distances along every ray (metres)
//! with their falloff weights and prefiltered levels, the flat-area constants in metres, and
//! the conversion of a distance along a ray into an offset in cells for a row's cell size
//! ([`RayPlan::offset`]), split into an integer part and a fraction ([`split_offset`]).

use super::params::{falloff_weight, weightless_step};
use super::{invalid, AoParams, Sampling};
use crate::error::{Num, Result};
use crate::grid::{CellSize, Orientation};

/// Largest sampling level: coarse cells of 2^6 = 64 cells.
const MAX_LEVEL_LOG2: u32 = 6;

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
    /// the elevations themselves (see [`prefilter::CoarseLevel`](super::prefilter::CoarseLevel)).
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
