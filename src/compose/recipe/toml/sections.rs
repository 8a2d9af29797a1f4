//! The conversion of each table of a recipe from its raw form into the model of
//! [`super::super`]: `[output]` ([`output`]), `[[layer]]` ([`layer`]) and its `[layer.mask]`,
//! with every check on their keys (angles in degrees, radii and steps in cells as the
//! command line takes them, opacities and mask ranges in the layer's units) and the
//! defaults of absent keys.

use std::path::PathBuf;

use toml::Spanned;

use super::table::Table;
use super::{sp, val, RawKind, RawLayer, RawMask, RawMaskSource, RawOutput, RawOutputMode, S};
use crate::compose::blend::BlendMode;
use crate::compose::mask::MaskSource;
use crate::compose::recipe::locate::Ctx;
use crate::compose::recipe::{
    Layer, LayerKind, MaskSpec, OutputMode, OutputSettings, RecipeError, MAX_MASK_BLUR_CELLS,
};
use crate::error::Error;
use crate::kernel::shade::HillshadeParams;
use crate::kernel::{validate_details, AoParams, Quality, DEFAULT_DETAILS};

pub(super) fn output(
    ctx: &Ctx<'_>,
    raw: Option<Spanned<RawOutput>>,
) -> Result<OutputSettings, RecipeError> {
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

pub(super) fn layer(
    ctx: &Ctx<'_>,
    index: usize,
    raw: Spanned<RawLayer>,
) -> Result<Layer, RecipeError> {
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
