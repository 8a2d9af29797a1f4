//! The compute stage: blocks as tasks on the worker pool, each computed, encoded and handed
//! to the writer.

use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, Receiver, Sender};

use crate::engine::buffers::RenderBuffers;
use crate::engine::compute::Split;
use crate::engine::memory::serial_blocks;
use crate::engine::panicked;
use crate::engine::progress::{Marks, Progress};
use crate::engine::report::{busy_time, pool_cpu, thread_cpu, RenderReport};
use crate::engine::stages::read::ReadMsg;
use crate::engine::stages::write::WriteMsg;
use crate::error::{Error, Result};
use crate::grid::{CellSize, Window};
use crate::io::block_tiles::BlockTiles;
use crate::io::cog::Tile;
use crate::io::sink::OutputType;
use crate::products::{BlockInputs, BlockKernel};

/// What one block's compute task reports back.
struct Computed {
    started: Instant,
    ended: Instant,
    samples: u64,
    /// CPU time spent encoding the tile and handing it to the writer, if reported.
    handover_cpu: Option<Duration>,
}

/// Compute stage (calling thread): up to `compute_blocks` blocks at a time as tasks on the
/// pool (the kernel's row tasks nest inside), each encoded and handed to the writer.
pub(crate) struct ComputeStage<'a> {
    /// Where the workers encode each block's tiles (base, and the overview tiles of its
    /// cells alone), if they do.
    pub tiles: Option<&'a BlockTiles>,
    /// The product's kernel, bound to the raster.
    pub kernel: &'a dyn BlockKernel,
    /// The raster's georeferencing (cell sizes by row).
    pub georef: &'a crate::units::Georef,
    /// The rendered window.
    pub window: Window,
    /// The output's encoding.
    pub output_type: OutputType,
    /// The worker pool.
    pub pool: &'a rayon::ThreadPool,
    /// From the reader; dropped when the stage ends.
    pub rx: Receiver<Result<ReadMsg>>,
    /// To the writer; dropped when the stage ends.
    pub tx: Sender<WriteMsg>,
    /// Ray samples per cell, for the report.
    pub samples_per_cell: u64,
    /// Blocks the reader will send.
    pub expected: usize,
    /// Blocks in compute at once.
    pub compute_blocks: usize,
    /// Where block buffers come from and go back to.
    pub buffers: &'a RenderBuffers,
    /// Progress of the blocks.
    pub progress: &'a dyn Progress,
    /// Phase timestamps (the first block received, started and computed).
    pub marks: &'a Marks,
}

impl ComputeStage<'_> {
    /// Computes every block received, adding to `report`, and tells the writer when all are
    /// handed over.
    pub(crate) fn run(self, report: &mut RenderReport) -> Result<()> {
        let ComputeStage {
            tiles,
            kernel,
            georef,
            window,
            output_type,
            pool,
            rx,
            tx,
            samples_per_cell,
            expected,
            compute_blocks,
            buffers,
            progress,
            marks,
        } = self;
        let (rx, tx) = (&rx, &tx);
        let writer_gone = || Error::Internal {
            stage: "writer",
            message: "the thread stopped".into(),
        };
        // A place for every task in flight: a finished task never waits to report.
        let (done_tx, done_rx) = bounded::<Result<Computed>>(compute_blocks);
        let mut spans: Vec<(Instant, Instant)> = Vec::new();
        let mut in_flight = 0;
        let mut handled = 0;
        let pool_cpu_start = pool_cpu(pool);
        let threads = pool.current_num_threads();
        let serial = serial_blocks(compute_blocks, threads);
        let mut handover_cpu = Some(Duration::ZERO);
        let mut collect = |r: Result<Computed>, report: &mut RenderReport| -> Result<()> {
            let c = r?;
            report.computed += 1;
            report.samples += c.samples;
            spans.push((c.started, c.ended));
            handover_cpu = handover_cpu.zip(c.handover_cpu).map(|(a, b)| a + b);
            Ok(())
        };
        let outcome = pool.in_place_scope(|scope| -> Result<()> {
            for msg in rx {
                marks.first(1, "first block received by the compute stage");
                handled += 1;
                match msg? {
                    ReadMsg::Empty(pb) => {
                        report.empty += 1;
                        tx.send(WriteMsg::Skip(pb.index, pb.output_window(&window)))
                            .map_err(|_| writer_gone())?;
                        progress.advance(1, pb.block.core.cells() as u64);
                    }
                    ReadMsg::Block(pb, dem, masks) => {
                        if in_flight == compute_blocks {
                            let r = done_rx.recv().map_err(|_| panicked("compute task"))?;
                            in_flight -= 1;
                            collect(r, report)?;
                        }
                        in_flight += 1;
                        // The last blocks split their rows, so the render's tail uses every thread.
                        let split = if serial && expected - handled >= threads {
                            Split::Serial
                        } else {
                            Split::Rows
                        };
                        let done_tx = done_tx.clone();
                        scope.spawn(move |_| {
                            let run = || -> Result<Computed> {
                                let core = pb.block.core;
                                let cells: Vec<CellSize> = (core.row..core.row_end())
                                    .map(|r| georef.cell_size(r))
                                    .collect();
                                // The kernel writes every core cell.
                                let mut a = buffers.values.take(core.cells(), 0.0);
                                let started = Instant::now();
                                marks.first(2, "first block's kernel starts");
                                let inputs = BlockInputs {
                                    dem: &dem,
                                    masks: &masks,
                                };
                                kernel.compute_inputs(&inputs, &cells, &mut a, split)?;
                                let ended = Instant::now();
                                marks.first(3, "first block's kernel ends");
                                buffers.dem.give(dem.into_data());
                                for m in masks {
                                    buffers.dem.give(m.into_data());
                                }
                                // Encoding and sending run on this thread alone (no pool tasks
                                // are taken meanwhile), so its CPU clock measures them.
                                let cpu0 = thread_cpu();
                                let tile = Tile::encode_in(
                                    pb.output_window(&window),
                                    a,
                                    output_type,
                                    buffers,
                                );
                                if let Some(t) = tiles {
                                    t.put(&tile);
                                }
                                tx.send(WriteMsg::Tile(pb.index, tile))
                                    .map_err(|_| writer_gone())?;
                                let handover_cpu = cpu0.zip(thread_cpu()).map(|(a, b)| b - a);
                                progress.advance(1, core.cells() as u64);
                                Ok(Computed {
                                    started,
                                    ended,
                                    samples: core.cells() as u64 * samples_per_cell,
                                    handover_cpu,
                                })
                            };
                            // A panic must reach the stage as an error, not leave its slot taken.
                            let result =
                                std::panic::catch_unwind(std::panic::AssertUnwindSafe(run))
                                    .unwrap_or_else(|_| Err(panicked("compute task")));
                            let _ = done_tx.send(result);
                        });
                    }
                }
            }
            Ok(())
        });
        // Every spawned task has ended (the scope waits); collect what they reported.
        drop(done_tx);
        let mut first_error = outcome.err();
        for r in done_rx.iter() {
            if let Err(e) = collect(r, report) {
                first_error.get_or_insert(e);
            }
        }
        report.kernel_time += busy_time(&mut spans);
        report.threads = pool.current_num_threads();
        report.encode_cpu = handover_cpu;
        report.kernel_cpu = match (pool_cpu_start, pool_cpu(pool), handover_cpu) {
            (Some(a), Some(b), Some(h)) => Some(b.saturating_sub(a).saturating_sub(h)),
            _ => None,
        };
        if let Some(e) = first_error {
            return Err(e);
        }
        if handled != expected {
            return Err(Error::Internal {
                stage: "reader",
                message: format!("the thread stopped after {handled} of {expected} blocks"),
            });
        }
        tx.send(WriteMsg::Done).map_err(|_| writer_gone())?;
        Ok(())
    }
}
