//! The recipe's TOML: the raw serde types (private, as written, with their spans) and their
//! conversion and validation into the model of [`super`]. This module owns the raw types and
//! [`parse`]; `sections` converts each table (`[output]`, `[[layer]]`, `[layer.mask]`) and
//! `table` phrases the messages about a table's keys. Spans are byte ranges of the recipe's
//! text (turned into line numbers by `locate`).

mod sections;
mod table;
#[cfg(test)]
mod tests;

use std::ops::Range;

use serde::Deserialize;
use toml::Spanned;

use super::locate::Ctx;
use super::{Recipe, RecipeError};
use crate::kernel::shade::{GradientAlg, ShadeMode};
use crate::kernel::{Falloff, NamedEnum, Quality};
use sections::{layer, output};

type S<T> = Option<Spanned<T>>;

/// A tone curve as written: points of any length, so that a point that is not `[x, y]` is an
/// error naming it (a fixed `[f64; 2]` drops a third coordinate without a word).
type RawCurve = Vec<Spanned<Vec<f64>>>;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRecipe {
    output: S<RawOutput>,
    layer: S<Vec<Spanned<RawLayer>>>,
}

#[derive(Deserialize, Clone, Copy, PartialEq)]
#[serde(rename_all = "lowercase")]
enum RawOutputMode {
    #[serde(alias = "gray")]
    Grey,
    Rgb,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawOutput {
    mode: S<RawOutputMode>,
    // As written, so that a colour that is not [r, g, b] is an error naming it (a fixed
    // `[u8; 3]` drops a fourth value without a word).
    light: S<Vec<u8>>,
    shadow: S<Vec<u8>>,
    curve: S<RawCurve>,
    levels: S<RawLevels>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawLevels {
    black: Option<f64>,
    white: Option<f64>,
    gamma: Option<f64>,
}

#[derive(Deserialize, Clone, Copy, PartialEq)]
#[serde(rename_all = "lowercase")]
enum RawKind {
    Ao,
    Hillshade,
    Slope,
    Elevation,
    Constant,
}

impl RawKind {
    fn name(self) -> &'static str {
        match self {
            RawKind::Ao => "ao",
            RawKind::Hillshade => "hillshade",
            RawKind::Slope => "slope",
            RawKind::Elevation => "elevation",
            RawKind::Constant => "constant",
        }
    }

    /// The kind-specific keys this kind takes.
    fn keys(self) -> &'static [&'static str] {
        match self {
            RawKind::Ao => &[
                "radius",
                "rays",
                "aperture",
                "azimuth",
                "step",
                "flat",
                "flat_gradient",
                "flat_distance",
                "falloff",
                "quality",
                "details",
            ],
            RawKind::Hillshade => &["azimuth", "altitude", "zfactor", "alg", "mode"],
            RawKind::Slope => &["max_deg"],
            RawKind::Elevation => &["min", "max"],
            RawKind::Constant => &["value"],
        }
    }
}

/// A library enum written by name (`falloff = "none"`): parsed by the type's own `FromStr`,
/// so a recipe takes exactly the names (and aliases) the library defines.
#[derive(Clone, Copy)]
struct Named<T>(T);

impl<'de, T: NamedEnum> Deserialize<'de> for Named<T> {
    /// Read as serde reads a unit-variant enum (a quoted name; a table's key is the name), so
    /// that the parser's messages stay those of an enum.
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Visit<T>(std::marker::PhantomData<T>);
        impl<'de, T: NamedEnum> serde::de::Visitor<'de> for Visit<T> {
            type Value = Named<T>;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                write!(f, "one of {}", T::ACCEPTED.join(", "))
            }
            fn visit_enum<A: serde::de::EnumAccess<'de>>(
                self,
                data: A,
            ) -> Result<Self::Value, A::Error> {
                use serde::de::{Error as _, VariantAccess as _};
                let (name, rest): (String, _) = data.variant()?;
                let Ok(value) = name.parse::<T>() else {
                    return Err(A::Error::custom(unknown_variant(
                        &name,
                        T::NAMES,
                        T::ACCEPTED,
                    )));
                };
                rest.unit_variant()?;
                Ok(Named(value))
            }
        }
        d.deserialize_enum("name", T::ACCEPTED, Visit(std::marker::PhantomData))
    }
}

/// serde's message for an unknown variant, with the accepted names listed as its derive lists
/// them (in order, or all sorted when there are aliases), so the messages stay those of the
/// derived enums they replace.
fn unknown_variant(name: &str, names: &[&str], accepted: &[&str]) -> String {
    let mut list: Vec<&str> = accepted.to_vec();
    if accepted.len() > names.len() {
        list.sort_unstable();
    }
    let quoted: Vec<String> = list.iter().map(|n| format!("`{n}`")).collect();
    match quoted.as_slice() {
        [] => format!("unknown variant `{name}`, there are no variants"),
        [one] => format!("unknown variant `{name}`, expected {one}"),
        [a, b] => format!("unknown variant `{name}`, expected {a} or {b}"),
        many => format!(
            "unknown variant `{name}`, expected one of {}",
            many.join(", ")
        ),
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawLayer {
    kind: S<RawKind>,
    blend: S<String>,
    opacity: S<f64>,
    curve: S<RawCurve>,
    levels: S<RawLevels>,
    mask: S<RawMask>,
    // ao
    radius: S<f64>,
    rays: S<usize>,
    aperture: S<f64>,
    azimuth: S<f64>,
    step: S<f64>,
    flat: S<f64>,
    flat_gradient: S<f64>,
    flat_distance: S<f64>,
    falloff: S<Named<Falloff>>,
    quality: S<Named<Quality>>,
    details: S<f64>,
    // hillshade
    altitude: S<f64>,
    zfactor: S<f64>,
    alg: S<Named<GradientAlg>>,
    mode: S<Named<ShadeMode>>,
    // slope
    max_deg: S<f64>,
    // elevation
    min: S<f64>,
    max: S<f64>,
    // constant
    value: S<f64>,
}

impl RawLayer {
    /// Spans of the kind-specific keys that are present.
    fn specific_keys(&self) -> Vec<(&'static str, Range<usize>)> {
        let all = [
            ("radius", sp(&self.radius)),
            ("rays", sp(&self.rays)),
            ("aperture", sp(&self.aperture)),
            ("azimuth", sp(&self.azimuth)),
            ("step", sp(&self.step)),
            ("flat", sp(&self.flat)),
            ("flat_gradient", sp(&self.flat_gradient)),
            ("flat_distance", sp(&self.flat_distance)),
            ("falloff", sp(&self.falloff)),
            ("quality", sp(&self.quality)),
            ("details", sp(&self.details)),
            ("altitude", sp(&self.altitude)),
            ("zfactor", sp(&self.zfactor)),
            ("alg", sp(&self.alg)),
            ("mode", sp(&self.mode)),
            ("max_deg", sp(&self.max_deg)),
            ("min", sp(&self.min)),
            ("max", sp(&self.max)),
            ("value", sp(&self.value)),
        ];
        all.into_iter()
            .filter_map(|(k, s)| s.map(|s| (k, s)))
            .collect()
    }
}

#[derive(Deserialize, Clone, Copy, PartialEq)]
#[serde(rename_all = "lowercase")]
enum RawMaskSource {
    Elevation,
    Slope,
    Raster,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMask {
    source: S<RawMaskSource>,
    path: S<String>,
    from: S<f64>,
    to: S<f64>,
    invert: S<bool>,
    blur: S<f64>,
    curve: S<RawCurve>,
    levels: S<RawLevels>,
}

fn sp<T>(v: &S<T>) -> Option<Range<usize>> {
    v.as_ref().map(Spanned::span)
}

fn val<T: Copy>(v: &S<T>) -> Option<T> {
    v.as_ref().map(|s| *s.get_ref())
}

/// Parses and validates a recipe: the body of [`Recipe::from_toml`].
pub(super) fn parse(text: &str, origin: &str) -> Result<Recipe, RecipeError> {
    let ctx = Ctx { text, origin };
    let raw: RawRecipe = toml::from_str(text).map_err(|e| ctx.syntax(&e))?;
    let output = output(&ctx, raw.output)?;
    let (span, layers) = match raw.layer {
        Some(l) => {
            let span = l.span();
            (Some(span), l.into_inner())
        }
        None => (None, Vec::new()),
    };
    if layers.is_empty() {
        return Err(ctx.invalid(
            span,
            "layer",
            "no [[layer]] table; a recipe needs at least one layer".to_string(),
        ));
    }
    let layers = layers
        .into_iter()
        .enumerate()
        .map(|(i, l)| layer(&ctx, i + 1, l))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Recipe { layers, output })
}
