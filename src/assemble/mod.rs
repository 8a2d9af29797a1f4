//! Assembling a sharded render: the journals, tile packs and part files that `ao --shard
//! I/N` left in a shared directory become one COG.
//!
//! Checks, before any output is written: every shard 0..N-1 has its journal, all journals
//! carry the same manifest (inputs, parameters, plan; only their shard and staging differ),
//! the shards' block runs partition the plan, and every block is recorded done exactly
//! once. Missing shards, blocks, part files or packs are named, with the shard to re-run;
//! the output may be no part file or pack, nor have an interrupted render's partial files
//! beside it (they are that render's to resume), and is locked as a render's is
//! ([`crate::io::guard`]).
//!
//! Then the COG is laid out from tiles that are already encoded. Each shard left a **tile
//! pack** ([`pack_path`]): the tiles wholly its own, base and overviews, encoded once by the
//! shard. Packs are used only if they belong to their journal (source digest); their tiles
//! are copied undecoded, each checked against its checksum (a damaged one is an error
//! naming the pack). The tiles no pack holds (overview tiles straddling shards and the
//! levels above them, or every tile of a shard without a valid pack, e.g. from an older
//! terrain-ao) are made with [`crate::io::tiff::tiling`]: from the tiles of the level
//! below, decoded from a pack or made before, and from the part files' cells, each block
//! checked against its journal (`io::staged_cells`). A shard staged in its tile store alone
//! (blocks of whole tiles: its journal says so) left no part file, only its pack, which
//! must then be valid (else [`Error::MissingPack`] names the shard to re-run); a shard
//! staged in a part file needs it (re-running that complete shard only rewrites its pack).
//! The COG is georeferenced as the journals record the input (geotransform and CRS).
//! Creation options and provenance are the shards' manifest's
//! (`--compress`, `--blocksize`, ... are the render's, not the assembly's); the COG is the
//! same, byte for byte, as a single-process render of the plan. Memory does not grow with
//! the output's width: per tile being made, its source window and the tiles it reads, a
//! few blocks of the parts, and an index of 56 bytes or so per tile.

mod pack;

pub(crate) use pack::{pack_of, write_shard_pack, PackFrom};
pub use pack::{pack_path, PackReport};

use std::collections::{BTreeMap, HashMap};
use std::ops::Range;
use std::path::{Path, PathBuf};

use crate::engine::Progress;
use crate::engine::{cog_phase, cog_written_files, lock_path, part_stem};
use crate::error::{Error, Result};
use crate::grid::GeoTransform;
use crate::io::block_tiles::{copy_cog, FinishPlan};
use crate::io::cog::{cog_tags_for, finish_encoded, staging_path};
use crate::io::cog_stream::StreamSample;
use crate::io::guard;
use crate::io::journal::{self, Contents, Manifest};
use crate::io::sink::{self, OutputSpec, OutputType};
use crate::io::staged_cells::{Part as PartFile, PartCells};
use crate::io::tiff::from_staging::spill_dir_of;
use crate::io::tiff::tiling::{make_tiles, StoredTiles, TileGrid};
use crate::io::tile_store::{TileFile, TileKey};
use crate::plan::{BlockPlan, Shard};
use pack::{grid_of, plan_of, style_of};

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
    /// Tiles copied from the shards' packs and made.
    pub tiles: AssembledTiles,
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

/// Assembles the parts in `dir` into the COG `output`, within a budget of `memory_mib` MiB
/// (`--memory`: GDAL's cache, which the caller sets, then the tiles it makes, on as many of
/// the rayon pool's threads as their blocks and codec states fit).
pub fn assemble(
    dir: &Path,
    output: &Path,
    memory_mib: usize,
    progress: &dyn Progress,
) -> Result<AssembleReport> {
    sink::check_output_path(output)?;
    crate::engine::memory_budget_bytes(memory_mib)?;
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
            _ => return Err(bad(dir, unreadable_journal(&e.path(), &name))),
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
    // Same render everywhere, the shard aside, and how each shard was staged (which only
    // says whether it left a part file: see below).
    let common = |c: &Contents| {
        let mut m = Manifest {
            shard: None,
            ..c.manifest.clone()
        };
        m.plan.staged = journal::Staged::GeoTiff;
        m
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
    let plan = plan_of(&manifest)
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
    // Every shard has its part file, or (staged in its tile store alone, it made none) a
    // pack of its journal; none of them (nor their journals) is a file written here, and
    // no other run writes this output; all before anything is written.
    let mut reads = guard::Reads::default();
    for p in parts.values() {
        let tif = part_path(p.shard);
        let pack = pack_path(&tif);
        let packed = p.contents.manifest.plan.staged == journal::Staged::Tiles;
        match packed {
            false if std::fs::metadata(&tif).is_ok() => reads.add_raster(&tif, "part file"),
            false => {
                return Err(Error::MissingPart {
                    path: tif,
                    index: p.shard.index,
                    count: p.shard.count,
                })
            }
            true if pack::pack_of(&pack, &p.contents)?.is_none() => {
                return Err(Error::MissingPack {
                    path: pack,
                    index: p.shard.index,
                    count: p.shard.count,
                })
            }
            true => {}
        }
        reads.add(&pack, format!("the tile pack {}", pack.display()));
        reads.add(
            &p.journal,
            format!("the part journal {}", p.journal.display()),
        );
    }
    // Nor is any file the shards were rendered from (the DEM, its VRT's sources, masks,
    // as their manifest lists them): `assemble parts dem.tif` must not replace the DEM.
    for input in &manifest.inputs {
        let path = Path::new(&input.path);
        reads.add(
            path,
            format!(
                "{}, an input of the render these parts are of",
                path.display()
            ),
        );
    }
    guard::check_writes(&cog_written_files(output), &reads, "output")?;
    // Also when this node mounts the inputs elsewhere than the rendering nodes did (the
    // recorded path then names nothing here): an existing output that is a recorded input
    // by inode, size and modification time is refused too.
    if output.exists() {
        let now = journal::FileIdentity::of(output);
        if let Some(input) = manifest.inputs.iter().find(|i| {
            i.size > 0 && i.inode == now.inode && i.size == now.size && i.mtime == now.mtime
        }) {
            return Err(Error::SameFile {
                what: "output",
                path: output.to_path_buf(),
                other: format!(
                    "{}, an input of the render these parts are of (the same inode, size \
                     and modification time)",
                    input.path
                ),
                choose: "output",
            });
        }
    }
    let _lock = guard::OutputLock::acquire(&lock_path(output), output)?;
    // A render of the same OUT that was interrupted left its staging file and journal for a
    // resume: that staging file is not this assembly's to replace.
    let render_journal = journal::journal_path(output);
    if render_journal.exists() {
        // A render staged in its tile store alone has no staging file: name what is there.
        let (staging, tiles) = (staging_path(output), crate::engine::tiles_path(output));
        let (partial, other) = match staging.exists() || !tiles.exists() {
            true => (staging, tiles),
            false => (tiles, staging),
        };
        return Err(bad(
            output,
            format!(
                "{} is the partial output of an interrupted render of {} (its journal {} is \
                 there): resume that render, or delete it, the journal and any {} to \
                 assemble into this name",
                partial.display(),
                output.display(),
                render_journal.display(),
                other.display()
            ),
        ));
    }

    // Georeferencing as the shards' journals record it: the input's, for the window.
    let spec = OutputSpec {
        path: output.to_path_buf(),
        width: plan.window.width,
        height: plan.window.height,
        geotransform: GeoTransform(manifest.raster.geotransform).for_window(&plan.window),
        projection_wkt: manifest.raster.projection_wkt.clone(),
        output_type,
        cog,
        staging: Default::default(),
        provenance: manifest.provenance(),
    };
    let job = Job {
        dir,
        spec: &spec,
        manifest: &manifest,
        plan,
        parts: &parts,
        part_path: &part_path,
        memory_mib,
    };
    let tiles = match output_type {
        OutputType::U8 | OutputType::Rgb { .. } => job.run::<u8>(progress)?,
        OutputType::U16 => job.run::<u16>(progress)?,
        OutputType::F32 => job.run::<f32>(progress)?,
    };
    Ok(AssembleReport {
        shards: n,
        blocks: job.plan.len(),
        width: spec.width,
        height: spec.height,
        tiles,
    })
}

/// What an assembly works from, once its parts are checked.
struct Job<'a> {
    dir: &'a Path,
    spec: &'a OutputSpec,
    manifest: &'a Manifest,
    plan: BlockPlan,
    parts: &'a BTreeMap<usize, Part>,
    part_path: &'a dyn Fn(Shard) -> PathBuf,
    /// The budget (MiB): GDAL's cache, and the tiles it makes.
    memory_mib: usize,
}

impl Job<'_> {
    /// The shards' packs that belong to their journals, and which pack holds each tile.
    fn packs(&self, grid: &TileGrid) -> Result<Packs> {
        let mut packs = Packs::default();
        for p in self.parts.values() {
            let path = pack_path(&(self.part_path)(p.shard));
            let store = match pack::pack_of(&path, &p.contents)? {
                Some(store) => store,
                // Staged in its tile store alone, the shard has nothing else (checked at the
                // start: its pack changed since, a re-run of the shard, say).
                None if p.contents.manifest.plan.staged == journal::Staged::Tiles => {
                    return Err(Error::MissingPack {
                        path,
                        index: p.shard.index,
                        count: p.shard.count,
                    })
                }
                // Left by another run of this shard: its tiles are made again.
                None => continue,
            };
            let i = packs.stores.len();
            for key in store.keys() {
                let (level, col, row) = key;
                let inside = level < grid.levels() && {
                    let (c, r) = grid.tiles(level);
                    col < c && row < r
                };
                if !inside {
                    return Err(bad(
                        self.dir,
                        format!("{} holds tile {key:?}, outside the output", path.display()),
                    ));
                }
                if let Some(j) = packs.holder.insert(key, i) {
                    return Err(bad(
                        self.dir,
                        format!(
                            "tile {key:?} is in two packs ({} and {})",
                            packs.paths[j].display(),
                            path.display()
                        ),
                    ));
                }
            }
            packs.stores.push(store);
            packs.paths.push(path);
        }
        Ok(packs)
    }

    /// Makes the tiles no pack holds, then lays out the COG from both; returns the counts.
    fn run<T: StreamSample>(&self, progress: &dyn Progress) -> Result<AssembledTiles> {
        let grid = grid_of(self.manifest);
        let style = style_of::<T>(self.manifest);
        let packs = self.packs(&grid)?;
        // The cells of the shards that have a part file (the others' tiles, all in their
        // packs, checked above, are never read from cells: their blocks hold whole tiles).
        let runs = self
            .parts
            .values()
            .filter(|p| p.contents.manifest.plan.staged != journal::Staged::Tiles)
            .map(|p| {
                (
                    PartFile {
                        path: (self.part_path)(p.shard),
                        shard_index: p.shard.index,
                        checksums: p.contents.checksums.clone(),
                    },
                    p.blocks.clone(),
                )
            })
            .collect();
        let total = grid.total();
        let copied = packs.holder.len();
        // Room to make tiles is needed only if there are some to make (the packs may hold
        // them all); a budget without it is refused naming the one that would do.
        let how = if copied < total {
            let m = &self.manifest.plan;
            crate::engine::check_encoder_room(
                self.memory_mib,
                (m.block_size, self.plan.max_core_cells()),
                m.output_type,
                &m.cog,
            )?;
            let room = crate::engine::finish_room_bytes(self.memory_mib)?;
            pack::tile_plan(self.manifest, room, rayon::current_num_threads())?
        } else {
            FinishPlan {
                threads: 1,
                blocks: 1,
            }
        };
        let cells = PartCells::<T>::open(self.dir, self.plan.clone(), self.spec.output_type, runs)?
            .with_cache_blocks(how.blocks);
        let made = TileFile::unnamed_in(&spill_dir_of(&self.spec.path))?;
        progress.start("assembling", (total - copied) as u64, "tiles");
        let group = self.plan.block_size.div_ceil(grid.tile());
        let cells_per_tile = (grid.tile() * grid.tile()) as u64;
        how.run(|| {
            make_tiles(
                &grid,
                &style,
                &cells,
                &packs,
                &|k| !packs.holder.contains_key(&k),
                group,
                &made,
                &|n| progress.advance(n as u64, n as u64 * cells_per_tile),
            )
        })?;
        progress.finish();
        drop(cells);
        let (geo, _) = cog_tags_for(self.spec)?;
        let spec = self.spec;
        cog_phase(progress, |p| {
            finish_encoded(
                spec,
                Box::new(|out, fin, p: &mut dyn FnMut(f64)| {
                    copy_cog::<T, _>(
                        out,
                        fin,
                        ((spec.width, spec.height), spec.output_type, &spec.cog),
                        geo,
                        &|k| match packs.get(k)? {
                            Some(b) => Ok(Some(b)),
                            None => made.get(k),
                        },
                        p,
                    )
                }),
                p,
            )
        })?;
        Ok(AssembledTiles {
            total,
            copied,
            packs: packs.stores.len(),
        })
    }
}

/// Tile counts of an assembly.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AssembledTiles {
    /// Tiles in the COG (every level).
    pub total: usize,
    /// Tiles copied from the shards' packs, undecoded.
    pub copied: usize,
    /// Shards whose pack was used.
    pub packs: usize,
}

/// The shards' packs in use.
#[derive(Default)]
struct Packs {
    stores: Vec<TileFile>,
    paths: Vec<PathBuf>,
    /// Which store holds each tile.
    holder: HashMap<TileKey, usize>,
}

impl StoredTiles for Packs {
    fn get(&self, key: TileKey) -> Result<Option<Vec<u8>>> {
        match self.holder.get(&key) {
            Some(&i) => self.stores[i].get(key),
            None => Ok(None),
        }
    }
}

/// Why the journal `path` (named `name`) cannot be read: another terrain-ao's format (its
/// shard is to be rendered again with this one), or not a journal at all.
fn unreadable_journal(path: &Path, name: &str) -> String {
    use std::io::Read;
    let mut head = Vec::new();
    let _ = std::fs::File::open(path).map(|f| f.take(64).read_to_end(&mut head));
    let first = head.split(|&b| b == b'\n').next().unwrap_or_default();
    match std::str::from_utf8(first)
        .ok()
        .and_then(|l| l.strip_prefix("terrain-ao journal "))
    {
        Some(v) if v != journal::FORMAT.to_string() => format!(
            "{name} is a journal of format {v}, written by another terrain-ao (this one reads \
             format {}): render that shard again with this one",
            journal::FORMAT
        ),
        _ => format!("{name} is not a terrain-ao journal"),
    }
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
