//! A COG built incrementally from its base rows: rows pushed in order go through the
//! [`Pyramid`] (base tiles and overviews at once), each batch of tiles they complete is
//! encoded on the rayon pool in the background while the caller goes on, and
//! [`CogBuilder::write`] lays the file out from the encoded tiles without decoding any.
//!
//! Two callers feed it: the engine's writer stage, with strips of tile rows as the blocks
//! complete them (so the tiles are encoded while the kernel still runs and the finish is a
//! copy), and [`super::from_staging`], with the rows of a finished staging file.
//!
//! **Spill.** The COG puts the smallest overview first, and its last tile is known only after
//! the last base row, so encoded tiles are appended to an unnamed spill file beside the output
//! (`O_TMPFILE`: no name that could meet an input, gone with the process whatever happens) and
//! copied from there, undecoded, into the COG. Disk: the spill holds the compressed output
//! once more until the COG is written.
//!
//! **Memory.** The pyramid's bound ([`Pyramid::memory_bound_bytes`]), the raw tiles of at most
//! [`MAX_BATCHES`] batches being encoded (a batch is the tiles one push completed: at most a
//! tile row of the base and, under half as many, of the overviews), and 16 bytes of index per
//! tile. [`CogBuilder::memory_bytes`] bounds it from the sizes alone.
//!
//! **Threads.** Batches are encoded on rayon's global pool, or on a pool of the builder's
//! own when its threads are to be bounded ([`BuildOptions::encode_threads`]: each holds a
//! codec's state), never on the caller's: the engine's writer calls from its own thread
//! while the kernel's pool may be waiting on the writer's queue, so an encode that needed a
//! kernel thread could wait for ever (and a caller inside the pool it waits on, with one
//! thread, would).

use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex};

use rayon::prelude::*;

use super::cog::{write_cog, BigTiff, CogConfig, CogSummary, GeoTags};
use super::encode::{encode_tile, TileEncoding};
use super::overview::{LevelTile, Pyramid, PyramidConfig, Sample};
use super::{Compression, Predictor, Resampling};
use crate::error::{Error, Result};

/// Batches of tiles being encoded at once; a push waits while this many are in flight.
pub const MAX_BATCHES: usize = 2;

/// How the COG is laid out and encoded (the source's sizes and georeferencing aside).
#[derive(Debug, Clone, PartialEq)]
pub struct BuildOptions {
    /// Tile size: 256, 512 or 1024.
    pub tile: usize,
    /// Compression.
    pub codec: Compression,
    /// Compression level (`None`: GDAL's default for the codec).
    pub level: Option<u32>,
    /// Whether to use GDAL's predictor for the sample type (ignored without compression).
    pub predictor: bool,
    /// Whether to build overviews.
    pub overviews: bool,
    /// Overview resampling.
    pub resampling: Resampling,
    /// BigTIFF or not.
    pub bigtiff: BigTiff,
    /// Threads that encode at once: a pool of the builder's own of that many (each holds its
    /// codec's state: a memory bound counts them), or `None` for rayon's global pool.
    pub encode_threads: Option<usize>,
}

impl Default for BuildOptions {
    /// 512 tiles, DEFLATE at level 6 with the predictor, AVERAGE overviews: what the engine's
    /// finish asks GDAL's COG driver for.
    fn default() -> Self {
        Self {
            tile: 512,
            codec: Compression::Deflate,
            level: None,
            predictor: true,
            overviews: true,
            resampling: Resampling::Average,
            bigtiff: BigTiff::Auto,
            encode_threads: None,
        }
    }
}

impl BuildOptions {
    /// The tile encoding for samples of type `T`.
    pub fn encoding<T: Sample>(&self) -> TileEncoding {
        let base = if self.predictor {
            TileEncoding::gdal(self.codec, T::TYPE)
        } else {
            TileEncoding {
                codec: self.codec,
                level: None,
                predictor: Predictor::None,
            }
        };
        TileEncoding {
            level: self.level,
            ..base
        }
    }
}

impl BuildOptions {
    /// The layout of a `width` x `height` COG of `bands` samples of `T` per pixel with these
    /// options and `geo`'s tags, checked.
    pub fn cog_config<T: Sample>(
        &self,
        (width, height): (usize, usize),
        bands: usize,
        geo: GeoTags,
    ) -> Result<CogConfig> {
        let config = CogConfig {
            width,
            height,
            tile: self.tile,
            sample_type: T::TYPE,
            bands,
            encoding: self.encoding::<T>(),
            overviews: self.overviews,
            bigtiff: self.bigtiff,
            geo,
        };
        config.validate()?;
        Ok(config)
    }
}

/// The key of a tile: level, column, row.
type Key = (usize, usize, usize);

/// Encoded tiles waiting for the COG: appended to an unnamed file, found by their key.
struct Spill {
    /// `None` once [`CogBuilder::write`] took it.
    file: Option<std::io::BufWriter<std::fs::File>>,
    /// Where each tile's bytes start in the file, and how many there are.
    index: std::collections::HashMap<Key, (u64, usize)>,
    end: u64,
    /// The first failure of a background encode or append.
    failed: Option<Error>,
}

/// What the background encodes share with the builder.
struct Shared {
    spill: Mutex<Spill>,
    /// Batches in flight, and the signal that one ended.
    in_flight: Mutex<usize>,
    ended: Condvar,
}

impl Shared {
    fn spill(&self) -> std::sync::MutexGuard<'_, Spill> {
        self.spill.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Waits until at most `n` batches are in flight.
    fn wait_for_at_most(&self, n: usize) {
        let mut busy = self.in_flight.lock().unwrap_or_else(|p| p.into_inner());
        while *busy > n {
            busy = self.ended.wait(busy).unwrap_or_else(|p| p.into_inner());
        }
    }
}

/// The incremental COG builder (see the module docs).
pub struct CogBuilder<T: Sample> {
    config: CogConfig,
    pyramid: Pyramid<T>,
    shared: Arc<Shared>,
    /// Tiles completed by the rows pushed since the last batch was sent.
    pending: Vec<LevelTile<T>>,
    /// Where the spill lives (named in its errors).
    spill_dir: PathBuf,
    /// The pool batches are encoded on ([`BuildOptions::encode_threads`]); `None`: rayon's
    /// global one.
    pool: Option<Arc<rayon::ThreadPool>>,
}

impl<T: Sample> std::fmt::Debug for CogBuilder<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CogBuilder")
            .field("width", &self.config.width)
            .field("height", &self.config.height)
            .field("tile", &self.config.tile)
            .finish()
    }
}

impl<T: Sample> CogBuilder<T> {
    /// A builder for a `width` x `height` COG of `bands` bands (1, or 4 for RGBA) with
    /// `nodata` (one band only), georeferenced by `geo`; its spill lives in `spill_dir`.
    pub fn new(
        (width, height): (usize, usize),
        bands: usize,
        nodata: Option<f64>,
        geo: GeoTags,
        options: &BuildOptions,
        spill_dir: &Path,
    ) -> Result<Self> {
        let encoding = options.encoding::<T>();
        encoding.validate(T::TYPE)?;
        let pyramid = Pyramid::<T>::new(PyramidConfig {
            width,
            height,
            tile: options.tile,
            bands,
            nodata,
            resampling: options.resampling,
            overviews: options.overviews,
            emit_base: true,
        })?;
        let config = options.cog_config::<T>((width, height), bands, geo)?;
        let pool = match options.encode_threads {
            None => None,
            Some(n) => Some(Arc::new(crate::io::bounded_pool(n, "ao-cog")?)),
        };
        let spill = tempfile::tempfile_in(spill_dir).map_err(|cause| Error::Io {
            path: spill_dir.to_path_buf(),
            cause,
        })?;
        Ok(Self {
            config,
            pyramid,
            shared: Arc::new(Shared {
                spill: Mutex::new(Spill {
                    file: Some(std::io::BufWriter::with_capacity(1 << 20, spill)),
                    index: std::collections::HashMap::new(),
                    end: 0,
                    failed: None,
                }),
                in_flight: Mutex::new(0),
                ended: Condvar::new(),
            }),
            pending: Vec::new(),
            spill_dir: spill_dir.to_path_buf(),
            pool,
        })
    }

    /// Bytes a builder for a COG `width` cells wide of `bytes_per_cell` (all bands) with
    /// `tile`-sided tiles holds at most: the pyramid's bands (under `width * (2 tile + 10)`
    /// cells, [`super::overview`]) and [`MAX_BATCHES`] batches of raw tiles, plus the batch
    /// being collected (each under one and a half tile rows of the base), the index aside.
    pub fn memory_bytes(width: usize, bytes_per_cell: usize, tile: usize) -> usize {
        let row = width.saturating_mul(bytes_per_cell);
        let batches = (MAX_BATCHES + 1).saturating_mul(tile.saturating_mul(3) / 2);
        row.saturating_mul(
            tile.saturating_mul(2)
                .saturating_add(10)
                .saturating_add(batches),
        )
    }

    /// Rows pushed so far.
    pub fn rows_in(&self) -> usize {
        self.pyramid.rows_in()
    }

    /// Pushes the next base rows (whole rows, `width * bands` samples each, pixel-interleaved)
    /// and starts encoding the tiles they complete.
    pub fn push_rows(&mut self, rows: &[T]) -> Result<()> {
        let n = self.config.width * self.config.bands;
        if n == 0 || !rows.len().is_multiple_of(n) {
            return Err(Error::Internal {
                stage: "COG builder",
                message: format!("{} samples are not whole rows of {n}", rows.len()),
            });
        }
        for row in rows.chunks_exact(n) {
            let pending = &mut self.pending;
            self.pyramid.push_row(row, &mut |t| {
                pending.push(t);
                Ok::<(), Error>(())
            })?;
        }
        self.send_batch()?;
        self.check_failed()
    }

    /// The first error of a background encode, if any.
    fn check_failed(&self) -> Result<()> {
        match self.shared.spill().failed.take() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    /// Hands the pending tiles to the pool (waiting while [`MAX_BATCHES`] are in flight).
    fn send_batch(&mut self) -> Result<()> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let batch = std::mem::take(&mut self.pending);
        self.shared.wait_for_at_most(MAX_BATCHES - 1);
        {
            let mut busy = self
                .shared
                .in_flight
                .lock()
                .unwrap_or_else(|p| p.into_inner());
            *busy += 1;
        }
        let shared = Arc::clone(&self.shared);
        let (tile, bands, encoding) = (self.config.tile, self.config.bands, self.config.encoding);
        let dir = self.spill_dir.clone();
        let job = move || {
            let done: Vec<(Key, Result<Vec<u8>>)> = batch
                .into_par_iter()
                .map(|t| {
                    let bytes = encode_tile(T::as_samples(&t.samples), tile, bands, &encoding);
                    ((t.level, t.col, t.row), bytes)
                })
                .collect();
            {
                let mut spill = shared.spill();
                for (key, r) in done {
                    let r = r.and_then(|b| {
                        let file = spill.file.as_mut().ok_or_else(|| Error::Internal {
                            stage: "COG builder",
                            message: "a tile was encoded after the COG was written".into(),
                        })?;
                        file.write_all(&b).map_err(|cause| Error::Io {
                            path: dir.clone(),
                            cause,
                        })?;
                        let at = spill.end;
                        spill.index.insert(key, (at, b.len()));
                        spill.end += b.len() as u64;
                        Ok(())
                    });
                    if let Err(e) = r {
                        spill.failed.get_or_insert(e);
                    }
                }
            }
            let mut busy = shared.in_flight.lock().unwrap_or_else(|p| p.into_inner());
            *busy -= 1;
            shared.ended.notify_all();
        };
        match &self.pool {
            Some(pool) => pool.spawn(job),
            None => rayon::spawn(job),
        }
        Ok(())
    }

    /// Writes the COG to `out` (`out_path` names it in errors) once every row was pushed:
    /// waits for the encodes, then copies the tiles in COG order, calling `progress` with the
    /// fraction of tiles copied.
    pub fn write<W: Write + Seek>(
        mut self,
        out: &mut W,
        out_path: &Path,
        progress: &mut dyn FnMut(f64),
    ) -> Result<CogSummary> {
        if !self.pyramid.is_complete() {
            return Err(Error::Internal {
                stage: "COG builder",
                message: format!(
                    "{} of {} rows were pushed",
                    self.pyramid.rows_in(),
                    self.config.height
                ),
            });
        }
        self.send_batch()?;
        self.shared.wait_for_at_most(0);
        self.check_failed()?;
        let spill_io = |cause| Error::Io {
            path: self.spill_dir.clone(),
            cause,
        };
        let (file, mut index) = {
            let mut spill = self.shared.spill();
            (spill.file.take(), std::mem::take(&mut spill.index))
        };
        let mut file = file
            .ok_or_else(|| Error::Internal {
                stage: "COG builder",
                message: "the COG was already written".into(),
            })?
            .into_inner()
            .map_err(|e| spill_io(e.into_error()))?;
        let total = index.len().max(1) as f64;
        let mut copied = 0usize;
        let summary = write_cog(
            out,
            out_path,
            &self.config,
            &mut |l: usize, c: usize, r: usize| {
                copied += 1;
                if copied.is_multiple_of(64) {
                    progress(copied as f64 / total);
                }
                let (at, len) = index.remove(&(l, c, r)).ok_or_else(|| Error::Write {
                    path: out_path.to_path_buf(),
                    message: format!("tile {c},{r} of level {l} was never encoded"),
                })?;
                let mut bytes = vec![0u8; len];
                file.seek(SeekFrom::Start(at)).map_err(spill_io)?;
                file.read_exact(&mut bytes).map_err(spill_io)?;
                Ok(bytes)
            },
        )?;
        progress(1.0);
        Ok(summary)
    }
}

impl<T: Sample> Drop for CogBuilder<T> {
    /// Waits for the encodes still running: they hold the spill, which goes with the builder.
    fn drop(&mut self) {
        self.shared.wait_for_at_most(0);
    }
}
