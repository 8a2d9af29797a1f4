//! The per-block compositing of a [`Recipe`]: from each layer's kernel output (and mask
//! source) for a block's core cells to the final value per cell, and its byte encoding.
//!
//! This module owns the per-cell rules, all pure, allocation-free and on row-major slices of
//! the block's core cells (any order, as long as every slice uses the same one):
//!
//! 1. layer value from the kernel output ([`layer_value`]): AO and hillshade as they are (in
//!    `[0, 1]`), slope (degrees) as `1 - min(slope / max_deg, 1)`, elevation (metres) as
//!    `clamp((z - min) / (max - min), 0, 1)`, a constant as its value; then the layer's tone;
//! 2. mask from the mask source ([`mask_value`]): the caller reads the source (elevation in
//!    metres, slope in degrees, or the raster's values), blurs it with the mask's
//!    `blur_cells` (it has the halo; [`super::mask::gaussian_blur`]) and crops it to the core;
//!    here it is ramped (`from -> 0`, `to -> 1`, clamped), inverted if asked, then toned;
//! 3. compositing ([`composite_cells`]): the canvas starts white (1); for each layer in
//!    order `canvas = (1 - a) canvas + a B(canvas, v)` with `B` the layer's blend mode and
//!    `a = opacity x mask` (the W3C source-over of [`super::blend::composite`]); then the
//!    output tone.
//!
//! Nodata: a NaN layer value (or kernel output) makes the cell NaN, whatever the mask or the
//! opacity. A NaN mask value (e.g. nodata in a raster mask) leaves the layer out at that cell
//! (`a = 0`), as [`super::blend::composite_into`] does. Constant layers carry no nodata of
//! their own.
//!
//! Units: layer, mask and canvas values are dimensionless in `[0, 1]`; mask sources are in
//! their own units (metres, degrees, raster values).

use super::blend::composite;
use super::recipe::{LayerKind, MaskSpec, OutputMode, Recipe};

/// One layer's inputs for a block's core cells.
#[derive(Debug, Clone, Copy, Default)]
pub struct LayerData<'a> {
    /// The kernel output per cell: AO or shade in `[0, 1]`, slope in degrees, elevation in
    /// metres; NaN = nodata. Ignored for constant layers (pass `&[]`).
    pub values: &'a [f32],
    /// The mask source per cell (blurred and cropped to the core by the caller), if the
    /// layer has a mask; NaN = no mask value (the layer is left out there).
    pub mask: Option<&'a [f32]>,
}

/// A layer's value in `[0, 1]` from its kernel output `raw`, before the layer's tone. NaN
/// stays NaN (except for a constant layer, which ignores `raw`).
#[inline]
pub fn layer_value(kind: &LayerKind, raw: f32) -> f32 {
    match *kind {
        LayerKind::Ao { .. } | LayerKind::Hillshade(_) => raw,
        LayerKind::Slope { max_deg } => (1.0 - (f64::from(raw) / max_deg).clamp(0.0, 1.0)) as f32,
        LayerKind::Elevation { min, max } => {
            ((f64::from(raw) - min) / (max - min)).clamp(0.0, 1.0) as f32
        }
        LayerKind::Constant(v) => v,
    }
}

/// The mask in `[0, 1]` from its (blurred) source value: ramp, inversion, tone. NaN stays NaN.
#[inline]
pub fn mask_value(spec: &MaskSpec, source: f32) -> f32 {
    if source.is_nan() {
        return f32::NAN;
    }
    let mut m = ((f64::from(source) - spec.from) / (spec.to - spec.from)).clamp(0.0, 1.0);
    if spec.invert {
        m = 1.0 - m;
    }
    spec.tone.eval(m) as f32
}

/// Composites one layer onto `out` (the canvas), `values` giving the toned layer value per
/// cell.
fn apply_layer(
    out: &mut [f32],
    values: impl Iterator<Item = f32>,
    mode: super::blend::BlendMode,
    opacity: f32,
    mask: Option<(&MaskSpec, &[f32])>,
) {
    match mask {
        None => {
            for (c, v) in out.iter_mut().zip(values) {
                *c = composite(mode, *c, v, opacity);
            }
        }
        Some((spec, m)) => {
            for ((c, v), &s) in out.iter_mut().zip(values).zip(m) {
                let mv = mask_value(spec, s);
                let a = if mv.is_nan() { 0.0 } else { opacity * mv };
                *c = composite(mode, *c, v, a);
            }
        }
    }
}

/// The final values of a block's core cells: `layers[i]` holds the inputs of
/// `recipe.layers[i]`, `out` (one value per cell) receives the composited and output-toned
/// value in `[0, 1]`, or NaN. No allocation.
///
/// Panics (programming errors) if `layers` and `recipe.layers` differ in number, if a
/// non-constant layer's `values` or a mask's slice differ in length from `out`, or if a mask
/// slice is given for a layer without a mask or missing for one with a mask.
pub fn composite_cells(recipe: &Recipe, layers: &[LayerData<'_>], out: &mut [f32]) {
    assert_eq!(
        recipe.layers.len(),
        layers.len(),
        "one LayerData per recipe layer"
    );
    out.fill(1.0);
    for (i, (layer, data)) in recipe.layers.iter().zip(layers).enumerate() {
        let mask = match (&layer.mask, data.mask) {
            (Some(spec), Some(m)) => {
                assert_eq!(m.len(), out.len(), "mask of layer {i} has the wrong size");
                Some((spec, m))
            }
            (None, None) => None,
            (Some(_), None) => panic!("layer {i} has a mask but no mask values were given"),
            (None, Some(_)) => panic!("mask values given for layer {i}, which has no mask"),
        };
        let (mode, opacity, tone) = (layer.blend, layer.opacity, &layer.tone);
        match layer.kind {
            LayerKind::Constant(c) => {
                let v = tone.eval_f32(c);
                apply_layer(out, std::iter::repeat(v), mode, opacity, mask);
            }
            ref kind => {
                assert_eq!(
                    data.values.len(),
                    out.len(),
                    "values of layer {i} have the wrong size"
                );
                let values = data
                    .values
                    .iter()
                    .map(|&raw| tone.eval_f32(layer_value(kind, raw)));
                apply_layer(out, values, mode, opacity, mask);
            }
        }
    }
    recipe.output.tone.apply(out);
}

/// A value in `[0, 1]` as a grey byte, `round(255 v)`; clamped, NaN (nodata) gives 0.
#[inline]
pub fn encode_grey(v: f32) -> u8 {
    if v.is_nan() {
        return 0;
    }
    (255.0 * v.clamp(0.0, 1.0)).round() as u8
}

/// A value in `[0, 1]` as a colour: per channel `round(shadow + v (light - shadow))`, so 0
/// gives `shadow` and 1 gives `light`; clamped, NaN (nodata) gives black `[0, 0, 0]` (the
/// caller marks nodata in its mask or alpha band).
#[inline]
pub fn encode_rgb(v: f32, light: [u8; 3], shadow: [u8; 3]) -> [u8; 3] {
    if v.is_nan() {
        return [0; 3];
    }
    let t = v.clamp(0.0, 1.0);
    std::array::from_fn(|c| {
        let (s, l) = (f32::from(shadow[c]), f32::from(light[c]));
        (s + t * (l - s)).round().clamp(0.0, 255.0) as u8
    })
}

/// Encodes `v` with `mode` into `out`, which holds [`OutputMode::channels`] bytes.
///
/// Panics if `out` has the wrong length.
#[inline]
pub fn encode(mode: &OutputMode, v: f32, out: &mut [u8]) {
    match *mode {
        OutputMode::Grey => {
            assert_eq!(out.len(), 1, "grey output has one channel");
            out[0] = encode_grey(v);
        }
        OutputMode::Rgb { light, shadow } => {
            out.copy_from_slice(&encode_rgb(v, light, shadow));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::compose::blend::{blend, BlendMode};
    use crate::compose::curve::{Curve, Tone};
    use crate::compose::mask::MaskSource;
    use crate::compose::recipe::Layer;
    use crate::kernel::shade::HillshadeParams;

    const EPS: f32 = 1e-6;

    fn recipe(text: &str) -> Recipe {
        Recipe::from_toml(text, "test.toml").unwrap()
    }

    #[test]
    fn multiply_ao_onto_hillshade_follows_the_w3c_formula() {
        let r = recipe(
            "[[layer]]\nkind = \"hillshade\"\n[[layer]]\nkind = \"ao\"\nblend = \"multiply\"\nopacity = 0.6\n",
        );
        let hs = [0.0f32, 0.3, 0.7, 1.0, 0.5];
        let ao = [1.0f32, 0.8, 0.25, 0.0, 0.5];
        let mut out = [0.0f32; 5];
        let layers = [
            LayerData {
                values: &hs,
                mask: None,
            },
            LayerData {
                values: &ao,
                mask: None,
            },
        ];
        composite_cells(&r, &layers, &mut out);
        for i in 0..5 {
            // Normal onto white gives the hillshade; multiply at opacity a:
            // (1 - a) Cb + a Cb Cs.
            let want = 0.4 * hs[i] + 0.6 * hs[i] * ao[i];
            assert!(
                (out[i] - want).abs() < EPS,
                "cell {i}: {} vs {want}",
                out[i]
            );
            assert!((out[i] - composite(BlendMode::Multiply, hs[i], ao[i], 0.6)).abs() < EPS);
        }
        // Opaque multiply is the plain product.
        let r = recipe(
            "[[layer]]\nkind = \"hillshade\"\n[[layer]]\nkind = \"ao\"\nblend = \"multiply\"\n",
        );
        composite_cells(&r, &layers, &mut out);
        for i in 0..5 {
            assert!((out[i] - hs[i] * ao[i]).abs() < EPS);
        }
    }

    #[test]
    fn every_blend_mode_on_the_white_canvas() {
        for mode in BlendMode::ALL {
            let r = Recipe {
                layers: vec![
                    Layer {
                        kind: LayerKind::Constant(0.4),
                        ..Layer::default()
                    },
                    Layer {
                        kind: LayerKind::Hillshade(HillshadeParams::default()),
                        blend: mode,
                        opacity: 0.5,
                        ..Layer::default()
                    },
                ],
                ..Recipe::default()
            };
            let v = [0.1f32, 0.9];
            let mut out = [0.0f32; 2];
            composite_cells(
                &r,
                &[
                    LayerData::default(),
                    LayerData {
                        values: &v,
                        mask: None,
                    },
                ],
                &mut out,
            );
            for i in 0..2 {
                let want = 0.5 * 0.4 + 0.5 * blend(mode, 0.4, v[i]);
                assert!((out[i] - want).abs() < EPS, "{mode}: {} vs {want}", out[i]);
            }
        }
    }

    #[test]
    fn masks_ramp_invert_and_tone() {
        let spec = |invert, tone| MaskSpec {
            source: MaskSource::Elevation,
            from: 500.0,
            to: 2500.0,
            invert,
            blur_cells: 0.0,
            tone,
            path_location: None,
        };
        let z = [0.0f32, 500.0, 1000.0, 1500.0, 2500.0, 4000.0];
        let plain: Vec<f32> = z
            .iter()
            .map(|&s| mask_value(&spec(false, Tone::Identity), s))
            .collect();
        assert_eq!(plain, vec![0.0, 0.0, 0.25, 0.5, 1.0, 1.0]);
        let inv: Vec<f32> = z
            .iter()
            .map(|&s| mask_value(&spec(true, Tone::Identity), s))
            .collect();
        assert_eq!(inv, vec![1.0, 1.0, 0.75, 0.5, 0.0, 0.0]);
        let gamma = Curve::levels(0.0, 1.0, 0.5).unwrap();
        assert!((mask_value(&spec(false, gamma), 1500.0) - 0.25).abs() < EPS);
        // A falling ramp: from > to.
        let fall = MaskSpec {
            from: 30.0,
            to: 10.0,
            ..spec(false, Tone::Identity)
        };
        assert_eq!(mask_value(&fall, 20.0), 0.5);
        assert_eq!(mask_value(&fall, 40.0), 0.0);
        assert_eq!(mask_value(&fall, 0.0), 1.0);
        assert!(mask_value(&fall, f32::NAN).is_nan());

        // In a stack: an AO layer multiplied onto white under an inverted elevation mask.
        let r = recipe(
            "[[layer]]\nkind = \"ao\"\nblend = \"multiply\"\nopacity = 0.8\n[layer.mask]\nsource = \"elevation\"\nfrom = 500\nto = 2500\ninvert = true\n",
        );
        let ao = [0.5f32; 6];
        let mut out = [0.0f32; 6];
        composite_cells(
            &r,
            &[LayerData {
                values: &ao,
                mask: Some(&z),
            }],
            &mut out,
        );
        for i in 0..6 {
            let a = 0.8 * inv[i];
            let want = (1.0 - a) + a * 0.5;
            assert!(
                (out[i] - want).abs() < EPS,
                "cell {i}: {} vs {want}",
                out[i]
            );
        }
    }

    #[test]
    fn nan_propagates_from_layers_not_from_masks() {
        let r = recipe(
            "[[layer]]\nkind = \"hillshade\"\n[[layer]]\nkind = \"ao\"\nblend = \"multiply\"\nopacity = 0.0\n[layer.mask]\nsource = \"raster\"\npath = \"m.tif\"\n",
        );
        let hs = [0.5f32, f32::NAN, 0.5, 0.5];
        let ao = [0.5f32, 0.5, f32::NAN, 0.5];
        let m = [1.0f32, 1.0, 1.0, f32::NAN];
        let mut out = [0.0f32; 4];
        composite_cells(
            &r,
            &[
                LayerData {
                    values: &hs,
                    mask: None,
                },
                LayerData {
                    values: &ao,
                    mask: Some(&m),
                },
            ],
            &mut out,
        );
        assert_eq!(out[0], 0.5);
        assert!(out[1].is_nan());
        // NaN even though the layer's opacity is 0.
        assert!(out[2].is_nan());
        // A NaN mask leaves the layer out.
        assert_eq!(out[3], 0.5);
        assert_eq!(encode_grey(out[1]), 0);
    }

    #[test]
    fn slope_elevation_constant_and_output_tone() {
        let slope = LayerKind::Slope { max_deg: 60.0 };
        assert_eq!(layer_value(&slope, 0.0), 1.0);
        assert!((layer_value(&slope, 15.0) - 0.75).abs() < EPS);
        assert_eq!(layer_value(&slope, 75.0), 0.0);
        assert!(layer_value(&slope, f32::NAN).is_nan());
        let elev = LayerKind::Elevation {
            min: 100.0,
            max: 300.0,
        };
        assert_eq!(layer_value(&elev, 50.0), 0.0);
        assert_eq!(layer_value(&elev, 150.0), 0.25);
        assert_eq!(layer_value(&elev, 400.0), 1.0);
        let rev = LayerKind::Elevation {
            min: 300.0,
            max: 100.0,
        };
        assert_eq!(layer_value(&rev, 150.0), 0.75);
        assert_eq!(layer_value(&LayerKind::Constant(0.3), f32::NAN), 0.3);

        // Layer tone, then output tone: elevation 200 m -> 0.5 -> gamma 0.5 -> 0.25 ->
        // output levels black 0.25 -> 0.
        let r = recipe(
            "[output]\nlevels = { black = 0.25 }\n[[layer]]\nkind = \"elevation\"\nmin = 100\nmax = 300\nlevels = { gamma = 0.5 }\n",
        );
        let z = [200.0f32, 300.0];
        let mut out = [0.0f32; 2];
        composite_cells(
            &r,
            &[LayerData {
                values: &z,
                mask: None,
            }],
            &mut out,
        );
        assert!(out[0].abs() < EPS, "{}", out[0]);
        assert_eq!(out[1], 1.0);
    }

    #[test]
    fn byte_encodings() {
        let light = [250, 240, 200];
        let shadow = [10, 20, 80];
        assert_eq!(encode_rgb(0.0, light, shadow), shadow);
        assert_eq!(encode_rgb(1.0, light, shadow), light);
        assert_eq!(encode_rgb(0.5, light, shadow), [130, 130, 140]);
        assert_eq!(encode_rgb(-1.0, light, shadow), shadow);
        assert_eq!(encode_rgb(7.0, light, shadow), light);
        assert_eq!(encode_rgb(f32::NAN, light, shadow), [0, 0, 0]);
        // A light darker than the shadow (an inverted ramp) works too.
        assert_eq!(encode_rgb(0.25, [0, 0, 0], [200, 100, 40]), [150, 75, 30]);
        assert_eq!(encode_grey(0.0), 0);
        assert_eq!(encode_grey(1.0), 255);
        assert_eq!(encode_grey(0.5), 128);
        assert_eq!(encode_grey(2.0), 255);
        let mut px = [0u8; 3];
        encode(&OutputMode::Rgb { light, shadow }, 1.0, &mut px);
        assert_eq!(px, light);
        let mut g = [0u8; 1];
        encode(&OutputMode::Grey, 0.2, &mut g);
        assert_eq!(g, [51]);
    }

    #[test]
    #[should_panic(expected = "has a mask but no mask values")]
    fn missing_mask_values_panic() {
        let r = recipe(
            "[[layer]]\nkind = \"ao\"\n[layer.mask]\nsource = \"slope\"\nfrom = 0\nto = 10\n",
        );
        let v = [0.5f32];
        composite_cells(
            &r,
            &[LayerData {
                values: &v,
                mask: None,
            }],
            &mut [0.0],
        );
    }
}
