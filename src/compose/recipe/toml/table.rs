//! The messages about one table of a recipe ([`Table`]): every message about a key has the
//! form "`key` in TABLE: what" (or "missing key `key` in TABLE: why"), at the key's span (a
//! byte range of the recipe's text) or at the table's header; and the checks on values that
//! phrase their refusals that way (ranges, finiteness, required keys, tone curves and levels,
//! the kernel's parameter errors mapped back to the keys that set them).

use std::ops::Range;

use toml::Spanned;

use super::{sp, RawCurve, RawLevels, S};
use crate::compose::curve::{Curve, CurveError, Levels, Tone};
use crate::compose::recipe::locate::Ctx;
use crate::compose::recipe::RecipeError;
use crate::error::Error;

/// One table of the recipe being validated: the context, the table's name as messages say it
/// (`[[layer]] 2`) and its header's span (where a missing key is reported). Every message about
/// a key has the form "`key` in TABLE: what" (or "missing key `key` in TABLE: why") and is built
/// here.
pub(super) struct Table<'a> {
    ctx: &'a Ctx<'a>,
    pub(super) section: String,
    pub(super) header: Range<usize>,
}

impl<'a> Table<'a> {
    /// The table `raw` named `section` in messages, and its value.
    pub(super) fn of<T>(ctx: &'a Ctx<'a>, section: String, raw: Spanned<T>) -> (Self, T) {
        let header = raw.span();
        let t = Table {
            ctx,
            section,
            header,
        };
        (t, raw.into_inner())
    }

    /// An error at `span` about `key`: "`key` in TABLE: what".
    pub(super) fn at(
        &self,
        span: Range<usize>,
        key: &str,
        what: impl std::fmt::Display,
    ) -> RecipeError {
        let section = &self.section;
        self.said(span, key, format!("`{key}` in {section}: {what}"))
    }

    /// An error at `span` about `key` with the whole message given.
    pub(super) fn said(&self, span: Range<usize>, key: &str, message: String) -> RecipeError {
        self.ctx.invalid(Some(span), key, message)
    }

    /// A required key that is absent, reported at the table's header.
    pub(super) fn missing(&self, key: &str, why: &str) -> RecipeError {
        let section = &self.section;
        self.said(
            self.header.clone(),
            key,
            format!("missing key `{key}` in {section}: {why}"),
        )
    }

    /// A key that only applies when `condition` holds (for example `mode = "rgb"`).
    pub(super) fn only_with<T>(
        &self,
        key: &str,
        v: &S<T>,
        condition: &str,
    ) -> Result<(), RecipeError> {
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

    pub(super) fn in_range(
        &self,
        v: &Spanned<f64>,
        key: &str,
        lo: f64,
        hi: f64,
    ) -> Result<f64, RecipeError> {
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
    pub(super) fn required(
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
    pub(super) fn tone(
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
    pub(super) fn param_error(
        &self,
        e: Error,
        keys: &[(&'static str, Range<usize>)],
    ) -> RecipeError {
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
