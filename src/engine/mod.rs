//! The streaming engine: DEMs of any size through a block product (AO, hillshade, a recipe)
//! with bounded memory.
//!
//! ```text
//!  reader thread ──(bounded)──► compute (rayon pool, 4+ blocks) ──(bounded, tiles)──► writer
//!  own DemSource                 kernel per block                                    thread
//!  recycled buffers              encode (u8/u16)                                     Staging + Journal
//! ```
//!
//! - The [`BlockPlan`] splits the rendered window into blocks; blocks already in the journal
//!   (resume) are skipped, blocks whose core is all nodata are journaled without computing.
//! - One reader thread owns its own GDAL dataset, reads each block's window (core plus halo,
//!   clipped to the raster) into a reusable buffer and pads it by edge replication into a
//!   recycled block buffer ([`buffers`]).
//! - The compute stage runs up to [`COMPUTE_BLOCKS`] blocks (threads + 2 on larger machines,
//!   as the budget allows) at a time as tasks on the pool. With at least threads + 2 blocks
//!   in compute each task computes its block whole on one thread ([`Split::Serial`]): a
//!   thread whose block is done or waiting for the writer has other blocks to start, and
//!   no task splitting, stealing or waiting happens inside a block. Otherwise, and for the
//!   render's last blocks, a block splits its rows over every worker ([`Split::Rows`]), so
//!   a one-block render uses every core too. Each task then encodes its tile and hands it
//!   to the writer; meanwhile the reader prefetches the next blocks.
//! - Exactly one writer thread owns the output: staging GeoTIFF, periodic commits (close,
//!   fsync, reopen) followed by journal appends, and finally the COG. Its queue holds encoded
//!   tiles (many per block slot of memory), so the workers ride through a commit. With
//!   `RenderJob::stream_cog` a fresh render's writer also lays each block into the COG's
//!   strips, whose tiles and overviews are encoded on rayon's global pool as the strips
//!   complete ([`crate::io::cog_stream`]), so the finish only copies them. By default the
//!   workers encode their blocks' COG tiles instead ([`crate::io::block_tiles`]); at odd
//!   sizes only the base tiles, and the writer reads back each strip of one tile row of the
//!   base once its blocks are in and makes the overview tiles from it (the crate-private
//!   `io::overview_feed`). Where the workers make every tile, or every base tile with that
//!   feed decoding them back (blocks of whole tiles, room in the budget; a shard makes the
//!   rest from the store and seals it into its pack), the render is staged in that tile
//!   store alone: no staging GeoTIFF, commits fsync the store
//!   before the journal records its tiles, and a resume takes a block as done when the
//!   store kept every base tile of it (or it was all nodata). The manifest says which
//!   staging a render has ([`journal::Staged`]).
//!
//! **Memory bound** (`--memory`): GDAL's block cache gets a quarter of the budget (16 to
//! 256 MiB); the rest, less a fixed 48 MiB for code, rayon stacks and small buffers, pays for
//! blocks in flight: each costs its padded input (4 bytes per cell, and as much again for every
//! mask raster the product reads with it: `BlockInputs`), the reader's raw window
//! (4 bytes per cell), the A values of its core (4 bytes) and the encoded tile (up to 5 bytes
//! per core cell), plus the product's scratch (the fast paths' coarse levels: 8 bytes per
//! cell; the pre-smoothed copy: 20). One block is being read, up to [`COMPUTE_BLOCKS`] (or
//! threads + 2) computed (as many as fit, at least 2) and one written; the queues between
//! the stages get what remains (at most 8 blocks, at least one each; the writer's share as
//! encoded tiles, up to 64). What is left (`MemoryPlan::writer_bytes`) is the writer's for the
//! COG it may build as the blocks come, or for an odd-sized render's overview feed (its
//! pyramid's bands, a strip read back and the tiles it completes): neither is made (the
//! stream is dropped) when it would hold more, and the finish then reads the staging file. A budget that cannot hold that is an error naming what the
//! fixed part (GDAL's cache and the overhead) takes and the smallest budget that holds the
//! blocks, or a smaller `--block`; budgets whose bytes would not fit a `usize` are refused. Recycled buffers never outnumber those once in use at the same time
//! ([`buffers`]). Not covered: GDAL's own overhead outside its cache (drivers, VRT
//! source handles) and the COG driver's temporary overview file, which lives on disk.

pub mod buffers;
mod compute;
mod job;
mod memory;
mod progress;
mod report;
mod resume;
mod stages;
mod tile_staging;

use std::time::Instant;

use crossbeam_channel::bounded;

pub use compute::{ao_in_memory, compute_block, halo_for_raster, Split};
pub(crate) use job::{check_render_files, cog_written_files};
pub use job::{
    check_threads, checkpoint_from_secs, lock_path, max_threads, part_stem, resolve_region,
    tiles_path, OutputPaths, Preview, Region, RenderJob, ResumeMode, DEFAULT_MEMORY_MIB,
    DEFAULT_PREVIEW_SIZE, MAX_BLOCK, MAX_CHECKPOINT_SECS, MIN_BLOCK, PREVIEW_SIZES,
};
pub(crate) use memory::{check_encoder_room, finish_room_bytes};
pub use memory::{
    gdal_cache_bytes, memory_budget_bytes, MemoryPlan, PlanSizes, COMPUTE_BLOCKS, MAX_MEMORY_MIB,
};
use progress::Marks;
pub use progress::{NoProgress, Progress};
use report::thread_cpu;
pub use report::RenderReport;
use resume::open_output;
pub use resume::{fingerprint, shard_line};
use stages::compute::ComputeStage;
use stages::read::{ReadMsg, ReadStage};
pub(crate) use stages::write::cog_phase;
use stages::write::{TilesOnly, WriteMsg, WriteStage};
use tile_staging::{note_kept, resume_from_store, sealed_shard, OpenTiles, TileStaging};

use crate::assemble::{pack_path, write_shard_pack, PackFrom};
use crate::error::{Error, Result};
use crate::io::block_tiles::BlockTiles;
use crate::io::cog::FinishedBy;
use crate::io::cog_stream::CogStream;
use crate::io::journal;
use crate::io::sink::{self, OutputSpec};
use crate::io::source::DemSource;
use crate::io::tile_store::pack_temporary_path;
use crate::io::{guard, preview};
use crate::kernel::Backend;
use crate::plan::{block_weight, shard_range, BlockPlan, PlannedBlock, TILE_SIZE};
use buffers::RenderBuffers;

/// Renders the AO of `job.input` into `job.output` through the block pipeline.
pub fn render_ao(job: &RenderJob, progress: &dyn Progress) -> Result<RenderReport> {
    let t0 = Instant::now();
    let marks = Marks::new(t0, job.timings);
    marks.mark("render starts");
    marks.memory("memory at the start");
    job.validate()?;
    let paths = OutputPaths::of(job);
    if let Some(p) = &job.preview {
        if job.shard.is_some() {
            return Err(Error::InvalidParameter {
                name: "preview",
                message: "a shard has no finished output to preview; preview the assembled COG"
                    .into(),
            });
        }
        guard::check_png_name(&p.path)?;
    }
    match job.shard {
        None => sink::check_output_path(&job.output)?,
        Some(_) => {
            if job.output.exists() && !job.output.is_dir() {
                return Err(Error::Write {
                    path: job.output.clone(),
                    message: "with --shard the output must be a directory shared by all shards"
                        .into(),
                });
            }
        }
    }
    let src = DemSource::open_with_options(&job.input, job.band, job.zfactor, &job.open_options)?;
    marks.mark("input open (elevation origin from the approximate range included)");
    let (rw, rh) = (src.width(), src.height());
    let georef = *src.georef();
    let kernel = job.product.bind(
        &georef,
        src.origin_m(),
        (rw, rh),
        src.projection_wkt(),
        Backend::detect(),
    )?;
    marks.mark("product bound");
    let mask_rasters = kernel.mask_rasters();
    let window = resolve_region(job.region, &src)?;
    let plan = BlockPlan::new(rw, rh, window, job.block_size, |rows| {
        kernel
            .halo_for(&mut rows.map(|r| georef.cell_size(r)))
            .min(rw.max(rh) + 2)
    })?;
    let max_core = plan
        .blocks
        .iter()
        .map(|b| b.block.core.cells())
        .max()
        .unwrap_or(0);
    marks.mark("block plan made");
    check_threads(job.threads)?;
    memory::check_encoder_room(
        job.memory_mib,
        (job.block_size, max_core),
        job.output_type,
        &job.cog,
    )?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(job.threads.unwrap_or(0))
        .thread_name(|i| format!("ao-worker-{i}"))
        .build()
        .map_err(|e| Error::InvalidParameter {
            name: "threads",
            message: e.to_string(),
        })?;
    let mem = MemoryPlan::new(
        job.memory_mib,
        PlanSizes {
            mask_bands: mask_rasters.len(),
            buffer_cells: plan.max_buffer_cells(),
            core_cells: max_core,
            scratch_per_cell: kernel.scratch_bytes_per_cell(),
            tile_bytes_per_cell: job.output_type.tile_bytes_per_cell(),
            threads: pool.current_num_threads(),
            block_size: job.block_size,
            encoder_bytes: if job.encode_on_workers {
                job.cog.encoder_state_bytes()
            } else {
                0
            },
        },
    )?;
    crate::io::set_gdal_cache_bytes(mem.gdal_cache);
    let finish_room = finish_room_bytes(job.memory_mib)?;
    marks.mark("worker pool built, memory planned");

    // The blocks this run owns: all of them, or the shard's contiguous, weight-balanced run.
    let owned = match job.shard {
        None => 0..plan.len(),
        Some(shard) => {
            shard.check_blocks(plan.len())?;
            let cores: Vec<crate::grid::Window> =
                plan.blocks.iter().map(|b| b.block.core).collect();
            let valid = src.estimate_valid_cells_of(&cores, pool.current_num_threads())?;
            let weights: Vec<u64> = valid
                .iter()
                .zip(&cores)
                .map(|(&v, w)| block_weight(v, w.cells() as u64))
                .collect();
            shard_range(&weights, shard)
        }
    };

    // Nothing is written before this point; from here on, only files checked here, and only
    // under the lock (which a second render to the same output finds taken).
    check_render_files(job, &paths)?;
    if job.shard.is_some() {
        // The shards' shared directory holds the lock, so it comes first.
        std::fs::create_dir_all(&job.output).map_err(|cause| Error::Io {
            path: job.output.clone(),
            cause,
        })?;
    }
    let size = (window.width, window.height);
    let tiling = TileStaging::plan(job, &paths, &mem, pool.current_num_threads(), size);
    let (tiles_only, staged) = (tiling.tiles_only, tiling.staged());
    // Named in a second run's refusal: the output, or what the shard writes.
    let writes = match (&paths.cog, tiles_only) {
        (Some(cog), _) => cog.clone(),
        (None, true) => pack_path(&paths.staging),
        (None, false) => paths.staging.clone(),
    };
    let _lock = guard::OutputLock::acquire(&paths.lock, &writes)?;

    if tiling.short_of_memory {
        progress.note(
            "staged in a GeoTIFF, not in the tile store alone: --memory leaves the writer no \
             room for an encoder or the overview feed's strip (a larger --memory or a \
             smaller --block avoids it)",
        );
    }
    let mut fp = fingerprint(job, &src, &plan, staged)?;
    let spec = OutputSpec {
        path: job.output.clone(),
        width: window.width,
        height: window.height,
        geotransform: georef.geotransform.for_window(&window),
        projection_wkt: src.projection_wkt().to_string(),
        output_type: job.output_type,
        cog: job.cog,
        staging: job.staging,
        provenance: fp.provenance(),
    };
    if let Some(shard) = job.shard {
        fp.shard = Some(shard_line(shard, &owned));
    }
    marks.mark("output checked and locked, fingerprint taken");
    // A shard staged in its tile store alone keeps no store once its pack is sealed from
    // it: a complete one is known by its journal and its pack (a resume would find no
    // store, and start over); so is one staged in a part file.
    if job.shard.is_some() {
        if let Some(pack) = sealed_shard(&paths, &fp, &owned)? {
            progress.note(&resume::resumed_note(owned.len(), owned.len(), 0, ""));
            return Ok(RenderReport {
                width: window.width,
                height: window.height,
                blocks: owned.len(),
                resumed: owned.len(),
                pack: Some(pack),
                total_time: t0.elapsed(),
                ..Default::default()
            });
        }
    }
    let opened = open_output(job, &paths, &spec, &fp, &plan, owned.len(), progress)?;
    let (mut staging, journal, recorded_tiles) = (opened.staging, opened.journal, opened.tiles);
    // Verified against the staging file; a render staged in its tile store alone verifies
    // them below, once the store is open.
    let mut done: Vec<usize> = match tiles_only {
        true => Vec::new(),
        false => opened.done.iter().map(|(i, _)| *i).collect(),
    };
    // A fresh render may build its COG as the blocks come (`stream_cog`); a resume's blocks
    // already done are only in the staging file, which its finish reads instead.
    let stream = match (&paths.cog, staging.as_mut()) {
        (Some(cog), Some(st)) if job.stream_cog && done.is_empty() => CogStream::new(
            (spec.width, spec.height),
            spec.output_type,
            &spec.cog,
            st.cog_tags()?,
            mem.writer_bytes,
            cog,
        )?,
        _ => None,
    };
    if let (Some(_), None, Some(st)) = (&paths.cog, &stream, staging.as_mut()) {
        // Here PROJ is warm (the input's CRS was read on this thread); on the writer's
        // thread it would first open its database, while the first block is read. (A
        // stream has its tags already.)
        st.prepare_finish();
    }
    if job.shard.is_some() && done.len() < owned.len() {
        // The blocks about to be computed would make a pack left by an earlier run
        // stale; it goes before any of them is written (the assembly would not use it
        // anyway: its digest is of the journal it was made under).
        for f in [
            pack_path(&paths.staging),
            pack_temporary_path(&pack_path(&paths.staging)),
        ] {
            match std::fs::remove_file(&f) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                    return Err(Error::Io { path: f, cause: e })
                }
                _ => {}
            }
        }
    }
    let (block_tiles, mut feed) = tiling.open(OpenTiles {
        job,
        paths: &paths,
        spec: &spec,
        plan: &plan,
        recorded: &recorded_tiles,
        done: &done,
        streaming: stream.is_some(),
        owned: owned.len(),
    })?;
    let mut empty_done = Vec::new();
    if let (true, Some(t)) = (tiles_only, block_tiles.as_ref()) {
        (done, empty_done) = resume_from_store(
            &opened.done,
            &plan,
            &spec,
            owned.len(),
            (t, feed.as_mut()),
            progress,
        )?;
    }
    if let Some(t) = block_tiles.as_ref() {
        note_kept(t, progress);
    }
    marks.mark(&format!(
        "staging output and journal open: staged in the {staged}"
    ));
    let pending: Vec<PlannedBlock> = {
        let mut is_done = vec![false; plan.len()];
        for &d in &done {
            if d < is_done.len() {
                is_done[d] = true;
            }
        }
        plan.blocks[owned.clone()]
            .iter()
            .filter(|b| !is_done[b.index])
            .copied()
            .collect()
    };
    let mut report = RenderReport {
        width: window.width,
        height: window.height,
        blocks: owned.len(),
        resumed: owned.len() - pending.len(),
        ..Default::default()
    };

    let samples_per_cell = kernel.samples_per_cell();

    // The reader's own dataset, with the derived parameters (the elevation origin) of this one.
    let reader_src = src.reopen()?;
    // The product's mask rasters, for the reader too (checked against the DEM's grid when
    // the product was bound).
    let masks = mask_rasters
        .iter()
        .map(|p| DemSource::open_values(p))
        .collect::<Result<Vec<_>>>()?;
    marks.mark("reader's dataset open");
    progress.start("ambient occlusion", pending.len() as u64, "blocks");
    // Every block buffer in flight may come back for reuse.
    let buffers = RenderBuffers::new(mem.read_queue + mem.compute_blocks + mem.write_queue);
    let outcome = std::thread::scope(|scope| {
        // The channels live in this closure: if a stage cannot start, returning drops them
        // and a stage already running sees its peer gone and ends.
        let (read_tx, read_rx) = bounded::<Result<ReadMsg>>(mem.read_queue);
        let (write_tx, write_rx) = bounded::<WriteMsg>(mem.write_queue);
        let spawn_failed = |stage: &'static str, cause: std::io::Error| Error::Internal {
            stage,
            message: format!("cannot start the thread: {cause}"),
        };
        let pending = &pending;
        let buffers = &buffers;
        let marks = &marks;
        let reader = std::thread::Builder::new()
            .name("ao-reader".into())
            .spawn_scoped(scope, move || {
                let r = ReadStage {
                    src: reader_src,
                    // The first open's dataset helps read the first block, then closes.
                    helper: Some(src),
                    masks,
                    pending,
                    tx: read_tx,
                    buffers,
                    marks,
                }
                .run();
                (r, thread_cpu())
            })
            .map_err(|e| spawn_failed("reader", e))?;
        let paths = &paths;
        let block_tiles = block_tiles.as_ref();
        let plan = &plan;
        let render_pool = &pool;
        let writer = std::thread::Builder::new()
            .name("ao-writer".into())
            .spawn_scoped(scope, move || {
                WriteStage {
                    staging,
                    tiles_only: tiles_only.then_some(TilesOnly {
                        spec: &spec,
                        store: paths.tiles.as_deref().unwrap_or(&paths.staging),
                        empty: empty_done,
                    }),
                    journal,
                    rx: write_rx,
                    buffers,
                    checkpoint: job.checkpoint,
                    expected: pending.len(),
                    cog: paths.cog.as_deref(),
                    output_type: job.output_type,
                    aligned: job.block_size.is_multiple_of(TILE_SIZE),
                    progress,
                    finish_room,
                    pool: render_pool,
                    stream,
                    tiles: block_tiles.map(|t| (t, plan)),
                    feed,
                }
                .run()
            })
            .map_err(|e| spawn_failed("writer", e))?;
        // The stage owns its channels: when it ends, the reader and writer see it gone.
        let computed = ComputeStage {
            kernel: kernel.as_ref(),
            georef: &georef,
            window,
            output_type: job.output_type,
            pool: &pool,
            rx: read_rx,
            tx: write_tx,
            samples_per_cell,
            expected: pending.len(),
            compute_blocks: mem.compute_blocks,
            buffers,
            progress,
            marks,
            tiles: block_tiles,
        }
        .run(&mut report);
        marks.mark("every block computed and handed to the writer");
        let (read_result, reader_cpu) = reader
            .join()
            .unwrap_or_else(|_| (Err(panicked("reader")), None));
        let write_result = writer.join().unwrap_or_else(|_| Err(panicked("writer")));
        marks.mark("writer done (last commits and the COG)");
        report.reader_cpu = reader_cpu;
        if let Ok((cpu, by)) = &write_result {
            report.writer_cpu = *cpu;
            report.cog_writer = *by;
            if *by == Some(FinishedBy::WorkerTiles) {
                report.finish_made_tiles = block_tiles.map(BlockTiles::finish_made);
                if let Some(n) = report.finish_made_tiles {
                    marks.mark(&format!("the finish made {n} tiles, copied the rest"));
                }
            }
        }
        let write_result = write_result.map(|_| ());
        // The first real cause wins: a writer failure makes the compute stage's send fail.
        write_result.and(computed).and(read_result)
    });
    report.recycled_peak_bytes = buffers.meter().peak();
    report.block_budget_bytes = mem.block_bytes;
    outcome?;
    progress.finish();
    if let Some(shard) = job.shard {
        // The shard's own tiles, encoded once here, for `assemble` to copy.
        let contents = match journal::read(&paths.journal)? {
            Some(Ok(c)) => c,
            _ => {
                return Err(Error::Write {
                    path: paths.journal.clone(),
                    message: "the part journal cannot be read back".into(),
                })
            }
        };
        // Staged in its tile store alone, the shard seals that store into its pack; else
        // the pack is made from the part file and the workers' tiles. On the render's
        // pool, so `--threads` holds here too.
        let from = match tiles_only {
            true => PackFrom::Store,
            false => PackFrom::Part,
        };
        report.pack = Some(pool.install(|| {
            write_shard_pack(
                (&paths.staging, from),
                shard.index,
                &contents,
                (owned.clone(), finish_room),
                block_tiles.and_then(BlockTiles::into_store),
                progress,
            )
        })?);
        marks.mark("shard's tile pack written");
    }
    // Still under the lock, so two renders sharing a preview cannot interleave its writes.
    if let (Some(p), Some(cog)) = (&job.preview, &paths.cog) {
        preview::write_preview(cog, &p.path, p.max_size)?;
    }
    report.total_time = t0.elapsed();
    marks.memory("memory at the end");
    marks.mark("render ends");
    Ok(report)
}

/// The error of a stage (thread or task) that panicked: a bug, said as one.
pub(crate) fn panicked(stage: &'static str) -> Error {
    Error::Internal {
        stage,
        message: "the thread panicked".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_panicked_stage_is_an_internal_error_naming_it() {
        match panicked("writer") {
            Error::Internal { stage, message } => {
                assert_eq!((stage, message.as_str()), ("writer", "the thread panicked"))
            }
            other => panic!("expected an internal error, got {other:?}"),
        }
        assert_eq!(
            panicked("reader").to_string(),
            "internal error in the reader: the thread panicked"
        );
    }
}
