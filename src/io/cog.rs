//! The output file, from first tile to finished COG. Owned by exactly one writer thread.
//!
//! 1. **Staging**: a tiled (512 x 512), sparse GeoTIFF `OUT.partial.tif` receives each finished
//!    block as it arrives (blocks need not align with tiles: GDAL merges partial tiles),
//!    except in a render staged in its tile store alone
//!    ([`super::journal::Staged::Tiles`], which has none: [`finish_tiles_only`]).
//!    `u8` and `u16` outputs get the nodata value 0 (valid cells are at least 1), RGB an
//!    alpha band, `f32` NaN nodata ([`super::sink`]); no mask band, so the COG has none
//!    either. Its metadata holds the [`super::sink::Provenance`]. Blocks
//!    whose core is all nodata are never written: sparse tiles read back as nodata. The
//!    staging file is uncompressed when its full size fits in a quarter of the free space of
//!    its file system ([`staging_compressed`]), else ZSTD with a predictor. It is created at
//!    level 1, but GDAL 3.6 keeps no compression level for a GeoTIFF reopened in update mode
//!    (neither open nor configuration options set it), so after the first commit tiles are
//!    compressed at ZSTD's default level 9, several times the writer's CPU of level 1 or of
//!    no compression, for the same ratio (docs/performance.md). That CPU is taken from the
//!    kernel, hence no compression whenever the disk allows.
//! 2. **Commit** ([`Staging::commit`]): close the dataset (this, not `FlushCache`, is what
//!    makes GDAL write every tile and the directory), fsync the file, reopen it; then fsync
//!    the workers' tile store ([`super::block_tiles::BlockTiles::commit`]). Only after a
//!    commit may the journal record the blocks and tiles written before it. A render that makes its
//!    COG skips the last commit: the finish follows at once, and only if it fails is the file
//!    made durable and the rest journaled ([`Staging::finish`]).
//! 3. **Finish** ([`Staging::finish`], [`Staging::finish_tiles`]): the staging file becomes
//!    `OUT.partial.cog.tif` with the [`super::sink::CogOptions`] (codec, level, tile size,
//!    overviews and their resampling; by default DEFLATE, 512, AVERAGE overviews) and the
//!    staging file's metadata, written by terrain-ao's own COG writer ([`super::tiff`]). By
//!    default the workers have encoded each block's base tiles and the overview tiles as
//!    the blocks completed them ([`super::block_tiles`]; at odd sizes the writer makes the
//!    overview tiles from strips of the base instead, in the crate-private
//!    `io::overview_feed`), so the finish makes only the tiles of blocks a resume found done
//!    or all nodata (and those over them) and copies. An assembly
//!    copies its shards' tiles likewise, and a render with `stream_cog` has built the COG
//!    as its blocks came ([`super::cog_stream`]). Otherwise (block sizes that are not
//!    multiples of the tile size, or `encode_on_workers` off) the staging file is read once,
//!    the overviews built from its rows and every tile encoded on the rayon pool; the bytes
//!    are the same either way. When that writer's rows (a few tile rows of the full width,
//!    [`memory_bytes`](super::tiff::from_staging::memory_bytes)) would not fit in the memory
//!    budget beside GDAL's cache, GDAL's COG driver makes the file instead, within its block
//!    cache ([`FinishedBy`] says which,
//!    and the CLI's summary names GDAL's). The file is fsynced and renamed to `OUT`,
//!    and the staging file and journal are removed. `OUT` therefore only ever appears
//!    complete. An uncompressed COG that cannot fit in the free space is refused before the
//!    copy; a copy that fails on a full disk says so (GDAL's own last message there is about
//!    a directory or block it could not read back). Either way the finishing file goes and
//!    the staging file and journal stay, so a re-run with room finishes.
//!
//! This module owns steps 1 and 2 (the staging file, the encoded [`Tile`]s and their
//! checksums, reading tiles back); step 3's work is in the crate-private `io::finish`, whose
//! public names ([`finish_encoded`], [`cog_tags_for`], [`FinishedBy`], ...) are re-exported here.

use std::ffi::CString;
use std::path::{Path, PathBuf};

use gdal::raster::{Buffer, RasterCreationOptions};
use gdal::{Dataset, DatasetOptions, DriverManager, GdalOpenFlags, Metadata};

use super::cog_stream::CogStream;
use super::finish::{dataset_metadata, make_cog, sample_type_of, set_output_metadata};
use super::sink::{quantise_into, Compression, OutputSpec, OutputType, StagingCodec};
use super::tiff::from_staging::staging_geo;
use super::{fsync_path, gdal_message};
use crate::engine::buffers::RenderBuffers;
use crate::error::{Error, Result};
use crate::grid::Window;

pub use super::finish::{
    cog_tags_for, finish_encoded, room_for_worker_tiles, CogTags, FinishedBy, WriteEncoded,
};

/// A finished block, encoded for the output type.
#[derive(Debug, Clone)]
pub struct Tile {
    /// Where it goes, in output coordinates.
    pub window: Window,
    /// The samples (row-major, `window` sized).
    pub data: TileData,
}

/// Samples of a [`Tile`].
#[derive(Debug, Clone)]
#[non_exhaustive]
pub enum TileData {
    /// `max(1, round(255 A))`, 0 at nodata.
    U8(Vec<u8>),
    /// `max(1, round(65535 A))`, 0 at nodata.
    U16(Vec<u16>),
    /// A, NaN at nodata.
    F32(Vec<f32>),
    /// Red, green and blue planes (one after the other) and the alpha plane (255 valid, 0
    /// nodata).
    Rgb(Vec<u8>, Vec<u8>),
}

/// A checksum against lost or torn writes, not a cryptographic hash: FNV-1a 64 over the
/// little-endian 64-bit words of each part (the last one zero-padded), the words dealt round
/// robin to four lanes so that four multiply chains run at once (one chain was a large share
/// of the writer thread's time), then the lanes and each part's length folded in, FNV style.
#[derive(Debug, Clone)]
pub struct LaneHash {
    h: u64,
}

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;

impl Default for LaneHash {
    fn default() -> Self {
        Self::new()
    }
}

impl LaneHash {
    /// An empty hash.
    pub fn new() -> Self {
        Self { h: FNV_OFFSET }
    }

    /// Hashes one part (a byte string).
    pub fn part(&mut self, bytes: &[u8]) {
        let mut lanes = [FNV_OFFSET; 4];
        let mut groups = bytes.chunks_exact(32);
        for g in &mut groups {
            for (lane, w) in lanes.iter_mut().zip(g.chunks_exact(8)) {
                let mut b = [0u8; 8];
                b.copy_from_slice(w);
                *lane = (*lane ^ u64::from_le_bytes(b)).wrapping_mul(FNV_PRIME);
            }
        }
        let rest = groups.remainder();
        for (lane, w) in lanes.iter_mut().zip(rest.chunks(8)) {
            let mut b = [0u8; 8];
            b[..w.len()].copy_from_slice(w);
            *lane = (*lane ^ u64::from_le_bytes(b)).wrapping_mul(FNV_PRIME);
        }
        for x in lanes.into_iter().chain([bytes.len() as u64]) {
            self.h = (self.h ^ x).wrapping_mul(FNV_PRIME);
        }
    }

    /// Hashes one part made of the byte encodings of `values` (gathered into one byte buffer
    /// first: the u16 and f32 outputs, not the common u8 one).
    pub fn part_of<T: Copy, const N: usize>(&mut self, values: &[T], bytes: impl Fn(T) -> [u8; N]) {
        let mut all = vec![0u8; values.len() * N];
        for (dst, &v) in all.chunks_exact_mut(N).zip(values) {
            dst.copy_from_slice(&bytes(v));
        }
        self.part(&all);
    }

    /// The checksum.
    pub fn finish(&self) -> u64 {
        self.h
    }
}

impl Tile {
    /// Encodes A values (NaN = nodata) of `window` for `output_type`.
    ///
    /// Serial, on the calling thread: a block's compute task encodes while the pool's other
    /// threads go on with the next block's kernel (a parallel encode here stalled every
    /// worker on one block's last pass).
    pub fn encode(window: Window, a: Vec<f32>, output_type: OutputType) -> Tile {
        Self::encode_in(window, a, output_type, &RenderBuffers::new(0))
    }

    /// `window` all nodata, encoded for `output_type` (what an all-nodata block's checksum
    /// is of, and what clears a window).
    pub fn nodata(window: Window, output_type: OutputType) -> Tile {
        Self::encode(window, vec![f32::NAN; window.cells()], output_type)
    }

    /// [`Tile::encode`] with the sample and alpha buffers taken from `buffers`, to which `a`
    /// goes back when the tile does not keep it.
    pub fn encode_in(
        window: Window,
        a: Vec<f32>,
        output_type: OutputType,
        buffers: &RenderBuffers,
    ) -> Tile {
        let alpha = |a: &[f32]| -> Vec<u8> {
            let mut m = buffers.bytes.take(a.len(), 0);
            for (m, x) in m.iter_mut().zip(a) {
                *m = if x.is_nan() { 0 } else { 255 };
            }
            m
        };
        let data = match output_type {
            OutputType::F32 => {
                return Tile {
                    window,
                    data: TileData::F32(a),
                }
            }
            OutputType::U8 => {
                let mut v = buffers.bytes.take(a.len(), 0);
                quantise_into(&a, &mut v);
                TileData::U8(v)
            }
            OutputType::U16 => {
                let mut v = vec![0u16; a.len()];
                quantise_into(&a, &mut v);
                TileData::U16(v)
            }
            OutputType::Rgb { light, shadow } => {
                let n = a.len();
                let mut planes = vec![0u8; 3 * n];
                for (ch, plane) in planes.chunks_mut(n).enumerate() {
                    let (s0, l0) = (shadow[ch] as f64, light[ch] as f64);
                    for (p, &x) in plane.iter_mut().zip(&a) {
                        if !x.is_nan() {
                            *p = (s0 + x.clamp(0.0, 1.0) as f64 * (l0 - s0)).round() as u8;
                        }
                    }
                }
                TileData::Rgb(planes, alpha(&a))
            }
        };
        buffers.values.give(a);
        Tile { window, data }
    }

    /// Hands the tile's buffers back to `buffers`.
    pub fn recycle(self, buffers: &RenderBuffers) {
        match self.data {
            TileData::F32(v) => buffers.values.give(v),
            TileData::U8(v) => buffers.bytes.give(v),
            TileData::U16(_) => {}
            TileData::Rgb(_, alpha) => buffers.bytes.give(alpha),
        }
    }

    /// Checksum of the encoded samples, as the journal records it, so a resumed render can
    /// verify that a block really is in the partial file: [`LaneHash`] over the samples'
    /// little-endian bytes (RGB: the colour planes, then the alpha plane). All NaNs of an f32
    /// tile hash alike (GDAL may not keep a NaN's payload).
    pub fn checksum(&self) -> u64 {
        let mut h = LaneHash::new();
        match &self.data {
            TileData::U8(v) => h.part(v),
            TileData::Rgb(v, alpha) => {
                h.part(v);
                h.part(alpha);
            }
            TileData::U16(v) => h.part_of(v, |x| x.to_le_bytes()),
            TileData::F32(v) => {
                h.part_of(v, |x| if x.is_nan() { f32::NAN } else { x }.to_le_bytes());
            }
        }
        h.finish()
    }

    /// Heap bytes held by the tile.
    pub fn bytes(&self) -> usize {
        match &self.data {
            TileData::U8(v) => v.len(),
            TileData::U16(v) => 2 * v.len(),
            TileData::F32(v) => 4 * v.len(),
            TileData::Rgb(v, alpha) => v.len() + alpha.len(),
        }
    }
}

/// The staging GeoTIFF of a render.
pub struct Staging {
    spec: OutputSpec,
    path: PathBuf,
    ds: Option<Dataset>,
    /// The COG's georeferencing tags and nodata value, made ahead of the finish
    /// ([`Staging::prepare_finish`]).
    tags: Option<CogTags>,
}

impl std::fmt::Debug for Staging {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Staging").field("path", &self.path).finish()
    }
}

/// Path of the staging file for `output`.
pub fn staging_path(output: &Path) -> PathBuf {
    super::sink::partial_path(output)
}

/// Path of the COG being finished for `output`.
pub fn finishing_path(output: &Path) -> PathBuf {
    let mut s = output.as_os_str().to_owned();
    s.push(".partial.cog.tif");
    PathBuf::from(s)
}

impl Staging {
    fn err(&self, message: String) -> Error {
        Error::Write {
            path: self.path.clone(),
            message,
        }
    }

    /// Creates a new, empty staging file at `path` for `spec` (replacing any old one).
    pub fn create(spec: &OutputSpec, path: &Path) -> Result<Self> {
        let path = path.to_path_buf();
        let werr = |message: String| Error::Write {
            path: path.clone(),
            message,
        };
        let _ = std::fs::remove_file(&path);
        let driver =
            DriverManager::get_driver_by_name("GTiff").map_err(|e| werr(gdal_message(e)))?;
        let mut opts = RasterCreationOptions::new();
        // The staging file is an intermediate (the COG is compressed as asked): when it must
        // be compressed, ZSTD with a predictor, at level 1 until the first commit reopens it
        // (then GDAL's default, 9: see the module doc).
        let predictor = if spec.output_type == OutputType::F32 {
            "3"
        } else {
            "2"
        };
        let mut kv = vec![
            ("TILED", "YES"),
            ("BLOCKXSIZE", "512"),
            ("BLOCKYSIZE", "512"),
            ("SPARSE_OK", "TRUE"),
            ("BIGTIFF", "IF_SAFER"),
        ];
        if !staging_compressed(spec, &path) {
            kv.push(("COMPRESS", "NONE"));
        } else {
            kv.extend([
                ("COMPRESS", "ZSTD"),
                ("ZSTD_LEVEL", "1"),
                ("PREDICTOR", predictor),
            ]);
        }
        for (k, v) in kv {
            opts.add_name_value(k, v)
                .map_err(|e| werr(gdal_message(e)))?;
        }
        let ds = match spec.output_type {
            OutputType::U8 | OutputType::Rgb { .. } => driver
                .create_with_band_type_with_options::<u8, _>(
                    &path,
                    spec.width,
                    spec.height,
                    spec.output_type.bands(),
                    &opts,
                ),
            OutputType::U16 => driver.create_with_band_type_with_options::<u16, _>(
                &path,
                spec.width,
                spec.height,
                1,
                &opts,
            ),
            OutputType::F32 => driver.create_with_band_type_with_options::<f32, _>(
                &path,
                spec.width,
                spec.height,
                1,
                &opts,
            ),
        }
        .map_err(|e| werr(gdal_message(e)))?;
        let mut staging = Staging {
            spec: spec.clone(),
            path,
            ds: Some(ds),
            tags: None,
        };
        staging.init_metadata()?;
        staging.commit()?;
        Ok(staging)
    }

    fn init_metadata(&mut self) -> Result<()> {
        let spec = self.spec.clone();
        let ds = self.ds.as_mut().expect("open staging dataset");
        set_output_metadata(ds, &spec).map_err(|e| self.err(gdal_message(e)))
    }

    /// Reopens the existing staging file at `path` to resume a render; checks its size.
    pub fn reopen(spec: &OutputSpec, path: &Path) -> Result<Self> {
        let path = path.to_path_buf();
        let mut s = Staging {
            spec: spec.clone(),
            path,
            ds: None,
            tags: None,
        };
        s.open()?;
        let ds = s.ds.as_ref().expect("opened");
        if ds.raster_size() != (spec.width, spec.height) {
            return Err(s.err(format!(
                "staging file is {:?}, expected {} x {}",
                ds.raster_size(),
                spec.width,
                spec.height
            )));
        }
        Ok(s)
    }

    fn open(&mut self) -> Result<()> {
        let options = DatasetOptions {
            open_flags: GdalOpenFlags::GDAL_OF_RASTER
                | GdalOpenFlags::GDAL_OF_UPDATE
                | GdalOpenFlags::GDAL_OF_VERBOSE_ERROR,
            ..Default::default()
        };
        let ds = Dataset::open_ex(&self.path, options).map_err(|e| self.err(gdal_message(e)))?;
        self.ds = Some(ds);
        Ok(())
    }

    /// Lets GDAL compress and write the tiles it holds now, on this (the writer's) thread,
    /// while the workers compute, instead of all at the next commit. Never a commit: nothing
    /// is journaled on the strength of it (GDAL's `FlushCache` does not make a file durable).
    pub fn flush(&mut self) -> Result<()> {
        // GDALFlushCache reports nothing before GDAL 3.7 (the `gdal` crate's `flush_cache`
        // then always succeeds), and a commit's close finds nothing left to write: a tile
        // write that failed here (a full disk) would go unnoticed and its block be
        // journaled. So GDAL's error state is read around it, as around `close`.
        let ds = self.ds.as_mut().expect("open staging dataset");
        let r = checked_by_error_state(|| ds.flush_cache().map_err(gdal_message));
        r.map_err(|m| self.err(format!("writing the partial output: {m}")))
    }

    /// Writes a tile into the staging file (not yet durable: see [`Staging::commit`]) and
    /// gives it back, its buffers to reuse.
    pub fn write(&mut self, tile: Tile) -> Result<Tile> {
        let w = tile.window;
        let pos = (w.col as isize, w.row as isize);
        let size = (w.width, w.height);
        let ds = self.ds.as_ref().expect("open staging dataset");
        // GDAL borrows each buffer inside a `Buffer`; they come back out for reuse.
        fn put<T: gdal::raster::GdalType + Copy>(
            band: &mut gdal::raster::RasterBand<'_>,
            pos: (isize, isize),
            size: (usize, usize),
            v: Vec<T>,
        ) -> std::result::Result<Vec<T>, gdal::errors::GdalError> {
            let mut buf = Buffer::new(size, v);
            band.write(pos, size, &mut buf)?;
            Ok(buf.into_shape_and_vec().1)
        }
        let r = (|| {
            let mut band = ds.rasterband(1)?;
            let data = match tile.data {
                TileData::F32(v) => TileData::F32(put(&mut band, pos, size, v)?),
                TileData::U8(v) => TileData::U8(put(&mut band, pos, size, v)?),
                TileData::U16(v) => TileData::U16(put(&mut band, pos, size, v)?),
                TileData::Rgb(v, alpha) => {
                    let n = w.cells();
                    for b in 0..3 {
                        let plane = v[b * n..(b + 1) * n].to_vec();
                        ds.rasterband(b + 1)?
                            .write(pos, size, &mut Buffer::new(size, plane))?;
                    }
                    let alpha = put(&mut ds.rasterband(4)?, pos, size, alpha)?;
                    TileData::Rgb(v, alpha)
                }
            };
            Ok::<Tile, gdal::errors::GdalError>(Tile { window: w, data })
        })();
        r.map_err(|e| self.err(format!("block at {w}: {}", gdal_message(e))))
    }

    /// Resume: clears each of `tiles` (output windows of whole staging tiles) that cannot be
    /// read back, by writing it whole as nodata (a whole-tile write does not read the old
    /// one), and returns how many it cleared. A write cut short by a full disk or a kill can
    /// leave such a tile; the journal then records no block in it (a recorded block's tile
    /// was read back to verify it), but writing any block into it would first have to read
    /// it, and fail.
    pub fn clear_unreadable(&mut self, tiles: &[Window]) -> Result<usize> {
        let mut cleared = 0;
        for &w in tiles {
            if self.read_back(w).is_ok() {
                continue;
            }
            let _ = super::take_gdal_errors(); // the failed read's messages
            let empty = Tile::nodata(w, self.spec.output_type);
            self.write(empty)
                .map_err(|e| self.err(format!("clearing the damaged tile at {w}: {e}")))?;
            cleared += 1;
        }
        Ok(cleared)
    }

    /// Resume: writes each of `windows` (output windows) as nodata, e.g. the blocks whose
    /// recorded checksum did not match (a block computed again as all nodata writes
    /// nothing, so its old cells would stay). Their tiles must be readable (a partial
    /// tile's write reads it first).
    pub fn clear(&mut self, windows: &[Window]) -> Result<()> {
        for &w in windows {
            let empty = Tile::nodata(w, self.spec.output_type);
            self.write(empty)
                .map_err(|e| self.err(format!("clearing the unverified block at {w}: {e}")))?;
        }
        Ok(())
    }

    /// Makes everything written so far durable: close, fsync, reopen.
    pub fn commit(&mut self) -> Result<()> {
        self.close()?;
        self.open()
    }

    /// The last commit of a render that makes no COG now (a shard, or one that failed
    /// elsewhere): everything written durable, and the file left closed for a re-run or
    /// `assemble`.
    pub fn seal(&mut self) -> Result<()> {
        self.close()
    }

    /// Makes the COG's georeferencing tags now ([`cog_tags_for`]: GDAL and PROJ turn the
    /// CRS into GeoTIFF keys, tens of milliseconds on a thread's first use of PROJ), so that
    /// the finish, after the last block, does not. Called on the thread that read the
    /// input's CRS. A failure here is only retried, and reported, by the finish.
    pub fn prepare_finish(&mut self) {
        if self.tags.is_none() {
            self.tags = cog_tags_for(&self.spec).ok();
        }
    }

    fn close(&mut self) -> Result<()> {
        self.close_unsynced()?;
        fsync_path(&self.path).map_err(|e| self.err(format!("fsync: {e}")))
    }

    /// Closes the dataset (every tile written to the file, not yet durable).
    fn close_unsynced(&mut self) -> Result<()> {
        if let Some(ds) = self.ds.take() {
            // GDALClose reports nothing before GDAL 3.7 (the `gdal` crate's `close` then
            // always succeeds), yet it is where deferred tile writes fail, e.g. on a full
            // disk. Read GDAL's error state around it instead.
            checked_by_error_state(|| ds.close().map_err(gdal_message))
                .map_err(|m| self.err(format!("closing the partial output: {m}")))?;
        }
        Ok(())
    }

    /// The open dataset, to read back what was written through it (on the writer's own
    /// thread); `None` while it is closed (only ever inside a commit or after the seal).
    pub(crate) fn dataset(&self) -> Option<&Dataset> {
        self.ds.as_ref()
    }

    /// Reads `window` back from the (open) staging file as a tile of the spec's type.
    pub fn read_back(&self, window: Window) -> Result<Tile> {
        let ds = self.ds.as_ref().expect("open staging dataset");
        read_tile(ds, window, self.spec.output_type)
    }

    /// What a [`CogStream`] of this output needs: the COG's georeferencing and metadata tags
    /// and the nodata value, read from the staging file as its finish reads them.
    pub fn cog_tags(&self) -> Result<CogTags> {
        let ds = self.ds.as_ref().expect("open staging dataset");
        staging_geo(
            ds,
            sample_type_of(self.spec.output_type),
            dataset_metadata(ds),
        )
    }

    /// Turns the staging file into the final COG at `spec.path` (see the module docs) and
    /// deletes the staging file. With a complete `stream` (a fresh render's, [`CogStream`])
    /// the COG is a copy of its encoded tiles; else it is made from the staging file.
    /// `progress(fraction)` is called as the COG is made.
    ///
    /// The finish needs no commit before it (the staging file is only there for a re-run):
    /// the caller skips its last commit, and only if the finish fails is the staging file
    /// made durable and `durable` called, for the caller to journal the blocks written
    /// since its last commit. A kill meanwhile leaves the journal behind the file, never
    /// ahead: a re-run computes those blocks again. A complete stream needs not even the
    /// file closed; else it is closed (every tile written) for the finish to read.
    pub fn finish(
        self,
        room: (usize, usize),
        stream: Option<CogStream>,
        durable: &mut dyn FnMut() -> Result<()>,
        progress: &mut dyn FnMut(f64),
    ) -> Result<FinishedBy> {
        let stream = stream.filter(CogStream::is_complete);
        let streamed = stream.is_some();
        let encoded = stream.map(|s| -> Box<WriteEncoded<'_>> {
            Box::new(move |out, fin, p| s.write(out, fin, p).map(|_| ()))
        });
        self.finish_with(!streamed, durable, |s| {
            let tags = s.tags.take();
            make_cog(&s.spec, &s.path, room, encoded, tags, progress)
        })
    }

    /// The frame of every finish: the staging file closed first if `close` (every tile
    /// written to it for the finish to read; not fsynced: no commit before the finish),
    /// then `make`; the staging file deleted after, or on failure made durable and
    /// `durable` called, both left for a re-run.
    fn finish_with(
        mut self,
        close: bool,
        durable: &mut dyn FnMut() -> Result<()>,
        make: impl FnOnce(&mut Self) -> Result<FinishedBy>,
    ) -> Result<FinishedBy> {
        if close {
            self.close_unsynced()?;
        }
        match make(&mut self) {
            Ok(by) => {
                // A streamed finish's last blocks are only in GDAL's cache: written, never
                // fsynced, and deleted with the file.
                if let Some(ds) = self.ds.take() {
                    let _ = ds.close();
                    let _ = super::take_gdal_errors();
                }
                let _ = std::fs::remove_file(&self.path);
                Ok(by)
            }
            Err(e) => {
                // The blocks since the last commit are made durable first (the journal may
                // only name blocks that are on disk), or left for the re-run to compute.
                if self.close().is_ok() {
                    let _ = durable();
                }
                Err(e)
            }
        }
    }
}

impl Staging {
    /// Turns the complete staging file into the COG at `spec.path` with the tiles the workers
    /// encoded (`tiles`: base tiles and the overview tiles made as the blocks came; the rest
    /// made from those and the staging file, whose blocks are those of `plan`, keeping
    /// `blocks` of them read: [`super::block_tiles::BlockTiles::finish_plan`]), then deletes
    /// the staging file. Uncommitted before, as for
    /// [`Staging::finish`]: on failure the staging file is made durable and `durable`
    /// called, and both stay for a re-run.
    pub fn finish_tiles(
        self,
        tiles: &super::block_tiles::BlockTiles,
        plan: &crate::plan::BlockPlan,
        blocks: usize,
        durable: &mut dyn FnMut() -> Result<()>,
        progress: &mut dyn FnMut(f64),
    ) -> Result<FinishedBy> {
        self.finish_with(true, durable, |s| {
            let (geo, _) = match s.tags.take() {
                Some(tags) => tags,
                None => cog_tags_for(&s.spec)?,
            };
            let path = s.path.clone();
            let write: Box<WriteEncoded<'_>> = Box::new(move |out, fin, p| {
                tiles.write_cog(
                    super::block_tiles::RestFrom::Staging(&path, plan, blocks),
                    geo,
                    (out, fin),
                    p,
                )
            });
            make_cog(&s.spec, &s.path, (0, 1), Some(write), None, progress)?;
            Ok(FinishedBy::WorkerTiles)
        })
    }
}

/// Makes the COG at `spec.path` of a render staged in its tile store alone: every tile the
/// workers did not make is of an all-nodata block (`empty` says of a window whether its
/// block is one) or over them, and is made here; then the copy. On failure `durable` is
/// called (the tiles made since the last commit are committed) and the store and journal
/// stay for a re-run.
pub fn finish_tiles_only(
    spec: &OutputSpec,
    tiles: &super::block_tiles::BlockTiles,
    empty: &(dyn Fn(Window) -> bool + Sync),
    durable: &mut dyn FnMut() -> Result<()>,
    progress: &mut dyn FnMut(f64),
) -> Result<FinishedBy> {
    let made = (|| {
        let (geo, _) = cog_tags_for(spec)?;
        let write: Box<WriteEncoded<'_>> = Box::new(move |out, fin, p| {
            tiles.write_cog(
                super::block_tiles::RestFrom::Nodata(empty),
                geo,
                (out, fin),
                p,
            )
        });
        make_cog(
            spec,
            &staging_path(&spec.path),
            (0, 1),
            Some(write),
            None,
            progress,
        )
    })();
    match made {
        Ok(_) => Ok(FinishedBy::WorkerTiles),
        Err(e) => {
            let _ = durable();
            Err(e)
        }
    }
}

/// Runs a GDAL call whose failures GDAL 3.6 may only leave in this thread's error state
/// (`GDALClose`, `GDALFlushCache`): the state is cleared first, and a failure it records
/// afterwards is an error, every message GDAL emitted meanwhile joined.
fn checked_by_error_state(
    call: impl FnOnce() -> std::result::Result<(), String>,
) -> std::result::Result<(), String> {
    // SAFETY: CPLErrorReset only clears this thread's error state.
    unsafe { gdal_sys::CPLErrorReset() };
    let _ = super::take_gdal_errors();
    call()?;
    match last_gdal_failure() {
        None => Ok(()),
        Some(last) => {
            let mut all = super::take_gdal_errors();
            all.dedup();
            Err(if all.is_empty() { last } else { all.join("; ") })
        }
    }
}

/// GDAL's last error on this thread if it was a failure (since the last `CPLErrorReset`).
fn last_gdal_failure() -> Option<String> {
    // SAFETY: CPLGetLastErrorType/Msg read this thread's error state; the message pointer is
    // a NUL-terminated string owned by GDAL, valid until the next GDAL call on this thread,
    // and copied at once.
    unsafe {
        let t = gdal_sys::CPLGetLastErrorType();
        if t == gdal_sys::CPLErr::CE_Failure || t == gdal_sys::CPLErr::CE_Fatal {
            let msg = std::ffi::CStr::from_ptr(gdal_sys::CPLGetLastErrorMsg())
                .to_string_lossy()
                .into_owned();
            Some(if msg.is_empty() {
                "GDAL reported a failure".into()
            } else {
                msg
            })
        } else {
            None
        }
    }
}

/// Bytes per cell of a staging file (or an uncompressed COG) for `output_type`: every band's
/// samples.
pub(super) fn staging_bytes_per_cell(output_type: OutputType) -> u64 {
    output_type.tile_bytes_per_cell() as u64
}

/// Whether the staging file for `spec` at `path` is compressed. [`StagingCodec::Auto`]: not
/// for uncompressed outputs, nor when the whole file uncompressed takes at most a quarter of
/// the free space where it lives (compression only saves disk; it costs CPU the kernel would
/// use); unknown free space means compressed.
pub fn staging_compressed(spec: &OutputSpec, path: &Path) -> bool {
    match spec.staging {
        StagingCodec::Zstd => return true,
        StagingCodec::None => return false,
        StagingCodec::Auto if spec.cog.compression == Compression::None => return false,
        StagingCodec::Auto => {}
    }
    let raw = spec.width as u64 * spec.height as u64 * staging_bytes_per_cell(spec.output_type);
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let Ok(c) = CString::new(dir.as_os_str().as_encoded_bytes()) else {
        return true;
    };
    // SAFETY: `c` is a valid NUL-terminated string that outlives the call; the function only
    // reads it and returns a number (negative when unknown).
    let free = unsafe { gdal_sys::VSIGetDiskFreeSpace(c.as_ptr()) };
    free < 0 || raw.saturating_mul(4) > free as u64
}

/// Reads `window` of a staging or part file back as a [`Tile`] of `output_type` (every band).
/// Used to assemble shards.
pub fn read_tile(ds: &Dataset, window: Window, output_type: OutputType) -> Result<Tile> {
    let pos = (window.col as isize, window.row as isize);
    let size = (window.width, window.height);
    let r = (|| {
        let band = ds.rasterband(1)?;
        Ok::<_, gdal::errors::GdalError>(match output_type {
            OutputType::F32 => {
                let mut v = vec![0f32; window.cells()];
                band.read_into_slice::<f32>(pos, size, size, &mut v, None)?;
                TileData::F32(v)
            }
            OutputType::U8 => {
                let mut v = vec![0u8; window.cells()];
                band.read_into_slice::<u8>(pos, size, size, &mut v, None)?;
                TileData::U8(v)
            }
            OutputType::U16 => {
                let mut v = vec![0u16; window.cells()];
                band.read_into_slice::<u16>(pos, size, size, &mut v, None)?;
                TileData::U16(v)
            }
            OutputType::Rgb { .. } => {
                let n = window.cells();
                let mut v = vec![0u8; 3 * n];
                for b in 0..3 {
                    ds.rasterband(b + 1)?.read_into_slice::<u8>(
                        pos,
                        size,
                        size,
                        &mut v[b * n..(b + 1) * n],
                        None,
                    )?;
                }
                let mut alpha = vec![0u8; n];
                ds.rasterband(4)?
                    .read_into_slice::<u8>(pos, size, size, &mut alpha, None)?;
                TileData::Rgb(v, alpha)
            }
        })
    })();
    let data = r.map_err(|e| Error::Read {
        path: PathBuf::from(ds.description().unwrap_or_default()),
        window,
        message: gdal_message(e),
    })?;
    Ok(Tile { window, data })
}

#[cfg(test)]
mod tests;
