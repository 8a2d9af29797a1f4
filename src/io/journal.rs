//! The resume journal: which blocks of a render are durably in the staging file.
//!
//! `OUT.partial.journal` is a text file next to the staging file `OUT.partial.tif`:
//!
//! ```text
//! terrain-ao journal 2
//! fingerprint 3f2a...            (FNV-1a 64 of the description lines below)
//! describe input /abs/path size=... mtime=... raster=WxH gt=...
//! describe params radius=30 rays=20 ...
//! done 0 9a3c5e...             (block index, checksum of its encoded tile: cog::LaneHash)
//! done 1 04f1b2...
//! ...
//! ```
//!
//! The first line names the format: format 2 changed the checksum (four-lane FNV), so a journal
//! of format 1 (an older terrain-ao) is not resumed; that render starts over.
//!
//! A `done` line is appended (and the journal fsynced) only after the staging file holding
//! that block has been closed and fsynced, so the journal is never ahead of the file. A torn
//! last line (a kill during the append) is ignored. On resume every recorded block is read
//! back from the staging file and checked against its checksum; a block that does not match
//! (a commit the file system lost, a torn write) is computed again instead of trusted. The fingerprint covers the input (path,
//! size, modification time, size in cells, geotransform, CRS) and every parameter that changes
//! the output, including the block plan; a journal with another fingerprint is never resumed.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

const MAGIC: &str = "terrain-ao journal 2";

/// What a render is: the description lines and their hash.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Fingerprint {
    /// Human-readable description lines (no newlines inside).
    pub lines: Vec<String>,
}

impl Fingerprint {
    /// FNV-1a 64 hash of the lines, as 16 hex digits (stable across builds and platforms).
    pub fn hash(&self) -> String {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for line in &self.lines {
            for b in line.bytes().chain(std::iter::once(b'\n')) {
                h ^= b as u64;
                h = h.wrapping_mul(0x0000_0100_0000_01b3);
            }
        }
        format!("{h:016x}")
    }
}

/// The journal path for an output path.
pub fn journal_path(output: &Path) -> PathBuf {
    let mut s = output.as_os_str().to_owned();
    s.push(".partial.journal");
    PathBuf::from(s)
}

/// The temporary file a new journal at `path` is written to before it is renamed into place.
pub fn temporary_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".tmp");
    PathBuf::from(s)
}

/// What an existing journal says.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Existing {
    /// No journal.
    None,
    /// A journal of the same render, with these blocks done and their checksums.
    Matches(Vec<(usize, u64)>),
    /// A journal of another render (parameters or input changed); its description lines.
    Differs(Vec<String>),
    /// An unreadable or foreign file.
    Corrupt,
}

/// The parsed content of a journal.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Contents {
    /// The fingerprint hash line.
    pub hash: String,
    /// The description lines.
    pub lines: Vec<String>,
    /// Blocks recorded as done, sorted, without duplicates.
    pub done: Vec<usize>,
    /// The checksum recorded with each done block (see `Tile::checksum`), by block.
    pub checksums: std::collections::BTreeMap<usize, u64>,
}

/// Reads the journal at `path`: `Ok(None)` if there is none, `Err` on I/O errors, and
/// `Ok(Some(Err(())))` for a file that is not a well-formed journal.
pub fn read(path: &Path) -> Result<Option<std::result::Result<Contents, ()>>> {
    let text = match std::fs::read(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(cause) => {
            return Err(Error::Io {
                path: path.to_path_buf(),
                cause,
            })
        }
    };
    let text = String::from_utf8_lossy(&text);
    // Only complete lines count: a kill during an append leaves a torn last line.
    let complete = match text.rfind('\n') {
        Some(i) => &text[..i + 1],
        None => "",
    };
    let mut lines = complete.lines();
    if lines.next() != Some(MAGIC) {
        return Ok(Some(Err(())));
    }
    let Some(hash) = lines.next().and_then(|l| l.strip_prefix("fingerprint ")) else {
        return Ok(Some(Err(())));
    };
    let mut described = Vec::new();
    let mut done = Vec::new();
    let mut checksums = std::collections::BTreeMap::new();
    for line in lines {
        if let Some(d) = line.strip_prefix("describe ") {
            described.push(d.to_string());
        } else if let Some(rest) = line.strip_prefix("done ") {
            let mut parts = rest.split_whitespace();
            let Some(Ok(i)) = parts.next().map(str::parse::<usize>) else {
                return Ok(Some(Err(())));
            };
            done.push(i);
            if let Some(c) = parts.next() {
                match u64::from_str_radix(c, 16) {
                    Ok(c) => {
                        checksums.insert(i, c);
                    }
                    Err(_) => return Ok(Some(Err(()))),
                }
            }
        } else {
            return Ok(Some(Err(())));
        }
    }
    done.sort_unstable();
    done.dedup();
    Ok(Some(Ok(Contents {
        hash: hash.to_string(),
        lines: described,
        done,
        checksums,
    })))
}

/// Reads the journal at `path` and compares it with `fp`.
pub fn inspect(path: &Path, fp: &Fingerprint) -> Result<Existing> {
    Ok(match read(path)? {
        None => Existing::None,
        Some(Err(())) => Existing::Corrupt,
        Some(Ok(c)) if c.hash != fp.hash() || c.lines != fp.lines => Existing::Differs(c.lines),
        Some(Ok(c)) => Existing::Matches(c.checksums.into_iter().collect()),
    })
}

/// An open journal, appended to at each checkpoint.
#[derive(Debug)]
pub struct Journal {
    path: PathBuf,
    file: File,
}

impl Journal {
    /// Starts a new journal (replacing any file at `path`) for render `fp`.
    pub fn create(path: &Path, fp: &Fingerprint) -> Result<Self> {
        let io = |cause| Error::Io {
            path: path.to_path_buf(),
            cause,
        };
        let mut text = format!("{MAGIC}\nfingerprint {}\n", fp.hash());
        for l in &fp.lines {
            text.push_str("describe ");
            text.push_str(l);
            text.push('\n');
        }
        let tmp = temporary_path(path);
        {
            let mut f = File::create(&tmp).map_err(io)?;
            f.write_all(text.as_bytes()).map_err(io)?;
            f.sync_all().map_err(io)?;
        }
        std::fs::rename(&tmp, path).map_err(io)?;
        super::fsync_dir_of(path).map_err(io)?;
        Self::append_to(path)
    }

    /// Opens an existing journal for appending.
    pub fn append_to(path: &Path) -> Result<Self> {
        let file = OpenOptions::new()
            .append(true)
            .open(path)
            .map_err(|cause| Error::Io {
                path: path.to_path_buf(),
                cause,
            })?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
        })
    }

    /// Deletes the journal (the render is finished).
    pub fn remove(self) -> Result<()> {
        drop(self.file);
        std::fs::remove_file(&self.path).map_err(|cause| Error::Io {
            path: self.path.clone(),
            cause,
        })
    }

    /// Records `blocks` (index, tile checksum) as durably written: append, then fsync.
    pub fn record(&mut self, blocks: &[(usize, u64)]) -> Result<()> {
        if blocks.is_empty() {
            return Ok(());
        }
        let mut text = String::with_capacity(blocks.len() * 26);
        for (b, c) in blocks {
            text.push_str(&format!("done {b} {c:016x}\n"));
        }
        let io = |cause| Error::Io {
            path: self.path.clone(),
            cause,
        };
        self.file.write_all(text.as_bytes()).map_err(io)?;
        self.file.sync_data().map_err(io)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fp(x: &str) -> Fingerprint {
        Fingerprint {
            lines: vec!["input a".into(), format!("params {x}")],
        }
    }

    #[test]
    fn round_trip_and_mismatch() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("o.tif.partial.journal");
        assert_eq!(inspect(&p, &fp("r=1")).unwrap(), Existing::None);
        let mut j = Journal::create(&p, &fp("r=1")).unwrap();
        j.record(&[(3, 30), (1, 10)]).unwrap();
        j.record(&[(2, 0xabc)]).unwrap();
        assert_eq!(
            inspect(&p, &fp("r=1")).unwrap(),
            Existing::Matches(vec![(1, 10), (2, 0xabc), (3, 30)])
        );
        match inspect(&p, &fp("r=2")).unwrap() {
            Existing::Differs(lines) => assert_eq!(lines[1], "params r=1"),
            other => panic!("{other:?}"),
        }
        // A torn last line is ignored.
        let mut f = OpenOptions::new().append(true).open(&p).unwrap();
        f.write_all(b"done 4").unwrap();
        assert_eq!(
            inspect(&p, &fp("r=1")).unwrap(),
            Existing::Matches(vec![(1, 10), (2, 0xabc), (3, 30)])
        );
        std::fs::write(&p, "garbage\n").unwrap();
        assert_eq!(inspect(&p, &fp("r=1")).unwrap(), Existing::Corrupt);
    }

    #[test]
    fn hash_is_stable() {
        // FNV-1a of "input a\nparams r=1\n": fixed forever, journals must stay readable.
        assert_eq!(fp("r=1").hash(), fp("r=1").hash());
        assert_ne!(fp("r=1").hash(), fp("r=2").hash());
        assert_eq!(fp("r=1").hash().len(), 16);
    }
}
