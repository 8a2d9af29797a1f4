//! Assembling a sharded render: the part files and journals that `ao --shard I/N` left in a
//! shared directory become one COG.
//!
//! Checks, before any output is written: every shard 0..N-1 has its journal, all journals
//! carry the same manifest (inputs, parameters, plan; only their shard differs), the
//! shards' block runs partition the plan, and every block is recorded done exactly once.
//! Missing shards, blocks or part files are named, with the shard to re-run; the output may
//! be no part file, nor have an interrupted render's partial files beside it (they are that
//! render's to resume), and is locked as a render's is ([`crate::io::guard`]). Then the blocks are
//! copied shard by shard, in plan order, into the COG built as they come
//! ([`crate::io::cog_stream`]: tiles and overviews encoded on the rayon pool while the parts
//! are read), with the creation options and provenance of the shards' manifest
//! (`--compress`, `--blocksize`, ... are the render's, not the assembly's); the same bytes as
//! a single-process render of the plan. Only an output too wide for that builder's bands in
//! the default memory budget goes through a staging file the finish reads, as a resumed
//! render's does; a failed assembly removes that file. The parts' cells are still decoded
//! and every tile encoded again (no byte copy of the shards' tiles yet).

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use gdal::Dataset;

use crate::engine::Progress;
use crate::engine::{cog_phase, cog_written_files, finish_cog, lock_path, part_stem};
use crate::error::{Error, Result};
use crate::grid::{GeoTransform, Window};
use crate::io::cog::{cog_tags_for, finish_stream, read_tile, staging_path, Staging};
use crate::io::cog_stream::CogStream;
use crate::io::journal::{self, Contents, Manifest};
use crate::io::sink::{self, OutputSpec};
use crate::io::{gdal_message, guard};
use crate::plan::{BlockPlan, Shard};

/// What assembling did.
#[derive(Debug, Clone, Default)]
pub struct AssembleReport {
    /// Shards found.
    pub shards: usize,
    /// Blocks copied.
    pub blocks: usize,
    /// Output size (cells).
    pub width: usize,
    /// Output size (cells).
    pub height: usize,
}

/// Parts and journals of `dir` that do not make one output.
fn bad(dir: &Path, reason: String) -> Error {
    Error::Assemble {
        dir: dir.to_path_buf(),
        reason,
    }
}

/// Parses `part-IIIII-of-NNNNN.journal`.
fn parse_part_name(name: &str) -> Option<Shard> {
    let stem = name.strip_prefix("part-")?.strip_suffix(".journal")?;
    let (i, n) = stem.split_once("-of-")?;
    Shard::new(i.parse().ok()?, n.parse().ok()?).ok()
}

/// A part as its journal describes it.
struct Part {
    shard: Shard,
    journal: PathBuf,
    contents: Contents,
    blocks: Range<usize>,
}

/// Assembles the parts in `dir` into the COG `output`.
pub fn assemble(dir: &Path, output: &Path, progress: &dyn Progress) -> Result<AssembleReport> {
    sink::check_output_path(output)?;
    let entries = std::fs::read_dir(dir).map_err(|cause| Error::Io {
        path: dir.to_path_buf(),
        cause,
    })?;
    let mut found: BTreeMap<usize, (Shard, String, PathBuf, Contents)> = BTreeMap::new();
    let mut counts = std::collections::BTreeSet::new();
    for e in entries {
        let e = e.map_err(|cause| Error::Io {
            path: dir.to_path_buf(),
            cause,
        })?;
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(shard) = parse_part_name(&name) else {
            continue;
        };
        counts.insert(shard.count);
        let contents = match journal::read(&e.path())? {
            Some(Ok(c)) => c,
            _ => return Err(bad(dir, format!("{name} is not a terrain-ao journal"))),
        };
        found.insert(shard.index, (shard, name, e.path(), contents));
    }
    if counts.is_empty() {
        return Err(bad(
            dir,
            "no part-*-of-*.journal files: nothing to assemble".into(),
        ));
    }
    if counts.len() > 1 {
        return Err(bad(
            dir,
            format!("parts of different shard counts {counts:?} in one directory"),
        ));
    }
    let n = *counts.iter().next().unwrap_or(&0);
    // Every part's index is below n, so n - parts.len() are missing. The count comes from
    // file names and can be huge: name the first few, never one entry per shard.
    let absent = n - found.len();
    if absent > 0 {
        let first: Vec<usize> = (0..n).filter(|i| !found.contains_key(i)).take(8).collect();
        let list: Vec<String> = first.iter().map(|i| i.to_string()).collect();
        let more = if absent > first.len() {
            format!(", ... ({absent} in all)")
        } else {
            String::new()
        };
        return Err(bad(
            dir,
            format!(
                "shard(s) {}{more} of {n} missing (no {}.journal): run them, then assemble again",
                list.join(", "),
                part_stem(Shard {
                    index: first.first().copied().unwrap_or(0),
                    count: n
                })
            ),
        ));
    }
    // Each journal is of the shard its name says.
    let mut parts: BTreeMap<usize, Part> = BTreeMap::new();
    for (index, (shard, name, journal, contents)) in found {
        let blocks = contents
            .manifest
            .shard
            .filter(|s| s.index == shard.index && s.count == shard.count)
            .map(|s| s.first_block..s.end_block)
            .ok_or_else(|| {
                bad(
                    dir,
                    format!(
                        "{name} is not the journal of shard {}/{}",
                        shard.index, shard.count
                    ),
                )
            })?;
        parts.insert(
            index,
            Part {
                shard,
                journal,
                contents,
                blocks,
            },
        );
    }
    // Same render everywhere, the shard aside.
    let common = |c: &Contents| Manifest {
        shard: None,
        ..c.manifest.clone()
    };
    let first = &parts[&0];
    let manifest = common(&first.contents);
    for p in parts.values() {
        let changes = manifest.changes(&common(&p.contents));
        if !changes.is_empty() {
            return Err(bad(
                dir,
                format!(
                    "{} comes from another render than {}: {}",
                    p.journal.display(),
                    first.journal.display(),
                    Manifest::describe_changes(&changes)
                ),
            ));
        }
    }
    let (output_type, cog) = (manifest.plan.output_type, manifest.plan.cog);
    let w = manifest.plan.window;
    let plan = BlockPlan::new(
        manifest.plan.raster_width,
        manifest.plan.raster_height,
        Window::new(w[0], w[1], w[2], w[3]),
        manifest.plan.block_size,
        |_| 0,
    )
    .map_err(|e| bad(dir, format!("the journals' plan is not valid: {e}")))?;
    // The shards' runs must partition the plan, and each block be done exactly once.
    let mut expected_start = 0;
    for p in parts.values() {
        if p.blocks.start != expected_start {
            return Err(bad(
                dir,
                format!(
                    "shard {} starts at block {}, expected {expected_start}",
                    p.shard.index, p.blocks.start
                ),
            ));
        }
        expected_start = p.blocks.end;
    }
    if expected_start != plan.len() {
        return Err(bad(
            dir,
            format!("the shards cover {expected_start} of {} blocks", plan.len()),
        ));
    }
    let mut owners = vec![0u32; plan.len()];
    for p in parts.values() {
        for &b in &p.contents.done {
            if b < owners.len() {
                owners[b] += 1;
            }
        }
    }
    let mut problems = Vec::new();
    for p in parts.values() {
        let absent: Vec<usize> = p.blocks.clone().filter(|&b| owners[b] == 0).collect();
        if !absent.is_empty() {
            let list: Vec<String> = absent.iter().take(8).map(|b| b.to_string()).collect();
            problems.push(format!(
                "shard {} is missing {} of its {} blocks ({}{}): re-run shard {}",
                p.shard.index,
                absent.len(),
                p.blocks.len(),
                list.join(", "),
                if absent.len() > 8 { ", ..." } else { "" },
                p.shard.index
            ));
        }
    }
    if let Some(b) = owners.iter().position(|&c| c > 1) {
        problems.push(format!("block {b} is recorded by more than one shard"));
    }
    if !problems.is_empty() {
        return Err(bad(dir, problems.join("; ")));
    }

    let part_path = |s: Shard| dir.join(format!("{}.tif", part_stem(s)));
    // Every part file is there, none of them (nor their journals) is a file written here,
    // and no other run writes this output; all before anything is written.
    let mut reads = guard::Reads::default();
    for p in parts.values() {
        let tif = part_path(p.shard);
        if std::fs::metadata(&tif).is_err() {
            return Err(Error::MissingPart {
                path: tif,
                index: p.shard.index,
                count: p.shard.count,
            });
        }
        reads.add_raster(&tif, "part file");
        reads.add(&p.journal, format!("the part file {}", p.journal.display()));
    }
    guard::check_writes(&cog_written_files(output), &reads, "output")?;
    let _lock = guard::OutputLock::acquire(&lock_path(output), output)?;
    // A render of the same OUT that was interrupted left its staging file and journal for a
    // resume: that staging file is not this assembly's to replace.
    let render_journal = journal::journal_path(output);
    if render_journal.exists() {
        return Err(bad(
            output,
            format!(
                "{} is the partial output of an interrupted render of {} (its journal {} is \
                 there): resume that render, or delete both files to assemble into this name",
                staging_path(output).display(),
                output.display(),
                render_journal.display()
            ),
        ));
    }

    // Georeferencing from the first part file.
    let first_ds = open_part(&part_path(first.shard))?;
    let gt = GeoTransform(
        first_ds
            .geo_transform()
            .map_err(|e| bad(dir, gdal_message(e)))?,
    );
    let spec = OutputSpec {
        path: output.to_path_buf(),
        width: plan.window.width,
        height: plan.window.height,
        geotransform: gt,
        projection_wkt: first_ds.projection(),
        output_type,
        cog,
        staging: Default::default(),
        provenance: manifest.provenance(),
    };
    drop(first_ds);
    // Assembly takes no `--memory`: it gets a render's default budget. With the blocks
    // copied in plan order the COG is built as they come ([`CogStream`]: the builder's
    // bands and at most a block row of strips), and nothing else is written until the
    // finish; if even the builder does not fit (very wide outputs), the blocks go through
    // a staging file and the finish reads it.
    let room = crate::engine::finish_room_bytes(crate::engine::DEFAULT_MEMORY_MIB)?;
    let stream = CogStream::new(
        (spec.width, spec.height),
        output_type,
        &cog,
        cog_tags_for(&spec)?,
        room,
        output,
    )?;
    let mut sink = match stream {
        Some(stream) => Sink::Stream(stream),
        None => {
            // A failed assembly leaves nothing: the staging file it created goes (nothing
            // to resume).
            let staging_file = staging_path(output);
            let was_there = std::fs::symlink_metadata(&staging_file).is_ok();
            match Staging::create(&spec, &staging_file) {
                Ok(s) => Sink::Staging(s, guard::Created::new(&staging_file)),
                Err(e) => {
                    if !was_there {
                        let _ = std::fs::remove_file(&staging_file);
                    }
                    return Err(e);
                }
            }
        }
    };
    progress.start("assembling", plan.len() as u64, "blocks");
    for p in parts.values() {
        let ds = open_part(&part_path(p.shard))?;
        if ds.raster_size() != (spec.width, spec.height) {
            return Err(bad(
                dir,
                format!("{} has the wrong size", part_path(p.shard).display()),
            ));
        }
        for b in &plan.blocks[p.blocks.clone()] {
            let w: Window = b.output_window(&plan.window);
            let tile = read_tile(&ds, w, output_type)?;
            if let Some(&crc) = p.contents.checksums.get(&b.index) {
                if tile.checksum() != crc {
                    return Err(bad(
                        dir,
                        format!(
                            "block {} in {} does not match its journal: re-run shard {}",
                            b.index,
                            part_path(p.shard).display(),
                            p.shard.index
                        ),
                    ));
                }
            }
            match &mut sink {
                // Blocks in plan order hold at most a block row of strips: the stream's
                // room was checked for its builder, and the strips are not let grow.
                Sink::Stream(s) => {
                    s.put(&tile)?;
                }
                Sink::Staging(s, _) => {
                    s.write(tile)?;
                }
            }
            progress.advance(1, w.cells() as u64);
        }
    }
    progress.finish();
    match sink {
        Sink::Stream(stream) => {
            cog_phase(progress, |p| finish_stream(&spec, stream, p))?;
        }
        Sink::Staging(staging, created) => {
            // Nothing to journal: a failed assembly leaves nothing to resume.
            finish_cog(staging, room, None, &mut || Ok(()), progress)?;
            created.keep();
        }
    }
    Ok(AssembleReport {
        shards: n,
        blocks: plan.len(),
        width: spec.width,
        height: spec.height,
    })
}

/// Where an assembly's blocks go: the COG built as they come, or a staging file.
enum Sink {
    Stream(CogStream),
    Staging(Staging, guard::Created),
}

fn open_part(path: &Path) -> Result<Dataset> {
    Dataset::open(path).map_err(|e| Error::Open {
        path: path.to_path_buf(),
        message: gdal_message(e),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn part_names_parse() {
        assert_eq!(
            parse_part_name("part-00002-of-00004.journal"),
            Some(Shard { index: 2, count: 4 })
        );
        assert_eq!(parse_part_name("part-00004-of-00004.journal"), None);
        assert_eq!(parse_part_name("other.journal"), None);
    }
}
