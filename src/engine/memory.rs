//! The memory plan: how a `--memory` budget is split between GDAL's cache, a fixed overhead
//! and the blocks in flight (being read, computed, written, and queued between the stages).

use crate::error::{Error, Result};

/// Memory set aside for everything but blocks and GDAL's cache.
const FIXED_OVERHEAD_MIB: usize = 48;

/// Queue depths and cache size derived from the memory budget.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MemoryPlan {
    /// GDAL block cache (bytes).
    pub gdal_cache: usize,
    /// Blocks waiting between reader and compute.
    pub read_queue: usize,
    /// Encoded tiles waiting between compute and writer.
    pub write_queue: usize,
    /// Blocks the compute stage works on at once (2 to [`COMPUTE_BLOCKS`], or threads + 2).
    pub compute_blocks: usize,
    /// Bytes the plan allows for the blocks in flight (being read, queued, computed and
    /// written, with their encoded tiles), GDAL's cache, the overhead and the scratch aside:
    /// what the recycled buffers of a render must stay within.
    pub block_bytes: usize,
    /// Bytes left once the blocks, GDAL's cache, the overhead and the scratch are paid: the
    /// writer's share while the blocks come, for the COG it builds as they do
    /// ([`crate::io::cog_stream`]).
    pub writer_bytes: usize,
    /// Workers whose codec states ([`PlanSizes::encoder_bytes`]) the plan holds besides:
    /// one per block in compute (at most one per thread), out of what the blocks in compute
    /// leave down to one block per queue, as many as fit (never at the cost of a block in
    /// compute); 0 when none fits or the workers encode nothing.
    pub encoder_slots: usize,
}

/// What the memory plan needs to know of a render.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlanSizes {
    /// Cells of the largest block buffer (core and halo).
    pub buffer_cells: usize,
    /// Cells of the largest block core.
    pub core_cells: usize,
    /// Scratch bytes per buffer cell the product's computation allocates besides.
    pub scratch_per_cell: usize,
    /// Bytes per core cell of an encoded tile (samples and mask).
    pub tile_bytes_per_cell: usize,
    /// Worker threads.
    pub threads: usize,
    /// Mask rasters read with every block (each a padded block of 4 bytes per cell).
    pub mask_bands: usize,
    /// Block side (cells), to name in the message of a budget that cannot hold the blocks.
    pub block_size: usize,
    /// Bytes each worker that encodes its block's tiles holds for its codec meanwhile
    /// ([`CogOptions::encoder_state_bytes`](crate::io::sink::CogOptions::encoder_state_bytes);
    /// 0 when the workers encode nothing).
    pub encoder_bytes: usize,
}

/// Most encoded tiles the writer's queue holds, whatever the budget.
const MAX_WRITE_QUEUE: usize = 64;

/// Largest memory budget (MiB): 1 PiB, beyond any machine, and small enough that the budget
/// in bytes and the sums made of it fit in a 64-bit `usize`.
pub const MAX_MEMORY_MIB: usize = 1 << 30;

/// The budget of `--memory` in bytes, checked: beyond [`MAX_MEMORY_MIB`] it is refused, not
/// wrapped (2^44 MiB shifted into bytes is 0). Renders and `assemble` share it; what a
/// render needs at least depends on its blocks ([`MemoryPlan::new`] says how much).
pub fn memory_budget_bytes(memory_mib: usize) -> Result<usize> {
    memory_mib
        .checked_mul(1 << 20)
        .filter(|_| memory_mib <= MAX_MEMORY_MIB)
        .ok_or_else(|| Error::InvalidParameter {
            name: "memory",
            message: format!("{memory_mib} MiB; it must be at most {MAX_MEMORY_MIB} MiB (1 PiB)"),
        })
}

/// What the COG phase may hold of a budget of `memory_mib` besides GDAL's block cache (the
/// blocks' buffers are freed before it starts).
pub(crate) fn finish_room_bytes(memory_mib: usize) -> Result<usize> {
    let budget = memory_budget_bytes(memory_mib)?;
    Ok(budget.saturating_sub(gdal_cache_bytes(budget)))
}

/// Refuses, before anything is written, a budget of `memory_mib` in which not even one
/// thread can make the output's tiles from blocks of `block_cells` (the plan's largest;
/// `block_size` is named in the message) after the blocks are done
/// ([`FinishPlan::within`](crate::io::block_tiles::FinishPlan::within) in what the COG
/// phase may hold, [`finish_room_bytes`]: a finish, a shard's pack, `assemble`), so that no
/// render fails at its end for it. The codec's state per encoding thread counts
/// ([`CogOptions::encoder_state_bytes`](crate::io::sink::CogOptions::encoder_state_bytes):
/// ZSTD's top levels hold hundreds of MiB each). The message names the budget that would do.
pub(crate) fn check_encoder_room(
    memory_mib: usize,
    (block_size, block_cells): (usize, usize),
    output_type: crate::io::sink::OutputType,
    cog: &crate::io::sink::CogOptions,
) -> Result<()> {
    let fits = |mib: usize| {
        finish_room_bytes(mib).is_ok_and(|room| {
            crate::io::block_tiles::FinishPlan::within(block_cells, output_type, cog, room, 1)
                .is_some()
        })
    };
    if fits(memory_mib) {
        return Ok(());
    }
    let (mut lo, mut hi) = (memory_mib, MAX_MEMORY_MIB);
    while hi - lo > 1 {
        let mid = lo + (hi - lo) / 2;
        if fits(mid) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    let state = cog.encoder_state_bytes();
    let level = cog.level.or(cog.compression.default_level());
    let codec = format!(
        "{}{}",
        cog.compression.gdal_name(),
        level.map_or(String::new(), |l| format!(" level {l}"))
    );
    let leaves = finish_room_bytes(memory_mib).unwrap_or(0);
    Err(if state > leaves {
        Error::InvalidParameter {
            name: if cog.level.is_some() {
                "level"
            } else {
                "compress"
            },
            message: format!(
                "{codec} holds {} MiB per encoding thread, more than --memory {memory_mib} \
                 leaves for writing the COG; raise --memory to at least {hi} or lower the level",
                state.div_ceil(1 << 20),
            ),
        }
    } else {
        Error::InvalidParameter {
            name: "memory",
            message: format!(
                "{memory_mib} MiB leaves {} MiB for writing the COG, less than one thread \
                 needs to make its tiles from blocks of {block_size} with {codec}; raise \
                 --memory to at least {hi}, or lower --block or the level",
                leaves >> 20
            ),
        }
    })
}

/// GDAL's block cache for a budget of `budget` bytes: a quarter of it, 16 to 256 MiB.
pub fn gdal_cache_bytes(budget: usize) -> usize {
    (budget / 4).clamp(16 << 20, 256 << 20)
}

impl MemoryPlan {
    /// Splits `memory_mib` for a render of these `sizes`.
    pub fn new(memory_mib: usize, sizes: PlanSizes) -> Result<Self> {
        let PlanSizes {
            buffer_cells,
            core_cells,
            scratch_per_cell,
            threads,
            encoder_bytes,
            ..
        } = sizes;
        let budget = memory_budget_bytes(memory_mib)?;
        let gdal_cache = gdal_cache_bytes(budget);
        // Saturating: a sum too large for a usize cannot fit in any budget either.
        let per_block = buffer_cells
            .saturating_mul(8)
            .saturating_add(core_cells.saturating_mul(9))
            .saturating_add(
                buffer_cells
                    .saturating_mul(4)
                    .saturating_mul(sizes.mask_bands),
            );
        let scratch_each = buffer_cells.saturating_mul(scratch_per_cell);
        // With `compute_blocks` in compute, the bytes left for the blocks in flight and the
        // writer (after GDAL's cache, the overhead and the compute blocks' scratch).
        let rest_of = |budget: usize, compute_blocks: usize| {
            // Only the blocks being computed hold the product's scratch.
            let scratch = compute_blocks.saturating_mul(scratch_each);
            let taken = gdal_cache_bytes(budget)
                .saturating_add(FIXED_OVERHEAD_MIB << 20)
                .saturating_add(scratch);
            budget.saturating_sub(taken)
        };
        // The blocks left for the queues if there is at least one for each (as many blocks
        // in compute as fit, at least MIN_COMPUTE_BLOCKS).
        let fits = |budget: usize, compute_blocks: usize| {
            let fixed = fixed_blocks(compute_blocks);
            let in_flight = rest_of(budget, compute_blocks) / per_block.max(1);
            (in_flight >= fixed + 2).then(|| in_flight - fixed)
        };
        let planned = (MIN_COMPUTE_BLOCKS..=max_compute_blocks(threads))
            .rev()
            .find_map(|n| fits(budget, n).map(|spare| (n, spare)));
        let Some((compute_blocks, spare)) = planned else {
            let mib = |bytes: usize| bytes as f64 / (1 << 20) as f64;
            let left = budget.saturating_sub(gdal_cache + (FIXED_OVERHEAD_MIB << 20));
            let scratch = if scratch_each > 0 {
                format!(
                    " and {MIN_COMPUTE_BLOCKS} x {:.1} MiB of scratch",
                    mib(scratch_each)
                )
            } else {
                String::new()
            };
            // The smallest budget that fits: what is left grows with the budget.
            let fits_mib = |m: usize| fits(m << 20, MIN_COMPUTE_BLOCKS).is_some();
            let block = sizes.block_size;
            let need = if fits_mib(MAX_MEMORY_MIB) {
                let (mut lo, mut hi) = (memory_mib, MAX_MEMORY_MIB);
                while hi - lo > 1 {
                    let mid = lo + (hi - lo) / 2;
                    if fits_mib(mid) {
                        hi = mid;
                    } else {
                        lo = mid;
                    }
                }
                format!("at least {hi} MiB is needed at --block {block}, or lower --block")
            } else {
                format!("no budget up to {MAX_MEMORY_MIB} MiB holds them at --block {block}; lower --block")
            };
            return Err(Error::InvalidParameter {
                name: "memory",
                message: format!(
                    "{memory_mib} MiB; the fixed part (GDAL cache {} MiB + {FIXED_OVERHEAD_MIB} MiB \
                     overhead) leaves {} MiB for {} blocks in flight of {:.1} MiB{scratch}; {need}",
                    gdal_cache >> 20,
                    left >> 20,
                    fixed_blocks(MIN_COMPUTE_BLOCKS) + 2,
                    mib(per_block),
                ),
            });
        };
        // Each worker encodes the block it computed, holding its codec's state meanwhile:
        // the states of one per block in compute (at most one per thread) come out of what
        // the compute blocks leave, down to one block in each queue (never out of the blocks
        // in compute), as many as fit; the caller gives the others what is left to the writer.
        let rest = rest_of(budget, compute_blocks);
        let for_encoders =
            rest.saturating_sub((fixed_blocks(compute_blocks) + 2).saturating_mul(per_block));
        let encoder_slots = match encoder_bytes {
            0 => 0,
            each => (for_encoders / each).min(compute_blocks.min(threads)),
        };
        let encoders = encoder_slots.saturating_mul(encoder_bytes);
        let spare = spare.min(
            (rest.saturating_sub(encoders) / per_block.max(1))
                .saturating_sub(fixed_blocks(compute_blocks)),
        );
        let queues = spare.min(8);
        let read_queue = (queues / 2).max(1);
        // The writer's queue holds encoded tiles, a fraction of a block's memory each (u8: 2
        // of the 17 bytes a block slot is charged per core cell), so the same memory holds
        // several times more of them: enough for the workers to go on through a commit
        // (closing and fsyncing the staging file takes far longer than a cheap kernel needs
        // for a block; docs/performance.md).
        let write_slots = (queues - read_queue).max(1);
        let tile_bytes = (sizes.core_cells * sizes.tile_bytes_per_cell).max(1);
        let write_queue =
            (write_slots * per_block / tile_bytes).clamp(write_slots, MAX_WRITE_QUEUE);
        // Saturating like the sums above: a plan that got here fits its budget.
        let block_bytes =
            (fixed_blocks(compute_blocks) + read_queue + write_slots).saturating_mul(per_block);
        let writer_bytes = budget
            .saturating_sub(gdal_cache)
            .saturating_sub(FIXED_OVERHEAD_MIB << 20)
            .saturating_sub(compute_blocks.saturating_mul(scratch_each))
            .saturating_sub(block_bytes)
            .saturating_sub(encoders);
        Ok(Self {
            gdal_cache,
            read_queue,
            write_queue,
            compute_blocks,
            block_bytes,
            writer_bytes,
            encoder_slots,
        })
    }
}

/// Blocks held outside the queues with `compute_blocks` in compute: one being read, one
/// received and waiting for a compute slot, the compute blocks, one being written.
fn fixed_blocks(compute_blocks: usize) -> usize {
    compute_blocks + 3
}

/// Most blocks the compute stage works on at once for up to 2 threads; more threads allow
/// threads + 2 (`max_compute_blocks`); the memory plan may allow fewer, never under 2.
/// While a block is encoded and handed to the writer, the others keep every worker busy:
/// with 2, a worker often found nothing to take (one block encoding, the other's last rows
/// taken) and slept, while 3 to 8 did about equally well (docs/performance.md). With
/// threads + 2 blocks each thread computes whole blocks (`serial_blocks`).
pub const COMPUTE_BLOCKS: usize = 4;

/// Fewest blocks the compute stage works on at once; a budget that cannot hold them is refused.
const MIN_COMPUTE_BLOCKS: usize = 2;

/// Most blocks in compute for `threads` threads: [`COMPUTE_BLOCKS`], or enough for every
/// thread to compute a whole block of its own with two to spare ([`serial_blocks`]).
fn max_compute_blocks(threads: usize) -> usize {
    COMPUTE_BLOCKS.max(threads + 2)
}

/// Whether `compute_blocks` blocks in compute let each of `threads` threads run whole blocks
/// ([`Split::Serial`](crate::engine::Split::Serial)): a block that finishes or waits to be handed over leaves its thread
/// another block to start. Otherwise every block splits its rows over the pool.
pub(crate) fn serial_blocks(compute_blocks: usize, threads: usize) -> bool {
    compute_blocks >= threads + 2
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_codec_whose_state_the_finish_cannot_hold_is_refused_naming_the_budget() {
        use crate::io::sink::{CogOptions, Compression, OutputType};
        let zstd = |level| CogOptions {
            compression: Compression::Zstd,
            level,
            ..CogOptions::default()
        };
        let check =
            |mib, cog: &CogOptions| check_encoder_room(mib, (1024, 1 << 20), OutputType::U8, cog);
        assert!(check(256, &zstd(None)).is_ok());
        assert!(check(64, &CogOptions::default()).is_ok());
        let m = check(256, &zstd(Some(22))).unwrap_err().to_string();
        assert!(
            m.starts_with("invalid parameter --level: ZSTD level 22 holds "),
            "{m}"
        );
        // The budget it names is the least that holds one encoder.
        let at_least: usize = m
            .split("at least ")
            .nth(1)
            .and_then(|r| r.split(' ').next())
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("{m}"));
        assert!(check(at_least, &zstd(Some(22))).is_ok());
        assert!(check(at_least - 1, &zstd(Some(22))).is_err());
        // Room for the codec's state, not for it and the blocks a thread reads besides.
        let m = check_encoder_room(128, (4096, 1 << 24), OutputType::F32, &zstd(Some(19)))
            .unwrap_err()
            .to_string();
        assert!(
            m.starts_with("invalid parameter --memory: 128 MiB leaves "),
            "{m}"
        );
    }

    #[test]
    fn memory_plan_fits_blocks_scratch_tiles_and_threads_into_the_budget() {
        let (buf, core) = (1200 * 1200, 1024 * 1024);
        let sizes = |scratch_per_cell, threads| PlanSizes {
            buffer_cells: buf,
            core_cells: core,
            scratch_per_cell,
            tile_bytes_per_cell: 2,
            threads,
            block_size: 1024,
            mask_bands: 0,
            encoder_bytes: 0,
        };
        let plain = MemoryPlan::new(1024, sizes(0, 2)).unwrap();
        let fast = MemoryPlan::new(1024, sizes(12, 2)).unwrap();
        // Scratch for the compute blocks (4 x 17 MB) costs a few queue slots here.
        assert_eq!((plain.compute_blocks, fast.compute_blocks), (4, 4));
        assert!(fast.read_queue + fast.write_queue >= plain.read_queue + plain.write_queue - 4);
        assert!(fast.read_queue >= 1 && fast.write_queue >= 1);
        // The writer's queue counts encoded tiles in the memory of its block slots (4 here):
        // an 8-bit tile and its mask take 2 of the 17 bytes per cell a slot is charged.
        assert_eq!(plain.write_queue, 4 * (buf * 8 + core * 9) / (core * 2));
        let f32_tiles = MemoryPlan::new(
            1024,
            PlanSizes {
                tile_bytes_per_cell: 4,
                ..sizes(0, 2)
            },
        )
        .unwrap();
        assert!(f32_tiles.write_queue < plain.write_queue && f32_tiles.write_queue >= 4);
        // Two threads compute whole blocks each; sixteen get more blocks in compute where
        // the budget allows (then whole blocks too), else split every block's rows.
        assert!(serial_blocks(plain.compute_blocks, 2));
        let wide = MemoryPlan::new(1024, sizes(0, 16)).unwrap();
        assert_eq!(wide.compute_blocks, 18);
        assert!(serial_blocks(wide.compute_blocks, 16));
        let tight = MemoryPlan::new(512, sizes(0, 16)).unwrap();
        assert!(tight.compute_blocks < 18, "{tight:?}");
        assert!(!serial_blocks(tight.compute_blocks, 16));
        // A small budget computes fewer blocks at once before it refuses.
        let small = MemoryPlan::new(300, sizes(0, 2)).unwrap();
        assert!(
            small.compute_blocks >= 2 && small.compute_blocks < 4,
            "{small:?}"
        );
        // A budget that cannot hold the fixed blocks plus a slot per queue is refused.
        let tiny = FIXED_OVERHEAD_MIB + 16 + 1;
        match MemoryPlan::new(tiny, sizes(12, 2)) {
            Err(Error::InvalidParameter { name, .. }) => assert_eq!(name, "memory"),
            other => panic!("expected a memory error, got {other:?}"),
        }
    }

    #[test]
    fn the_workers_codec_states_are_held_beside_the_blocks_when_they_fit() {
        // AO at the defaults: blocks of 1024 with a halo of 30, u8 tiles.
        let sizes = |threads, encoder_bytes| PlanSizes {
            buffer_cells: 1084 * 1084,
            core_cells: 1024 * 1024,
            scratch_per_cell: 0,
            tile_bytes_per_cell: 1,
            threads,
            block_size: 1024,
            mask_bands: 0,
            encoder_bytes,
        };
        for threads in [2, 8, 16, 32, 33, 34, 64] {
            let without = MemoryPlan::new(1024, sizes(threads, 0)).unwrap();
            let deflate = MemoryPlan::new(1024, sizes(threads, 1 << 20)).unwrap();
            let what = format!("{threads} threads: {deflate:?} against {without:?}");
            // Never a block in compute fewer for the states (whole blocks per thread where
            // they were: 34 at 32 threads).
            assert_eq!(deflate.compute_blocks, without.compute_blocks, "{what}");
            assert_eq!(without.encoder_slots, 0, "{what}");
            // DEFLATE's 1 MiB: at least one worker's, at most one per block in compute.
            assert!(
                deflate.encoder_slots >= 1
                    && deflate.encoder_slots <= deflate.compute_blocks.min(threads),
                "{what}"
            );
            // Where room is plenty, every worker's; the queues keep one block each.
            if threads <= 16 {
                assert_eq!(
                    deflate.encoder_slots,
                    deflate.compute_blocks.min(threads),
                    "{what}"
                );
            }
            assert!(
                deflate.read_queue >= 1 && deflate.write_queue >= 1,
                "{what}"
            );
            if threads == 32 {
                // 720 MiB for 40 blocks of 17.96 MiB: 34 in compute, 3 fixed, 2 in the
                // queues leave 19.4 MiB, 19 states.
                assert_eq!(
                    (deflate.compute_blocks, deflate.encoder_slots),
                    (34, 19),
                    "{what}"
                );
            }
        }
        // States larger than all that is left: none held, the rest of the plan unchanged.
        let huge = MemoryPlan::new(1024, sizes(64, 500 << 20)).unwrap();
        assert_eq!(huge.encoder_slots, 0, "{huge:?}");
        assert_eq!(huge, MemoryPlan::new(1024, sizes(64, 0)).unwrap());
    }

    #[test]
    fn a_refused_budget_names_the_fixed_part_and_the_real_minimum() {
        for (buf, core, scratch, threads) in [
            (1200 * 1200, 1024 * 1024, 0, 2),
            (1200 * 1200, 1024 * 1024, 20, 16),
            (300 * 300, 256 * 256, 8, 2),
            (80 * 80, 16 * 16, 0, 1),
        ] {
            let sizes = PlanSizes {
                buffer_cells: buf,
                core_cells: core,
                scratch_per_cell: scratch,
                tile_bytes_per_cell: 2,
                threads,
                block_size: 1024,
                mask_bands: 0,
                encoder_bytes: 0,
            };
            let message = |mib: usize| match MemoryPlan::new(mib, sizes) {
                Err(Error::InvalidParameter { name, message }) => {
                    assert_eq!(name, "memory");
                    message
                }
                other => panic!("{mib} MiB: expected a memory error, got {other:?}"),
            };
            let m = message(64);
            assert!(
                m.starts_with(
                    "64 MiB; the fixed part (GDAL cache 16 MiB + 48 MiB overhead) leaves 0 MiB"
                ),
                "{m}"
            );
            let min: usize = m
                .split("at least ")
                .nth(1)
                .and_then(|s| s.split(" MiB is needed at --block 1024").next())
                .and_then(|s| s.parse().ok())
                .unwrap_or_else(|| panic!("no minimum in {m}"));
            assert!(MemoryPlan::new(min, sizes).is_ok(), "{min} MiB");
            assert!(message(min - 1).contains(&format!("at least {min} MiB")));
        }
        // Budgets whose bytes overflow are refused, not wrapped to nothing.
        for mib in [MAX_MEMORY_MIB + 1, 1 << 44, usize::MAX] {
            assert!(memory_budget_bytes(mib).is_err(), "{mib}");
            let sizes = PlanSizes {
                buffer_cells: 100,
                core_cells: 100,
                scratch_per_cell: 0,
                tile_bytes_per_cell: 1,
                threads: 1,
                block_size: 16,
                mask_bands: 0,
                encoder_bytes: 0,
            };
            match MemoryPlan::new(mib, sizes) {
                Err(Error::InvalidParameter { message, .. }) => {
                    assert!(message.contains("it must be at most"), "{message}")
                }
                other => panic!("{mib}: {other:?}"),
            }
        }
        assert_eq!(memory_budget_bytes(MAX_MEMORY_MIB).unwrap(), 1 << 50);
        assert_eq!(
            gdal_cache_bytes(memory_budget_bytes(1 << 20).unwrap()),
            256 << 20
        );
    }
}
