//! The cells of an output as staging GeoTIFFs hold them: any window, read block by block from
//! the file that holds each block, every block checked against the checksum its journal
//! recorded (where one is given) before any of its cells is used. The files are a sharded
//! render's part files (full-size, sparse: a shard writes only its own blocks), or a render's
//! own staging file (one part holding every block).
//!
//! Each file is read through GDAL, one dataset per file behind a lock (a GDAL dataset is not
//! to be read from two threads at once). Blocks read are kept in a small cache, so the base
//! tiles of one block, made one after the other, read it once.

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use gdal::Dataset;

use crate::error::{Error, Result};
use crate::grid::Window;
use crate::io::cog::read_tile;
use crate::io::cog_stream::{interleaved, StreamSample};
use crate::io::sink::OutputType;
use crate::io::tiff::tiling::BaseCells;
use crate::plan::BlockPlan;

/// Blocks kept read (per [`PartCells`]) unless told otherwise
/// ([`PartCells::with_cache_blocks`]): enough for each worker's current block and the
/// next, so that neighbouring tiles do not read a block twice.
fn cache_blocks() -> usize {
    rayon::current_num_threads()
        .saturating_mul(2)
        .saturating_add(2)
}

/// One shard's part file and what its journal says of its blocks.
pub struct Part {
    /// The part file (named in errors).
    pub path: PathBuf,
    /// Its shard (named in errors: the one to re-run).
    pub shard_index: usize,
    /// Checksums of its blocks, by block index (a block without one, all nodata, is not
    /// checked).
    pub checksums: BTreeMap<usize, u64>,
}

/// The cells of the output from its parts (see the module docs).
pub struct PartCells<T> {
    plan: BlockPlan,
    output_type: OutputType,
    bands: usize,
    /// Part of each block (index into `parts`), `None` for a block no part holds.
    owner: Vec<Option<usize>>,
    parts: Vec<Part>,
    datasets: Vec<Mutex<Dataset>>,
    cache: Mutex<VecDeque<(usize, Arc<Vec<T>>)>>,
    /// Most blocks `cache` keeps.
    cache_cap: usize,
    /// Where the assembly's errors point.
    dir: PathBuf,
}

impl<T: StreamSample> PartCells<T> {
    /// The cells of the output of `plan` from `parts`, each with the blocks it holds (a
    /// range of block indices, plan order); `dir` is named in errors.
    pub fn open(
        dir: &Path,
        plan: BlockPlan,
        output_type: OutputType,
        parts: Vec<(Part, std::ops::Range<usize>)>,
    ) -> Result<Self> {
        let mut owner = vec![None; plan.len()];
        let mut datasets = Vec::with_capacity(parts.len());
        let mut list = Vec::with_capacity(parts.len());
        for (i, (part, run)) in parts.into_iter().enumerate() {
            for b in run {
                if let Some(o) = owner.get_mut(b) {
                    *o = Some(i);
                }
            }
            let ds = Dataset::open(&part.path).map_err(|e| Error::Open {
                path: part.path.clone(),
                message: crate::io::gdal_message(e),
            })?;
            let want = (plan.window.width, plan.window.height);
            if ds.raster_size() != want {
                return Err(Error::Assemble {
                    dir: dir.to_path_buf(),
                    reason: format!(
                        "{} is {:?}, not the plan's {want:?}",
                        part.path.display(),
                        ds.raster_size()
                    ),
                });
            }
            datasets.push(Mutex::new(ds));
            list.push(part);
        }
        Ok(Self {
            bands: output_type.bands(),
            plan,
            output_type,
            owner,
            parts: list,
            datasets,
            cache: Mutex::new(VecDeque::new()),
            cache_cap: cache_blocks(),
            dir: dir.to_path_buf(),
        })
    }

    /// Keeps at most `blocks` blocks read (at least one), for a caller with a memory bound.
    pub fn with_cache_blocks(mut self, blocks: usize) -> Self {
        self.cache_cap = blocks.max(1);
        self
    }

    /// Block `b`'s cells (its output window, pixel-interleaved), checked against its journal.
    fn block(&self, b: usize) -> Result<Arc<Vec<T>>> {
        {
            let cache = self.cache.lock().unwrap_or_else(|p| p.into_inner());
            if let Some((_, cells)) = cache.iter().find(|(i, _)| *i == b) {
                return Ok(Arc::clone(cells));
            }
        }
        let bad = |reason: String| Error::Assemble {
            dir: self.dir.clone(),
            reason,
        };
        let p = self.owner[b].ok_or_else(|| bad(format!("no part holds block {b}")))?;
        let part = &self.parts[p];
        let w = self.plan.blocks[b].output_window(&self.plan.window);
        let tile = {
            let ds = self.datasets[p].lock().unwrap_or_else(|e| e.into_inner());
            read_tile(&ds, w, self.output_type)?
        };
        if let Some(&crc) = part.checksums.get(&b) {
            if tile.checksum() != crc {
                return Err(bad(format!(
                    "block {b} in {} does not match its journal: re-run shard {}",
                    part.path.display(),
                    part.shard_index
                )));
            }
        }
        let cells =
            interleaved::<T>(&tile.data, w.cells(), self.bands).ok_or_else(|| Error::Internal {
                stage: "assembly",
                message: format!("block {b} read as another sample type"),
            })?;
        let cells = Arc::new(cells.into_owned());
        let mut cache = self.cache.lock().unwrap_or_else(|p| p.into_inner());
        if !cache.iter().any(|(i, _)| *i == b) {
            if cache.len() >= self.cache_cap {
                cache.pop_front();
            }
            cache.push_back((b, Arc::clone(&cells)));
        }
        Ok(cells)
    }
}

impl<T: StreamSample> BaseCells<T> for PartCells<T> {
    fn read(&self, window: Window) -> Result<Vec<T>> {
        let nb = self.bands;
        let fill = T::from_mean(0.0);
        let mut out = vec![fill; window.cells() * nb];
        if window.cells() == 0 {
            return Ok(out);
        }
        let bs = self.plan.block_size;
        for br in window.row / bs..=(window.row_end() - 1) / bs {
            for bc in window.col / bs..=(window.col_end() - 1) / bs {
                let b = br * self.plan.cols + bc;
                let cells = self.block(b)?;
                let bw = self.plan.blocks[b].output_window(&self.plan.window);
                let (c0, r0) = (bw.col.max(window.col), bw.row.max(window.row));
                let (c1, r1) = (
                    bw.col_end().min(window.col_end()),
                    bw.row_end().min(window.row_end()),
                );
                for r in r0..r1 {
                    let s = ((r - bw.row) * bw.width + (c0 - bw.col)) * nb;
                    let d = ((r - window.row) * window.width + (c0 - window.col)) * nb;
                    out[d..d + (c1 - c0) * nb].copy_from_slice(&cells[s..s + (c1 - c0) * nb]);
                }
            }
        }
        Ok(out)
    }
}
