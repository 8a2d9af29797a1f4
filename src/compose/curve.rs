//! Tone mapping of values in `[0, 1]`: curves through control points and input levels.
//!
//! - [`Curve`]: a monotone piecewise cubic Hermite curve through control points `(x, y)`
//!   (Fritsch and Carlson 1980, "Monotone piecewise cubic interpolation", SIAM J. Numer. Anal.
//!   17(2)), the kind of curve photo editors draw: it passes through every point, never
//!   overshoots between them, and is flat before the first and after the last point. The
//!   control points must rise in `x` and be monotone in `y`, so the mapping keeps (or exactly
//!   reverses) the order of tones.
//! - [`Levels`]: input levels, `((x - black) / (white - black))^(1 / gamma)` clamped to
//!   `[0, 1]`; gamma > 1 brightens the mid-tones, < 1 darkens them.
//! - [`Tone`]: either of them (or the identity), evaluated the same way.
//!
//! Units: inputs, outputs and control points are dimensionless in `[0, 1]`; NaN maps to NaN.

use crate::error::Error;

/// Why a curve or levels could not be built. Points are numbered from 0 in the order given.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum CurveError {
    /// Fewer than two control points.
    #[error("a tone curve needs at least 2 points, got {count}")]
    TooFewPoints {
        /// Points given.
        count: usize,
    },
    /// A coordinate outside `[0, 1]` (or not finite).
    #[error("point {index} ({x}, {y}) is outside [0, 1] x [0, 1]")]
    OutOfRange {
        /// Index of the point.
        index: usize,
        /// Its x.
        x: f64,
        /// Its y.
        y: f64,
    },
    /// The x coordinates do not strictly increase.
    #[error("point {index} ({x}, {y}) does not lie right of point {} (x = {prev_x}); x must strictly increase", .index - 1)]
    NotIncreasing {
        /// Index of the point.
        index: usize,
        /// Its x.
        x: f64,
        /// Its y.
        y: f64,
        /// x of the point before it.
        prev_x: f64,
    },
    /// The y values change direction.
    #[error("point {index} ({x}, {y}) turns the curve {}: the points before it {}, but a tone curve must be monotone", turn(.rising), before(.rising))]
    NotMonotone {
        /// Index of the point.
        index: usize,
        /// Its x.
        x: f64,
        /// Its y.
        y: f64,
        /// Whether the curve rose before this point (it falls at it), or fell (it rises).
        rising: bool,
    },
    /// Invalid levels.
    #[error("levels: {message}")]
    Levels {
        /// What is wrong.
        message: String,
    },
}

fn turn(rising: &bool) -> &'static str {
    if *rising {
        "down"
    } else {
        "up"
    }
}

fn before(rising: &bool) -> &'static str {
    if *rising {
        "rise"
    } else {
        "fall"
    }
}

impl From<CurveError> for Error {
    fn from(e: CurveError) -> Self {
        let name = match e {
            CurveError::Levels { .. } => "levels",
            _ => "curve",
        };
        Error::InvalidParameter {
            name,
            message: e.to_string(),
        }
    }
}

/// A monotone cubic tone curve through control points (Fritsch-Carlson tangents).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Curve {
    xs: Vec<f64>,
    ys: Vec<f64>,
    /// Tangent `dy/dx` at each point.
    ms: Vec<f64>,
}

impl Curve {
    /// The curve through `points` (`(x, y)` in `[0, 1]`, x strictly increasing, y
    /// non-decreasing or non-increasing, at least two).
    pub fn new(points: &[(f64, f64)]) -> Result<Curve, CurveError> {
        if points.len() < 2 {
            return Err(CurveError::TooFewPoints {
                count: points.len(),
            });
        }
        let unit = |v: f64| v.is_finite() && (0.0..=1.0).contains(&v);
        for (index, &(x, y)) in points.iter().enumerate() {
            if !(unit(x) && unit(y)) {
                return Err(CurveError::OutOfRange { index, x, y });
            }
        }
        // Direction of the curve: set by the first pair of points with different y.
        let mut rising: Option<bool> = None;
        for (index, w) in points.windows(2).enumerate() {
            let ((x0, y0), (x, y)) = (w[0], w[1]);
            let index = index + 1;
            if x <= x0 {
                return Err(CurveError::NotIncreasing {
                    index,
                    x,
                    y,
                    prev_x: x0,
                });
            }
            if y != y0 {
                let up = y > y0;
                match rising {
                    None => rising = Some(up),
                    Some(r) if r != up => {
                        return Err(CurveError::NotMonotone {
                            index,
                            x,
                            y,
                            rising: r,
                        })
                    }
                    Some(_) => {}
                }
            }
        }
        let xs: Vec<f64> = points.iter().map(|p| p.0).collect();
        let ys: Vec<f64> = points.iter().map(|p| p.1).collect();
        let ms = fritsch_carlson(&xs, &ys);
        Ok(Curve { xs, ys, ms })
    }

    /// The identity curve `(0, 0)`, `(1, 1)`.
    pub fn identity() -> Curve {
        Curve {
            xs: vec![0.0, 1.0],
            ys: vec![0.0, 1.0],
            ms: vec![1.0, 1.0],
        }
    }

    /// Input levels as a [`Tone`]: black point, white point (`0 <= black < white <= 1`) and
    /// gamma (> 0), see [`Levels`].
    pub fn levels(black: f64, white: f64, gamma: f64) -> Result<Tone, CurveError> {
        Levels::new(black, white, gamma).map(Tone::Levels)
    }

    /// The control points.
    pub fn points(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        self.xs.iter().copied().zip(self.ys.iter().copied())
    }

    /// The curve at `x`: the first point's y left of it, the last point's y right of it,
    /// NaN for NaN.
    pub fn eval(&self, x: f64) -> f64 {
        if x.is_nan() {
            return f64::NAN;
        }
        let n = self.xs.len();
        if x <= self.xs[0] {
            return self.ys[0];
        }
        if x >= self.xs[n - 1] {
            return self.ys[n - 1];
        }
        // Interval k with xs[k] <= x < xs[k + 1].
        let k = self.xs.partition_point(|&xk| xk <= x) - 1;
        let h = self.xs[k + 1] - self.xs[k];
        let t = (x - self.xs[k]) / h;
        let t2 = t * t;
        let t3 = t2 * t;
        let h00 = 2.0 * t3 - 3.0 * t2 + 1.0;
        let h10 = t3 - 2.0 * t2 + t;
        let h01 = -2.0 * t3 + 3.0 * t2;
        let h11 = t3 - t2;
        let y = h00 * self.ys[k]
            + h10 * h * self.ms[k]
            + h01 * self.ys[k + 1]
            + h11 * h * self.ms[k + 1];
        // Monotone by construction; the clamp only removes rounding past the end values.
        let (lo, hi) = if self.ys[k] <= self.ys[k + 1] {
            (self.ys[k], self.ys[k + 1])
        } else {
            (self.ys[k + 1], self.ys[k])
        };
        y.clamp(lo, hi)
    }

    /// [`Curve::eval`] on an `f32` value.
    pub fn eval_f32(&self, x: f32) -> f32 {
        self.eval(f64::from(x)) as f32
    }
}

/// Fritsch-Carlson tangents for data that is monotone in `ys`: secant slopes, averaged at
/// interior points (zero where the secants change sign or one is zero), then scaled down on
/// each interval where `alpha^2 + beta^2 > 9` so the cubic cannot overshoot.
fn fritsch_carlson(xs: &[f64], ys: &[f64]) -> Vec<f64> {
    let n = xs.len();
    let d: Vec<f64> = (0..n - 1)
        .map(|k| (ys[k + 1] - ys[k]) / (xs[k + 1] - xs[k]))
        .collect();
    let mut m = vec![0.0; n];
    m[0] = d[0];
    m[n - 1] = d[n - 2];
    for k in 1..n - 1 {
        m[k] = if d[k - 1] * d[k] > 0.0 {
            0.5 * (d[k - 1] + d[k])
        } else {
            0.0
        };
    }
    for k in 0..n - 1 {
        if d[k] == 0.0 {
            m[k] = 0.0;
            m[k + 1] = 0.0;
            continue;
        }
        let a = m[k] / d[k];
        let b = m[k + 1] / d[k];
        let s = a * a + b * b;
        if s > 9.0 {
            let tau = 3.0 / s.sqrt();
            m[k] = tau * a * d[k];
            m[k + 1] = tau * b * d[k];
        }
    }
    m
}

/// Input levels: `clamp((x - black) / (white - black), 0, 1)^(1 / gamma)`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Levels {
    /// Input value mapped to 0 (and everything below it).
    pub black: f64,
    /// Input value mapped to 1 (and everything above it).
    pub white: f64,
    /// Mid-tone gamma: > 1 brightens, < 1 darkens, 1 is linear.
    pub gamma: f64,
}

impl Default for Levels {
    fn default() -> Self {
        Self {
            black: 0.0,
            white: 1.0,
            gamma: 1.0,
        }
    }
}

impl Levels {
    /// Checked levels: `0 <= black < white <= 1`, `gamma` finite and > 0.
    pub fn new(black: f64, white: f64, gamma: f64) -> Result<Levels, CurveError> {
        let unit = |v: f64| v.is_finite() && (0.0..=1.0).contains(&v);
        if !(unit(black) && unit(white)) {
            return Err(CurveError::Levels {
                message: format!("black point {black} and white point {white} must be in [0, 1]"),
            });
        }
        if black >= white {
            return Err(CurveError::Levels {
                message: format!("black point {black} must be below the white point {white}"),
            });
        }
        if !(gamma.is_finite() && gamma > 0.0) {
            return Err(CurveError::Levels {
                message: format!("gamma {gamma} must be finite and > 0"),
            });
        }
        Ok(Levels {
            black,
            white,
            gamma,
        })
    }

    /// The levels at `x`; NaN for NaN.
    pub fn eval(&self, x: f64) -> f64 {
        if x.is_nan() {
            return f64::NAN;
        }
        let t = ((x - self.black) / (self.white - self.black)).clamp(0.0, 1.0);
        if self.gamma == 1.0 {
            t
        } else {
            t.powf(1.0 / self.gamma)
        }
    }
}

/// A tone mapping of `[0, 1]` onto `[0, 1]`.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize)]
#[non_exhaustive]
pub enum Tone {
    /// Values unchanged.
    #[default]
    Identity,
    /// A curve through control points.
    Curve(Curve),
    /// Input levels.
    Levels(Levels),
}

impl Tone {
    /// The mapping at `x`; NaN for NaN.
    pub fn eval(&self, x: f64) -> f64 {
        match self {
            Tone::Identity => x,
            Tone::Curve(c) => c.eval(x),
            Tone::Levels(l) => l.eval(x),
        }
    }

    /// [`Tone::eval`] on an `f32` value.
    pub fn eval_f32(&self, x: f32) -> f32 {
        self.eval(f64::from(x)) as f32
    }

    /// Maps every value of `values` in place.
    pub fn apply(&self, values: &mut [f32]) {
        if matches!(self, Tone::Identity) {
            return;
        }
        for v in values {
            *v = self.eval_f32(*v);
        }
    }
}

impl From<Curve> for Tone {
    fn from(c: Curve) -> Self {
        Tone::Curve(c)
    }
}

impl From<Levels> for Tone {
    fn from(l: Levels) -> Self {
        Tone::Levels(l)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn samples() -> impl Iterator<Item = f64> {
        (0..=1000).map(|i| i as f64 / 1000.0)
    }

    #[test]
    fn identity_curve_is_the_identity() {
        let c = Curve::new(&[(0.0, 0.0), (1.0, 1.0)]).unwrap();
        for x in samples() {
            assert!((c.eval(x) - x).abs() < 1e-12, "{x}: {}", c.eval(x));
        }
        assert_eq!(c, Curve::identity());
        // Collinear interior points keep it linear.
        let c = Curve::new(&[(0.0, 0.0), (0.3, 0.3), (0.6, 0.6), (1.0, 1.0)]).unwrap();
        for x in samples() {
            assert!((c.eval(x) - x).abs() < 1e-12);
        }
        assert!(c.eval(f64::NAN).is_nan());
    }

    #[test]
    fn curve_passes_through_points_and_is_monotone() {
        let pts = [(0.0, 0.0), (0.2, 0.05), (0.5, 0.7), (0.6, 0.72), (1.0, 1.0)];
        let c = Curve::new(&pts).unwrap();
        for (x, y) in pts {
            assert!((c.eval(x) - y).abs() < 1e-12, "through ({x}, {y})");
        }
        let mut prev = c.eval(0.0);
        for x in samples() {
            let y = c.eval(x);
            assert!(y >= prev - 1e-15, "not monotone at {x}: {y} < {prev}");
            assert!((0.0..=1.0).contains(&y));
            prev = y;
        }
        // No overshoot on a plateau between steep parts.
        let c = Curve::new(&[(0.0, 0.0), (0.1, 0.5), (0.9, 0.5), (1.0, 1.0)]).unwrap();
        for x in samples().filter(|&x| (0.1..=0.9).contains(&x)) {
            assert!((c.eval(x) - 0.5).abs() < 1e-12, "{x}: {}", c.eval(x));
        }
    }

    #[test]
    fn falling_curve_and_flat_ends() {
        let c = Curve::new(&[(0.2, 0.9), (0.5, 0.4), (0.8, 0.1)]).unwrap();
        assert_eq!(c.eval(0.0), 0.9);
        assert_eq!(c.eval(0.1), 0.9);
        assert_eq!(c.eval(1.0), 0.1);
        let mut prev = c.eval(0.0);
        for x in samples() {
            let y = c.eval(x);
            assert!(y <= prev + 1e-15);
            prev = y;
        }
        // Invert as a curve.
        let inv = Curve::new(&[(0.0, 1.0), (1.0, 0.0)]).unwrap();
        assert!((inv.eval(0.25) - 0.75).abs() < 1e-12);
    }

    #[test]
    fn rejects_bad_points_naming_the_point() {
        match Curve::new(&[(0.0, 0.0), (0.4, 0.6), (0.7, 0.3), (1.0, 1.0)]) {
            Err(e @ CurveError::NotMonotone { index: 2, .. }) => {
                let m = e.to_string();
                assert!(m.contains("point 2 (0.7, 0.3)"), "{m}");
                assert!(m.contains("monotone"), "{m}");
            }
            other => panic!("expected NotMonotone at point 2, got {other:?}"),
        }
        // A flat start does not fix the direction; the first change does.
        assert!(Curve::new(&[(0.0, 0.5), (0.5, 0.5), (0.7, 0.2), (1.0, 0.0)]).is_ok());
        match Curve::new(&[(0.0, 0.5), (0.5, 0.5), (0.7, 0.2), (1.0, 0.4)]) {
            Err(CurveError::NotMonotone {
                index: 3,
                rising: false,
                ..
            }) => {}
            other => panic!("expected NotMonotone at point 3, got {other:?}"),
        }
        match Curve::new(&[(0.0, 0.0), (0.5, 0.5), (0.5, 0.6), (1.0, 1.0)]) {
            Err(e @ CurveError::NotIncreasing { index: 2, .. }) => {
                assert!(e.to_string().contains("point 2 (0.5, 0.6)"), "{e}");
            }
            other => panic!("expected NotIncreasing, got {other:?}"),
        }
        assert!(matches!(
            Curve::new(&[(0.0, 0.0), (1.2, 1.0)]),
            Err(CurveError::OutOfRange { index: 1, .. })
        ));
        assert!(matches!(
            Curve::new(&[(0.0, f64::NAN), (1.0, 1.0)]),
            Err(CurveError::OutOfRange { index: 0, .. })
        ));
        assert!(matches!(
            Curve::new(&[(0.5, 0.5)]),
            Err(CurveError::TooFewPoints { count: 1 })
        ));
        let e: Error = CurveError::TooFewPoints { count: 0 }.into();
        assert!(matches!(e, Error::InvalidParameter { name: "curve", .. }));
    }

    #[test]
    fn levels_black_white_gamma() {
        let t = Curve::levels(0.0, 1.0, 1.0).unwrap();
        for x in samples() {
            assert_eq!(t.eval(x), x);
        }
        let t = Curve::levels(0.2, 0.8, 1.0).unwrap();
        assert_eq!(t.eval(0.0), 0.0);
        assert_eq!(t.eval(0.2), 0.0);
        assert!((t.eval(0.5) - 0.5).abs() < 1e-12);
        assert_eq!(t.eval(0.8), 1.0);
        assert_eq!(t.eval(1.0), 1.0);
        // Gamma 2 brightens the mid-tones: 0.25^(1/2) = 0.5; ends stay fixed.
        let t = Curve::levels(0.0, 1.0, 2.0).unwrap();
        assert_eq!(t.eval(0.0), 0.0);
        assert_eq!(t.eval(1.0), 1.0);
        assert!((t.eval(0.25) - 0.5).abs() < 1e-12);
        let t = Curve::levels(0.0, 1.0, 0.5).unwrap();
        assert!((t.eval(0.5) - 0.25).abs() < 1e-12);
        // Black, white and gamma together: mid-point of [0.1, 0.9] with gamma 2.
        let t = Curve::levels(0.1, 0.9, 2.0).unwrap();
        assert!((t.eval(0.5) - 0.5f64.sqrt()).abs() < 1e-12);
        assert!(t.eval(f64::NAN).is_nan());
        // On f32 rasters (values exactly representable in f32).
        let t = Curve::levels(0.25, 0.75, 2.0).unwrap();
        let mut v = [0.25f32, 0.5, 0.75, f32::NAN];
        t.apply(&mut v);
        assert_eq!(v[0], 0.0);
        assert!((v[1] - 0.5f32.sqrt()).abs() < 1e-7);
        assert_eq!(v[2], 1.0);
        assert!(v[3].is_nan());

        for (b, w, g) in [
            (0.5, 0.5, 1.0),
            (0.6, 0.4, 1.0),
            (-0.1, 1.0, 1.0),
            (0.0, 1.0, 0.0),
        ] {
            match Levels::new(b, w, g) {
                Err(e @ CurveError::Levels { .. }) => {
                    let e: Error = e.into();
                    assert!(matches!(e, Error::InvalidParameter { name: "levels", .. }));
                }
                other => panic!("({b}, {w}, {g}): expected an error, got {other:?}"),
            }
        }
        assert_eq!(Tone::default().eval(0.3), 0.3);
    }
}
