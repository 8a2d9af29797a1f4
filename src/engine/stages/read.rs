//! The reader stage: one thread owning its own dataset reads the blocks in plan order and
//! pads them into recycled block buffers.
//!
//! The first block is read while every worker waits: when the stage has a second dataset of
//! the input ([`ReadStage::helper`]) and the driver returns stored cells
//! ([`DemSource::reads_stored_cells`]), its window is read as two row ranges at once (split
//! on a storage block boundary, so no tile is decoded twice), one on each dataset; the cells
//! are those of one read. The helper's dataset is closed after that block.

use crossbeam_channel::Sender;

use crate::engine::buffers::RenderBuffers;
use crate::engine::progress::Marks;
use crate::error::{Error, Result};
use crate::grid::Window;
use crate::io::source::DemSource;
use crate::kernel::{clipped_window, DemBlock, Serial};
use crate::plan::PlannedBlock;

/// What the reader hands to the compute stage.
pub(crate) enum ReadMsg {
    /// A block to compute: its elevations and the product's mask rasters over it.
    Block(PlannedBlock, DemBlock, Vec<DemBlock>),
    /// A block whose core is all nodata.
    Empty(PlannedBlock),
}

/// Reader stage: its own dataset, one reusable raw buffer, blocks in plan order.
pub(crate) struct ReadStage<'a> {
    /// The reader's own dataset.
    pub src: DemSource,
    /// Another dataset of the same band (with the same derived parameters), to read the first
    /// block's window in two parts at once; `None` reads it whole.
    pub helper: Option<DemSource>,
    /// The product's mask rasters (co-registered with `src`), read over every block too.
    pub masks: Vec<DemSource>,
    /// The blocks to read, in plan order.
    pub pending: &'a [PlannedBlock],
    /// To the compute stage; dropped when the stage ends.
    pub tx: Sender<Result<ReadMsg>>,
    /// Where block buffers come from.
    pub buffers: &'a RenderBuffers,
    /// Phase timestamps (the first block read).
    pub marks: &'a Marks,
}

impl ReadStage<'_> {
    /// Reads every pending block, or stops at the first read error (sent on) or when the
    /// compute stage is gone.
    pub(crate) fn run(self) -> Result<()> {
        let ReadStage {
            src,
            mut helper,
            masks,
            pending,
            tx,
            buffers,
            marks,
        } = self;
        let (rw, rh) = (src.width(), src.height());
        let mut raw: Vec<f32> = Vec::new();
        for pb in pending {
            let clip = clipped_window(&pb.block, rw, rh);
            raw.resize(clip.cells(), 0.0);
            // Only the first block has a helper: it is closed once that block is read.
            let read = match helper.take() {
                Some(h) => read_in_two(&src, h, clip, &mut raw),
                None => src.read_window_into(clip, &mut raw),
            };
            if let Err(e) = read {
                let _ = tx.send(Err(e));
                return Ok(());
            }
            let core = pb.block.core;
            let (dc, dr) = (core.col - clip.col, core.row - clip.row);
            let all_nodata = (0..core.height).all(|r| {
                let s = (dr + r) * clip.width + dc;
                raw[s..s + core.width].iter().all(|v| v.is_nan())
            });
            let msg = if all_nodata {
                ReadMsg::Empty(*pb)
            } else {
                let data = buffers.dem.take(pb.block.buffer_cells(), 0.0);
                let dem = DemBlock::from_raster_part_in(&pb.block, rw, rh, &raw, data, &Serial);
                // The same window of every mask raster, padded the same way: the product
                // reads nothing itself.
                let mut mask_blocks = Vec::with_capacity(masks.len());
                for m in &masks {
                    if let Err(e) = m.read_window_into(clip, &mut raw) {
                        let _ = tx.send(Err(e));
                        return Ok(());
                    }
                    let data = buffers.dem.take(pb.block.buffer_cells(), 0.0);
                    mask_blocks.push(DemBlock::from_raster_part_in(
                        &pb.block, rw, rh, &raw, data, &Serial,
                    ));
                }
                ReadMsg::Block(*pb, dem, mask_blocks)
            };
            marks.first(0, "first block read and padded");
            if tx.send(Ok(msg)).is_err() {
                break; // the compute stage stopped (an error elsewhere)
            }
        }
        Ok(())
    }
}

/// Reads `clip` into `raw` as [`DemSource::read_window_into`] does, the rows above a storage
/// block boundary near the middle ([`split_rows`]) on `helper` in a thread of its own (which closes it) and
/// the rest on `src`, when the driver allows it and such a boundary lies inside the window
/// (else whole, on `src`). A read error names the whole window, as one read's would.
fn read_in_two(src: &DemSource, helper: DemSource, clip: Window, raw: &mut [f32]) -> Result<()> {
    let top = match split_rows(clip, src.block_rows()) {
        Some(top) if src.reads_stored_cells() => top,
        _ => return src.read_window_into(clip, raw),
    };
    let upper = Window::new(clip.col, clip.row, clip.width, top);
    let lower = Window::new(clip.col, clip.row + top, clip.width, clip.height - top);
    let (up, down) = raw.split_at_mut(upper.cells());
    let result = std::thread::scope(|scope| {
        let handle = std::thread::Builder::new()
            .name("ao-reader-2".into())
            .spawn_scoped(scope, move || helper.read_window_into(upper, up))
            .ok()?;
        let below = src.read_window_into(lower, down);
        let above = handle
            .join()
            .unwrap_or_else(|_| Err(crate::engine::panicked("reader")));
        Some(above.and(below))
    });
    // No thread to be had: one read, whole.
    let result = result.unwrap_or_else(|| src.read_window_into(clip, raw));
    result.map_err(|e| match e {
        Error::Read { path, message, .. } => Error::Read {
            path,
            window: clip,
            message,
        },
        other => other,
    })
}

/// Rows of `clip` above the split: the first storage block boundary (a multiple of
/// `block_rows` in raster rows) at or after its middle row, else the last one before it;
/// `None` when no boundary lies strictly inside the window. Rounding towards the bottom gives
/// the helper (the upper part) the larger share of the blocks: the reader, which pads the
/// block afterwards, decodes fewer.
fn split_rows(clip: Window, block_rows: usize) -> Option<usize> {
    let b = block_rows.max(1);
    let middle = clip.row + clip.height / 2;
    let inside = |boundary: usize| {
        let top = boundary.checked_sub(clip.row)?;
        (top > 0 && top < clip.height).then_some(top)
    };
    inside(middle.div_ceil(b) * b).or_else(|| inside(middle / b * b))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_split_falls_on_a_block_boundary_inside_the_window() {
        let w = |row, height| Window::new(0, row, 10, height);
        // 1088 rows from 0 (5 rows of 256-row tiles), middle 544: 3 tile rows above, 2 below.
        assert_eq!(split_rows(w(0, 1088), 256), Some(768));
        // From row 992 (a block's halo above its core), 1088 rows: middle 1536, a boundary.
        assert_eq!(split_rows(w(992, 1088), 256), Some(544));
        // The window's only inner boundary, after the middle (row 150).
        assert_eq!(split_rows(w(0, 300), 256), Some(256));
        // The only inner boundary lies before the middle (row 275).
        assert_eq!(split_rows(w(250, 50), 256), Some(6));
        // Scanlines: the middle itself.
        assert_eq!(split_rows(w(3, 11), 1), Some(5));
        // One strip holds the window: no boundary inside, read whole.
        assert_eq!(split_rows(w(0, 100), 4096), None);
        assert_eq!(split_rows(w(0, 1), 1), None);
        assert_eq!(split_rows(w(0, 0), 1), None);
    }

    #[test]
    fn a_window_read_in_two_has_the_cells_of_one_read() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("data/bigtujunga_30m.tif");
        let src = DemSource::open(&path, 1, 1.0).expect("open");
        assert!(src.reads_stored_cells());
        for clip in [
            Window::new(0, 0, src.width(), src.height()),
            Window::new(17, 5, 301, 400),
            Window::new(100, 600, 50, 1),
        ] {
            let whole = src.read_window(clip).expect("read");
            let mut two = vec![0.0f32; clip.cells()];
            let helper = src.reopen().expect("reopen");
            read_in_two(&src, helper, clip, &mut two).expect("read in two");
            assert!(
                whole
                    .iter()
                    .zip(&two)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{clip:?}"
            );
        }
    }
}
