//! The block plan: how a render splits into blocks. Pure and deterministic, so that a single
//! run, a resumed run and (later) cluster shards always agree on block numbers.
//!
//! The render covers an output window of the raster (the whole raster by default). Blocks are
//! laid on a grid anchored at the window's top-left corner with `block_size` cells per side
//! (the last row and column of blocks are smaller), numbered row-major, which is also the
//! processing order: reads move along bands of rows. With `block_size` a multiple of the
//! output tile size (512), every block covers whole tiles. Each block carries the halo the
//! kernel needs for its rows (geographic rasters: the largest reach over the block's rows).

use std::ops::Range;

use crate::error::{Error, Result};
use crate::grid::{Block, Window};

/// Output tile size of the COG (cells).
pub const TILE_SIZE: usize = 512;

/// One block of the plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlannedBlock {
    /// Position in the plan (row-major), the block's identity in journals.
    pub index: usize,
    /// Core (raster coordinates) and halo.
    pub block: Block,
}

impl PlannedBlock {
    /// The block's core in output coordinates (relative to the plan's window).
    pub fn output_window(&self, window: &Window) -> Window {
        Window::new(
            self.block.core.col - window.col,
            self.block.core.row - window.row,
            self.block.core.width,
            self.block.core.height,
        )
    }
}

/// The block grid of one render.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BlockPlan {
    /// Raster size (cells).
    pub raster_width: usize,
    /// Raster height (cells).
    pub raster_height: usize,
    /// The rendered window, raster coordinates.
    pub window: Window,
    /// Block side (cells).
    pub block_size: usize,
    /// Blocks per row of the grid.
    pub cols: usize,
    /// Block rows of the grid.
    pub rows: usize,
    /// All blocks, row-major.
    pub blocks: Vec<PlannedBlock>,
}

impl BlockPlan {
    /// Plans `window` of a `raster_width x raster_height` raster in blocks of `block_size`;
    /// `halo_for_rows(rows)` gives the halo for blocks covering raster rows `rows`.
    pub fn new(
        raster_width: usize,
        raster_height: usize,
        window: Window,
        block_size: usize,
        halo_for_rows: impl Fn(Range<usize>) -> usize,
    ) -> Result<Self> {
        if block_size < 1 {
            return Err(Error::InvalidParameter {
                name: "block",
                message: "block size must be at least 1 cell".into(),
            });
        }
        let full = Window::new(0, 0, raster_width, raster_height);
        if window.width == 0 || window.height == 0 || !full.contains(&window) {
            return Err(Error::InvalidParameter {
                name: "window",
                message: format!(
                    "{window} is empty or not inside the raster ({raster_width} x {raster_height})"
                ),
            });
        }
        let cols = window.width.div_ceil(block_size);
        let rows = window.height.div_ceil(block_size);
        let mut blocks = Vec::with_capacity(cols * rows);
        for br in 0..rows {
            let row = window.row + br * block_size;
            let height = block_size.min(window.row_end() - row);
            let halo = halo_for_rows(row..row + height);
            for bc in 0..cols {
                let col = window.col + bc * block_size;
                let width = block_size.min(window.col_end() - col);
                blocks.push(PlannedBlock {
                    index: blocks.len(),
                    block: Block {
                        core: Window::new(col, row, width, height),
                        halo,
                    },
                });
            }
        }
        Ok(Self {
            raster_width,
            raster_height,
            window,
            block_size,
            cols,
            rows,
            blocks,
        })
    }

    /// Number of blocks.
    pub fn len(&self) -> usize {
        self.blocks.len()
    }

    /// Whether the plan has no blocks (never true for a valid plan).
    pub fn is_empty(&self) -> bool {
        self.blocks.is_empty()
    }

    /// The largest block core (its output cells) in cells.
    pub fn max_core_cells(&self) -> usize {
        self.blocks
            .iter()
            .map(|b| b.block.core.cells())
            .max()
            .unwrap_or(0)
    }

    /// The largest block buffer (core plus halo on every side) in cells.
    pub fn max_buffer_cells(&self) -> usize {
        self.blocks
            .iter()
            .map(|b| {
                (b.block.core.width + 2 * b.block.halo) * (b.block.core.height + 2 * b.block.halo)
            })
            .max()
            .unwrap_or(0)
    }
}

/// One shard of a plan: `index` (0-based) of `count`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    /// This shard, 0-based.
    pub index: usize,
    /// Number of shards.
    pub count: usize,
}

impl Shard {
    /// A checked shard.
    pub fn new(index: usize, count: usize) -> Result<Self> {
        if count == 0 || index >= count {
            return Err(Error::InvalidParameter {
                name: "shard",
                message: format!("{index}/{count}; it must be I/N with 0 <= I < N"),
            });
        }
        Ok(Self { index, count })
    }

    /// Checks that a plan of `blocks` blocks has at least one block per shard. More shards
    /// than blocks is refused rather than run as empty shards: each would still take a
    /// node, read the input's plan and write a journal (and, staged in a part file, a part
    /// file the size of the whole output), for nothing.
    pub fn check_blocks(&self, blocks: usize) -> Result<()> {
        if self.count > blocks {
            return Err(Error::InvalidParameter {
                name: "shard",
                message: format!(
                    "{}/{}; {} shards for a plan of {blocks} blocks: at most one shard per \
                     block (a smaller --block makes more blocks)",
                    self.index, self.count, self.count
                ),
            });
        }
        Ok(())
    }
}

/// The weight of a block of `cells` cells of which about `valid` (an estimate from a
/// sample) are not nodata, for [`shard_range`]: its valid cells, which the kernel computes,
/// and a sixteenth of all its cells, for what every block costs whatever it holds (its
/// read, with the halo, and its nodata check). So a block whose few valid cells the sample
/// missed still weighs what reading it costs.
pub fn block_weight(valid: u64, cells: u64) -> u64 {
    valid.saturating_add(cells / 16)
}

/// The blocks of `shard`: blocks `0..weights.len()` (plan order) split into `shard.count`
/// contiguous runs of nearly equal total weight, block `b` going to the shard in which the
/// midpoint of its weight interval falls. Contiguous runs keep each shard's reads local;
/// zero-weight blocks cost nothing. Deterministic: every shard computes the same
/// split. Only this shard's run is computed (one pass over the blocks, nothing allocated per
/// shard), so the shard count costs nothing; a shard can still own no block (a run of heavy
/// blocks elsewhere), and `assemble` accepts such empty runs.
pub fn shard_range(weights: &[u64], shard: Shard) -> Range<usize> {
    let n = weights.len();
    let count = shard.count as u128;
    if shard.count == 0 {
        return n..n;
    }
    let total: u128 = weights.iter().map(|&w| w as u128).sum();
    // Shard owning block `b`, `before` being the weight of the blocks before it: twice the
    // midpoint of the block's interval, times count, over twice the total. Never decreasing
    // in `b`, so a shard's run starts at the first block a shard at or after it owns.
    let owner = |b: usize, before: u128, w: u64| -> u128 {
        let o = if total == 0 {
            b as u128 * count / n.max(1) as u128
        } else {
            (2 * before + w as u128).saturating_mul(count) / (2 * total)
        };
        o.min(count - 1)
    };
    let index = shard.index as u128;
    let (mut start, mut end) = (n, n);
    let mut before: u128 = 0;
    for (b, &w) in weights.iter().enumerate() {
        let o = owner(b, before, w);
        if o >= index && start == n {
            start = b;
        }
        if o > index {
            end = b;
            break;
        }
        before += w as u128;
    }
    start.min(end)..end
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The split as it was computed before `shard_range`: every shard's run at once (one
    /// allocation per shard), kept as the reference the one-shard computation must equal.
    fn shard_ranges(weights: &[u64], count: usize) -> Vec<Range<usize>> {
        let total: u128 = weights.iter().map(|&w| w as u128).sum();
        let mut ranges = vec![0..0; count];
        if count == 0 {
            return ranges;
        }
        let mut start = 0;
        let mut shard = 0;
        let mut before: u128 = 0;
        for (b, &w) in weights.iter().enumerate() {
            // Twice the midpoint of the block's interval, times count, over twice the total.
            let owner = if total == 0 {
                (b * count / weights.len().max(1)) as u128
            } else {
                ((2 * before + w as u128) * count as u128) / (2 * total)
            };
            let owner = (owner as usize).min(count - 1);
            while shard < owner {
                ranges[shard] = start..b;
                start = b;
                shard += 1;
            }
            before += w as u128;
        }
        while shard < count {
            ranges[shard] = start..weights.len();
            start = weights.len();
            shard += 1;
        }
        ranges
    }

    /// Every shard's run, one shard at a time.
    fn all_ranges(weights: &[u64], count: usize) -> Vec<Range<usize>> {
        (0..count)
            .map(|index| shard_range(weights, Shard::new(index, count).unwrap()))
            .collect()
    }

    #[test]
    fn blocks_whose_sample_found_little_still_weigh_their_reading() {
        // 16 blocks of 1024², nodata but for a 40 x 40 island each, which the sample saw
        // in three of them: the 7 shards get 2 or 3 blocks each, not 10 and some none.
        let cells = 1024 * 1024;
        let weights: Vec<u64> = (0..16)
            .map(|b| block_weight(if [3, 9, 12].contains(&b) { 1600 } else { 0 }, cells))
            .collect();
        for i in 0..7 {
            let r = shard_range(&weights, Shard { index: i, count: 7 });
            assert!((2..=3).contains(&r.len()), "shard {i}: {r:?}");
        }
        assert_eq!(block_weight(0, cells), cells / 16);
        assert_eq!(block_weight(u64::MAX, cells), u64::MAX);
    }

    #[test]
    fn one_shard_at_a_time_equals_the_whole_split() {
        // Weights of every shape: uniform, zero runs, one heavy block, random, all zero.
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut rand = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        let mut sets: Vec<Vec<u64>> = vec![
            vec![],
            vec![7],
            vec![0; 13],
            vec![100; 40],
            (0..100)
                .map(|i| if i % 7 == 0 { 0 } else { 100 + i })
                .collect(),
            (0..50)
                .map(|i| if i == 17 { 1_000_000 } else { 3 })
                .collect(),
            (0..64).map(|i| if i < 32 { 0 } else { 1 << 20 }).collect(),
        ];
        for len in [1, 2, 5, 33, 257] {
            sets.push((0..len).map(|_| rand() % 1000).collect());
            sets.push(
                (0..len)
                    .map(|_| {
                        if rand() % 3 == 0 {
                            0
                        } else {
                            rand() % (1 << 32)
                        }
                    })
                    .collect(),
            );
        }
        for weights in &sets {
            let n = weights.len();
            let counts = (1..=n + 3).chain([2 * n + 1, 1000]);
            for count in counts {
                assert_eq!(
                    all_ranges(weights, count),
                    shard_ranges(weights, count),
                    "{count} shards of {weights:?}"
                );
            }
        }
    }

    #[test]
    fn huge_shard_counts_cost_nothing_and_more_shards_than_blocks_are_refused() {
        let weights = vec![5u64; 24];
        for count in [25, 100_000_000, 4_000_000_000, usize::MAX] {
            // Computed without a per-shard allocation (usize::MAX shards would not fit).
            let first = shard_range(&weights, Shard::new(0, count).unwrap());
            let last = shard_range(&weights, Shard::new(count - 1, count).unwrap());
            if count == 25 {
                assert_eq!((first, last), (0..1, 23..24));
            } else {
                assert_eq!((first, last), (0..0, 24..24));
            }
            match Shard::new(0, count).unwrap().check_blocks(24) {
                Err(Error::InvalidParameter { name, message }) => {
                    assert_eq!(name, "shard");
                    assert!(
                        message.starts_with(&format!(
                            "0/{count}; {count} shards for a plan of 24 blocks"
                        )),
                        "{message}"
                    );
                }
                other => panic!("expected a shard error, got {other:?}"),
            }
        }
        assert!(Shard::new(23, 24).unwrap().check_blocks(24).is_ok());
    }

    #[test]
    fn blocks_tile_the_window_exactly_once() {
        for (w, h, bs) in [
            (1000, 700, 64),
            (1000, 700, 200),
            (513, 1, 512),
            (7, 9, 1024),
        ] {
            let win = Window::new(0, 0, w, h);
            let plan = BlockPlan::new(w, h, win, bs, |_| 5).unwrap();
            let mut covered = vec![0u8; w * h];
            for (i, b) in plan.blocks.iter().enumerate() {
                assert_eq!(b.index, i);
                assert_eq!(b.block.halo, 5);
                let c = b.block.core;
                assert!(c.width <= bs && c.height <= bs);
                for r in c.row..c.row_end() {
                    for col in c.col..c.col_end() {
                        covered[r * w + col] += 1;
                    }
                }
            }
            assert!(covered.iter().all(|&n| n == 1), "{w}x{h} by {bs}");
            assert_eq!(plan.len(), w.div_ceil(bs) * h.div_ceil(bs));
        }
    }

    #[test]
    fn row_major_order_and_window_offsets() {
        let win = Window::new(100, 50, 300, 250);
        let plan = BlockPlan::new(1000, 1000, win, 128, |rows| rows.start / 100).unwrap();
        assert_eq!((plan.cols, plan.rows), (3, 2));
        let cores: Vec<Window> = plan.blocks.iter().map(|b| b.block.core).collect();
        assert_eq!(cores[0], Window::new(100, 50, 128, 128));
        assert_eq!(cores[2], Window::new(356, 50, 44, 128));
        assert_eq!(cores[3], Window::new(100, 178, 128, 122));
        // Halo depends on the block's rows.
        assert_eq!(plan.blocks[0].block.halo, 0);
        assert_eq!(plan.blocks[3].block.halo, 1);
        assert_eq!(
            plan.blocks[4].output_window(&win),
            Window::new(128, 128, 128, 122)
        );
    }

    #[test]
    fn shards_are_contiguous_balanced_and_cover_everything() {
        let weights: Vec<u64> = (0..100)
            .map(|i| if i % 7 == 0 { 0 } else { 100 + i })
            .collect();
        for count in [1, 2, 3, 4, 7, 100, 150] {
            let r = all_ranges(&weights, count);
            assert_eq!(r.len(), count);
            assert_eq!(r[0].start, 0);
            assert_eq!(r[count - 1].end, 100);
            for w in r.windows(2) {
                assert_eq!(w[0].end, w[1].start);
            }
            let total: u64 = weights.iter().sum();
            let heaviest = *weights.iter().max().unwrap();
            for range in &r {
                let load: u64 = weights[range.clone()].iter().sum();
                assert!(
                    load.abs_diff(total / count as u64) <= 2 * heaviest,
                    "{count} shards: {range:?} carries {load}"
                );
            }
        }
        // All-nodata (zero weight) blocks cost nothing; with no weight at all, split by count.
        let r = all_ranges(&[0, 0, 5, 5, 0, 0], 2);
        assert_eq!(r, vec![0..3, 3..6]);
        let r = all_ranges(&[0; 4], 2);
        assert_eq!(r, vec![0..2, 2..4]);
        assert!(Shard::new(2, 2).is_err());
        assert!(Shard::new(0, 0).is_err());
    }

    #[test]
    fn rejects_bad_windows_and_blocks() {
        assert!(BlockPlan::new(10, 10, Window::new(0, 0, 11, 10), 4, |_| 0).is_err());
        assert!(BlockPlan::new(10, 10, Window::new(0, 0, 0, 10), 4, |_| 0).is_err());
        assert!(BlockPlan::new(10, 10, Window::new(0, 0, 10, 10), 0, |_| 0).is_err());
        // An end that overflows (wrapped: column 30, inside the raster) is refused by name.
        let wrapped = Window::new(usize::MAX - 49, 0, 80, 20);
        match BlockPlan::new(200, 200, wrapped, 16, |_| 0) {
            Err(Error::InvalidParameter { name, message }) => {
                assert_eq!(name, "window");
                assert!(message.contains("not inside the raster"), "{message}");
            }
            other => panic!("expected a window error, got {other:?}"),
        }
        let wrapped = Window::new(0, usize::MAX - 49, 20, 80);
        assert!(BlockPlan::new(200, 200, wrapped, 16, |_| 0).is_err());
    }
}
