//! Separable blend modes of W3C *Compositing and Blending Level 1* (section 10.1) and opacity
//! compositing, on single channel values.
//!
//! Units: backdrop `Cb`, source `Cs`, opacity and results are dimensionless in `[0, 1]`
//! (0 = black). Inputs outside `[0, 1]` are clamped to it first; NaN (nodata) in the backdrop,
//! the source or the opacity gives NaN.
//!
//! The formulas, `B(Cb, Cs)`:
//! - normal: `Cs`; multiply: `Cb Cs`; screen: `Cb + Cs - Cb Cs`;
//! - hard light: `multiply(Cb, 2 Cs)` if `Cs <= 0.5`, else `screen(Cb, 2 Cs - 1)`;
//! - overlay: `hard-light(Cs, Cb)` (the same with the roles swapped);
//! - soft light: `Cb - (1 - 2 Cs) Cb (1 - Cb)` if `Cs <= 0.5`, else
//!   `Cb + (2 Cs - 1) (D(Cb) - Cb)` with `D(Cb) = ((16 Cb - 12) Cb + 4) Cb` if `Cb <= 0.25`,
//!   else `sqrt(Cb)`;
//! - darken: `min(Cb, Cs)`; lighten: `max(Cb, Cs)`.
//!
//! [`composite`] mixes the blend result with the backdrop by the layer's opacity:
//! `(1 - opacity) Cb + opacity B(Cb, Cs)` (source-over with an opaque backdrop).

use std::fmt;
use std::str::FromStr;

use crate::error::Error;

/// A separable blend mode (CSS `mix-blend-mode` names).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize)]
#[non_exhaustive]
pub enum BlendMode {
    /// The source replaces the backdrop.
    #[default]
    Normal,
    /// Product: darkens; white is neutral (the usual way to lay a hillshade or AO on colour).
    Multiply,
    /// Inverse of the product of inverses: lightens; black is neutral.
    Screen,
    /// Multiply or screen depending on the backdrop; keeps the backdrop's highlights and
    /// shadows, mid-grey source is neutral.
    Overlay,
    /// A softer overlay (W3C formula with `D(Cb)`); mid-grey source is neutral.
    SoftLight,
    /// Multiply or screen depending on the source; mid-grey source is neutral.
    HardLight,
    /// The darker of the two.
    Darken,
    /// The lighter of the two.
    Lighten,
}

impl BlendMode {
    /// Every mode, in declaration order.
    pub const ALL: [BlendMode; 8] = [
        BlendMode::Normal,
        BlendMode::Multiply,
        BlendMode::Screen,
        BlendMode::Overlay,
        BlendMode::SoftLight,
        BlendMode::HardLight,
        BlendMode::Darken,
        BlendMode::Lighten,
    ];

    /// The CSS name (`normal`, `multiply`, `screen`, `overlay`, `soft-light`, `hard-light`,
    /// `darken`, `lighten`).
    pub fn name(self) -> &'static str {
        match self {
            BlendMode::Normal => "normal",
            BlendMode::Multiply => "multiply",
            BlendMode::Screen => "screen",
            BlendMode::Overlay => "overlay",
            BlendMode::SoftLight => "soft-light",
            BlendMode::HardLight => "hard-light",
            BlendMode::Darken => "darken",
            BlendMode::Lighten => "lighten",
        }
    }
}

impl fmt::Display for BlendMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for BlendMode {
    type Err = Error;

    /// Parses a CSS name, case-insensitively, with `_` or a space accepted for `-`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let key = s.trim().to_ascii_lowercase().replace(['_', ' '], "-");
        BlendMode::ALL
            .into_iter()
            .find(|m| m.name() == key || m.name().replace('-', "") == key)
            .ok_or_else(|| Error::InvalidParameter {
                name: "blend",
                message: format!(
                    "unknown blend mode {s:?}; expected one of {}",
                    BlendMode::ALL.map(|m| m.name()).join(", ")
                ),
            })
    }
}

#[inline]
fn multiply(cb: f32, cs: f32) -> f32 {
    cb * cs
}

#[inline]
fn screen(cb: f32, cs: f32) -> f32 {
    cb + cs - cb * cs
}

#[inline]
fn hard_light(cb: f32, cs: f32) -> f32 {
    if cs <= 0.5 {
        multiply(cb, 2.0 * cs)
    } else {
        screen(cb, 2.0 * cs - 1.0)
    }
}

#[inline]
fn soft_light(cb: f32, cs: f32) -> f32 {
    if cs <= 0.5 {
        cb - (1.0 - 2.0 * cs) * cb * (1.0 - cb)
    } else {
        let d = if cb <= 0.25 {
            ((16.0 * cb - 12.0) * cb + 4.0) * cb
        } else {
            cb.sqrt()
        };
        cb + (2.0 * cs - 1.0) * (d - cb)
    }
}

/// The blend function `B(backdrop, source)` of `mode`, in `[0, 1]`.
#[inline]
pub fn blend(mode: BlendMode, backdrop: f32, source: f32) -> f32 {
    if backdrop.is_nan() || source.is_nan() {
        return f32::NAN;
    }
    let cb = backdrop.clamp(0.0, 1.0);
    let cs = source.clamp(0.0, 1.0);
    let v = match mode {
        BlendMode::Normal => cs,
        BlendMode::Multiply => multiply(cb, cs),
        BlendMode::Screen => screen(cb, cs),
        BlendMode::Overlay => hard_light(cs, cb),
        BlendMode::SoftLight => soft_light(cb, cs),
        BlendMode::HardLight => hard_light(cb, cs),
        BlendMode::Darken => cb.min(cs),
        BlendMode::Lighten => cb.max(cs),
    };
    v.clamp(0.0, 1.0)
}

/// `(1 - opacity) backdrop + opacity blend(mode, backdrop, source)`, opacity clamped to
/// `[0, 1]`.
#[inline]
pub fn composite(mode: BlendMode, backdrop: f32, source: f32, opacity: f32) -> f32 {
    let b = blend(mode, backdrop, source);
    let o = opacity.clamp(0.0, 1.0);
    ((1.0 - o) * backdrop.clamp(0.0, 1.0) + o * b).clamp(0.0, 1.0)
}

/// [`composite`] over whole rasters: `backdrop[i] = composite(mode, backdrop[i], source[i],
/// opacity * mask[i])`, with `mask` (per-cell opacity in `[0, 1]`, NaN = leave the backdrop
/// unchanged) optional.
///
/// Panics if the slices differ in length (a programming error).
pub fn composite_into(
    mode: BlendMode,
    backdrop: &mut [f32],
    source: &[f32],
    opacity: f32,
    mask: Option<&[f32]>,
) {
    assert_eq!(backdrop.len(), source.len(), "layers differ in size");
    match mask {
        None => {
            for (b, &s) in backdrop.iter_mut().zip(source) {
                *b = composite(mode, *b, s, opacity);
            }
        }
        Some(m) => {
            assert_eq!(backdrop.len(), m.len(), "mask differs in size");
            for ((b, &s), &mv) in backdrop.iter_mut().zip(source).zip(m) {
                if !mv.is_nan() {
                    *b = composite(mode, *b, s, opacity * mv.clamp(0.0, 1.0));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const EPS: f32 = 1e-6;

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() <= EPS
    }

    /// Points of the unit square, ends included.
    const GRID: [f32; 7] = [0.0, 0.1, 0.25, 0.4, 0.5, 0.75, 1.0];

    #[test]
    fn normal_multiply_screen() {
        for cb in GRID {
            for cs in GRID {
                assert!(close(blend(BlendMode::Normal, cb, cs), cs));
                assert!(close(blend(BlendMode::Multiply, cb, cs), cb * cs));
                assert!(close(
                    blend(BlendMode::Screen, cb, cs),
                    1.0 - (1.0 - cb) * (1.0 - cs)
                ));
            }
        }
        // Neutral elements: white for multiply, black for screen.
        assert_eq!(blend(BlendMode::Multiply, 0.3, 1.0), 0.3);
        assert_eq!(blend(BlendMode::Screen, 0.3, 0.0), 0.3);
        assert_eq!(blend(BlendMode::Multiply, 0.0, 1.0), 0.0);
        assert_eq!(blend(BlendMode::Screen, 1.0, 0.0), 1.0);
    }

    #[test]
    fn overlay_and_hard_light_at_chosen_points() {
        // overlay(Cb, Cs) = 2 Cb Cs for Cb <= 0.5, else 1 - 2 (1 - Cb)(1 - Cs).
        let cases = [
            (0.0, 0.0, 0.0),
            (0.0, 1.0, 0.0),
            (1.0, 0.0, 1.0),
            (1.0, 1.0, 1.0),
            (0.25, 0.5, 0.25),
            (0.5, 0.8, 0.8),
            (0.75, 0.5, 0.75),
            (0.75, 0.2, 1.0 - 2.0 * 0.25 * 0.8),
            (0.3, 0.6, 2.0 * 0.3 * 0.6),
        ];
        for (cb, cs, want) in cases {
            let got = blend(BlendMode::Overlay, cb, cs);
            assert!(close(got, want), "overlay({cb}, {cs}) = {got}, want {want}");
            // Hard light is overlay with the layers swapped.
            let got = blend(BlendMode::HardLight, cs, cb);
            assert!(
                close(got, want),
                "hard-light({cs}, {cb}) = {got}, want {want}"
            );
        }
        // Mid-grey source is neutral in hard light.
        for cb in GRID {
            assert!(close(blend(BlendMode::HardLight, cb, 0.5), cb));
        }
    }

    #[test]
    fn soft_light_follows_the_w3c_formula() {
        let cases = [
            // Cs <= 0.5: Cb - (1 - 2Cs) Cb (1 - Cb)
            (0.0, 0.0, 0.0),
            (1.0, 0.0, 1.0),
            (0.5, 0.0, 0.25),
            (0.5, 0.25, 0.5 - 0.5 * 0.25),
            (0.8, 0.5, 0.8),
            // Cs > 0.5, Cb <= 0.25: D = ((16 Cb - 12) Cb + 4) Cb
            (0.0, 1.0, 0.0),
            (0.25, 1.0, 0.5), // D(0.25) = (-8*0.25 + 4)*0.25 = 0.5 = sqrt(0.25): continuous
            (
                0.1,
                0.75,
                0.1 + 0.5 * ((((1.6 - 12.0) * 0.1) + 4.0) * 0.1 - 0.1),
            ),
            // Cs > 0.5, Cb > 0.25: D = sqrt(Cb)
            (0.64, 1.0, 0.8),
            (0.36, 0.75, 0.36 + 0.5 * (0.6 - 0.36)),
            (1.0, 1.0, 1.0),
        ];
        for (cb, cs, want) in cases {
            let got = blend(BlendMode::SoftLight, cb, cs);
            assert!(
                close(got, want),
                "soft-light({cb}, {cs}) = {got}, want {want}"
            );
        }
    }

    #[test]
    fn darken_lighten() {
        for cb in GRID {
            for cs in GRID {
                assert_eq!(blend(BlendMode::Darken, cb, cs), cb.min(cs));
                assert_eq!(blend(BlendMode::Lighten, cb, cs), cb.max(cs));
            }
        }
    }

    #[test]
    fn results_stay_in_the_unit_interval() {
        for m in BlendMode::ALL {
            for i in 0..=20 {
                for j in 0..=20 {
                    let v = blend(m, i as f32 / 20.0, j as f32 / 20.0);
                    assert!((0.0..=1.0).contains(&v), "{m} gave {v}");
                }
            }
        }
        // Out-of-range inputs are clamped.
        assert_eq!(blend(BlendMode::Multiply, 2.0, -1.0), 0.0);
        assert_eq!(blend(BlendMode::Screen, 2.0, 0.0), 1.0);
    }

    #[test]
    fn composite_mixes_by_opacity() {
        for m in BlendMode::ALL {
            assert!(close(composite(m, 0.3, 0.8, 0.0), 0.3));
            assert!(close(composite(m, 0.3, 0.8, 1.0), blend(m, 0.3, 0.8)));
            let half = composite(m, 0.3, 0.8, 0.5);
            assert!(close(half, 0.5 * 0.3 + 0.5 * blend(m, 0.3, 0.8)));
        }
        assert!(close(
            composite(BlendMode::Multiply, 0.5, 0.2, 0.25),
            0.75 * 0.5 + 0.25 * 0.1
        ));
        assert!(close(composite(BlendMode::Normal, 0.5, 0.2, 7.0), 0.2));
    }

    #[test]
    fn nan_propagates() {
        for m in BlendMode::ALL {
            assert!(blend(m, f32::NAN, 0.5).is_nan());
            assert!(blend(m, 0.5, f32::NAN).is_nan());
            assert!(composite(m, 0.5, 0.5, f32::NAN).is_nan());
        }
    }

    #[test]
    fn composite_into_respects_the_mask() {
        let mut b = vec![0.5f32; 3];
        let s = vec![0.2f32; 3];
        let mask = vec![0.0, 1.0, f32::NAN];
        composite_into(BlendMode::Multiply, &mut b, &s, 1.0, Some(&mask));
        assert_eq!(b, vec![0.5, 0.1, 0.5]);
        composite_into(BlendMode::Normal, &mut b, &s, 1.0, None);
        assert_eq!(b, vec![0.2; 3]);
    }

    #[test]
    fn names_round_trip() {
        for m in BlendMode::ALL {
            assert_eq!(m.name().parse::<BlendMode>().unwrap(), m);
            assert_eq!(m.to_string(), m.name());
        }
        assert_eq!(
            "Soft_Light".parse::<BlendMode>().unwrap(),
            BlendMode::SoftLight
        );
        assert_eq!(
            "softlight".parse::<BlendMode>().unwrap(),
            BlendMode::SoftLight
        );
        match "burn".parse::<BlendMode>() {
            Err(Error::InvalidParameter { name, message }) => {
                assert_eq!(name, "blend");
                assert!(message.contains("soft-light"), "{message}");
            }
            other => panic!("expected an error, got {other:?}"),
        }
    }
}
