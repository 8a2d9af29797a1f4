//! The reader stage: one thread owning its own dataset reads the blocks in plan order and
//! pads them into recycled block buffers.

use crossbeam_channel::Sender;

use crate::engine::buffers::RenderBuffers;
use crate::engine::progress::Marks;
use crate::error::Result;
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
            if let Err(e) = src.read_window_into(clip, &mut raw) {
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
