//! The writer stage: the one thread that owns the output (staging file, commits, journal)
//! and finally turns it into the COG. A commit fsyncs the staging file, then the tile store
//! (the workers append to it; the writer alone commits it), then appends to the journal.

use std::collections::HashSet;
use std::time::{Duration, Instant};

use crossbeam_channel::Receiver;

use crate::engine::buffers::RenderBuffers;
use crate::engine::progress::Progress;
use crate::engine::report::thread_cpu;
use crate::error::{Error, Result};
use crate::grid::Window;
use crate::io::block_tiles::BlockTiles;
use crate::io::cog::{finish_tiles_only, FinishedBy, Staging, Tile};
use crate::io::cog_stream::CogStream;
use crate::io::journal::Journal;
use crate::io::overview_feed::{OverviewFeed, StripsIn};
use crate::io::sink::{OutputSpec, OutputType};
use crate::io::tile_store::TileKey;
use crate::plan::BlockPlan;

/// Cells written between flushes of the staging file when blocks do not align with tiles.
const FLUSH_CELLS: usize = 8 << 20;

/// What the compute stage hands to the writer.
pub(crate) enum WriteMsg {
    /// A finished tile of block `index`.
    Tile(usize, Tile),
    /// Block `index` (output window) needs no writing (all nodata): only journal it.
    Skip(usize, Window),
    /// Every block was handed over: finish the output. Without it (an error elsewhere) the
    /// writer only commits what it has, for a later resume.
    Done,
}

/// Writer stage: owns staging file and journal; commits every `checkpoint`; then the COG.
pub(crate) struct WriteStage<'a> {
    /// The staging GeoTIFF (`None` for a render staged in its tile store alone).
    pub staging: Option<Staging>,
    /// For a render staged in its tile store alone ([`crate::io::journal::Staged::Tiles`]):
    /// its output and the blocks a resume found done and all nodata.
    pub tiles_only: Option<TilesOnly<'a>>,
    /// The journal of the blocks committed to it.
    pub journal: Journal,
    /// From the compute stage.
    pub rx: Receiver<WriteMsg>,
    /// Where the tiles' buffers go back to.
    pub buffers: &'a RenderBuffers,
    /// Time between commits.
    pub checkpoint: Duration,
    /// Blocks the compute stage hands over (a tile or a skip each): after the last, no
    /// checkpoint commit, since what follows (the finish, or the seal) makes it needless.
    pub expected: usize,
    /// The finished COG, or `None` for a shard (its part file or tile store stays, for its
    /// pack).
    pub cog: Option<&'a std::path::Path>,
    /// The output's encoding (for the checksums of skipped blocks).
    pub output_type: OutputType,
    /// Whether blocks align with the output's tiles (then each is flushed at once).
    pub aligned: bool,
    /// Progress of the COG phase.
    pub progress: &'a dyn Progress,
    /// What the COG phase may hold (bytes) besides GDAL's cache, once the blocks are done.
    pub finish_room: usize,
    /// The render's pool: the finish runs on it, so that `--threads` holds there too.
    pub pool: &'a rayon::ThreadPool,
    /// A fresh render's COG, built as the blocks come (`None` unless the job asks for it,
    /// and for a resume or a shard, or when it would not fit in its share of the budget): dropped as soon as it would hold
    /// more than that share or fails, the finish then reading the staging file instead.
    pub stream: Option<CogStream>,
    /// The tiles the workers encoded, and the plan (whose blocks the staging file
    /// holds), for a finish that makes only the rest.
    pub tiles: Option<(&'a BlockTiles, &'a BlockPlan)>,
    /// The overview tiles of an odd-sized render, made from the staging file's strips (or,
    /// for a render staged in its tile store alone, its base tiles) as the blocks complete
    /// them and stored with the workers' base tiles (`None` otherwise). With a staging
    /// file dropped if it fails, the finish then making what it did not; without, its
    /// failure is the render's.
    pub feed: Option<OverviewFeed>,
}

impl WriteStage<'_> {
    /// Writes and journals every tile received, then makes the COG if every block came.
    /// Returns the thread's CPU time up to the end of the AO phase (before the COG), if
    /// reported, and which writer made the COG (`None` when none was made).
    pub(crate) fn run(self) -> Result<(Option<Duration>, Option<FinishedBy>)> {
        let WriteStage {
            mut staging,
            tiles_only,
            mut journal,
            rx,
            buffers,
            checkpoint,
            expected,
            cog,
            output_type,
            aligned,
            progress,
            finish_room,
            pool,
            mut stream,
            tiles,
            feed: mut overviews,
        } = self;
        // The stream is an optimisation beside the staging file, which stays the durable
        // state: whatever goes wrong with it only means the finish reads the staging file.
        let feed = |stream: &mut Option<CogStream>, r: Result<bool>| {
            if !matches!(r, Ok(true)) {
                *stream = None;
            }
        };
        // The tiles stored since the last commit, made durable for the journal (which only
        // then records them: never ahead of the store).
        let commit_tiles = || tiles.map(|(t, _)| t.commit()).unwrap_or_default();
        // Where the store holds the only copy of the blocks, its failure is the render's:
        // no block whose tiles it lost may be journaled.
        let store_failed = || -> Result<()> {
            match (&tiles_only, tiles.and_then(|(t, _)| t.failure())) {
                (Some(only), Some(why)) => Err(Error::Write {
                    path: only.store.to_path_buf(),
                    message: format!("the tile store failed: {why}"),
                }),
                _ => Ok(()),
            }
        };
        // Beside a staging file the feed is an optimisation, like the stream: a failure only
        // drops it, a panic too (as a worker's in the tile store), so that the writer still
        // journals. Without one it reads the store's base tiles (those of all-nodata blocks,
        // which only the finish stores, read as nodata) and is the only maker of the
        // overview tiles: its failure is the render's.
        let advance = |feed: &mut Option<OverviewFeed>,
                       staging: &Option<Staging>,
                       nodata: &HashSet<TileKey>,
                       window: Option<Window>|
         -> Result<()> {
            let (Some(f), Some((t, _))) = (feed.as_mut(), tiles) else {
                return Ok(());
            };
            let in_nodata = |k: TileKey| nodata.contains(&k);
            let from = match staging.as_ref().map(Staging::dataset) {
                // A store that failed is not used: neither is what the feed would add.
                Some(Some(ds)) if t.usable() => StripsIn::Staging(ds),
                Some(_) => {
                    *feed = None;
                    return Ok(());
                }
                None => {
                    store_failed()?;
                    StripsIn::Store(&in_nodata)
                }
            };
            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                window
                    .map_or(Ok(()), |w| f.filled(w))
                    .and_then(|()| f.advance(from, t))
            }));
            match (r, staging.is_some()) {
                (Ok(Ok(())), _) => Ok(()),
                (_, true) => {
                    *feed = None;
                    Ok(())
                }
                (Ok(Err(e)), false) => Err(e),
                (Err(_), false) => Err(Error::Internal {
                    stage: "overview feed",
                    message: "making the overview tiles panicked".into(),
                }),
            }
        };
        // The base tiles of the all-nodata blocks of a render staged in its tile store
        // alone: the only ones the workers did not store.
        let mut nodata: HashSet<TileKey> = match (&tiles_only, tiles) {
            (Some(only), Some((t, _))) => only
                .empty
                .iter()
                .flat_map(|w| t.base_tiles_over(*w))
                .collect(),
            _ => HashSet::new(),
        };
        // A failure of a render staged in its tile store alone that is not the store's (the
        // feed's) still journals the blocks since the last commit: their tiles are in the
        // store, made durable first, and a resume keeps them.
        let journal_then = |journal: &mut Journal, pending: &[(usize, u64)], e: Error| -> Error {
            if tiles_only.is_some() && store_failed().is_ok() {
                let stored = commit_tiles();
                if store_failed().is_ok() {
                    let _ = journal.record(pending, &stored);
                }
            }
            e
        };
        if overviews.is_some() {
            // A resume's strips whose blocks were all done before.
            advance(&mut overviews, &staging, &nodata, None)
                .map_err(|e| journal_then(&mut journal, &[], e))?;
        }
        let mut pending: Vec<(usize, u64)> = Vec::new();
        let mut last = Instant::now();
        let mut unflushed = 0usize;
        let mut complete = false;
        let mut received = 0usize;
        for msg in rx {
            if !matches!(msg, WriteMsg::Done) {
                received += 1;
            }
            match msg {
                WriteMsg::Tile(index, tile) => {
                    let crc = tile.checksum();
                    let window = tile.window;
                    let cells = window.cells();
                    if let Some(s) = stream.as_mut() {
                        let r = s.put(&tile);
                        feed(&mut stream, r);
                    }
                    match staging.as_mut() {
                        Some(st) => {
                            st.write(tile)?.recycle(buffers);
                            // Compress as we go, not all at the next commit. Blocks aligned
                            // to the 512 tiles complete their tiles, so flushing after each
                            // is free; otherwise flush now and then, since a flushed partial
                            // tile is written again later.
                            unflushed += cells;
                            if aligned || unflushed >= FLUSH_CELLS {
                                st.flush()?;
                                unflushed = 0;
                            }
                        }
                        // The worker stored its tiles before handing it over.
                        None => {
                            store_failed()?;
                            tile.recycle(buffers);
                        }
                    }
                    pending.push((index, crc));
                    if overviews.is_some() {
                        // Read back through the same dataset, whose cache holds what is
                        // not flushed yet (or from the store, which has the block's tiles).
                        advance(&mut overviews, &staging, &nodata, Some(window))
                            .map_err(|e| journal_then(&mut journal, &pending, e))?;
                    }
                }
                WriteMsg::Skip(index, window) => {
                    if let Some(s) = stream.as_mut() {
                        let r = s.skip(window);
                        feed(&mut stream, r);
                    }
                    pending.push((index, Tile::nodata(window, output_type).checksum()));
                    if let (Some(_), Some((t, _))) = (&tiles_only, tiles) {
                        nodata.extend(t.base_tiles_over(window));
                    }
                    if overviews.is_some() {
                        advance(&mut overviews, &staging, &nodata, Some(window))
                            .map_err(|e| journal_then(&mut journal, &pending, e))?;
                    }
                }
                WriteMsg::Done => {
                    complete = true;
                    break;
                }
            }
            // The last block's commit would only delay the finish (which commits if it
            // fails) or the seal, both of which follow at once.
            if received < expected && last.elapsed() >= checkpoint {
                if let Some(st) = staging.as_mut() {
                    st.commit()?;
                }
                let stored = commit_tiles();
                store_failed()?;
                journal.record(&pending, &stored)?;
                pending.clear();
                last = Instant::now();
            }
        }
        // Every tile is in (or the render failed): the idle buffers and the feed go before
        // the COG phase, whose room counts on the blocks' memory being free. Without a
        // staging file the feed made every overview tile, or the finish could not.
        buffers.clear();
        if let (true, Some(_), Some(f)) = (complete, &tiles_only, &overviews) {
            if !f.is_complete() {
                let e = Error::Internal {
                    stage: "overview feed",
                    message: "every block is in, but not every strip went through the feed".into(),
                };
                return Err(journal_then(&mut journal, &pending, e));
            }
        }
        drop(overviews);
        // Keep what was written, finished or not: a resume starts from here. A finish
        // needs no commit first: the staging file is only made durable (and the rest
        // journaled) if that finish fails.
        let finishing = complete && cog.is_some();
        let streamed = finishing && stream.as_ref().is_some_and(CogStream::is_complete);
        if !finishing {
            if let Some(st) = staging.as_mut() {
                st.seal()?;
            }
            let stored = commit_tiles();
            store_failed()?;
            journal.record(&pending, &stored)?;
            pending.clear();
        }
        let ao_cpu = thread_cpu();
        if !complete {
            return Ok((ao_cpu, None));
        }
        progress.finish();
        if cog.is_none() {
            // A shard: its part file or tile store, and its journal, stay for its pack.
            return Ok((ao_cpu, None));
        }
        let by = match (staging, tiles_only.as_ref(), tiles) {
            (Some(staging), _, _) => Self::finish_staged(
                staging,
                (&mut journal, &pending),
                (stream, streamed, tiles),
                (finish_room, pool, progress),
                &commit_tiles,
            )?,
            (None, Some(only), Some((t, _))) => {
                store_failed()?;
                // Every base tile the workers did not store is of an all-nodata block.
                let is_empty = move |w: Window| t.base_tiles_over(w).all(|k| nodata.contains(&k));
                pool.install(|| {
                    cog_phase(progress, |p| {
                        let durable = &mut || {
                            let stored = commit_tiles();
                            store_failed()?;
                            journal.record(&pending, &stored)
                        };
                        finish_tiles_only(only.spec, t, &is_empty, durable, p)
                    })
                })?
            }
            (None, ..) => {
                return Err(Error::Internal {
                    stage: "writer",
                    message: "neither a staging file nor a tile store to finish from".into(),
                })
            }
        };
        journal.remove()?;
        // The tile store goes last (whether or not this run used it): a kill before leaves
        // it without a journal, and the next render of this output starts it afresh.
        if let Some(cog) = cog {
            let store = crate::engine::tiles_path(cog);
            match std::fs::remove_file(&store) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                    return Err(crate::error::Error::Io {
                        path: store,
                        cause: e,
                    })
                }
                _ => {}
            }
        }
        Ok((ao_cpu, Some(by)))
    }

    /// The finish of a render with a staging file: the workers' tiles, when the finish can
    /// make the rest within its room (a resume's finish makes the tiles of the blocks it
    /// found done that the store did not keep), on the render's pool or on fewer threads if
    /// that is what fits; else the staging file's finish.
    fn finish_staged(
        staging: Staging,
        (journal, pending): (&mut Journal, &[(usize, u64)]),
        (stream, streamed, tiles): (Option<CogStream>, bool, Option<(&BlockTiles, &BlockPlan)>),
        (finish_room, pool, progress): (usize, &rayon::ThreadPool, &dyn Progress),
        commit_tiles: &(dyn Fn() -> Vec<crate::io::tile_store::StoredTile> + Sync),
    ) -> Result<FinishedBy> {
        let threads = pool.current_num_threads();
        let planned = tiles
            .filter(|(t, _)| !streamed && t.usable())
            .and_then(|(t, plan)| Some((t, plan, t.finish_plan(plan, finish_room, threads)?)));
        // Fewer threads than the render's: a pool of their own, or, if the system gives
        // none, the staging file's finish (which has its own bound).
        let fewer = match &planned {
            Some((_, _, how)) if how.threads < threads => {
                Some(crate::io::bounded_pool(how.threads, "ao-finish"))
            }
            _ => None,
        };
        let planned = planned.filter(|_| !matches!(fewer, Some(Err(_))));
        match planned {
            Some((t, plan, how)) => {
                let make = || {
                    cog_phase(progress, |p| {
                        let durable = &mut || journal.record(pending, &commit_tiles());
                        staging.finish_tiles(t, plan, how.blocks, durable, p)
                    })
                };
                match &fewer {
                    Some(Ok(small)) => small.install(make),
                    _ => pool.install(make),
                }
            }
            // Not on the render's pool: the staging file's finish waits on the encodes it
            // hands to rayon, which from inside a pool would queue behind the waiting
            // thread itself (with one thread, for ever).
            None => finish_cog(
                staging,
                (finish_room, threads),
                stream,
                &mut || journal.record(pending, &commit_tiles()),
                progress,
            ),
        }
    }
}

/// A render staged in its tile store alone, for the writer ([`WriteStage::tiles_only`]).
pub(crate) struct TilesOnly<'a> {
    /// The output.
    pub spec: &'a OutputSpec,
    /// The tile store (named in its failure).
    pub store: &'a std::path::Path,
    /// Output windows of the blocks a resume found done and all nodata.
    pub empty: Vec<Window>,
}

/// Turns a complete staging file (and its complete `stream`, if any) into the COG, as a
/// progress phase of its own.
pub(crate) fn finish_cog(
    staging: Staging,
    room: (usize, usize),
    stream: Option<CogStream>,
    durable: &mut dyn FnMut() -> Result<()>,
    progress: &dyn Progress,
) -> Result<FinishedBy> {
    cog_phase(progress, |p| staging.finish(room, stream, durable, p))
}

/// Runs `make` (given a progress callback taking the fraction done) as the "writing COG"
/// progress phase.
pub(crate) fn cog_phase<T>(
    progress: &dyn Progress,
    make: impl FnOnce(&mut dyn FnMut(f64)) -> Result<T>,
) -> Result<T> {
    progress.start("writing COG", 1000, "permille");
    let mut done = 0u64;
    let r = make(&mut |f| {
        let now = (f.clamp(0.0, 1.0) * 1000.0) as u64;
        if now > done {
            progress.advance(now - done, 0);
            done = now;
        }
    })?;
    progress.finish();
    Ok(r)
}
