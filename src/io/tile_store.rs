//! Stores of encoded COG tiles: [`TileFile`], tiles appended to one file and found by their
//! key, in three forms: unnamed (gone with the process), a render's **journaled store**
//! `OUT.partial.tiles` ([`TileFile::journaled`]: every tile written once, appended, and
//! recorded in the render's journal after an fsync of the store, [`TileFile::commit`]; a
//! shard's `part-I-of-N.partial.tiles`), and the **tile pack** a shard leaves for
//! `assemble` to copy from ([`TileFile::seal`], [`TileFile::open_pack`]).
//!
//! A key is `(level, col, row)`: level 0 the base, level `k` the `k`-th overview, tile
//! `(col, row)` of a level covering its pixels `col * tile ..` and rows `row * tile ..`
//! ([`super::tiff`]'s conventions). Every tile's bytes carry a checksum ([`LaneHash`]) that
//! is checked whenever they are read back, so a torn or damaged store is an error naming
//! the tile, never silently wrong cells.
//!
//! **Pack layout** (version 1, all integers little-endian):
//! - `b"TAOTILES"`, `u32` version, `u32` 0;
//! - the tiles' bytes, one after the other, in the order they were made;
//! - the index: per tile `level, col, row, offset, length, checksum` as six `u64`;
//! - the trailer: `u64` source digest, `u64` tile count, `u64` index offset, `u64` checksum
//!   of the index bytes, `b"TAOTILES"`.
//!
//! A journaled store has the pack's header and then tiles only: its index is the journal's
//! `tile` lines ([`StoredTile`], [`super::journal`]). A commit takes the tiles appended since
//! the last one, fsyncs the store, and only then hands them to the journal, so the journal
//! is never ahead of the file. A resume ([`TileFile::journaled`] with the journal's tiles)
//! truncates the store to the end of the last tile the journal records, reads every
//! recorded tile back and keeps those whose bytes match their checksum.
//!
//! The source digest ties a pack to what it was made from (the shard's journal: its manifest
//! and its blocks' checksums, [`crate::assemble`]); a pack whose digest does not match is
//! not used. A pack is written under a temporary name (or is a shard's journaled store),
//! fsynced with its index, then renamed into place, so a pack under its final name is
//! always whole.

use std::collections::HashMap;
use std::fs::File;
use std::io::Write;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use super::cog::LaneHash;
use crate::error::{Error, Result};

/// A tile's key: level, column, row.
pub type TileKey = (usize, usize, usize);

const MAGIC: &[u8; 8] = b"TAOTILES";
const VERSION: u32 = 1;
const HEADER_BYTES: u64 = 16;
const ENTRY_BYTES: usize = 48;
const TRAILER_BYTES: usize = 40;

/// Where a tile's bytes are and their checksum.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Entry {
    offset: u64,
    len: u64,
    checksum: u64,
}

fn checksum(bytes: &[u8]) -> u64 {
    let mut h = LaneHash::new();
    h.part(bytes);
    h.finish()
}

/// A tile of a journaled store as its journal records it: key, place, length, checksum of
/// its bytes ([`LaneHash`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StoredTile {
    /// Level, column, row.
    pub key: TileKey,
    /// Byte offset in the store.
    pub offset: u64,
    /// Byte length.
    pub len: u64,
    /// Checksum of the bytes.
    pub checksum: u64,
}

/// The index and the end of the data.
#[derive(Debug, Default)]
struct Index {
    tiles: HashMap<TileKey, Entry>,
    end: u64,
    /// A journaled store's tiles appended since the last [`TileFile::commit`] (`None` for
    /// the other stores, which keep no such list).
    uncommitted: Option<Vec<TileKey>>,
}

/// What a resume kept of a journaled store ([`TileFile::journaled`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Kept {
    /// Recorded tiles whose bytes matched their checksum.
    pub tiles: usize,
    /// Recorded tiles that did not (or lay outside the file): made again.
    pub dropped: usize,
}

/// Encoded tiles in one file, appended from any thread and read back by key (see the module
/// docs).
#[derive(Debug)]
pub struct TileFile {
    file: File,
    /// Named in errors.
    path: PathBuf,
    index: Mutex<Index>,
}

impl TileFile {
    fn io(&self, cause: std::io::Error) -> Error {
        Error::Io {
            path: self.path.clone(),
            cause,
        }
    }

    fn index(&self) -> std::sync::MutexGuard<'_, Index> {
        self.index.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// An unnamed store in `dir` (`O_TMPFILE`: gone with the process whatever happens).
    pub fn unnamed_in(dir: &Path) -> Result<Self> {
        let file = tempfile::tempfile_in(dir).map_err(|cause| Error::Io {
            path: dir.to_path_buf(),
            cause,
        })?;
        Ok(Self {
            file,
            path: dir.to_path_buf(),
            index: Mutex::new(Index::default()),
        })
    }

    /// A new pack being written at `path` (which must not exist: a temporary name, see
    /// [`Self::seal`]).
    pub fn create_pack(path: &Path) -> Result<Self> {
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .open(path);
        Self::started(path, file, None)
    }

    /// A store in `file` (just opened at `path`, empty or to be emptied) with its header
    /// written.
    fn started(
        path: &Path,
        file: std::io::Result<File>,
        uncommitted: Option<Vec<TileKey>>,
    ) -> Result<Self> {
        let io = |cause| Error::Io {
            path: path.to_path_buf(),
            cause,
        };
        let mut file = file.map_err(io)?;
        file.set_len(0).map_err(io)?;
        file.write_all(&header()).map_err(io)?;
        if uncommitted.is_some() {
            // A journaled store's name is durable before the journal can name its tiles.
            super::fsync_dir_of(path).map_err(io)?;
        }
        Ok(Self {
            file,
            path: path.to_path_buf(),
            index: Mutex::new(Index {
                tiles: HashMap::new(),
                end: HEADER_BYTES,
                uncommitted,
            }),
        })
    }

    /// The journaled store of a render at `path` (see the module docs): a new, empty one
    /// when `recorded` is empty (any file at `path` is emptied), else the store a journal
    /// recorded `recorded` of, truncated to the end of the last of them, keeping those whose
    /// bytes match their checksum (a store missing or of another format keeps none, and its
    /// new tiles go after where the recorded ones were).
    pub fn journaled(path: &Path, recorded: &[StoredTile]) -> Result<(Self, Kept)> {
        let open = || {
            std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(path)
        };
        // New tiles go after every byte a recorded tile names, kept or not, so that no
        // line of the journal ever describes bytes written since (a hole if the file is
        // shorter: a lost tail).
        let recorded_end = recorded
            .iter()
            .filter_map(|t| t.offset.checked_add(t.len))
            .fold(HEADER_BYTES, u64::max);
        let fresh = |dropped| {
            let store = Self::started(path, open(), Some(Vec::new()))?;
            store.extend_to(recorded_end)?;
            Ok((store, Kept { tiles: 0, dropped }))
        };
        if recorded.is_empty() {
            return fresh(0);
        }
        let Some(file) = existing(path, std::fs::OpenOptions::new().read(true).write(true))? else {
            return fresh(recorded.len());
        };
        let io = |cause| Error::Io {
            path: path.to_path_buf(),
            cause,
        };
        let size = file.metadata().map_err(io)?.len();
        let mut head = [0u8; HEADER_BYTES as usize];
        if size < HEADER_BYTES || file.read_exact_at(&mut head, 0).is_err() || head != header() {
            drop(file);
            return fresh(recorded.len());
        }
        let store = Self {
            file,
            path: path.to_path_buf(),
            index: Mutex::new(Index {
                tiles: HashMap::new(),
                end: HEADER_BYTES,
                uncommitted: Some(Vec::new()),
            }),
        };
        let mut kept = Kept::default();
        {
            let mut index = store.index();
            for t in recorded {
                let entry = Entry {
                    offset: t.offset,
                    len: t.len,
                    checksum: t.checksum,
                };
                let end = t.offset.checked_add(t.len).filter(|&e| e <= size);
                let good = t.offset >= HEADER_BYTES
                    && end.is_some()
                    && usize::try_from(t.len).is_ok_and(|len| {
                        let mut bytes = vec![0u8; len];
                        store.file.read_exact_at(&mut bytes, t.offset).is_ok()
                            && checksum(&bytes) == t.checksum
                    });
                if good {
                    if index.tiles.insert(t.key, entry).is_none() {
                        kept.tiles += 1;
                    }
                } else {
                    kept.dropped += 1;
                }
            }
        }
        // What follows the last recorded tile (tiles appended after the last commit, a torn
        // append) goes: the next tile is appended there.
        store.file.set_len(recorded_end).map_err(io)?;
        store.index().end = recorded_end;
        Ok((store, kept))
    }

    /// Makes `end` (at least the current end) the offset of the next tile, the file
    /// extended to it (a hole).
    fn extend_to(&self, end: u64) -> Result<()> {
        let mut index = self.index();
        if end > index.end {
            self.file.set_len(end).map_err(|e| self.io(e))?;
            index.end = end;
        }
        Ok(())
    }

    /// Makes the tiles appended since the last commit durable (fsync) and returns them, for
    /// the journal to record; none for a store that is not journaled.
    pub fn commit(&self) -> Result<Vec<StoredTile>> {
        let fresh: Vec<StoredTile> = {
            let mut index = self.index();
            let Some(keys) = index.uncommitted.as_mut().map(std::mem::take) else {
                return Ok(Vec::new());
            };
            keys.into_iter()
                .filter_map(|key| {
                    let e = index.tiles.get(&key)?;
                    Some(StoredTile {
                        key,
                        offset: e.offset,
                        len: e.len,
                        checksum: e.checksum,
                    })
                })
                .collect()
        };
        if !fresh.is_empty() {
            self.file.sync_data().map_err(|e| self.io(e))?;
        }
        Ok(fresh)
    }

    /// Appends the encoded tile `key`.
    pub fn put(&self, key: TileKey, bytes: &[u8]) -> Result<()> {
        let mut index = self.index();
        if index.tiles.contains_key(&key) {
            return Err(Error::Internal {
                stage: "tile store",
                message: format!("tile {key:?} was stored twice"),
            });
        }
        let at = index.end;
        self.file.write_all_at(bytes, at).map_err(|e| self.io(e))?;
        index.end += bytes.len() as u64;
        if let Some(u) = index.uncommitted.as_mut() {
            u.push(key);
        }
        index.tiles.insert(
            key,
            Entry {
                offset: at,
                len: bytes.len() as u64,
                checksum: checksum(bytes),
            },
        );
        Ok(())
    }

    /// Whether tile `key` is stored.
    pub fn contains(&self, key: TileKey) -> bool {
        self.index().tiles.contains_key(&key)
    }

    /// The keys of the tiles stored.
    pub fn keys(&self) -> Vec<TileKey> {
        self.index().tiles.keys().copied().collect()
    }

    /// Tiles stored.
    pub fn len(&self) -> usize {
        self.index().tiles.len()
    }

    /// Whether no tile is stored.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Bytes of tile data stored.
    pub fn data_bytes(&self) -> u64 {
        self.index().tiles.values().map(|e| e.len).sum()
    }

    /// Whether every tile's bytes match their checksum (read back, each once).
    pub fn verify(&self) -> Result<bool> {
        for key in self.keys() {
            match self.get(key) {
                Ok(_) => {}
                Err(Error::Io { cause, .. }) if cause.kind() == std::io::ErrorKind::InvalidData => {
                    return Ok(false)
                }
                Err(e) => return Err(e),
            }
        }
        Ok(true)
    }

    /// The bytes of tile `key`, checked against their checksum; `None` if it is not stored.
    pub fn get(&self, key: TileKey) -> Result<Option<Vec<u8>>> {
        let Some(e) = self.index().tiles.get(&key).copied() else {
            return Ok(None);
        };
        let len = usize::try_from(e.len).map_err(|_| self.damaged(key, "its length"))?;
        let mut bytes = vec![0u8; len];
        self.file
            .read_exact_at(&mut bytes, e.offset)
            .map_err(|e| self.io(e))?;
        if checksum(&bytes) != e.checksum {
            return Err(self.damaged(key, "its checksum"));
        }
        Ok(Some(bytes))
    }

    fn damaged(&self, (level, col, row): TileKey, what: &str) -> Error {
        Error::Io {
            path: self.path.clone(),
            cause: std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                format!(
                    "tile {col},{row} of level {level} does not match {what}: the tile store is \
                     damaged (a shard's pack: run that shard again, which makes the pack anew)"
                ),
            ),
        }
    }

    /// Makes a pack of this store (made by [`Self::create_pack`], or a shard's journaled
    /// store): writes the index and the trailer with `source_digest`, fsyncs, and renames
    /// it to `path` (then fsyncs the directory). On error a temporary pack is removed; a
    /// journaled store stays for a resume (which truncates it to its journal's tiles).
    pub fn seal(self, source_digest: u64, path: &Path) -> Result<()> {
        let tmp = self.path.clone();
        let journaled = self.index().uncommitted.is_some();
        let r = (|| {
            let index = self.index();
            let mut keys: Vec<&TileKey> = index.tiles.keys().collect();
            keys.sort();
            let mut bytes = Vec::with_capacity(keys.len() * ENTRY_BYTES + TRAILER_BYTES);
            for k in &keys {
                let e = index.tiles[*k];
                for v in [
                    k.0 as u64, k.1 as u64, k.2 as u64, e.offset, e.len, e.checksum,
                ] {
                    bytes.extend_from_slice(&v.to_le_bytes());
                }
            }
            let sum = checksum(&bytes);
            for v in [source_digest, keys.len() as u64, index.end, sum] {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
            bytes.extend_from_slice(MAGIC);
            self.file
                .write_all_at(&bytes, index.end)
                .map_err(|e| self.io(e))?;
            self.file.sync_all().map_err(|e| self.io(e))?;
            std::fs::rename(&tmp, path).map_err(|cause| Error::Io {
                path: path.to_path_buf(),
                cause,
            })?;
            super::fsync_dir_of(path).map_err(|cause| Error::Io {
                path: path.to_path_buf(),
                cause,
            })
        })();
        if r.is_err() && !journaled {
            let _ = std::fs::remove_file(&tmp);
        }
        r
    }

    /// Opens the pack at `path`: `Ok(None)` when there is none, or it is not a whole pack
    /// of this version (then it is not used, and the tiles are made again), else the store
    /// and its source digest.
    pub fn open_pack(path: &Path) -> Result<Option<(Self, u64)>> {
        let Some(file) = existing(path, std::fs::OpenOptions::new().read(true))? else {
            return Ok(None);
        };
        let io = |cause| Error::Io {
            path: path.to_path_buf(),
            cause,
        };
        let size = file.metadata().map_err(io)?.len();
        if size < HEADER_BYTES + TRAILER_BYTES as u64 {
            return Ok(None);
        }
        let mut head = [0u8; HEADER_BYTES as usize];
        file.read_exact_at(&mut head, 0).map_err(io)?;
        let mut trailer = [0u8; TRAILER_BYTES];
        file.read_exact_at(&mut trailer, size - TRAILER_BYTES as u64)
            .map_err(io)?;
        let word = |b: &[u8], i: usize| {
            let mut w = [0u8; 8];
            w.copy_from_slice(&b[i * 8..i * 8 + 8]);
            u64::from_le_bytes(w)
        };
        if &head[..8] != MAGIC || head[8..12] != VERSION.to_le_bytes() || &trailer[32..] != MAGIC {
            return Ok(None);
        }
        let (digest, count, index_at, sum) = (
            word(&trailer, 0),
            word(&trailer, 1),
            word(&trailer, 2),
            word(&trailer, 3),
        );
        let index_len = count.checked_mul(ENTRY_BYTES as u64);
        let whole = index_len
            .and_then(|n| n.checked_add(index_at))
            .and_then(|n| n.checked_add(TRAILER_BYTES as u64));
        if whole != Some(size) || index_at < HEADER_BYTES {
            return Ok(None);
        }
        let Some(index_len) = index_len.and_then(|n| usize::try_from(n).ok()) else {
            return Ok(None);
        };
        let mut bytes = vec![0u8; index_len];
        file.read_exact_at(&mut bytes, index_at).map_err(io)?;
        if checksum(&bytes) != sum {
            return Ok(None);
        }
        let mut tiles = HashMap::with_capacity(count as usize);
        for e in bytes.chunks_exact(ENTRY_BYTES) {
            let (level, col, row) = (word(e, 0), word(e, 1), word(e, 2));
            let entry = Entry {
                offset: word(e, 3),
                len: word(e, 4),
                checksum: word(e, 5),
            };
            let inside = entry
                .offset
                .checked_add(entry.len)
                .is_some_and(|end| entry.offset >= HEADER_BYTES && end <= index_at);
            let key = (
                usize::try_from(level),
                usize::try_from(col),
                usize::try_from(row),
            );
            let (Ok(level), Ok(col), Ok(row), true) = (key.0, key.1, key.2, inside) else {
                return Ok(None);
            };
            tiles.insert((level, col, row), entry);
        }
        Ok(Some((
            Self {
                file,
                path: path.to_path_buf(),
                index: Mutex::new(Index {
                    tiles,
                    end: index_at,
                    uncommitted: None,
                }),
            },
            digest,
        )))
    }
}

/// The file at `path` opened with `options`, or `None` if there is none.
fn existing(path: &Path, options: &std::fs::OpenOptions) -> Result<Option<File>> {
    match options.open(path) {
        Ok(f) => Ok(Some(f)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(cause) => Err(Error::Io {
            path: path.to_path_buf(),
            cause,
        }),
    }
}

/// A store's first bytes: magic, version, 0.
fn header() -> [u8; HEADER_BYTES as usize] {
    let mut head = [0u8; HEADER_BYTES as usize];
    head[..8].copy_from_slice(MAGIC);
    head[8..12].copy_from_slice(&VERSION.to_le_bytes());
    head
}

/// The temporary name a pack is written under before [`TileFile::seal`] renames it.
pub fn pack_temporary_path(pack: &Path) -> PathBuf {
    let mut s = pack.as_os_str().to_owned();
    s.push(".partial");
    PathBuf::from(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sealed_pack_reads_back_and_a_damaged_one_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.tiles");
        let tmp = pack_temporary_path(&path);
        let store = TileFile::create_pack(&tmp).unwrap();
        store.put((0, 1, 2), b"first tile").unwrap();
        store.put((3, 0, 0), &[7u8; 1000]).unwrap();
        assert!(store.put((0, 1, 2), b"again").is_err());
        store.seal(0xfeed, &path).unwrap();
        assert!(!tmp.exists());
        let (pack, digest) = TileFile::open_pack(&path).unwrap().unwrap();
        assert_eq!(digest, 0xfeed);
        assert_eq!(pack.len(), 2);
        assert_eq!(pack.get((0, 1, 2)).unwrap().unwrap(), b"first tile");
        assert_eq!(pack.get((3, 0, 0)).unwrap().unwrap(), vec![7u8; 1000]);
        assert!(pack.get((1, 0, 0)).unwrap().is_none());
        drop(pack);

        // A flipped byte in a tile is an error naming it; in the index, no pack at all.
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[HEADER_BYTES as usize + 2] ^= 1;
        std::fs::write(&path, &bytes).unwrap();
        let (pack, _) = TileFile::open_pack(&path).unwrap().unwrap();
        let e = pack.get((0, 1, 2)).unwrap_err().to_string();
        assert!(e.contains("tile 1,2 of level 0"), "{e}");
        bytes[HEADER_BYTES as usize + 2] ^= 1;
        let at = bytes.len() - TRAILER_BYTES - 3;
        bytes[at] ^= 1;
        std::fs::write(&path, &bytes).unwrap();
        assert!(TileFile::open_pack(&path).unwrap().is_none());
        // Cut short anywhere: not a pack.
        for cut in [0, 10, bytes.len() / 2, bytes.len() - 1] {
            std::fs::write(&path, &bytes[..cut]).unwrap();
            assert!(
                TileFile::open_pack(&path).unwrap().is_none(),
                "cut at {cut}"
            );
        }
        assert!(TileFile::open_pack(&dir.path().join("none"))
            .unwrap()
            .is_none());
    }

    #[test]
    fn a_journaled_store_resumes_what_its_commits_recorded_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("o.tif.partial.tiles");
        std::fs::write(&path, b"an older store's bytes, emptied").unwrap();
        let (store, kept) = TileFile::journaled(&path, &[]).unwrap();
        assert_eq!(kept, Kept::default());
        assert_eq!(store.len(), 0, "a fresh store is empty");
        store.put((0, 0, 0), &[1u8; 300]).unwrap();
        store.put((0, 1, 0), &[2u8; 200]).unwrap();
        let first = store.commit().unwrap();
        assert_eq!(first.len(), 2);
        assert!(store.commit().unwrap().is_empty(), "nothing new");
        store.put((1, 0, 0), &[3u8; 100]).unwrap();
        let second = store.commit().unwrap();
        assert_eq!(
            second.iter().map(|t| t.key).collect::<Vec<_>>(),
            [(1, 0, 0)]
        );
        // Appended after the last commit, never recorded: a kill here loses it.
        store.put((0, 0, 1), &[4u8; 50]).unwrap();
        drop(store);
        let recorded: Vec<StoredTile> = first.iter().chain(&second).copied().collect();
        let (store, kept) = TileFile::journaled(&path, &recorded).unwrap();
        assert_eq!(
            kept,
            Kept {
                tiles: 3,
                dropped: 0
            }
        );
        assert_eq!(store.get((1, 0, 0)).unwrap().unwrap(), vec![3u8; 100]);
        assert!(!store.contains((0, 0, 1)), "the uncommitted tile is gone");
        let end = HEADER_BYTES + 600;
        assert_eq!(std::fs::metadata(&path).unwrap().len(), end, "truncated");
        // New tiles go after the kept ones.
        store.put((0, 0, 1), &[5u8; 10]).unwrap();
        let third = store.commit().unwrap();
        assert_eq!(third[0].offset, end);
        drop(store);

        // A damaged tile is dropped, the others kept; a recorded tile past the end too.
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[HEADER_BYTES as usize + 310] ^= 0xff;
        std::fs::write(&path, &bytes).unwrap();
        let mut all: Vec<StoredTile> = recorded.iter().chain(&third).copied().collect();
        all.push(StoredTile {
            key: (2, 0, 0),
            offset: end + 10,
            len: 5,
            checksum: 0,
        });
        let (store, kept) = TileFile::journaled(&path, &all).unwrap();
        assert_eq!(
            kept,
            Kept {
                tiles: 3,
                dropped: 2
            }
        );
        assert!(!store.contains((0, 1, 0)), "the damaged tile");
        assert_eq!(store.get((0, 0, 1)).unwrap().unwrap(), vec![5u8; 10]);
        drop(store);
        // A store of another format, or none: nothing kept, a fresh store.
        std::fs::write(&path, b"not a tile store at all").unwrap();
        let (store, kept) = TileFile::journaled(&path, &all).unwrap();
        assert_eq!(
            kept,
            Kept {
                tiles: 0,
                dropped: 5
            }
        );
        assert!(store.is_empty());
        // New tiles never land where a recorded line says another tile was.
        store.put((0, 0, 0), b"new").unwrap();
        assert_eq!(store.commit().unwrap()[0].offset, end + 15);
        drop(store);
        std::fs::remove_file(&path).unwrap();
        let (_, kept) = TileFile::journaled(&path, &all).unwrap();
        assert_eq!(kept.dropped, 5);
        assert!(path.is_file());
        // Unnamed stores and packs are not journaled.
        let unnamed = TileFile::unnamed_in(dir.path()).unwrap();
        unnamed.put((0, 0, 0), b"x").unwrap();
        assert!(unnamed.commit().unwrap().is_empty());
    }

    #[test]
    fn an_unnamed_store_takes_tiles_from_many_threads() {
        let dir = tempfile::tempdir().unwrap();
        let store = TileFile::unnamed_in(dir.path()).unwrap();
        std::thread::scope(|s| {
            for t in 0..4usize {
                let store = &store;
                s.spawn(move || {
                    for i in 0..50usize {
                        store
                            .put((t, i, 0), &vec![(t * 50 + i) as u8; i + 1])
                            .unwrap();
                    }
                });
            }
        });
        assert_eq!(store.len(), 200);
        for t in 0..4usize {
            for i in 0..50usize {
                let b = store.get((t, i, 0)).unwrap().unwrap();
                assert_eq!(b, vec![(t * 50 + i) as u8; i + 1]);
            }
        }
    }
}
