//! Stores of encoded COG tiles: [`TileFile`], tiles appended to one file and found by their
//! key, and its durable form, the **tile pack** a shard leaves beside its part file for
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
//! The source digest ties a pack to what it was made from (the shard's journal: its manifest
//! and its blocks' checksums, [`crate::assemble`]); a pack whose digest does not match is
//! not used. A pack is written under a temporary name, fsynced, then renamed into place, so
//! a pack under its final name is always whole.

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

/// The index and the end of the data.
#[derive(Debug, Default)]
struct Index {
    tiles: HashMap<TileKey, Entry>,
    end: u64,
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
        let io = |cause| Error::Io {
            path: path.to_path_buf(),
            cause,
        };
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .open(path)
            .map_err(io)?;
        let mut head = Vec::with_capacity(HEADER_BYTES as usize);
        head.extend_from_slice(MAGIC);
        head.extend_from_slice(&VERSION.to_le_bytes());
        head.extend_from_slice(&0u32.to_le_bytes());
        file.write_all(&head).map_err(io)?;
        Ok(Self {
            file,
            path: path.to_path_buf(),
            index: Mutex::new(Index {
                tiles: HashMap::new(),
                end: HEADER_BYTES,
            }),
        })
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
                     damaged (a shard's pack: delete it and run that shard again, which only \
                     rewrites the pack)"
                ),
            ),
        }
    }

    /// Makes a pack of this store (made by [`Self::create_pack`]): writes the index and the
    /// trailer with `source_digest`, fsyncs, and renames it to `path` (then fsyncs the
    /// directory). On error the temporary file is removed.
    pub fn seal(self, source_digest: u64, path: &Path) -> Result<()> {
        let tmp = self.path.clone();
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
        if r.is_err() {
            let _ = std::fs::remove_file(&tmp);
        }
        r
    }

    /// Opens the pack at `path`: `Ok(None)` when there is none, or it is not a whole pack
    /// of this version (then it is not used, and the tiles are made again), else the store
    /// and its source digest.
    pub fn open_pack(path: &Path) -> Result<Option<(Self, u64)>> {
        let file = match File::open(path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(cause) => {
                return Err(Error::Io {
                    path: path.to_path_buf(),
                    cause,
                })
            }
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
                }),
            },
            digest,
        )))
    }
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
