//! The recipe's TOML: the raw serde types (private, as written, with their spans) and their
//! conversion and validation into the model of [`super`].

use std::ops::Range;
use std::path::PathBuf;

use serde::Deserialize;
use toml::Spanned;

use super::locate::Ctx;
use super::{
    Layer, LayerKind, MaskSpec, OutputMode, OutputSettings, Recipe, RecipeError,
    MAX_MASK_BLUR_CELLS,
};
use crate::compose::blend::BlendMode;
use crate::compose::curve::{Curve, CurveError, Levels, Tone};
use crate::compose::mask::MaskSource;
use crate::error::Error;
use crate::kernel::shade::{GradientAlg, HillshadeParams, ShadeMode};
use crate::kernel::{validate_details, AoParams, Falloff, NamedEnum, Quality, DEFAULT_DETAILS};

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

/// One table of the recipe being validated: the context, the table's name as messages say it
/// (`[[layer]] 2`) and its header's span (where a missing key is reported). Every message about
/// a key has the form "`key` in TABLE: what" (or "missing key `key` in TABLE: why") and is built
/// here.
struct Table<'a> {
    ctx: &'a Ctx<'a>,
    section: String,
    header: Range<usize>,
}

impl<'a> Table<'a> {
    /// The table `raw` named `section` in messages, and its value.
    fn of<T>(ctx: &'a Ctx<'a>, section: String, raw: Spanned<T>) -> (Self, T) {
        let header = raw.span();
        let t = Table {
            ctx,
            section,
            header,
        };
        (t, raw.into_inner())
    }

    /// An error at `span` about `key`: "`key` in TABLE: what".
    fn at(&self, span: Range<usize>, key: &str, what: impl std::fmt::Display) -> RecipeError {
        let section = &self.section;
        self.said(span, key, format!("`{key}` in {section}: {what}"))
    }

    /// An error at `span` about `key` with the whole message given.
    fn said(&self, span: Range<usize>, key: &str, message: String) -> RecipeError {
        self.ctx.invalid(Some(span), key, message)
    }

    /// A required key that is absent, reported at the table's header.
    fn missing(&self, key: &str, why: &str) -> RecipeError {
        let section = &self.section;
        self.said(
            self.header.clone(),
            key,
            format!("missing key `{key}` in {section}: {why}"),
        )
    }

    /// A key that only applies when `condition` holds (for example `mode = "rgb"`).
    fn only_with<T>(&self, key: &str, v: &S<T>, condition: &str) -> Result<(), RecipeError> {
        match sp(v) {
            Some(span) => {
                let section = &self.section;
                Err(self.said(
                    span,
                    key,
                    format!("`{key}` in {section} applies only to {condition}"),
                ))
            }
            None => Ok(()),
        }
    }

    fn in_range(&self, v: &Spanned<f64>, key: &str, lo: f64, hi: f64) -> Result<f64, RecipeError> {
        let x = *v.get_ref();
        if x.is_finite() && (lo..=hi).contains(&x) {
            Ok(x)
        } else {
            Err(self.at(v.span(), key, format!("{x} is outside [{lo}, {hi}]")))
        }
    }

    fn finite(&self, v: &Spanned<f64>, key: &str) -> Result<f64, RecipeError> {
        let x = *v.get_ref();
        if x.is_finite() {
            Ok(x)
        } else {
            Err(self.at(v.span(), key, format!("{x} is not a finite number")))
        }
    }

    /// A finite number that is required unless there is a `default`.
    fn required(
        &self,
        v: &S<f64>,
        key: &str,
        default: Option<f64>,
        why: &str,
    ) -> Result<f64, RecipeError> {
        match v {
            Some(v) => self.finite(v, key),
            None => default.ok_or_else(|| self.missing(key, why)),
        }
    }

    /// The tone of the table from its `curve` or `levels` key (at most one of them).
    fn tone(
        &self,
        curve: Option<Spanned<RawCurve>>,
        levels: Option<Spanned<RawLevels>>,
    ) -> Result<Tone, RecipeError> {
        let section = &self.section;
        match (curve, levels) {
            (Some(c), Some(l)) => {
                let (key, span) = if l.span().start > c.span().start {
                    ("levels", l.span())
                } else {
                    ("curve", c.span())
                };
                Err(self.said(
                    span,
                    key,
                    format!("`curve` and `levels` both given in {section}; use one of them"),
                ))
            }
            (Some(c), None) => {
                let mut points = Vec::with_capacity(c.get_ref().len());
                for (index, p) in c.get_ref().iter().enumerate() {
                    match p.get_ref().as_slice() {
                        &[x, y] => points.push((x, y)),
                        coords => {
                            let n = coords.len();
                            let list: Vec<String> = coords.iter().map(f64::to_string).collect();
                            return Err(self.at(
                                p.span(),
                                "curve",
                                format!(
                                    "point {index} has {n} coordinate{} ({}); a point is [x, y]",
                                    if n == 1 { "" } else { "s" },
                                    list.join(", ")
                                ),
                            ));
                        }
                    }
                }
                match Curve::new(&points) {
                    Ok(curve) if curve == Curve::identity() => Ok(Tone::Identity),
                    Ok(curve) => Ok(Tone::Curve(curve)),
                    Err(e) => Err(self.at(c.span(), "curve", e)),
                }
            }
            (None, Some(l)) => {
                let span = l.span();
                let l = l.into_inner();
                let d = Levels::default();
                let built = Levels::new(
                    l.black.unwrap_or(d.black),
                    l.white.unwrap_or(d.white),
                    l.gamma.unwrap_or(d.gamma),
                );
                built.map(Tone::Levels).map_err(|e| {
                    let what = match e {
                        CurveError::Levels { message } => message,
                        other => other.to_string(),
                    };
                    self.at(span, "levels", what)
                })
            }
            (None, None) => Ok(Tone::Identity),
        }
    }

    /// Maps a kernel validator's error (which names a command-line flag) to the recipe key.
    fn param_error(&self, e: Error, keys: &[(&'static str, Range<usize>)]) -> RecipeError {
        match e {
            Error::InvalidParameter { name, message } => {
                let key = name.replace('-', "_");
                let span = keys
                    .iter()
                    .find(|(k, _)| *k == key)
                    .map_or_else(|| self.header.clone(), |(_, s)| s.clone());
                self.at(span, &key, message)
            }
            other => self.said(
                self.header.clone(),
                "kind",
                format!("{}: {other}", self.section),
            ),
        }
    }
}

fn output(ctx: &Ctx<'_>, raw: Option<Spanned<RawOutput>>) -> Result<OutputSettings, RecipeError> {
    let Some(raw) = raw else {
        return Ok(OutputSettings::default());
    };
    let (t, raw) = Table::of(ctx, "[output]".to_string(), raw);
    let rgb = val(&raw.mode) == Some(RawOutputMode::Rgb);
    if !rgb {
        t.only_with("light", &raw.light, "mode = \"rgb\"")?;
        t.only_with("shadow", &raw.shadow, "mode = \"rgb\"")?;
    }
    let colour = |key: &str, raw: &S<Vec<u8>>, default: [u8; 3]| match raw {
        None => Ok(default),
        Some(c) => match c.get_ref().as_slice() {
            &[r, g, b] => Ok([r, g, b]),
            values => Err(t.said(
                c.span(),
                key,
                format!(
                    "`{key}` in {} has {} values {values:?}; a colour is [r, g, b]",
                    t.section,
                    values.len()
                ),
            )),
        },
    };
    let mode = if rgb {
        OutputMode::Rgb {
            light: colour("light", &raw.light, [255, 255, 255])?,
            shadow: colour("shadow", &raw.shadow, [0, 0, 0])?,
        }
    } else {
        OutputMode::Grey
    };
    let tone = t.tone(raw.curve, raw.levels)?;
    Ok(OutputSettings { mode, tone })
}

fn mask(ctx: &Ctx<'_>, index: usize, raw: Spanned<RawMask>) -> Result<MaskSpec, RecipeError> {
    let (t, raw) = Table::of(ctx, format!("[layer.mask] of [[layer]] {index}"), raw);
    let section = &t.section;
    let Some(kind) = val(&raw.source) else {
        return Err(t.missing("source", "expected \"elevation\", \"slope\" or \"raster\""));
    };
    let mut path_location = None;
    let source = match kind {
        RawMaskSource::Elevation | RawMaskSource::Slope => {
            t.only_with("path", &raw.path, "source = \"raster\"")?;
            if kind == RawMaskSource::Elevation {
                MaskSource::Elevation
            } else {
                MaskSource::SlopeDeg
            }
        }
        RawMaskSource::Raster => match &raw.path {
            Some(p) if !p.get_ref().trim().is_empty() => {
                path_location = Some(format!(
                    "{} line {}, key `path` in {section}",
                    ctx.origin,
                    ctx.line_of(p.span().start)
                ));
                MaskSource::Raster(PathBuf::from(p.get_ref()))
            }
            Some(p) => {
                return Err(t.said(p.span(), "path", format!("`path` in {section} is empty")))
            }
            None => {
                return Err(t.missing(
                    "path",
                    "source = \"raster\" needs `path = \"file.tif\"` (a raster on the DEM's grid, band 1)",
                ))
            }
        },
    };
    // Raster masks default to their values as stored in [0, 1].
    let default = |v: f64| (kind == RawMaskSource::Raster).then_some(v);
    let why = "the source value mapped to mask 0 (`from`) and to 1 (`to`) are required";
    let from = t.required(&raw.from, "from", default(0.0), why)?;
    let to = t.required(&raw.to, "to", default(1.0), why)?;
    if from == to {
        let span = sp(&raw.to)
            .or_else(|| sp(&raw.from))
            .unwrap_or_else(|| t.header.clone());
        return Err(t.said(
            span,
            "to",
            format!(
                "`from` and `to` in {section} are both {from}; the ramp needs two different values"
            ),
        ));
    }
    let blur_cells = match &raw.blur {
        Some(v) => t.in_range(v, "blur", 0.0, MAX_MASK_BLUR_CELLS)?,
        None => 0.0,
    };
    let invert = val(&raw.invert).unwrap_or(false);
    let tone = t.tone(raw.curve, raw.levels)?;
    Ok(MaskSpec {
        source,
        path_location,
        from,
        to,
        invert,
        blur_cells,
        tone,
    })
}

fn layer(ctx: &Ctx<'_>, index: usize, raw: Spanned<RawLayer>) -> Result<Layer, RecipeError> {
    let (t, raw) = Table::of(ctx, format!("[[layer]] {index}"), raw);
    let section = &t.section;
    let Some(kind) = val(&raw.kind) else {
        return Err(t.missing(
            "kind",
            "expected one of \"ao\", \"hillshade\", \"slope\", \"elevation\", \"constant\"",
        ));
    };
    let keys = raw.specific_keys();
    let allowed = kind.keys();
    for (key, span) in &keys {
        if !allowed.contains(key) {
            let list = allowed
                .iter()
                .map(|k| format!("`{k}`"))
                .collect::<Vec<_>>()
                .join(", ");
            return Err(t.said(
                span.clone(),
                key,
                format!(
                    "key `{key}` in {section} does not apply to kind = \"{}\" (it takes {list})",
                    kind.name()
                ),
            ));
        }
    }

    let layer_kind = match kind {
        RawKind::Ao => {
            let d = AoParams::default();
            let params = AoParams {
                radius_cells: val(&raw.radius).unwrap_or(d.radius_cells),
                rays: val(&raw.rays).unwrap_or(d.rays),
                aperture_deg: val(&raw.aperture).unwrap_or(d.aperture_deg),
                azimuth_deg: val(&raw.azimuth).unwrap_or(d.azimuth_deg),
                step_cells: val(&raw.step).unwrap_or(d.step_cells),
                flat: val(&raw.flat).unwrap_or(d.flat),
                flat_gradient: val(&raw.flat_gradient),
                flat_distance_cells: val(&raw.flat_distance),
                falloff: val(&raw.falloff).map_or(d.falloff, |n| n.0),
            };
            params.validate().map_err(|e| t.param_error(e, &keys))?;
            let quality = val(&raw.quality).map_or(Quality::default(), |n| n.0);
            let details = val(&raw.details).unwrap_or(DEFAULT_DETAILS);
            validate_details(details).map_err(|e| t.param_error(e, &keys))?;
            LayerKind::Ao {
                params,
                quality,
                details,
            }
        }
        RawKind::Hillshade => {
            let d = HillshadeParams::default();
            let params = HillshadeParams {
                azimuth_deg: val(&raw.azimuth).unwrap_or(d.azimuth_deg),
                altitude_deg: val(&raw.altitude).unwrap_or(d.altitude_deg),
                zfactor: val(&raw.zfactor).unwrap_or(d.zfactor),
                alg: val(&raw.alg).map_or(d.alg, |n| n.0),
                mode: val(&raw.mode).map_or(d.mode, |n| n.0),
                orientation: d.orientation,
            };
            params.validate().map_err(|e| t.param_error(e, &keys))?;
            LayerKind::Hillshade(params)
        }
        RawKind::Slope => {
            let max_deg = match &raw.max_deg {
                Some(v) => {
                    let x = t.in_range(v, "max_deg", 0.0, 90.0)?;
                    if x == 0.0 {
                        return Err(t.at(
                            v.span(),
                            "max_deg",
                            format!("{x}; it must be > 0 degrees"),
                        ));
                    }
                    x
                }
                None => 90.0,
            };
            LayerKind::Slope { max_deg }
        }
        RawKind::Elevation => {
            let why = "kind = \"elevation\" needs `min` and `max` (metres mapped to 0 and 1)";
            let min = t.required(&raw.min, "min", None, why)?;
            let max = t.required(&raw.max, "max", None, why)?;
            if min == max {
                return Err(ctx.invalid(
                    sp(&raw.max),
                    "max",
                    format!("`min` and `max` in {section} are both {min} m; they must differ"),
                ));
            }
            LayerKind::Elevation { min, max }
        }
        RawKind::Constant => match &raw.value {
            Some(v) => LayerKind::Constant(t.in_range(v, "value", 0.0, 1.0)? as f32),
            None => return Err(t.missing("value", "kind = \"constant\" needs `value` in [0, 1]")),
        },
    };

    let blend = match &raw.blend {
        None => BlendMode::Normal,
        Some(s) => s.get_ref().parse::<BlendMode>().map_err(|e| {
            let what = match e {
                Error::InvalidParameter { message, .. } => message,
                other => other.to_string(),
            };
            t.at(s.span(), "blend", what)
        })?,
    };
    let opacity = match &raw.opacity {
        Some(v) => t.in_range(v, "opacity", 0.0, 1.0)? as f32,
        None => 1.0,
    };
    let tone = t.tone(raw.curve, raw.levels)?;
    let mask = raw.mask.map(|m| mask(ctx, index, m)).transpose()?;
    Ok(Layer {
        kind: layer_kind,
        blend,
        opacity,
        tone,
        mask,
    })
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

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;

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
        let r = parse(
            "[[layer]]\nkind = \"ao\"\n[layer.mask]\nsource = \"raster\"\npath = \"m.tif\"\n",
        )
        .unwrap();
        let m = r.layers[0].mask.as_ref().unwrap();
        assert_eq!((m.from, m.to), (0.0, 1.0));
    }

    #[test]
    fn unknown_keys_name_line_key_and_layer() {
        let text = &after_a_hillshade_layer("blend = \"multiply\"\nopactiy = 0.5\n");
        let e = fails_at_key(
            "opactiy",
            text,
            7,
            &[
                "unknown key `opactiy` in [[layer]] 2",
                "expected one of",
                "`opacity`",
            ],
        );
        assert!(matches!(e, RecipeError::Syntax { .. }));

        fails(
            "[[layer]]\nkind = \"ao\"\n[layer.mask]\nsource = \"slope\"\nform = 3\n",
            5,
            &["unknown key `form` in [layer.mask] of [[layer]] 1"],
        );
        fails(
            "[output]\nmod = \"rgb\"\n[[layer]]\nkind = \"ao\"\n",
            2,
            &["unknown key `mod` in [output]"],
        );
        fails(
            "title = \"x\"\n[[layer]]\nkind = \"ao\"\n",
            1,
            &["unknown key `title` in the top level"],
        );
        // A multi-line curve above does not confuse the header scan.
        fails(
            "[[layer]]\nkind = \"ao\"\ncurve = [\n  [0, 0],\n  [1, 1]]\n\n[[layer]]\nkind = \"slope\"\nmaxdeg = 3\n",
            9,
            &["unknown key `maxdeg` in [[layer]] 2"],
        );
    }

    #[test]
    fn wrong_types_and_names() {
        fails(
            "[[layer]]\nkind = 3\n",
            2,
            &["key `kind` in [[layer]] 1", "expected a quoted name"],
        );
        fails(
            "[[layer]]\nkind = \"occlusion\"\n",
            2,
            &[
                "key `kind` in [[layer]] 1",
                "unknown value `occlusion`",
                "`hillshade`",
            ],
        );
        fails(
            "[[layer]]\nkind = \"ao\"\nfalloff = \"cubic\"\n",
            3,
            &["key `falloff` in [[layer]] 1", "`quadratic`"],
        );
        fails("[[layer]]\nkind = \"ao\"\nrays = -3\n", 3, &["key `rays`"]);
        fails(
            "[output]\nmode = \"rgb\"\nlight = [255, 300, 0]\n[[layer]]\nkind = \"ao\"\n",
            3,
            &["key `light` in [output]"],
        );
        fails(
            "[[layer]]\nkind = \"ao\"\ncurve = [\n  [0, 0],\n  [1, \"x\"]]\n",
            5,
            &["key `curve` in [[layer]] 1"],
        );
        fails(
            "[[layer]]\nkind = \"ao\"\nblend = \"burn\"\n",
            3,
            &["`blend` in [[layer]] 1", "unknown blend mode", "soft-light"],
        );
        // Non-ASCII text before the error.
        fails(
            "# Höhenrelief, Zürich\n[[layer]]\nkind = \"ao\"\nnote = \"é\"\n",
            4,
            &["unknown key `note` in [[layer]] 1"],
        );
        // TOML syntax errors keep the parser's message.
        fails("[[layer]]\nkind = \"ao\n", 2, &["[[layer]] 1"]);
    }

    /// The library's enums read by name give the messages of the serde enums they replaced:
    /// names in order, or every name and alias sorted.
    #[test]
    fn library_enum_names_keep_the_messages_of_an_enum() {
        let cases = [
            (
                "kind = \"ao\"\nquality = \"Exact\"",
                "key `quality` in [[layer]] 1: unknown value `Exact`, expected one of `exact`, `high`, `balanced`, `fast`, `draft`",
            ),
            (
                "kind = \"ao\"\nfalloff = \"off\"",
                "key `falloff` in [[layer]] 1: unknown value `off`, expected `quadratic` or `none`",
            ),
            (
                "kind = \"ao\"\nfalloff = 3",
                "key `falloff` in [[layer]] 1: expected a quoted name",
            ),
            (
                "kind = \"hillshade\"\nalg = \"sobel\"",
                "key `alg` in [[layer]] 1: unknown value `sobel`, expected one of `horn`, `zevenbergen`, `zevenbergen-thorne`, `zevenbergenthorne`",
            ),
            (
                "kind = \"hillshade\"\nmode = { single = 1 }",
                "key `single` in [[layer]] 1: expected table, found integer",
            ),
        ];
        for (body, message) in cases {
            let e = fails(&format!("[[layer]]\n{body}\n"), 3, &[]);
            assert_eq!(e.to_string(), format!("recipe.toml line 3: {message}"));
        }
        for (body, alg) in [
            (
                "alg = \"zevenbergen-thorne\"",
                GradientAlg::ZevenbergenThorne,
            ),
            ("alg = \"horn\"", GradientAlg::Horn),
        ] {
            let r = parse(&format!("[[layer]]\nkind = \"hillshade\"\n{body}\n")).unwrap();
            assert!(
                matches!(r.layers[0].kind, LayerKind::Hillshade(p) if p.alg == alg),
                "{body}: {r:?}"
            );
        }
    }

    #[test]
    fn curves_must_be_monotone() {
        let text = &after_a_hillshade_layer(
            "blend = \"multiply\"\ncurve = [[0, 0], [0.4, 0.6], [0.7, 0.3], [1, 1]]\n",
        );
        let e = fails_at_key(
            "curve",
            text,
            7,
            &["`curve` in [[layer]] 2", "point 2 (0.7, 0.3)", "monotone"],
        );
        assert!(matches!(e, RecipeError::Invalid { .. }));
        fails(
            "[output]\ncurve = [[0, 0], [0.5, 0.7], [0.4, 1]]\n[[layer]]\nkind = \"ao\"\n",
            2,
            &["`curve` in [output]", "strictly increase"],
        );
        fails(
            "[[layer]]\nkind = \"ao\"\n[layer.mask]\nsource = \"slope\"\nfrom = 0\nto = 30\ncurve = [[0, 1], [0.5, 0.2], [1, 0.4]]\n",
            7,
            &["`curve` in [layer.mask] of [[layer]] 1", "monotone"],
        );
        fails(
            "[[layer]]\nkind = \"ao\"\nlevels = { black = 0.6, white = 0.4 }\n",
            3,
            &["`levels` in [[layer]] 1", "black point 0.6"],
        );
    }

    #[test]
    fn colours_are_rgb_triples() {
        fails(
            "[output]\nmode = \"rgb\"\nlight = [255, 255, 255, 7]\n[[layer]]\nkind = \"ao\"\n",
            3,
            &[
                "`light` in [output] has 4 values [255, 255, 255, 7]",
                "[r, g, b]",
            ],
        );
        fails(
            "[output]\nmode = \"rgb\"\nshadow = [1, 2]\n[[layer]]\nkind = \"ao\"\n",
            3,
            &["`shadow` in [output] has 2 values"],
        );
    }

    #[test]
    fn curve_points_are_pairs() {
        // The line of the point itself, in a curve written over several lines.
        fails_at_key(
            "curve",
            "[[layer]]\nkind = \"ao\"\ncurve = [\n  [0, 0],\n  [0.5, 0.7, 9],\n  [1, 1]]\n",
            5,
            &[
                "`curve` in [[layer]] 1",
                "point 1 has 3 coordinates (0.5, 0.7, 9)",
                "[x, y]",
            ],
        );
        fails(
            "[output]\ncurve = [[0, 0], [1]]\n[[layer]]\nkind = \"ao\"\n",
            2,
            &["`curve` in [output]", "point 1 has 1 coordinate (1)"],
        );
        fails(
            "[[layer]]\nkind = \"ao\"\n[layer.mask]\nsource = \"slope\"\nfrom = 0\nto = 30\ncurve = [[0, 1, 0], [1, 0]]\n",
            7,
            &["`curve` in [layer.mask] of [[layer]] 1", "point 0 has 3"],
        );
        fails(
            "[[layer]]\nkind = \"ao\"\ncurve = [[0, 0], [], [1, 1]]\n",
            3,
            &["point 1 has 0 coordinates ()"],
        );
    }

    #[test]
    fn curve_and_levels_exclude_each_other() {
        fails(
            "[[layer]]\nkind = \"ao\"\ncurve = [[0, 0], [1, 1]]\nlevels = { gamma = 2 }\n",
            4,
            &["`curve` and `levels`", "[[layer]] 1"],
        );
        fails(
            "[output]\nlevels = { gamma = 2 }\ncurve = [[0, 0], [1, 1]]\n[[layer]]\nkind = \"ao\"\n",
            3,
            &["`curve` and `levels`", "[output]"],
        );
    }

    #[test]
    fn opacity_and_ranges() {
        fails_at_key(
            "opacity",
            "[[layer]]\nkind = \"ao\"\n\nopacity = 1.5\n",
            4,
            &["`opacity` in [[layer]] 1", "1.5 is outside [0, 1]"],
        );
        fails(
            "[[layer]]\nkind = \"ao\"\nopacity = nan\n",
            3,
            &["`opacity`"],
        );
        fails(
            "[[layer]]\nkind = \"ao\"\ndetails = 2\n",
            3,
            &["`details` in [[layer]] 1"],
        );
        fails(
            "[[layer]]\nkind = \"constant\"\nvalue = -0.5\n",
            3,
            &["`value`"],
        );
        fails(
            "[[layer]]\nkind = \"slope\"\nmax_deg = 0\n",
            3,
            &["`max_deg`", "> 0"],
        );
        fails(
            "[[layer]]\nkind = \"elevation\"\nmin = 100\nmax = 100\n",
            4,
            &["`min` and `max`", "differ"],
        );
        fails(
            "[[layer]]\nkind = \"ao\"\n[layer.mask]\nsource = \"slope\"\nfrom = 0\nto = 30\nblur = -1\n",
            7,
            &["`blur` in [layer.mask] of [[layer]] 1"],
        );
    }

    #[test]
    fn missing_required_keys() {
        fails_at_key(
            "max",
            "[[layer]]\nkind = \"ao\"\n\n[[layer]]\nkind = \"elevation\"\nmin = 0\n",
            4,
            &["missing key `max` in [[layer]] 2"],
        );
        fails(
            "[[layer]]\nblend = \"multiply\"\n",
            1,
            &["missing key `kind` in [[layer]] 1"],
        );
        fails(
            "[[layer]]\nkind = \"constant\"\n",
            1,
            &["missing key `value` in [[layer]] 1"],
        );
        fails(
            "[[layer]]\nkind = \"ao\"\n[layer.mask]\nfrom = 1\nto = 2\n",
            3,
            &["missing key `source` in [layer.mask] of [[layer]] 1"],
        );
        fails(
            "[[layer]]\nkind = \"ao\"\n[layer.mask]\nsource = \"elevation\"\nto = 2\n",
            3,
            &["missing key `from` in [layer.mask] of [[layer]] 1"],
        );
        match parse("[output]\nmode = \"grey\"\n") {
            Err(e @ RecipeError::Invalid { line: None, .. }) => {
                assert_eq!(e.key(), Some("layer"));
                assert!(
                    e.to_string().starts_with("recipe.toml: no [[layer]]"),
                    "{e}"
                );
            }
            other => panic!("expected a missing-layer error, got {other:?}"),
        }
        fails("layer = []\n", 1, &["no [[layer]]"]);
    }

    #[test]
    fn kernel_validation_names_the_key() {
        let text = &after_a_hillshade_layer("rays = 20\nradius = 0.5\n");
        fails_at_key(
            "radius",
            text,
            7,
            &["`radius` in [[layer]] 2", "at least 1"],
        );
        fails(
            "[[layer]]\nkind = \"ao\"\nrays = 0\n",
            3,
            &["`rays` in [[layer]] 1"],
        );
        fails(
            "[[layer]]\nkind = \"ao\"\naperture = 400\n",
            3,
            &["`aperture` in [[layer]] 1"],
        );
        fails(
            "[[layer]]\nkind = \"ao\"\nflat = 0.5\n",
            3,
            &["`flat` in [[layer]] 1"],
        );
        fails(
            "[[layer]]\nkind = \"ao\"\nflat = 3\nflat_gradient = -1\n",
            4,
            &["`flat_gradient` in [[layer]] 1"],
        );
        fails(
            "[[layer]]\nkind = \"ao\"\nflat_distance = 0\n",
            3,
            &["`flat_distance` in [[layer]] 1"],
        );
        // A step larger than the radius is reported at `step`.
        fails(
            "[[layer]]\nkind = \"ao\"\nradius = 2\nstep = 3\n",
            4,
            &["`step` in [[layer]] 1", "larger than the radius"],
        );
        fails(
            "[[layer]]\nkind = \"hillshade\"\n\naltitude = 95\n",
            4,
            &["`altitude` in [[layer]] 1", "[0, 90]"],
        );
        fails(
            "[[layer]]\nkind = \"hillshade\"\nzfactor = 0\n",
            3,
            &["`zfactor` in [[layer]] 1"],
        );
        // The engine's bound, printed readably.
        fails(
            "[[layer]]\nkind = \"hillshade\"\nzfactor = 1e300\n",
            3,
            &["`zfactor` in [[layer]] 1: 1e300; "],
        );
        // A step equal to the radius: every sample has weight 0.
        fails(
            "[[layer]]\nkind = \"ao\"\nradius = 4\nstep = 4\n",
            4,
            &["`step` in [[layer]] 1: 4 cells"],
        );
        fails(
            "[[layer]]\nkind = \"ao\"\nflat = 1e9\n",
            3,
            &["`flat` in [[layer]] 1: 1e9; "],
        );
    }

    #[test]
    fn keys_of_other_kinds_are_rejected() {
        fails(
            "[[layer]]\nkind = \"ao\"\naltitude = 30\n",
            3,
            &[
                "`altitude` in [[layer]] 1 does not apply to kind = \"ao\"",
                "`radius`",
            ],
        );
        fails(
            "[[layer]]\nkind = \"hillshade\"\nradius = 30\n",
            3,
            &["`radius`", "kind = \"hillshade\"", "`altitude`"],
        );
        fails(
            "[output]\nlight = [1, 2, 3]\n[[layer]]\nkind = \"ao\"\n",
            2,
            &["`light` in [output] applies only to mode = \"rgb\""],
        );
    }

    #[test]
    fn mask_rules() {
        fails_at_key(
            "path",
            "[[layer]]\nkind = \"ao\"\n\n[layer.mask]\nsource = \"raster\"\nfrom = 0\n",
            4,
            &["missing key `path` in [layer.mask] of [[layer]] 1"],
        );
        fails(
            "[[layer]]\nkind = \"ao\"\n[layer.mask]\nsource = \"elevation\"\npath = \"a.tif\"\nfrom = 0\nto = 1\n",
            5,
            &["`path`", "only to source = \"raster\""],
        );
        fails_at_key(
            "to",
            "[[layer]]\nkind = \"ao\"\n[layer.mask]\nsource = \"elevation\"\nfrom = 500\nto = 500.0\n",
            6,
            &["`from` and `to` in [layer.mask] of [[layer]] 1", "500"],
        );
        // Inline mask tables work too.
        let r = parse(
            "[[layer]]\nkind = \"ao\"\nmask = { source = \"slope\", from = 30, to = 5, invert = true }\n",
        )
        .unwrap();
        let m = r.layers[0].mask.as_ref().unwrap();
        assert_eq!((m.from, m.to, m.invert), (30.0, 5.0, true));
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
}
