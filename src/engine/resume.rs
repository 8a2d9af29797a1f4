//! Open-or-resume: the manifest of a render (the identity of every input file and every
//! parameter that changes the output, [`journal::Manifest`]) with its plan and shard, and the
//! decision between resuming a partial output (after verifying what it holds) and starting
//! over.

use crate::engine::job::{OutputPaths, RenderJob, ResumeMode};
use crate::engine::progress::Progress;
use crate::error::{Error, Result};
use crate::grid::Window;
use crate::io::block_tiles::BlockTiles;
use crate::io::cog::{finishing_path, Staging, Tile};
use crate::io::journal::{self, Existing, Journal, Manifest};
use crate::io::sink::{CogOptions, OutputSpec, OutputType};
use crate::io::source::DemSource;
use crate::io::tile_store::StoredTile;
use crate::plan::{BlockPlan, Shard};
use crate::plan::{PlannedBlock, TILE_SIZE};

/// The manifest of a render: the identity of every input file and every parameter that
/// changes the output (the shard is added by the caller).
pub fn fingerprint(
    job: &RenderJob,
    src: &DemSource,
    plan: &BlockPlan,
    staged: journal::Staged,
) -> Result<Manifest> {
    let product = job
        .product
        .canonical_params()
        .map_err(|e| Error::Internal {
            stage: "manifest",
            message: format!("cannot record the render's parameters for resuming: {e}"),
        })?;
    Ok(Manifest {
        format: journal::FORMAT,
        tool_version: env!("CARGO_PKG_VERSION").to_string(),
        output: journal::canonical_output(&job.output),
        product,
        raster: journal::RasterRead {
            band: job.band,
            zfactor: job.zfactor,
            open_options: job.open_options.clone(),
            geotransform: src.georef().geotransform.0,
            projection_wkt: src.projection_wkt().to_string(),
        },
        plan: journal::PlanRecord {
            staged,
            ..plan_line(plan, job.output_type, job.cog)
        },
        shard: None,
        inputs: journal::input_identities(&job.input, &job.product.input_files()),
    })
}

/// The plan of a manifest (assemble rebuilds the plan from it).
fn plan_line(plan: &BlockPlan, t: OutputType, cog: CogOptions) -> journal::PlanRecord {
    let w = plan.window;
    journal::PlanRecord {
        raster_width: plan.raster_width,
        raster_height: plan.raster_height,
        window: [w.col, w.row, w.width, w.height],
        block_size: plan.block_size,
        output_type: t,
        cog,
        staged: journal::Staged::GeoTiff,
    }
}

/// The shard of a part's manifest: which blocks the shard owns.
pub fn shard_line(shard: Shard, blocks: &std::ops::Range<usize>) -> journal::ShardRecord {
    journal::ShardRecord {
        index: shard.index,
        count: shard.count,
        first_block: blocks.start,
        end_block: blocks.end,
    }
}

/// What [`open_output`] opened.
pub(crate) struct Opened {
    /// The staging file (`None` for a render staged in its tile store alone).
    pub staging: Option<Staging>,
    /// The journal, appended to from here.
    pub journal: Journal,
    /// The blocks done, with their checksums: verified against the staging file, or for a
    /// render staged in its tile store alone as the journal lists them, to be verified
    /// against the store ([`crate::io::block_tiles::BlockTiles::holds_block`]).
    pub done: Vec<(usize, u64)>,
    /// The tiles the journal records in the render's tile store (verified when the store
    /// is opened: [`crate::io::tile_store::TileFile::journaled`]).
    pub tiles: Vec<StoredTile>,
}

/// Decides between resuming and starting over, and opens staging file (unless the render
/// is staged in its tile store alone: `fp.plan.staged`) and journal.
pub(crate) fn open_output(
    job: &RenderJob,
    paths: &OutputPaths,
    spec: &OutputSpec,
    fp: &Manifest,
    plan: &BlockPlan,
    n_blocks: usize,
    progress: &dyn Progress,
) -> Result<Opened> {
    let jpath = &paths.journal;
    // The file of a finish that was killed (up to the COG's size) is no run's state: a
    // finish writes it afresh. It goes now rather than hold its disk space until then.
    if let Some(cog) = &paths.cog {
        let fin = finishing_path(cog);
        match std::fs::remove_file(&fin) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(Error::Io {
                    path: fin,
                    cause: e,
                })
            }
            _ => {}
        }
    }
    let existing = journal::inspect(jpath, fp)?;
    let refuse = |why: String| Error::Resume {
        output: job.output.clone(),
        reason: why,
    };
    let tiles_only = fp.plan.staged == journal::Staged::Tiles;
    let staged = if tiles_only {
        paths.tiles.as_ref().is_some_and(|t| t.exists())
    } else {
        paths.staging.exists()
    };
    match existing {
        Existing::Matches(done, tiles) if staged && tiles_only => {
            let journal = Journal::append_to(jpath)?;
            return Ok(Opened {
                staging: None,
                journal,
                done,
                tiles,
            });
        }
        Existing::Matches(done, tiles) if staged => {
            match Staging::reopen(spec, &paths.staging) {
                Ok(mut staging) => {
                    // Trust nothing: read every recorded block back and check its checksum.
                    let mut verified = Vec::with_capacity(done.len());
                    for &(index, crc) in &done {
                        let Some(pb) = plan.blocks.get(index) else {
                            continue;
                        };
                        let ok = staging
                            .read_back(pb.output_window(&plan.window))
                            .is_ok_and(|t| t.checksum() == crc);
                        if ok {
                            verified.push(index);
                        }
                    }
                    progress.note(&resumed_note(
                        verified.len(),
                        n_blocks,
                        done.len() - verified.len(),
                        "failed verification",
                    ));
                    let cleared = staging.clear_unreadable(&unverified_tiles(plan, &verified))?;
                    if cleared > 0 {
                        progress.note(&format!(
                            "cleared {cleared} damaged tile(s) of the partial output that no \
                             finished block is in"
                        ));
                    }
                    // A recorded block that failed verification holds wrong cells, and one
                    // computed again as all nodata writes none: its window goes back to
                    // nodata now (its tiles are readable: cleared above, or read by a
                    // verified block). A block with data overwrites it anyway.
                    let is_verified: std::collections::HashSet<usize> =
                        verified.iter().copied().collect();
                    let failed: Vec<Window> = done
                        .iter()
                        .filter(|(i, _)| !is_verified.contains(i))
                        .filter_map(|(i, _)| plan.blocks.get(*i))
                        .map(|pb| pb.output_window(&plan.window))
                        .collect();
                    staging.clear(&failed)?;
                    let journal = Journal::append_to(jpath)?;
                    return Ok(Opened {
                        staging: Some(staging),
                        journal,
                        done: done
                            .into_iter()
                            .filter(|(i, _)| is_verified.contains(i))
                            .collect(),
                        tiles,
                    });
                }
                // A kill during a write can leave the staging file unreadable; the journal's
                // render is still the same, so even --resume starts over rather than fail.
                Err(e) => progress.note(&format!(
                    "the partial output is unreadable ({e}); starting over"
                )),
            }
        }
        // A shard staged in its tile store whose journal is complete sealed the store into
        // its pack: that pack is gone (a valid one was found before, `sealed_shard`).
        Existing::Matches(done, _)
            if job.resume == ResumeMode::Required
                && tiles_only
                && job.shard.is_some()
                && done.len() >= n_blocks =>
        {
            return Err(refuse(format!(
                "its tile pack {} is gone or not the one its journal made (the shard's tile \
                 store was sealed into it): run without --resume to compute the shard again",
                crate::assemble::pack_path(&paths.staging).display()
            )));
        }
        Existing::Matches(..) if job.resume == ResumeMode::Required => {
            let missing = match (tiles_only, &paths.tiles) {
                (true, Some(t)) => t,
                _ => &paths.staging,
            };
            return Err(refuse(format!(
                "the partial output file {} is missing",
                missing.display()
            )));
        }
        Existing::Differs(changes) if job.resume == ResumeMode::Required => {
            return Err(refuse(Manifest::describe_changes(&changes)));
        }
        Existing::Corrupt if job.resume == ResumeMode::Required => {
            return Err(refuse(format!(
                "{} is not a journal this terrain-ao can resume (damaged, foreign, or \
                 written by a version with another journal format)",
                jpath.display()
            )))
        }
        Existing::None if job.resume == ResumeMode::Required => {
            return Err(refuse(format!(
                "no journal {} to resume from",
                jpath.display()
            )))
        }
        Existing::Differs(changes) => progress.note(&format!(
            "the partial output is from another render ({}); starting over",
            Manifest::describe_changes(&changes)
        )),
        _ => {}
    }
    // A tile store of an earlier render of this output is not this one's (a fresh store
    // would replace it, and one this render does not use would hold its disk space until
    // the finish): it goes.
    if let Some(t) = &paths.tiles {
        match std::fs::remove_file(t) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(Error::Io {
                    path: t.clone(),
                    cause: e,
                })
            }
            _ => {}
        }
    }
    let staging = if tiles_only {
        // A staging file of an earlier render of this output (staged otherwise) is not
        // this one's: it goes, as a new one would replace it.
        match std::fs::remove_file(&paths.staging) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(Error::Io {
                    path: paths.staging.clone(),
                    cause: e,
                })
            }
            _ => None,
        }
    } else {
        Some(Staging::create(spec, &paths.staging)?)
    };
    let journal = Journal::create(jpath, fp)?;
    Ok(Opened {
        staging,
        journal,
        done: Vec::new(),
        tiles: Vec::new(),
    })
}

/// The note of a resume: `done` of `n_blocks` blocks already done, and `failed` recorded
/// blocks that `why` and are computed again.
pub(crate) fn resumed_note(done: usize, n_blocks: usize, failed: usize, why: &str) -> String {
    let mut note = format!("resuming: {done} of {n_blocks} blocks already done");
    if failed > 0 {
        note.push_str(&format!(
            "; {failed} recorded block(s) {why} and are computed again"
        ));
    }
    note
}

/// A render staged in its tile store alone: of the blocks its journal records done (index,
/// checksum), those verified (the store kept every base tile of them, or they were all
/// nodata: nothing stored), and the output windows of the all-nodata ones.
pub(crate) fn verify_in_store(
    recorded: &[(usize, u64)],
    plan: &BlockPlan,
    output_type: OutputType,
    tiles: &BlockTiles,
) -> (Vec<usize>, Vec<Window>) {
    let (mut done, mut empty) = (Vec::new(), Vec::new());
    for &(index, crc) in recorded {
        let Some(pb) = plan.blocks.get(index) else {
            continue;
        };
        let w = pb.output_window(&plan.window);
        if crc == Tile::nodata(w, output_type).checksum() {
            empty.push(w);
            done.push(index);
        } else if tiles.holds_block(w) {
            done.push(index);
        }
    }
    (done, empty)
}

/// The output tiles (whole 512 x 512 tiles, cut at the window's edge) that blocks other than
/// `verified` write into and no verified block does: on a resume, what may hold the damage of
/// an interrupted write that no journal entry vouches for.
pub(crate) fn unverified_tiles(plan: &BlockPlan, verified: &[usize]) -> Vec<Window> {
    use std::collections::BTreeSet;
    /// A tile's place in the output's tile grid (ordered row-major).
    #[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
    struct TileIndex {
        row: usize,
        col: usize,
    }
    let (w, h) = (plan.window.width, plan.window.height);
    let tiles_of = |b: &PlannedBlock| {
        let o = b.output_window(&plan.window);
        let cols = o.col / TILE_SIZE..=(o.col_end() - 1) / TILE_SIZE;
        let rows = o.row / TILE_SIZE..=(o.row_end() - 1) / TILE_SIZE;
        rows.flat_map(move |row| cols.clone().map(move |col| TileIndex { row, col }))
    };
    let mut is_verified = vec![false; plan.len()];
    for &i in verified {
        if let Some(v) = is_verified.get_mut(i) {
            *v = true;
        }
    }
    let vouched: BTreeSet<TileIndex> = plan
        .blocks
        .iter()
        .filter(|b| is_verified[b.index])
        .flat_map(tiles_of)
        .collect();
    let rest: BTreeSet<TileIndex> = plan
        .blocks
        .iter()
        .filter(|b| !is_verified[b.index])
        .flat_map(tiles_of)
        .filter(|t| !vouched.contains(t))
        .collect();
    rest.into_iter()
        .map(|t| {
            let (c, r) = (t.col * TILE_SIZE, t.row * TILE_SIZE);
            Window::new(c, r, TILE_SIZE.min(w - c), TILE_SIZE.min(h - r))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unverified_tiles_are_those_no_verified_block_touches() {
        let window = Window::new(0, 0, 1197, 643);
        let plan = BlockPlan::new(1197, 643, window, 128, |_| 4).unwrap();
        // Blocks 0-2 (columns 0-383 of the first row of blocks) vouch for tile (0, 0) only.
        let tiles = unverified_tiles(&plan, &[0, 1, 2]);
        let want = vec![
            Window::new(512, 0, 512, 512),
            Window::new(1024, 0, 173, 512),
            Window::new(0, 512, 512, 131),
            Window::new(512, 512, 512, 131),
            Window::new(1024, 512, 173, 131),
        ];
        assert_eq!(tiles, want);
        // Nothing verified: every tile; everything verified: none.
        assert_eq!(unverified_tiles(&plan, &[]).len(), 6);
        let all: Vec<usize> = (0..plan.len()).collect();
        assert!(unverified_tiles(&plan, &all).is_empty());
    }
}
