//! Tests of the recipe's TOML: what it accepts (every key, the defaults, the example
//! recipes, loading files) here, what it refuses and how the messages say it in `refusals`.

mod refusals;

use std::path::{Path, PathBuf};

use super::*;
use crate::compose::blend::BlendMode;
use crate::compose::curve::{Curve, Tone};
use crate::compose::mask::MaskSource;
use crate::compose::recipe::{LayerKind, OutputMode};
use crate::error::Error;
use crate::kernel::shade::HillshadeParams;
use crate::kernel::AoParams;

fn parse(text: &str) -> Result<Recipe, RecipeError> {
    Recipe::from_toml(text, "recipe.toml")
}

/// Parses `text`, expecting an error whose message has `line N` and every one of `words`.
fn fails(text: &str, line: usize, words: &[&str]) -> RecipeError {
    let e = match parse(text) {
        Ok(r) => panic!("expected an error, got {r:?}"),
        Err(e) => e,
    };
    let m = e.to_string();
    assert!(
        m.starts_with(&format!("recipe.toml line {line}: ")),
        "wrong line: {m}"
    );
    assert_eq!(e.line(), Some(line), "{m}");
    for w in words {
        assert!(m.contains(w), "{m:?} does not contain {w:?}");
    }
    assert!(!m.contains('\n'), "{m}");
    e
}

/// A recipe of a hillshade layer and an AO layer (header on line 4) with `keys` from
/// line 6 on.
fn after_a_hillshade_layer(keys: &str) -> String {
    format!("[[layer]]\nkind = \"hillshade\"\n\n[[layer]]\nkind = \"ao\"\n{keys}")
}

/// [`fails`], and the error names `key`.
fn fails_at_key(key: &str, text: &str, line: usize, words: &[&str]) -> RecipeError {
    let e = fails(text, line, words);
    assert_eq!(e.key(), Some(key));
    e
}

const EVERY_KEY: &str = r#"
[output]
mode = "rgb"
light = [250, 245, 230]
shadow = [20, 30, 60]
levels = { black = 0.05, white = 0.95, gamma = 1.2 }

[[layer]]
kind = "hillshade"
blend = "normal"
opacity = 0.9
azimuth = 300
altitude = 40
zfactor = 2.5
alg = "zevenbergen"
mode = "combined"
levels = { black = 0.1, white = 1.0, gamma = 0.8 }

[[layer]]
kind = "ao"
blend = "multiply"
opacity = 0.75
curve = [[0.0, 0.1], [0.5, 0.6], [1.0, 1.0]]
radius = 40
rays = 32
aperture = 135
azimuth = 315
step = 0.5
flat = 3
flat_gradient = 1.2
flat_distance = 15
falloff = "none"
quality = "balanced"
details = 0.5

[layer.mask]
source = "raster"
path = "masks/valleys.tif"
from = 0.2
to = 0.8
invert = true
blur = 2.5
curve = [[0, 0], [0.5, 0.3], [1, 1]]

[[layer]]
kind = "slope"
blend = "soft-light"
max_deg = 60

[layer.mask]
source = "elevation"
from = 2500.0
to = 500.0
levels = { gamma = 2.0 }

[[layer]]
kind = "elevation"
blend = "screen"
min = -10.5
max = 3000

[[layer]]
kind = "constant"
blend = "overlay"
value = 0.6

[layer.mask]
source = "slope"
from = 5
to = 30
"#;

#[test]
fn every_key_parses() {
    let r = parse(EVERY_KEY).unwrap();
    assert_eq!(
        r.output.mode,
        OutputMode::Rgb {
            light: [250, 245, 230],
            shadow: [20, 30, 60]
        }
    );
    assert_eq!(r.output.mode.channels(), 3);
    assert_eq!(r.output.tone, Curve::levels(0.05, 0.95, 1.2).unwrap());
    assert_eq!(r.layers.len(), 5);

    let hs = &r.layers[0];
    assert_eq!(hs.blend, BlendMode::Normal);
    assert_eq!(hs.opacity, 0.9);
    assert_eq!(hs.tone, Curve::levels(0.1, 1.0, 0.8).unwrap());
    assert_eq!(
        hs.kind,
        LayerKind::Hillshade(HillshadeParams {
            azimuth_deg: 300.0,
            altitude_deg: 40.0,
            zfactor: 2.5,
            alg: GradientAlg::ZevenbergenThorne,
            mode: ShadeMode::Combined,
            ..Default::default()
        })
    );
    assert!(hs.mask.is_none());

    let ao = &r.layers[1];
    assert_eq!(ao.blend, BlendMode::Multiply);
    assert_eq!(ao.opacity, 0.75);
    assert_eq!(
        ao.tone,
        Tone::Curve(Curve::new(&[(0.0, 0.1), (0.5, 0.6), (1.0, 1.0)]).unwrap())
    );
    assert_eq!(
        ao.kind,
        LayerKind::Ao {
            params: AoParams {
                radius_cells: 40.0,
                rays: 32,
                aperture_deg: 135.0,
                azimuth_deg: 315.0,
                step_cells: 0.5,
                flat: 3.0,
                flat_gradient: Some(1.2),
                flat_distance_cells: Some(15.0),
                falloff: Falloff::None,
            },
            quality: Quality::Balanced,
            details: 0.5,
        }
    );
    let m = ao.mask.as_ref().unwrap();
    assert_eq!(
        m.source,
        MaskSource::Raster(PathBuf::from("masks/valleys.tif"))
    );
    assert_eq!(
        (m.from, m.to, m.invert, m.blur_cells),
        (0.2, 0.8, true, 2.5)
    );
    assert_eq!(
        m.tone,
        Tone::Curve(Curve::new(&[(0.0, 0.0), (0.5, 0.3), (1.0, 1.0)]).unwrap())
    );

    let slope = &r.layers[2];
    assert_eq!(slope.kind, LayerKind::Slope { max_deg: 60.0 });
    assert_eq!(slope.blend, BlendMode::SoftLight);
    let m = slope.mask.as_ref().unwrap();
    assert_eq!(m.source, MaskSource::Elevation);
    assert_eq!(
        (m.from, m.to, m.invert, m.blur_cells),
        (2500.0, 500.0, false, 0.0)
    );
    assert_eq!(m.tone, Curve::levels(0.0, 1.0, 2.0).unwrap());

    assert_eq!(
        r.layers[3].kind,
        LayerKind::Elevation {
            min: -10.5,
            max: 3000.0
        }
    );
    assert_eq!(r.layers[3].blend, BlendMode::Screen);
    assert_eq!(r.layers[4].kind, LayerKind::Constant(0.6));
    assert_eq!(
        r.layers[4].mask.as_ref().unwrap().source,
        MaskSource::SlopeDeg
    );
}

#[test]
fn defaults() {
    let r = parse("[[layer]]\nkind = \"ao\"\n").unwrap();
    assert_eq!(r, Recipe::default());
    assert_eq!(r.output.mode.channels(), 1);
    // An identity curve is the identity tone.
    let r = parse("[[layer]]\nkind = \"ao\"\ncurve = [[0, 0], [1, 1]]\n").unwrap();
    assert_eq!(r.layers[0].tone, Tone::Identity);
    let r = parse("[output]\nmode = \"rgb\"\n[[layer]]\nkind = \"slope\"\n").unwrap();
    assert_eq!(
        r.output.mode,
        OutputMode::Rgb {
            light: [255; 3],
            shadow: [0; 3]
        }
    );
    assert_eq!(r.layers[0].kind, LayerKind::Slope { max_deg: 90.0 });
    let r = parse("[[layer]]\nkind = \"hillshade\"\n").unwrap();
    assert_eq!(
        r.layers[0].kind,
        LayerKind::Hillshade(HillshadeParams::default())
    );
    // Raster masks default to their stored values in [0, 1].
    let r =
        parse("[[layer]]\nkind = \"ao\"\n[layer.mask]\nsource = \"raster\"\npath = \"m.tif\"\n")
            .unwrap();
    let m = r.layers[0].mask.as_ref().unwrap();
    assert_eq!((m.from, m.to), (0.0, 1.0));
}

#[test]
fn converts_to_the_crate_error_and_loads_files() {
    let e: Error = parse("[[layer]]\nkind = \"ao\"\nopacity = 2\n")
        .unwrap_err()
        .into();
    match &e {
        Error::Recipe(r) => {
            assert_eq!((r.line(), r.key()), (Some(3), Some("opacity")));
            assert_eq!(e.to_string(), "invalid parameter --recipe");
            let source = std::error::Error::source(&e).map(|s| s.to_string());
            assert!(
                source
                    .as_deref()
                    .is_some_and(|s| s.starts_with("recipe.toml line 3: ")),
                "{source:?}"
            );
        }
        other => panic!("{other:?}"),
    }

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("r.toml");
    std::fs::write(
        &path,
        "[[layer]]\nkind = \"ao\"\n[layer.mask]\nsource = \"raster\"\npath = \"m.tif\"\n",
    )
    .unwrap();
    let r = Recipe::load(&path).unwrap();
    assert_eq!(
        r.layers[0].mask.as_ref().unwrap().source,
        MaskSource::Raster(dir.path().join("m.tif"))
    );
    std::fs::write(&path, "[[layer]]\nkind = \"ao\"\nradius = 0\n").unwrap();
    let m = Recipe::load(&path).unwrap_err().to_string();
    assert!(
        m.starts_with(&format!("{} line 3: ", path.display())),
        "{m}"
    );
    let missing = dir.path().join("none.toml");
    let e: Error = Recipe::load(&missing).unwrap_err().into();
    assert!(matches!(e, Error::Io { .. }), "{e:?}");
}

#[test]
fn example_recipes_parse() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples");
    let plain = Recipe::load(dir.join("plain-ao.toml")).unwrap();
    assert_eq!(plain, Recipe::default());

    let fig5 = Recipe::load(dir.join("figure5.toml")).unwrap();
    assert_eq!(fig5.layers.len(), 2);
    assert!(matches!(fig5.layers[0].kind, LayerKind::Hillshade(_)));
    assert_eq!(fig5.layers[0].blend, BlendMode::Normal);
    match &fig5.layers[1].kind {
        LayerKind::Ao { params, .. } => {
            assert_eq!(params.aperture_deg, 135.0);
            assert_eq!(params.azimuth_deg, 315.0);
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(fig5.layers[1].blend, BlendMode::Multiply);
    // The output curve lifts the mid-tones.
    assert!(fig5.output.tone.eval(0.5) > 0.55);

    let valleys = Recipe::load(dir.join("flat-valleys.toml")).unwrap();
    assert_eq!(valleys.layers.len(), 2);
    match &valleys.layers[0].kind {
        LayerKind::Hillshade(p) => assert_eq!(p.mode, ShadeMode::Multidirectional),
        other => panic!("{other:?}"),
    }
    let ao = &valleys.layers[1];
    assert_eq!(ao.blend, BlendMode::Multiply);
    match &ao.kind {
        LayerKind::Ao { params, .. } => assert_eq!(params.flat, 3.0),
        other => panic!("{other:?}"),
    }
    let m = ao.mask.as_ref().unwrap();
    assert_eq!(m.source, MaskSource::Elevation);
    assert!(m.from < m.to, "high terrain must get the full AO");
}
