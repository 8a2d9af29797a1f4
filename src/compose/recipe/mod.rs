//! Recipes: a TOML file describing a stack of relief layers and how they are composited.
//!
//! This module owns the recipe model (the public [`Recipe`]); the schema's serde types
//! (private) and their validation into the model are in `toml.rs`, the location of errors
//! ([`RecipeError`]) in `locate.rs`; the per-cell compositing is [`super::stack`]. Parameter
//! ranges are checked by the kernels' own validators ([`AoParams::validate`],
//! [`HillshadeParams::validate`]) and by [`Curve::new`](super::curve::Curve::new) /
//! [`Levels::new`](super::curve::Levels::new), so a recipe accepts exactly what the command
//! line accepts.
//!
//! The schema (every key optional unless marked *required*):
//!
//! ```toml
//! [output]                  # optional table
//! mode = "grey"             # "grey" (default) | "rgb"
//! light = [255, 255, 255]   # rgb only: colour of value 1 (default white)
//! shadow = [0, 0, 0]        # rgb only: colour of value 0 (default black)
//! curve = [[0, 0], [1, 1]]  # final tone curve, or `levels = { black, white, gamma }`, not both
//!
//! [[layer]]                 # at least one; composited in file order onto a white canvas
//! kind = "ao"               # required: "ao" | "hillshade" | "slope" | "elevation" | "constant"
//! blend = "multiply"        # a BlendMode name (default "normal")
//! opacity = 1.0             # [0, 1]
//! curve = [[0, 0], [1, 1]]  # per-layer tone curve, or `levels = {...}`, not both
//!
//! [layer.mask]              # optional: where the layer applies
//! source = "elevation"      # required: "elevation" (m) | "slope" (degrees) | "raster"
//! path = "mask.tif"         # required for "raster" only: band 1 of a raster on the DEM's grid
//!                           # (same size, geotransform and CRS)
//! from = 500.0              # source value mapped to mask 0 (required except for "raster")
//! to = 2500.0               # source value mapped to mask 1 (from > to: falling ramp)
//! invert = false
//! blur = 0.0                # Gaussian sigma of the source, cells (0 = none)
//! curve = [[0, 0], [1, 1]]  # mask tone curve, or `levels = {...}`
//! ```
//!
//! Keys per `kind` (defaults in brackets, units as on the command line):
//! - `ao`: `radius` (30 cells), `rays` (20), `aperture` (360 degrees), `azimuth` (315 degrees,
//!   where the light comes from), `step` (1 cell), `flat` (1 = off), `flat_gradient` (rise/run,
//!   default `arctan(2 flat)`), `flat_distance` (cells, default radius / 2), `falloff`
//!   (`"quadratic"` | `"none"`), `quality` (`"exact"` | `"high"` | `"balanced"` | `"fast"` |
//!   `"draft"`), `details` (1 = all detail, in `[0, 1]`);
//! - `hillshade`: `azimuth` (315), `altitude` (45 degrees), `zfactor` (1), `alg` (`"horn"` |
//!   `"zevenbergen"`), `mode` (`"single"` | `"multidirectional"` | `"combined"`);
//! - `slope`: `max_deg` (90): value `1 - min(slope / max_deg, 1)`, flat ground is white;
//! - `elevation`: `min`, `max` (metres, required, different): value
//!   `clamp((z - min) / (max - min), 0, 1)` (`min > max` makes low ground white);
//! - `constant`: `value` (required, `[0, 1]`).
//!
//! A key of another kind (say `altitude` on an AO layer) is an error, as is any unknown key.
//!
//! Errors: every [`RecipeError`] names the origin (the file), the 1-based TOML line and the
//! key. Lines come from the spans `toml` reports; for errors the parser reports (syntax, unknown
//! keys, wrong types) the table (`[[layer]] 2`, `[layer.mask] of [[layer]] 2`) is found by
//! scanning the table headers above the error, which is best effort: a key inside an inline
//! table is reported under the enclosing header. A missing required key is reported at the line
//! of its table's header.
//!
//! Units: opacities, tone values and mask values are dimensionless in `[0, 1]`; AO radius,
//! step, flat distance and mask blur are in cells; angles in degrees (azimuth 0 = north,
//! clockwise); elevations in metres; slopes in degrees.

mod locate;
mod toml;

use std::path::Path;

use super::blend::BlendMode;
use super::curve::Tone;
use super::mask::MaskSource;
use crate::kernel::shade::HillshadeParams;
use crate::kernel::{AoParams, Quality, DEFAULT_DETAILS};

pub use locate::RecipeError;

/// Largest mask blur accepted, Gaussian sigma in cells (the pipeline's halo grows with it).
pub const MAX_MASK_BLUR_CELLS: f64 = 1000.0;

// ---------------------------------------------------------------------------------------------
// Public, validated types.

/// A validated layer stack: layers composited in order onto a white canvas, then the output
/// settings.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Recipe {
    /// The layers, bottom first (at least one).
    pub layers: Vec<Layer>,
    /// Final tone and encoding.
    pub output: OutputSettings,
}

impl Default for Recipe {
    /// One AO layer with the default parameters, normal blend, grey output.
    fn default() -> Self {
        Self {
            layers: vec![Layer::default()],
            output: OutputSettings::default(),
        }
    }
}

/// One layer of the stack.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Layer {
    /// What the layer's values are.
    pub kind: LayerKind,
    /// How the layer is blended onto the canvas below.
    pub blend: BlendMode,
    /// Layer opacity in `[0, 1]`.
    pub opacity: f32,
    /// Tone mapping of the layer's values before blending.
    pub tone: Tone,
    /// Where the layer applies (per-cell opacity), if anywhere in particular.
    pub mask: Option<MaskSpec>,
}

impl Default for Layer {
    /// A default AO layer, normal blend, opaque, no tone, no mask.
    fn default() -> Self {
        Self {
            kind: LayerKind::default(),
            blend: BlendMode::Normal,
            opacity: 1.0,
            tone: Tone::Identity,
            mask: None,
        }
    }
}

/// What a layer is made of, with its parameters.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
#[non_exhaustive]
pub enum LayerKind {
    /// Ambient occlusion in `[0, 1]` (1 = open sky).
    Ao {
        /// Kernel parameters (validated).
        params: AoParams,
        /// Speed-for-accuracy preset.
        quality: Quality,
        /// Amount of terrain detail in `[0, 1]`, as `--details` (1 = all detail).
        details: f64,
    },
    /// Shaded relief in `[0, 1]`. `orientation` is north-up here; the pipeline sets it from
    /// the raster.
    Hillshade(HillshadeParams),
    /// Slope: value `1 - min(slope / max_deg, 1)`.
    Slope {
        /// Slope (degrees, in `(0, 90]`) at and above which the value is 0.
        max_deg: f64,
    },
    /// Elevation: value `clamp((z - min) / (max - min), 0, 1)`.
    Elevation {
        /// Elevation mapped to 0, metres.
        min: f64,
        /// Elevation mapped to 1, metres (different from `min`).
        max: f64,
    },
    /// The same value in `[0, 1]` everywhere (a flat tint or a paper tone).
    Constant(f32),
}

impl Default for LayerKind {
    /// AO with the default parameters, exact quality, all detail.
    fn default() -> Self {
        LayerKind::Ao {
            params: AoParams::default(),
            quality: Quality::default(),
            details: DEFAULT_DETAILS,
        }
    }
}

impl LayerKind {
    /// The recipe's name of the kind (`ao`, `hillshade`, `slope`, `elevation`, `constant`).
    pub fn name(&self) -> &'static str {
        match self {
            LayerKind::Ao { .. } => "ao",
            LayerKind::Hillshade(_) => "hillshade",
            LayerKind::Slope { .. } => "slope",
            LayerKind::Elevation { .. } => "elevation",
            LayerKind::Constant(_) => "constant",
        }
    }
}

/// A layer's mask: `tone(invert?(ramp(source)))` with the ramp `from -> 0`, `to -> 1`, clamped.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MaskSpec {
    /// What the mask is made from. A relative raster path is resolved against the recipe's
    /// directory by [`Recipe::load`] and kept as written by [`Recipe::from_toml`].
    pub source: MaskSource,
    /// Source value mapped to 0 (metres, degrees or raster units).
    pub from: f64,
    /// Source value mapped to 1 (different from `from`; `from > to` makes a falling ramp).
    pub to: f64,
    /// Whether the ramped mask is inverted (`1 - m`) before its tone.
    pub invert: bool,
    /// Gaussian sigma in cells applied to the source values before the ramp (0 = none); done
    /// by the caller, which has the halo.
    pub blur_cells: f64,
    /// Tone mapping of the mask, last.
    pub tone: Tone,
    /// Where a raster mask's `path` stands in the recipe ("recipe.toml line 12, key `path`
    /// in \[layer.mask\] of \[\[layer\]\] 2"), for errors found when the recipe is bound to
    /// a DEM (a missing file, a file on another grid).
    pub path_location: Option<String>,
}

/// How the final value in `[0, 1]` is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[non_exhaustive]
pub enum OutputMode {
    /// One band, `round(255 v)`.
    #[default]
    Grey,
    /// Three bands, linear from `shadow` (value 0) to `light` (value 1).
    Rgb {
        /// Colour of value 1.
        light: [u8; 3],
        /// Colour of value 0.
        shadow: [u8; 3],
    },
}

impl OutputMode {
    /// Bands of the encoded output: 1 for grey, 3 for RGB.
    pub fn channels(&self) -> usize {
        match self {
            OutputMode::Grey => 1,
            OutputMode::Rgb { .. } => 3,
        }
    }
}

/// The `[output]` table.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize)]
pub struct OutputSettings {
    /// Encoding.
    pub mode: OutputMode,
    /// Final tone mapping of the composited value.
    pub tone: Tone,
}

impl Recipe {
    /// Parses and validates a recipe. `origin` names the text in error messages (usually the
    /// file name); raster mask paths are kept as written.
    pub fn from_toml(text: &str, origin: &str) -> Result<Recipe, RecipeError> {
        toml::parse(text, origin)
    }

    /// Reads, parses and validates the recipe file at `path`. Relative raster mask paths are
    /// resolved against the recipe's directory.
    pub fn load(path: impl AsRef<Path>) -> Result<Recipe, RecipeError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|cause| RecipeError::Read {
            path: path.to_path_buf(),
            cause,
        })?;
        let mut recipe = Recipe::from_toml(&text, &path.display().to_string())?;
        if let Some(dir) = path.parent() {
            for layer in &mut recipe.layers {
                if let Some(MaskSpec {
                    source: MaskSource::Raster(p),
                    ..
                }) = &mut layer.mask
                {
                    if p.is_relative() {
                        *p = dir.join(&*p);
                    }
                }
            }
        }
        Ok(recipe)
    }
}
