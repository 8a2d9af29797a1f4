//! Who makes a render's COG tiles and where its blocks are staged, for
//! [`super::render_ao`]: the workers into the journaled tile store, which is the only
//! staging (no staging GeoTIFF) where they make every tile, or every base tile with the
//! writer's overview feed decoding them back (odd sizes), or (a shard) every base tile and
//! the overview tiles its blocks complete, sealed into its pack at its end; the workers
//! beside a staging GeoTIFF; a shard's workers beside its part file, into its pack; or the
//! finish, from the staging file. Also a resume's blocks verified against the store, a
//! complete shard known by its pack, and the notes a resume prints of it.

use std::ops::Range;

use super::job::{OutputPaths, RenderJob};
use super::memory::MemoryPlan;
use super::resume::{resumed_note, verify_in_store};
use super::Progress;
use crate::assemble::{pack_of, pack_path, PackReport};
use crate::error::{Error, Result};
use crate::grid::Window;
use crate::io::block_tiles::{BlockTiles, TilesAt};
use crate::io::cog::room_for_worker_tiles;
use crate::io::journal::{self, Manifest};
use crate::io::overview_feed::{FeedFrom, OverviewFeed};
use crate::io::sink::OutputSpec;
use crate::io::tile_store::{pack_temporary_path, StoredTile};
use crate::plan::BlockPlan;

/// How a render's tiles are made and staged ([`TileStaging::plan`]).
#[derive(Debug, Clone, Copy)]
pub(crate) struct TileStaging {
    /// Workers that may encode at once (each holds a codec's state meanwhile).
    pub encoder_slots: usize,
    /// What the memory plan leaves the writer (for the overview feed), the encoders' states
    /// taken from it when the plan had no room for them among the blocks.
    pub writer_budget: usize,
    /// Whether the render is staged in its tile store alone.
    pub tiles_only: bool,
    /// Whether (odd sizes, tiles only) the overview feed decodes the store's base tiles.
    feed_from_store: bool,
    /// Whether the render would be staged in its tile store alone but for the memory
    /// budget (no room for an encoder's state, or for the feed's decoded strip).
    pub short_of_memory: bool,
}

/// What [`TileStaging::open`] needs of the render.
pub(crate) struct OpenTiles<'a> {
    pub job: &'a RenderJob,
    pub paths: &'a OutputPaths,
    pub spec: &'a OutputSpec,
    pub plan: &'a BlockPlan,
    /// The tiles the journal records in the store (a resume's).
    pub recorded: &'a [StoredTile],
    /// The blocks a resume found done in the staging file (none when tiles only: those
    /// are verified against the store, [`resume_from_store`]).
    pub done: &'a [usize],
    /// Whether the writer builds the COG as the blocks come (`stream_cog`).
    pub streaming: bool,
    /// Blocks this run owns.
    pub owned: usize,
}

impl TileStaging {
    /// Decides, before anything is written (the staging goes into the manifest), for a
    /// `size` output with `mem`'s plan on `threads` threads.
    pub(crate) fn plan(
        job: &RenderJob,
        paths: &OutputPaths,
        mem: &MemoryPlan,
        threads: usize,
        size: (usize, usize),
    ) -> Self {
        // Each worker that encodes holds a codec's state meanwhile (ZSTD's grows to hundreds
        // of MiB at its top levels): the plan holds one per block in compute if they fit, else
        // as many as fit in what it leaves the writer encode at once, the others leaving their
        // blocks' tiles to the finish (none fit: the finish makes them all).
        let state = job.cog.encoder_state_bytes();
        let (encoder_slots, writer_budget) = match mem.encoder_slots {
            0 if state > 0 => {
                let slots = (mem.writer_bytes / state).min(threads);
                (slots, mem.writer_bytes - slots * state)
            }
            0 => (threads, mem.writer_bytes),
            n => (n, mem.writer_bytes),
        };
        // A render whose workers make every tile of their blocks, or (odd sizes) every base
        // tile while the writer's overview feed makes the overview tiles from them, and that
        // may hold at least one codec's state while the blocks are computed, keeps its tiles
        // in its tile store alone (no staging GeoTIFF); recorded in the manifest, so that a
        // resume is staged as the render it resumes (or starts over, when a smaller
        // `--memory` changes that). A shard needs no feed: the overview tiles its blocks'
        // tiles leave to make (odd sizes, or sources in another shard) are made from its
        // store once its blocks are done, and the store is then sealed into its pack
        // (`assemble::pack`).
        let (ot, cog, block) = (job.output_type, &job.cog, job.block_size);
        let shard = job.shard.is_some();
        let without_feed = shard || BlockTiles::make_every_tile(size, ot, cog, block);
        let feed_from_store = !without_feed
            && OverviewFeed::fits(size, ot, cog, block, writer_budget, FeedFrom::Store);
        let could = (paths.cog.is_some() || shard)
            && paths.tiles.is_some()
            && job.encode_on_workers
            && job.stage_in_tile_store
            && !(job.stream_cog && paths.cog.is_some())
            && block != 0
            && block.is_multiple_of(cog.block_size);
        let tiles_only = could && encoder_slots > 0 && (without_feed || feed_from_store);
        Self {
            encoder_slots,
            writer_budget,
            tiles_only,
            feed_from_store: tiles_only && feed_from_store,
            short_of_memory: could && !tiles_only,
        }
    }

    /// What the manifest records.
    pub(crate) fn staged(&self) -> journal::Staged {
        match self.tiles_only {
            true => journal::Staged::Tiles,
            false => journal::Staged::GeoTiff,
        }
    }

    /// The workers' tiles, if they encode any (a resume's too: the tile store keeps those
    /// of the blocks already done that its journal records, and the finish makes the
    /// rest), and the writer's overview feed at odd sizes.
    pub(crate) fn open(
        &self,
        o: OpenTiles<'_>,
    ) -> Result<(Option<BlockTiles>, Option<OverviewFeed>)> {
        let OpenTiles {
            job,
            paths,
            spec,
            plan,
            recorded,
            done,
            streaming,
            owned,
        } = o;
        let size = (spec.width, spec.height);
        let (ot, cog, block) = (spec.output_type, &spec.cog, job.block_size);
        let mut feed = None;
        let tiles = match (&paths.cog, &paths.tiles, self.encoder_slots) {
            // A shard staged in its store alone: the same, into the store its pack is
            // sealed from.
            (None, Some(store), slots) if self.tiles_only => {
                let at = TilesAt::Journaled(store, recorded);
                let tiles = BlockTiles::for_shard(size, ot, cog, block, at)?.ok_or_else(|| {
                    Error::Internal {
                        stage: "tile store",
                        message: "a shard staged in its tile store has none".into(),
                    }
                })?;
                return Ok((Some(tiles.with_encoders(slots).waiting()), None));
            }
            // The store holds the only copy of the blocks: every worker encodes, waiting
            // for an encoder's state when all are busy.
            (Some(_), Some(store), slots) if self.tiles_only => {
                let at = TilesAt::Journaled(store, recorded);
                let tiles = match self.feed_from_store {
                    false => BlockTiles::new(size, ot, cog, block, at)?,
                    true => {
                        let budget = self.writer_budget;
                        feed = OverviewFeed::new(size, ot, cog, block, budget, FeedFrom::Store)?;
                        BlockTiles::base_only(size, ot, cog, block, at)?.filter(|_| feed.is_some())
                    }
                };
                let tiles = tiles.ok_or_else(|| Error::Internal {
                    stage: "tile store",
                    message: "a render staged in its tile store has none, or no overview feed"
                        .into(),
                })?;
                return Ok((Some(tiles.with_encoders(slots).waiting()), feed));
            }
            (_, _, 0) => None,
            (Some(_), Some(store), _)
                if !streaming && job.encode_on_workers && room_for_worker_tiles(spec) =>
            {
                let at = TilesAt::Journaled(store, recorded);
                match BlockTiles::new(size, ot, cog, block, at)? {
                    Some(tiles) => Some(tiles),
                    // Odd sizes, staged in a GeoTIFF (the store feed did not fit, or the
                    // switch): the workers encode the base tiles, and the writer makes the
                    // overview tiles from the staging file's strips as the blocks complete
                    // them (a resume's blocks done are in it already), if that fits in its
                    // share of the budget.
                    None => {
                        let budget = self.writer_budget;
                        feed = OverviewFeed::new(size, ot, cog, block, budget, FeedFrom::Staging)?;
                        if let Some(f) = feed.as_mut() {
                            for pb in done.iter().filter_map(|&d| plan.blocks.get(d)) {
                                if f.filled(pb.output_window(&plan.window)).is_err() {
                                    feed = None;
                                    break;
                                }
                            }
                        }
                        match feed {
                            Some(_) => BlockTiles::base_only(size, ot, cog, block, at)?,
                            None => None,
                        }
                    }
                }
            }
            // A shard's workers encode into its pack (their blocks' tiles are all its own).
            (None, _, _)
                if job.shard.is_some()
                    && done.len() < owned
                    && job.encode_on_workers
                    && room_for_worker_tiles(spec) =>
            {
                BlockTiles::for_pack(
                    size,
                    ot,
                    cog,
                    block,
                    &pack_temporary_path(&pack_path(&paths.staging)),
                )?
            }
            _ => None,
        };
        Ok((tiles.map(|t| t.with_encoders(self.encoder_slots)), feed))
    }
}

/// A render staged in its tile store alone, resumed: of the blocks its journal records
/// done (index, checksum), those verified in `tiles` ([`verify_in_store`]), counted by the
/// overview `feed` first (from their kept base tiles), and the output windows of the
/// all-nodata ones; the resume's note says how many of the `owned` blocks are done.
pub(crate) fn resume_from_store(
    recorded: &[(usize, u64)],
    plan: &BlockPlan,
    spec: &OutputSpec,
    owned: usize,
    (tiles, feed): (&BlockTiles, Option<&mut OverviewFeed>),
    progress: &dyn Progress,
) -> Result<(Vec<usize>, Vec<Window>)> {
    let (done, empty) = verify_in_store(recorded, plan, spec.output_type, tiles);
    if let Some(f) = feed {
        for pb in done.iter().filter_map(|&d| plan.blocks.get(d)) {
            f.filled(pb.output_window(&plan.window))?;
        }
    }
    if !recorded.is_empty() {
        let failed = recorded.len() - done.len();
        progress.note(&resumed_note(
            done.len(),
            owned,
            failed,
            "are not whole in the tile store",
        ));
    }
    Ok((done, empty))
}

/// A shard that is complete: its journal (of the render `fp`, however each was staged: a
/// `--memory` that changes the staging does not undo a finished shard) records every
/// block of `owned` done, and its pack was made from them (the pack's source digest is of
/// this journal) and is whole (every tile read back against its checksum: a damaged pack
/// is not kept, the shard is computed again or its pack made anew). Nothing is then
/// computed or written again; the pack's figures are returned.
pub(crate) fn sealed_shard(
    paths: &OutputPaths,
    fp: &Manifest,
    owned: &Range<usize>,
) -> Result<Option<PackReport>> {
    let Some(Ok(contents)) = journal::read(&paths.journal)? else {
        return Ok(None);
    };
    let mut now = fp.clone();
    now.plan.staged = contents.manifest.plan.staged;
    // A shard staged in a part file needs it too (`assemble` reads its cells for the tiles
    // it shares with other shards).
    if !contents.manifest.changes(&now).is_empty()
        || !owned.clone().all(|b| contents.checksums.contains_key(&b))
        || (contents.manifest.plan.staged == journal::Staged::GeoTiff && !paths.staging.exists())
    {
        return Ok(None);
    }
    let Some(pack) = pack_of(&pack_path(&paths.staging), &contents)? else {
        return Ok(None);
    };
    if !pack.verify()? {
        return Ok(None);
    }
    Ok(Some(PackReport {
        tiles: pack.len(),
        bytes: pack.data_bytes(),
        kept: true,
    }))
}

/// The note of what a resume kept of the tile store, if it kept or dropped any tile.
pub(crate) fn note_kept(tiles: &BlockTiles, progress: &dyn Progress) {
    let kept = tiles.kept();
    if kept.tiles + kept.dropped == 0 {
        return;
    }
    let dropped = match kept.dropped {
        0 => String::new(),
        n => format!("; {n} recorded tile(s) failed verification and are made again"),
    };
    progress.note(&format!(
        "resuming: {} tile(s) of the tile store kept{dropped}",
        kept.tiles
    ));
}
