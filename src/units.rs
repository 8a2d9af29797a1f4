//! Units: turning a raster's georeferencing into cell sizes in metres, and its elevations
//! into metres.
//!
//! The rules are those of the AO contract (see `docs/contract.md`):
//! - projected CRS: `dx, dy = |pixel size| x` the CRS's linear unit (metres per unit);
//! - geographic CRS: per row, at the row's centre latitude `phi`, on the WGS84 ellipsoid:
//!   `dy = |dlat| M(phi)`, `dx = |dlon| N(phi) cos(phi)` with the meridional radius
//!   `M = a(1-e^2)/(1-e^2 sin^2 phi)^1.5` and the prime-vertical radius
//!   `N = a/(1-e^2 sin^2 phi)^0.5` (angles in radians);
//! - no CRS: the pixel size is taken as metres;
//! - elevations: the band's unit type if set (m, ft, US survey foot, ...), else the CRS's linear
//!   unit for a projected CRS, else metres; the z-factor multiplies on top.

use crate::grid::{CellSize, GeoTransform, Orientation};

/// WGS84 semi-major axis (metres).
pub const WGS84_A: f64 = 6_378_137.0;
/// WGS84 flattening.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;

/// The smallest east-west cell size, as a fraction of the north-south size, that a geographic
/// row may have. Only rows within about 0.006 degrees of a pole reach it; it keeps the ray
/// geometry finite there.
pub const MIN_DX_FRACTION: f64 = 1e-4;

/// What kind of horizontal coordinates a raster has.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum HorizontalUnits {
    /// No CRS: pixel sizes are taken as metres.
    Unknown,
    /// A projected CRS whose linear unit is this many metres.
    Projected {
        /// Metres per CRS unit (1 for metres, 0.3048006096 for US survey feet).
        metres_per_unit: f64,
    },
    /// A geographic CRS whose angular unit is this many radians (pi/180 for degrees).
    Geographic {
        /// Radians per CRS unit.
        radians_per_unit: f64,
    },
}

/// Georeferencing reduced to what the kernel needs: cell sizes per row and axis directions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Georef {
    /// The raster's geotransform (north-up: no rotation terms).
    pub geotransform: GeoTransform,
    /// The horizontal units of the CRS.
    pub units: HorizontalUnits,
    /// Raster height in rows (the reference cell is taken at its middle row).
    pub height: usize,
}

impl Georef {
    /// Cell size in metres of the cells of `row`.
    pub fn cell_size(&self, row: usize) -> CellSize {
        let g = self.geotransform.0;
        match self.units {
            HorizontalUnits::Unknown => CellSize {
                dx: g[1].abs(),
                dy: g[5].abs(),
            },
            HorizontalUnits::Projected { metres_per_unit } => CellSize {
                dx: g[1].abs() * metres_per_unit,
                dy: g[5].abs() * metres_per_unit,
            },
            HorizontalUnits::Geographic { radians_per_unit } => {
                let lat = (self.geotransform.row_center_y(row) * radians_per_unit)
                    .clamp(-std::f64::consts::FRAC_PI_2, std::f64::consts::FRAC_PI_2);
                let (m, n) = wgs84_radii(lat);
                let dy = g[5].abs() * radians_per_unit * m;
                let dx = (g[1].abs() * radians_per_unit * n * lat.cos()).max(dy * MIN_DX_FRACTION);
                CellSize { dx, dy }
            }
        }
    }

    /// For a geographic raster, the first row (0-based) whose centre latitude lies beyond
    /// +-90 degrees, with that latitude in degrees (to 1e-9); `None` when every row is on the globe (or
    /// the CRS is not geographic). A raster whose edge lies on a pole, with its cell centres
    /// inside, is fine; a centre beyond it means a wrong geotransform or CRS, where no cell
    /// size exists.
    pub fn row_beyond_pole(&self) -> Option<(usize, f64)> {
        let HorizontalUnits::Geographic { radians_per_unit } = self.units else {
            return None;
        };
        // Rows run monotonically: the extreme latitudes are those of the first and last rows.
        let last = self.height.checked_sub(1)?;
        // Exactly 1 for degrees, so the message shows the geotransform's own number.
        let degrees_per_unit = radians_per_unit.to_degrees();
        [0, last].into_iter().find_map(|row| {
            let lat = self.geotransform.row_center_y(row) * degrees_per_unit;
            // Rounding of the geotransform's terms, not a real excursion past the pole.
            let beyond = lat.is_nan() || lat.abs() > 90.0 + 1e-9;
            // To the nanodegree: the rest is the rounding of the row's centre.
            beyond.then_some((row, (lat * 1e9).round() / 1e9))
        })
    }

    /// The reference cell size `c` of the contract: `dy` of the raster's middle row
    /// (row `height / 2`), in metres. Radius and step in cells are multiplied by it.
    pub fn reference_cell_m(&self) -> f64 {
        self.cell_size(self.height / 2).dy
    }

    /// Which way the raster axes point.
    pub fn orientation(&self) -> Orientation {
        let g = self.geotransform.0;
        Orientation {
            cols_east: g[1] > 0.0,
            rows_south: g[5] < 0.0,
        }
    }
}

/// Meridional (M) and prime-vertical (N) radii of curvature of WGS84 at latitude `lat`
/// (radians), in metres.
pub fn wgs84_radii(lat: f64) -> (f64, f64) {
    let e2 = WGS84_F * (2.0 - WGS84_F);
    let s = lat.sin();
    let w = 1.0 - e2 * s * s;
    let m = WGS84_A * (1.0 - e2) / w.powf(1.5);
    let n = WGS84_A / w.sqrt();
    (m, n)
}

/// Metres per elevation unit from a band's unit type string (GDAL `GetUnitType`), or `None`
/// when the string is not a known length unit. An empty string is not handled here: the
/// caller falls back to the CRS's linear unit.
pub fn elevation_unit_metres(unit: &str) -> Option<f64> {
    let u = unit.trim().to_ascii_lowercase().replace(['_', '-'], " ");
    let metres = match u.as_str() {
        "m" | "metre" | "meter" | "metres" | "meters" => 1.0,
        "ft" | "foot" | "feet" | "international foot" | "intl foot" => 0.3048,
        "us survey foot" | "us survey feet" | "ftus" | "us ft" | "survey foot" | "foot us"
        | "us foot" | "foot_us" => 1200.0 / 3937.0,
        "km" | "kilometre" | "kilometer" => 1000.0,
        "dm" => 0.1,
        "cm" | "centimetre" | "centimeter" => 0.01,
        "mm" | "millimetre" | "millimeter" => 0.001,
        _ => return None,
    };
    Some(metres)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn radii_at_equator_and_pole() {
        let (m0, n0) = wgs84_radii(0.0);
        assert!((n0 - WGS84_A).abs() < 1e-6);
        assert!((m0 - 6_335_439.327).abs() < 1e-2);
        let (m90, n90) = wgs84_radii(std::f64::consts::FRAC_PI_2);
        assert!((m90 - n90).abs() < 1e-6);
        assert!((n90 - 6_399_593.626).abs() < 1e-2);
    }

    #[test]
    fn geographic_cells_shrink_east_west_with_latitude() {
        // 3 arc-second tile at 57 N (1201 rows starting at 58.000416 N).
        let d = 1.0 / 1200.0;
        let g = Georef {
            geotransform: GeoTransform([11.0 - d / 2.0, d, 0.0, 58.0 + d / 2.0, 0.0, -d]),
            units: HorizontalUnits::Geographic {
                radians_per_unit: std::f64::consts::PI / 180.0,
            },
            height: 1201,
        };
        let c = g.cell_size(600);
        // Latitude 57.5: dy about 92.8 m, dx about 50 m (cos 57.5 = 0.537).
        assert!((c.dy - 92.8).abs() < 0.2, "dy {}", c.dy);
        assert!(
            (c.dx / c.dy - 0.5388).abs() < 0.002,
            "ratio {}",
            c.dx / c.dy
        );
        assert_eq!(g.reference_cell_m(), c.dy);
        assert!(g.cell_size(0).dx < g.cell_size(1200).dx);
    }

    #[test]
    fn polar_rows_stay_finite() {
        let g = Georef {
            geotransform: GeoTransform([0.0, 0.001, 0.0, 90.0, 0.0, -0.001]),
            units: HorizontalUnits::Geographic {
                radians_per_unit: std::f64::consts::PI / 180.0,
            },
            height: 10,
        };
        let c = g.cell_size(0);
        assert!(c.dx > 0.0 && c.dx.is_finite());
        assert!(c.dx >= c.dy * MIN_DX_FRACTION);
    }

    #[test]
    fn rows_beyond_the_poles_are_found() {
        let geo = |top: f64, dlat: f64, height: usize| Georef {
            geotransform: GeoTransform([0.0, 0.5, 0.0, top, 0.0, dlat]),
            units: HorizontalUnits::Geographic {
                radians_per_unit: std::f64::consts::PI / 180.0,
            },
            height,
        };
        for (g, row, lat) in [
            (geo(91.0, -0.5, 10), 0, 90.75),
            (geo(-85.0, -0.5, 20), 19, -94.75),
            (geo(-95.0, 0.5, 4), 0, -94.75),
        ] {
            let (r, l) = g.row_beyond_pole().expect("a row beyond a pole");
            assert_eq!(r, row);
            assert!((l - lat).abs() < 1e-9, "{l} vs {lat}");
        }
        assert_eq!(
            geo(f64::NAN, -0.5, 4).row_beyond_pole().map(|r| r.0),
            Some(0)
        );
        // Edges on the poles, centres inside; cell centres exactly on them (grid-registered
        // global DEMs such as ETOPO1).
        assert_eq!(geo(90.0, -0.5, 360).row_beyond_pole(), None);
        assert_eq!(geo(90.25, -0.5, 361).row_beyond_pole(), None);
        let projected = Georef {
            units: HorizontalUnits::Projected {
                metres_per_unit: 1.0,
            },
            ..geo(5_000_000.0, -30.0, 10)
        };
        assert_eq!(projected.row_beyond_pole(), None);
    }

    #[test]
    fn elevation_units() {
        assert_eq!(elevation_unit_metres("m"), Some(1.0));
        assert_eq!(elevation_unit_metres("metre"), Some(1.0));
        assert_eq!(elevation_unit_metres("ft"), Some(0.3048));
        assert_eq!(
            elevation_unit_metres("US survey foot"),
            Some(1200.0 / 3937.0)
        );
        assert_eq!(elevation_unit_metres("ftUS"), Some(1200.0 / 3937.0));
        assert_eq!(elevation_unit_metres("furlong"), None);
    }
}
