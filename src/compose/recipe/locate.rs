//! Locating recipe errors: [`RecipeError`], and the TOML line, table and key of a byte offset
//! (from the spans the parser reports and the table headers above them).

use std::ops::Range;
use std::path::PathBuf;

use crate::error::Error;

/// Why a recipe could not be read. Messages are one line: `FILE line N: ...` naming the key.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RecipeError {
    /// The recipe file could not be read.
    #[error("cannot read recipe {}: {cause}", .path.display())]
    Read {
        /// The recipe path.
        path: PathBuf,
        /// The underlying error.
        cause: std::io::Error,
    },
    /// Not TOML, or not this schema: a syntax error, an unknown key, a value of the wrong type
    /// or an unknown name (as reported by the TOML parser, rephrased).
    #[error("{}: {message}", place(.origin, .line))]
    Syntax {
        /// File name (or whatever the caller passed as origin).
        origin: String,
        /// 1-based line of the error, when the parser gives a position.
        line: Option<usize>,
        /// The key concerned, when it can be told.
        key: Option<String>,
        /// What is wrong, naming the key and the table.
        message: String,
    },
    /// Well-formed TOML with a value out of range, a missing required key or keys that
    /// contradict each other.
    #[error("{}: {message}", place(.origin, .line))]
    Invalid {
        /// File name (or whatever the caller passed as origin).
        origin: String,
        /// 1-based line of the key (or of its table's header); `None` only when the recipe
        /// has no layer at all.
        line: Option<usize>,
        /// The key concerned.
        key: String,
        /// What is wrong, naming the key and the table.
        message: String,
    },
}

fn place(origin: &str, line: &Option<usize>) -> String {
    match line {
        Some(l) => format!("{origin} line {l}"),
        None => origin.to_string(),
    }
}

impl RecipeError {
    /// The 1-based TOML line of the error, if known.
    pub fn line(&self) -> Option<usize> {
        match self {
            RecipeError::Read { .. } => None,
            RecipeError::Syntax { line, .. } | RecipeError::Invalid { line, .. } => *line,
        }
    }

    /// The key concerned, if known.
    pub fn key(&self) -> Option<&str> {
        match self {
            RecipeError::Read { .. } => None,
            RecipeError::Syntax { key, .. } => key.as_deref(),
            RecipeError::Invalid { key, .. } => Some(key),
        }
    }
}

impl From<RecipeError> for Error {
    /// A read failure becomes [`Error::Io`]; everything else [`Error::Recipe`], which keeps the
    /// recipe error (its line and key) as its source.
    fn from(e: RecipeError) -> Self {
        match e {
            RecipeError::Read { path, cause } => Error::Io { path, cause },
            other => Error::Recipe(Box::new(other)),
        }
    }
}

/// The text being parsed, for turning spans into lines.
pub(super) struct Ctx<'a> {
    pub(super) text: &'a str,
    pub(super) origin: &'a str,
}

impl Ctx<'_> {
    pub(super) fn line_of(&self, offset: usize) -> usize {
        let end = offset.min(self.text.len());
        self.text.as_bytes()[..end]
            .iter()
            .filter(|&&b| b == b'\n')
            .count()
            + 1
    }

    pub(super) fn invalid(
        &self,
        span: Option<Range<usize>>,
        key: &str,
        message: String,
    ) -> RecipeError {
        RecipeError::Invalid {
            origin: self.origin.to_string(),
            line: span.map(|s| self.line_of(s.start)),
            key: key.to_string(),
            message,
        }
    }

    /// Rephrases an error of the TOML parser or of serde, naming the table and the key.
    pub(super) fn syntax(&self, e: &::toml::de::Error) -> RecipeError {
        let msg = e
            .message()
            .trim()
            .replace('\n', " ")
            .replace("wanted string or table", "expected a quoted name")
            .replace("unknown variant `", "unknown value `");
        let Some(span) = e.span() else {
            return RecipeError::Syntax {
                origin: self.origin.to_string(),
                line: None,
                key: None,
                message: msg,
            };
        };
        let mut at = span.start.min(self.text.len());
        while !self.text.is_char_boundary(at) {
            at -= 1;
        }
        let section = section_at(self.text, at);
        let unknown = msg
            .strip_prefix("unknown field `")
            .and_then(|rest| rest.split_once('`'));
        let (key, message) = match unknown {
            Some((name, tail)) => {
                let tail = tail.trim_start_matches(',').trim();
                (
                    Some(name.to_string()),
                    format!("unknown key `{name}` in {section} ({tail})"),
                )
            }
            None => match key_at(self.text, at) {
                Some(k) => {
                    let m = format!("key `{k}` in {section}: {msg}");
                    (Some(k), m)
                }
                None => (None, format!("in {section}: {msg}")),
            },
        };
        RecipeError::Syntax {
            origin: self.origin.to_string(),
            line: Some(self.line_of(at)),
            key,
            message,
        }
    }
}

/// Parses a table header line (`[a.b]` or `[[a]]`, a trailing comment allowed): the dotted
/// name and whether it is an array of tables. Lines of a multi-line array such as `[0, 1],` or
/// `[1, 1]]` are not headers.
fn header(line: &str) -> Option<(String, bool)> {
    let t = line.trim();
    let (inner, rest, array) = if let Some(r) = t.strip_prefix("[[") {
        let (inner, rest) = r.split_once("]]")?;
        (inner, rest, true)
    } else {
        let r = t.strip_prefix('[')?;
        let (inner, rest) = r.split_once(']')?;
        (inner, rest, false)
    };
    let rest = rest.trim();
    if !(rest.is_empty() || rest.starts_with('#')) {
        return None;
    }
    let ok = |c: char| c.is_ascii_alphanumeric() || "_-. \t\"'".contains(c);
    if inner.trim().is_empty() || !inner.chars().all(ok) {
        return None;
    }
    let name = inner
        .split('.')
        .map(|p| p.trim().trim_matches(|c| c == '"' || c == '\''))
        .collect::<Vec<_>>()
        .join(".");
    Some((name, array))
}

/// The table the byte `offset` of `text` lies in, as shown in messages (`[[layer]] 2`,
/// `[layer.mask] of [[layer]] 2`, `[output]`, `the top level`), from the headers above it.
fn section_at(text: &str, offset: usize) -> String {
    let end = text[offset..].find('\n').map_or(text.len(), |i| offset + i);
    let mut layers = 0usize;
    let mut current: Option<(String, bool)> = None;
    for line in text[..end].lines() {
        if let Some((name, array)) = header(line) {
            if array && name == "layer" {
                layers += 1;
            }
            current = Some((name, array));
        }
    }
    match current {
        None => "the top level".to_string(),
        Some((name, true)) if name == "layer" => format!("[[layer]] {layers}"),
        Some((name, false)) if name.starts_with("layer.") && layers > 0 => {
            format!("[{name}] of [[layer]] {layers}")
        }
        Some((name, true)) => format!("[[{name}]]"),
        Some((name, false)) => format!("[{name}]"),
    }
}

/// The key whose value holds the byte `offset`: the last `key =` before it on its line, or
/// else the nearest line above (within the same table) that starts with `key =` (for values
/// that span lines).
fn key_at(text: &str, offset: usize) -> Option<String> {
    let is_key = |c: char| c.is_ascii_alphanumeric() || c == '_' || c == '-';
    let key_before_eq = |s: &str| -> Option<String> {
        let (before, _) = s.rsplit_once('=')?;
        let before = before.trim_end();
        let start = before
            .char_indices()
            .rev()
            .take_while(|&(_, c)| is_key(c))
            .last()
            .map(|(i, _)| i)?;
        Some(before[start..].to_string())
    };
    let line_start = text[..offset].rfind('\n').map_or(0, |i| i + 1);
    if let Some(k) = key_before_eq(&text[line_start..offset]) {
        return Some(k);
    }
    for line in text[..line_start].lines().rev() {
        if header(line).is_some() {
            return None;
        }
        let t = line.trim_start();
        let k: String = t.chars().take_while(|&c| is_key(c)).collect();
        if !k.is_empty() && t[k.len()..].trim_start().starts_with('=') {
            return Some(k);
        }
    }
    None
}
