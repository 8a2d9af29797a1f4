//! The output file, from first tile to finished COG. Owned by exactly one writer thread.
//!
//! 1. **Staging**: a tiled (512 x 512), sparse GeoTIFF `OUT.partial.tif` receives each finished
//!    block as it arrives (blocks need not align with tiles: GDAL merges partial tiles).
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
//!    makes GDAL write every tile and the directory), fsync the file, reopen it. Only after a
//!    commit may the journal record the blocks written before it.
//! 3. **Finish** ([`Staging::finish`]): the staging file becomes `OUT.partial.cog.tif` with
//!    the [`super::sink::CogOptions`] (codec, level, tile size, overviews and their
//!    resampling; by default DEFLATE, 512, AVERAGE overviews) and the staging file's metadata,
//!    written by terrain-ao's own COG writer ([`super::tiff`]). An assembly (and a render
//!    with `stream_cog`) has built it as its blocks came ([`super::cog_stream`]: tiles and
//!    overviews encoded on the rayon pool meanwhile), so the finish only copies encoded
//!    tiles. Otherwise (a render by default, a resumed one) the staging file is read once,
//!    the overviews built from its rows and every tile encoded on the rayon pool; the bytes
//!    are the same either way. When that writer's rows (a few tile rows of the full width,
//!    [`memory_bytes`]) would not fit in the memory budget beside GDAL's cache, GDAL's
//!    COG driver makes the file instead, within its block cache ([`FinishedBy`] says which,
//!    and the CLI's summary names GDAL's). The file is fsynced and renamed to `OUT`,
//!    and the staging file and journal are removed. `OUT` therefore only ever appears
//!    complete. An uncompressed COG that cannot fit in the free space is refused before the
//!    copy; a copy that fails on a full disk says so (GDAL's own last message there is about
//!    a directory or block it could not read back). Either way the finishing file goes and
//!    the staging file and journal stay, so a re-run with room finishes.

use std::ffi::{c_int, c_void, CString};
use std::io::Write;
use std::path::{Path, PathBuf};

use gdal::raster::{Buffer, RasterCreationOptions};
use gdal::{Dataset, DatasetOptions, DriverManager, GdalOpenFlags, Metadata};

use super::cog_stream::{build_options, CogStream};
use super::sink::{
    quantise_into, CogOptions, Compression, OutputSpec, OutputType, Overviews, StagingCodec,
};
use super::tiff::cog::GeoTags;
use super::tiff::from_staging::{
    memory_bytes, staging_geo, write_cog_from_staging, StagingCogOptions,
};
use super::tiff::SampleType;
use super::{fsync_dir_of, fsync_path, gdal_message};
use crate::engine::buffers::RenderBuffers;
use crate::error::{Error, Result};
use crate::grid::Window;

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
        // journaled. Read GDAL's error state around it instead, as `close` does.
        // SAFETY: CPLErrorReset only clears this thread's error state.
        unsafe { gdal_sys::CPLErrorReset() };
        let _ = super::take_gdal_errors();
        let r = self
            .ds
            .as_mut()
            .expect("open staging dataset")
            .flush_cache();
        r.map_err(|e| self.err(gdal_message(e)))?;
        if let Some(last) = last_gdal_failure() {
            let mut all = super::take_gdal_errors();
            all.dedup();
            let message = if all.is_empty() { last } else { all.join("; ") };
            return Err(self.err(format!("writing the partial output: {message}")));
        }
        Ok(())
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
            let empty = Tile::encode(w, vec![f32::NAN; w.cells()], self.spec.output_type);
            self.write(empty)
                .map_err(|e| self.err(format!("clearing the damaged tile at {w}: {e}")))?;
            cleared += 1;
        }
        Ok(cleared)
    }

    /// Makes everything written so far durable: close, fsync, reopen.
    pub fn commit(&mut self) -> Result<()> {
        self.close()?;
        self.open()
    }

    fn close(&mut self) -> Result<()> {
        if let Some(ds) = self.ds.take() {
            // GDALClose reports nothing before GDAL 3.7 (the `gdal` crate's `close` then
            // always succeeds), yet it is where deferred tile writes fail, e.g. on a full
            // disk. Read GDAL's error state around it instead.
            // SAFETY: CPLErrorReset only clears this thread's error state.
            unsafe { gdal_sys::CPLErrorReset() };
            let _ = super::take_gdal_errors();
            ds.close().map_err(|e| self.err(gdal_message(e)))?;
            if let Some(last) = last_gdal_failure() {
                let mut all = super::take_gdal_errors();
                all.dedup();
                let message = if all.is_empty() { last } else { all.join("; ") };
                return Err(self.err(format!("closing the partial output: {message}")));
            }
        }
        fsync_path(&self.path).map_err(|e| self.err(format!("fsync: {e}")))
    }

    /// Reads `window` back from the (open) staging file as a tile of the spec's type.
    pub fn read_back(&self, window: Window) -> Result<Tile> {
        let ds = self.ds.as_ref().expect("open staging dataset");
        read_tile(ds, window, self.spec.output_type)
    }

    /// What a [`CogStream`] of this output needs: the COG's georeferencing and metadata tags
    /// and the nodata value, read from the staging file as its finish reads them.
    pub fn cog_tags(&self) -> Result<(GeoTags, Option<f64>)> {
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
    /// A streamed finish needs no commit before it (the staging file is only there for a
    /// re-run, and the stream holds every block): the caller skips its last commit, and
    /// only if the finish fails is the staging file closed and fsynced and `durable` called,
    /// for the caller to journal the blocks written since its last commit.
    pub fn finish(
        mut self,
        room: usize,
        stream: Option<CogStream>,
        durable: &mut dyn FnMut() -> Result<()>,
        progress: &mut dyn FnMut(f64),
    ) -> Result<FinishedBy> {
        let stream = stream.filter(CogStream::is_complete);
        let streamed = stream.is_some();
        if !streamed {
            self.close()?;
        }
        let encoded = stream.map(|s| -> Box<WriteEncoded<'_>> {
            Box::new(move |out, fin, p| s.write(out, fin, p).map(|_| ()))
        });
        match make_cog(&self.spec, &self.path, room, encoded, progress) {
            Ok(by) => {
                if streamed {
                    // Its last blocks are only in GDAL's cache: written, never fsynced, and
                    // deleted with the file.
                    if let Some(ds) = self.ds.take() {
                        let _ = ds.close();
                        let _ = super::take_gdal_errors();
                    }
                }
                let _ = std::fs::remove_file(&self.path);
                Ok(by)
            }
            Err(e) => {
                // The staging file and journal stay for a re-run; a streamed finish makes the
                // blocks since the last commit durable first (the journal may only name
                // blocks that are on disk), or leaves them for the re-run to compute.
                if streamed && self.close().is_ok() {
                    let _ = durable();
                }
                Err(e)
            }
        }
    }
}

impl Staging {
    /// Turns the complete staging file into the COG at `spec.path` with the base tiles the
    /// workers encoded (`tiles`; the rest made from the staging file, whose blocks are those
    /// of `plan`), then deletes the staging file. On failure the staging file (committed)
    /// stays for a re-run.
    pub fn finish_tiles(
        mut self,
        tiles: &super::block_tiles::BlockTiles,
        plan: &crate::plan::BlockPlan,
        progress: &mut dyn FnMut(f64),
    ) -> Result<FinishedBy> {
        self.close()?;
        let (geo, _) = cog_tags_for(&self.spec)?;
        let path = self.path.clone();
        let write: Box<WriteEncoded<'_>> =
            Box::new(move |out, fin, p| tiles.write_cog(&path, plan, geo, (out, fin), p));
        make_cog(&self.spec, &self.path, 0, Some(write), progress)?;
        let _ = std::fs::remove_file(&self.path);
        Ok(FinishedBy::WorkerTiles)
    }
}

/// Writes a COG of tiles already encoded into the new file `out` (named `fin`), telling
/// `progress` the fraction written: a [`CogStream`]'s, or an assembly's from the shards'
/// tiles.
pub type WriteEncoded<'a> = dyn FnOnce(&mut std::io::BufWriter<std::fs::File>, &Path, &mut dyn FnMut(f64)) -> Result<()>
    + 'a;

/// The COG of `spec` (from `encoded` tiles, else from the staging file at `staging`),
/// fsynced and renamed into place: the work of [`Staging::finish`] and [`finish_encoded`].
fn make_cog(
    spec: &OutputSpec,
    staging: &Path,
    room: usize,
    encoded: Option<Box<WriteEncoded<'_>>>,
    progress: &mut dyn FnMut(f64),
) -> Result<FinishedBy> {
    let out = spec.path.clone();
    let fin = finishing_path(&out);
    let werr = |message: String| Error::Write {
        path: out.clone(),
        message,
    };
    let _ = std::fs::remove_file(&fin);
    // Room for the COG: an uncompressed one takes its samples' bytes; a compressed one's
    // size is only known once written, so that copy is tried and a failure on a short
    // disk is named for what it is. The staging file (and a render's journal) stay
    // either way: a re-run with room finishes.
    let upper = cog_bytes(spec);
    let free = free_space(&fin);
    let mib = |b: u64| b as f64 / (1u64 << 20) as f64;
    let kept = "free some space and run the same command again (the rendered blocks are kept)";
    let no_space = |detail: String| Error::NoSpace {
        path: out.clone(),
        detail,
    };
    if let Some(free) = free {
        if spec.cog.compression == Compression::None && upper > free {
            return Err(no_space(format!(
                "the COG needs at least {:.1} MiB, {:.1} MiB are free; {kept}",
                mib(upper),
                mib(free)
            )));
        }
    }
    // terrain-ao's writer holds a few tile rows of the full width; when those do not fit
    // in `room` (outputs very wide for their `--memory`), GDAL's COG driver makes the file
    // within its block cache instead, at its (slower, serial) pace.
    let need = memory_bytes(
        spec.width,
        spec.output_type.tile_bytes_per_cell(),
        spec.cog.block_size,
    );
    let by = if encoded.is_some() {
        FinishedBy::Streamed
    } else if need <= room {
        FinishedBy::TerrainAo
    } else {
        FinishedBy::Gdal
    };
    let result = match encoded {
        Some(write) => write_new_file(&fin, |out| write(out, &fin, progress)),
        None => {
            let src = Dataset::open(staging).map_err(|e| werr(gdal_message(e)))?;
            let _ = super::take_gdal_errors();
            match by {
                FinishedBy::Gdal => {
                    create_copy_with_progress("COG", &src, &fin, &spec.cog.gdal_options(), progress)
                        .map_err(werr)
                }
                _ => write_finishing(&src, &fin, &spec.cog, progress),
            }
        }
    };
    if let Err(e) = result {
        let _ = std::fs::remove_file(&fin);
        // GDAL's last message is often a consequence (a directory or block it could not
        // read back); the cause is among the earlier ones (errno's text), or shows as a
        // disk that had less room than the COG might take.
        let said_full = match &e {
            Error::Io { cause, .. } => cause.kind() == std::io::ErrorKind::StorageFull,
            e => super::take_gdal_errors()
                .iter()
                .chain([&e.to_string()])
                .any(|m| m.contains("No space left on device")),
        };
        if said_full || free.is_some_and(|f| f < upper) {
            return Err(no_space(format!(
                "{} MiB were free for a COG of up to {:.1} MiB; {kept}",
                free.map_or("?".to_string(), |f| format!("{:.1}", mib(f))),
                mib(upper)
            )));
        }
        return Err(e);
    }
    let io_err = |what: &str, e: std::io::Error| {
        if e.kind() == std::io::ErrorKind::StorageFull {
            no_space(format!("{what}: {e}; {kept}"))
        } else {
            werr(format!("{what}: {e}"))
        }
    };
    fsync_path(&fin).map_err(|e| {
        let _ = std::fs::remove_file(&fin);
        io_err("fsync", e)
    })?;
    std::fs::rename(&fin, &out).map_err(|e| {
        let _ = std::fs::remove_file(&fin);
        io_err("renaming the finished file into place", e)
    })?;
    fsync_dir_of(&out).map_err(|e| werr(format!("fsync of the directory: {e}")))?;
    Ok(by)
}

/// Makes the COG of `spec` with `write` alone, from tiles already encoded (an assembly's,
/// which keeps no staging file): fsynced and renamed into place.
pub fn finish_encoded(
    spec: &OutputSpec,
    write: Box<WriteEncoded<'_>>,
    progress: &mut dyn FnMut(f64),
) -> Result<FinishedBy> {
    make_cog(spec, Path::new(""), 0, Some(write), progress)
}

/// Sets the georeferencing, provenance, nodata and colour interpretation of `spec` on a new
/// staging dataset (or on the stand-in of [`cog_tags_for`]).
fn set_output_metadata(
    ds: &mut Dataset,
    spec: &OutputSpec,
) -> std::result::Result<(), gdal::errors::GdalError> {
    ds.set_geo_transform(&spec.geotransform.0)?;
    if !spec.projection_wkt.is_empty() {
        ds.set_projection(&spec.projection_wkt)?;
    }
    for (key, value) in spec.provenance.items() {
        ds.set_metadata_item(key, value, "")?;
    }
    match spec.output_type {
        OutputType::Rgb { .. } => {
            use gdal::raster::ColorInterpretation as Ci;
            for (b, ci) in [
                (1, Ci::RedBand),
                (2, Ci::GreenBand),
                (3, Ci::BlueBand),
                (4, Ci::AlphaBand),
            ] {
                ds.rasterband(b)?.set_color_interpretation(ci)?;
            }
        }
        OutputType::F32 => ds.rasterband(1)?.set_no_data_value(Some(f64::NAN))?,
        _ => ds.rasterband(1)?.set_no_data_value(Some(0.0))?,
    }
    Ok(())
}

/// The COG tags of `spec` and its nodata value, as [`Staging::cog_tags`] reads them from a
/// staging file, without one: from a 1 x 1 stand-in in GDAL's memory file system with the
/// same metadata (so the CRS makes the same round trip through GeoTIFF keys).
pub fn cog_tags_for(spec: &OutputSpec) -> Result<(GeoTags, Option<f64>)> {
    static NEXT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let name = format!(
        "/vsimem/terrain-ao-tags-{}-{}.tif",
        std::process::id(),
        NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    );
    let werr = |e: gdal::errors::GdalError| Error::Write {
        path: spec.path.clone(),
        message: format!("recording the georeferencing: {}", gdal_message(e)),
    };
    let driver = DriverManager::get_driver_by_name("GTiff").map_err(werr)?;
    let bands = spec.output_type.bands();
    let result = (|| {
        let mut ds = match spec.output_type {
            OutputType::U8 | OutputType::Rgb { .. } => {
                driver.create_with_band_type::<u8, _>(&name, 1, 1, bands)
            }
            OutputType::U16 => driver.create_with_band_type::<u16, _>(&name, 1, 1, 1),
            OutputType::F32 => driver.create_with_band_type::<f32, _>(&name, 1, 1, 1),
        }
        .map_err(werr)?;
        set_output_metadata(&mut ds, spec).map_err(werr)?;
        ds.flush_cache().map_err(werr)?;
        drop(ds);
        let ds = Dataset::open(&name).map_err(werr)?;
        staging_geo(&ds, sample_type_of(spec.output_type), dataset_metadata(&ds))
    })();
    if let Ok(c) = CString::new(name) {
        // SAFETY: VSIUnlink takes a NUL-terminated path and only removes that in-memory file.
        unsafe { gdal_sys::VSIUnlink(c.as_ptr()) };
    }
    result
}

/// Which writer made a finished COG.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum FinishedBy {
    /// terrain-ao's own, from tiles encoded while the blocks came ([`CogStream`]): the finish
    /// only copied them.
    Streamed,
    /// terrain-ao's own, from the base tiles the workers encoded as the blocks came
    /// ([`super::block_tiles`]) and overview tiles made from the staging file.
    WorkerTiles,
    /// terrain-ao's own ([`super::tiff`]) from the staging file: tiles encoded in parallel,
    /// overviews from a pyramid.
    TerrainAo,
    /// GDAL's COG driver: when the own writer's rows would not fit in the memory budget.
    Gdal,
}

/// Writes the COG of the staging dataset `src` to `fin` with terrain-ao's own writer
/// ([`super::tiff`]): tiles read once, overviews built from them, every tile encoded on the
/// rayon pool, then laid out in COG order. The staging file's metadata items (the
/// provenance) go into the COG.
fn write_finishing(
    src: &Dataset,
    fin: &Path,
    cog: &CogOptions,
    progress: &mut dyn FnMut(f64),
) -> Result<()> {
    let options = StagingCogOptions {
        build: build_options(cog),
        metadata: dataset_metadata(src),
    };
    write_new_file(fin, |out| {
        write_cog_from_staging(src, out, fin, &options, progress).map(|_| ())
    })
}

/// Creates `fin` (which must not exist), has `write` fill it through a buffer, and flushes it.
fn write_new_file(
    fin: &Path,
    write: impl FnOnce(&mut std::io::BufWriter<std::fs::File>) -> Result<()>,
) -> Result<()> {
    let io = |cause| Error::Io {
        path: fin.to_path_buf(),
        cause,
    };
    let file = std::fs::OpenOptions::new()
        .write(true)
        .read(true)
        .create_new(true)
        .open(fin)
        .map_err(io)?;
    let mut out = std::io::BufWriter::with_capacity(1 << 20, file);
    write(&mut out)?;
    out.flush().map_err(io)
}

/// The metadata items of `ds`'s default domain (the provenance), as the COG records them.
fn dataset_metadata(ds: &Dataset) -> Vec<(String, String)> {
    ds.metadata_domain("")
        .unwrap_or_default()
        .iter()
        .filter_map(|item| item.split_once('='))
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect()
}

/// The TIFF sample type of an output type's samples.
fn sample_type_of(t: OutputType) -> SampleType {
    match t {
        OutputType::U8 | OutputType::Rgb { .. } => SampleType::U8,
        OutputType::U16 => SampleType::U16,
        OutputType::F32 => SampleType::F32,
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

/// Bytes of an uncompressed COG of `spec`: whole tiles of the COG's side at the full
/// resolution and, with overviews, at each overview (halving until a level fits in one tile,
/// as OVERVIEWS=AUTO makes them), every band's samples.
fn cog_bytes(spec: &OutputSpec) -> u64 {
    let per_cell = staging_bytes_per_cell(spec.output_type);
    let tile = spec.cog.block_size as u64;
    let (mut w, mut h) = (spec.width as u64, spec.height as u64);
    let mut total = 0u64;
    loop {
        let tiles = w.div_ceil(tile).saturating_mul(h.div_ceil(tile));
        total = total.saturating_add(tiles.saturating_mul(tile * tile * per_cell));
        if (w <= tile && h <= tile) || spec.cog.overviews == Overviews::None {
            return total;
        }
        w = w.div_ceil(2);
        h = h.div_ceil(2);
    }
}

/// Free bytes on the file system of `path`'s directory, where GDAL can tell.
fn free_space(path: &Path) -> Option<u64> {
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let c = CString::new(dir.as_os_str().as_encoded_bytes()).ok()?;
    // SAFETY: `c` is a valid NUL-terminated string that outlives the call; the function only
    // reads it and returns a number (negative when unknown).
    let free = unsafe { gdal_sys::VSIGetDiskFreeSpace(c.as_ptr()) };
    u64::try_from(free).ok()
}

/// Bytes per cell of a staging file (or an uncompressed COG) for `output_type`: every band's
/// samples.
fn staging_bytes_per_cell(output_type: OutputType) -> u64 {
    output_type.tile_bytes_per_cell() as u64
}

/// Whether the disk under `spec.path` has room for the workers' encoded base tiles
/// ([`super::block_tiles`]) besides what the render needs without them: the staging file
/// and the COG, each counted uncompressed, and the tiles (at most the COG's size) once
/// more. The tiles only save time; on a disk without that room they would take space the
/// staging file needs, so the finish then makes every tile from the staging file. Unknown
/// free space means no room.
pub fn room_for_worker_tiles(spec: &OutputSpec) -> bool {
    let staging = (spec.width as u64)
        .saturating_mul(spec.height as u64)
        .saturating_mul(staging_bytes_per_cell(spec.output_type));
    let need = staging.saturating_add(cog_bytes(spec).saturating_mul(2));
    free_space(&spec.path).is_some_and(|free| free >= need)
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

/// GDALCreateCopy with a progress callback (the `gdal` crate's `create_copy` has none).
fn create_copy_with_progress(
    driver: &str,
    src: &Dataset,
    dst: &Path,
    options: &[String],
    progress: &mut dyn FnMut(f64),
) -> std::result::Result<(), String> {
    let driver = DriverManager::get_driver_by_name(driver).map_err(gdal_message)?;
    let c_dst = CString::new(dst.to_string_lossy().as_bytes()).map_err(|e| e.to_string())?;
    let c_opts: Vec<CString> = options
        .iter()
        .map(|o| CString::new(o.as_str()).map_err(|e| e.to_string()))
        .collect::<std::result::Result<_, _>>()?;
    let mut ptrs: Vec<*mut std::ffi::c_char> =
        c_opts.iter().map(|c| c.as_ptr() as *mut _).collect();
    ptrs.push(std::ptr::null_mut());

    unsafe extern "C" fn on_progress(
        complete: f64,
        _message: *const std::ffi::c_char,
        arg: *mut c_void,
    ) -> c_int {
        // SAFETY: `arg` is the `&mut &mut dyn FnMut(f64)` passed below, alive for the whole
        // GDALCreateCopy call that invokes this callback, on the same thread.
        let f = unsafe { &mut *(arg as *mut &mut dyn FnMut(f64)) };
        f(complete);
        1
    }
    let mut progress_ref: &mut dyn FnMut(f64) = progress;
    // SAFETY: all pointers are valid for the call: the driver and source handles come from
    // live `gdal` objects, `c_dst` and `ptrs` (a NULL-terminated list of C strings owned by
    // `c_opts`) outlive it, and the progress argument points at `progress_ref` (see above).
    let handle = unsafe {
        gdal_sys::GDALCreateCopy(
            driver.c_driver(),
            c_dst.as_ptr(),
            src.c_dataset(),
            0,
            ptrs.as_mut_ptr(),
            Some(on_progress),
            &mut progress_ref as *mut &mut dyn FnMut(f64) as *mut c_void,
        )
    };
    if handle.is_null() {
        // SAFETY: CPLGetLastErrorMsg returns a pointer to a thread-local, NUL-terminated
        // string owned by GDAL, valid until the next GDAL call on this thread.
        let msg = unsafe { std::ffi::CStr::from_ptr(gdal_sys::CPLGetLastErrorMsg()) }
            .to_string_lossy()
            .into_owned();
        return Err(if msg.is_empty() {
            "GDAL could not create the COG".into()
        } else {
            msg
        });
    }
    // SAFETY: `handle` is a dataset GDALCreateCopy just returned; closing it once is how its
    // ownership ends. GDALClose flushes and reports errors through CPLGetLastErrorType.
    let err = unsafe {
        gdal_sys::CPLErrorReset();
        gdal_sys::GDALClose(handle);
        gdal_sys::CPLGetLastErrorType()
    };
    if err == gdal_sys::CPLErr::CE_Failure || err == gdal_sys::CPLErr::CE_Fatal {
        return Err("GDAL failed while closing the COG".into());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::GeoTransform;

    fn lane_hash(parts: &[&[u8]]) -> u64 {
        let mut h = LaneHash::new();
        for p in parts {
            h.part(p);
        }
        h.finish()
    }

    #[test]
    fn the_checksum_sees_every_byte_order_length_and_part_boundary() {
        let base: Vec<u8> = (0..1000u32).map(|i| (i * 7 % 251) as u8).collect();
        let h0 = lane_hash(&[&base]);
        // Any one byte, in full groups of 32 and in the padded tail.
        for i in [0, 1, 7, 8, 31, 32, 500, 991, 999] {
            let mut b = base.clone();
            b[i] ^= 1;
            assert_ne!(lane_hash(&[&b]), h0, "byte {i}");
        }
        // Two words swapped, in the same lane (i and i + 32) and across lanes.
        for (i, j) in [(0, 32), (0, 8), (64, 96)] {
            let mut b = base.clone();
            for k in 0..8 {
                b.swap(i + k, j + k);
            }
            assert_ne!(lane_hash(&[&b]), h0, "words at {i} and {j}");
        }
        // Trailing zeros are not the same as the zero padding, nor is a moved boundary.
        let mut longer = base.clone();
        longer.push(0);
        assert_ne!(lane_hash(&[&longer]), h0);
        assert_ne!(lane_hash(&[&base[..500], &base[500..]]), h0);
        assert_ne!(
            lane_hash(&[&base[..500], &base[500..]]),
            lane_hash(&[&base[..501], &base[501..]])
        );
        // Deterministic, and pinned: a change of the hash must come with a new journal format
        // (journal::MAGIC), since journals of the old one would no longer verify.
        assert_eq!(lane_hash(&[&base]), h0);
        assert_eq!(lane_hash(&[b"terrain-ao", b""]), PINNED);
    }
    const PINNED: u64 = 0x9cbb_c979_239e_1b66;

    fn spec(width: usize, compression: Compression) -> OutputSpec {
        OutputSpec {
            path: PathBuf::from("out.tif"),
            width,
            height: width,
            geotransform: GeoTransform([0.0, 1.0, 0.0, 0.0, 0.0, -1.0]),
            projection_wkt: String::new(),
            output_type: OutputType::U8,
            cog: crate::io::sink::CogOptions {
                compression,
                ..Default::default()
            },
            staging: StagingCodec::Auto,
            provenance: Default::default(),
        }
    }

    #[test]
    fn a_truncated_tile_is_cleared_on_resume_and_can_be_written_again() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.partial.tif");
        let spec = spec(1024, Compression::Deflate);
        let full = |w: Window, v: f32| Tile::encode(w, vec![v; w.cells()], OutputType::U8);
        let mut st = Staging::create(&spec, &path).unwrap();
        st.write(full(Window::new(0, 0, 512, 512), 0.25)).unwrap();
        st.commit().unwrap(); // tile (0, 0) first in the file
        st.write(full(Window::new(512, 0, 512, 512), 0.5)).unwrap();
        st.commit().unwrap();
        // Cut the file inside tile (1, 0), as a write stopped by a full disk can.
        let offset: u64 = {
            let ds = st.ds.as_ref().unwrap();
            let band = ds.rasterband(1).unwrap();
            band.metadata_item("BLOCK_OFFSET_1_0", "TIFF")
                .and_then(|v| v.parse().ok())
                .expect("tile (1, 0) is written")
        };
        drop(st);
        let file = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
        file.set_len(offset + 100).unwrap();
        drop(file);
        let mut st = Staging::reopen(&spec, &path).unwrap();
        let damaged = Window::new(512, 0, 512, 512);
        assert!(
            st.read_back(damaged).is_err(),
            "the cut tile should not read back"
        );
        // Without clearing, a block that covers part of the tile cannot be written.
        let part = Window::new(512, 0, 128, 128);
        assert_eq!(
            st.clear_unreadable(&[Window::new(0, 0, 512, 512), damaged])
                .unwrap(),
            1
        );
        st.write(full(part, 0.75)).unwrap();
        st.commit().unwrap();
        let back = st.read_back(damaged).unwrap();
        let TileData::U8(v) = back.data else {
            panic!("u8 tile")
        };
        for r in 0..512 {
            for c in 0..512 {
                let inside = r < 128 && c < 128;
                let want = if inside { 191 } else { 0 };
                assert_eq!(v[r * 512 + c], want, "at {c}, {r}");
            }
        }
        // The intact tile kept its values.
        let TileData::U8(v) = st.read_back(Window::new(0, 0, 512, 512)).unwrap().data else {
            panic!("u8 tile")
        };
        assert!(v.iter().all(|&x| x == 64));
    }

    #[test]
    fn staging_is_compressed_only_when_space_is_short() {
        let dir = std::env::temp_dir();
        let at = dir.join("x.partial.tif");
        // Uncompressed outputs never get a compressed staging file.
        assert!(!staging_compressed(
            &spec(10_000_000, Compression::None),
            &at
        ));
        // A small raster fits a quarter of any working disk: uncompressed.
        assert!(!staging_compressed(&spec(100, Compression::Deflate), &at));
        // 10^7 x 10^7 cells (200 TB uncompressed) does not: compressed.
        assert!(staging_compressed(
            &spec(10_000_000, Compression::Deflate),
            &at
        ));
        // Free space unknown (no such directory): compressed.
        assert!(staging_compressed(
            &spec(100, Compression::Zstd),
            Path::new("/nonexistent-dir-terrain-ao/x.tif")
        ));
        // Explicit choices win.
        let mut s = spec(100, Compression::Deflate);
        s.staging = StagingCodec::Zstd;
        assert!(staging_compressed(&s, &at));
        let mut s = spec(10_000_000, Compression::Deflate);
        s.staging = StagingCodec::None;
        assert!(!staging_compressed(&s, &at));
    }
}
