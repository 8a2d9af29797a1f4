//! Blocks of elevations as the kernels see them ([`DemBlock`]): a row-major buffer of `f32`
//! elevations in metres (NaN for nodata), its core window and the raster cells it holds in
//! buffer coordinates, edge replication outside the raster, which sides are the raster's own
//! edges ([`RasterEdges`]), and the window a block reads ([`clipped_window`], raster
//! coordinates).

use super::{RowLoop, Serial};
use crate::grid::{Block, Window};

/// Cells of halo the flat-area gradient needs: 3 for the blur plus 1 for the 3x3 gradient.
pub(crate) const FLAT_HALO: usize = 4;

/// A block of elevations as the kernels see it.
///
/// `data` is a row-major `width x height` buffer of elevations in metres (NaN = nodata).
/// `core` is the part to compute, in buffer coordinates. `raster` is the part of the buffer
/// that holds real raster cells; every cell outside it holds the value of the nearest cell of
/// `raster` (edge replication), which is what the contract's clamping of positions to the
/// outermost cell centres amounts to. [`DemBlock::from_raster_part`] builds that padding, so
/// the invariant holds by construction.
#[derive(Debug, Clone)]
pub struct DemBlock {
    data: Vec<f32>,
    width: usize,
    height: usize,
    core: Window,
    raster: Window,
    edges: RasterEdges,
    /// The core's position in the whole raster.
    core_in_raster: Window,
}

/// Which sides of a block's raster window are the raster's own edges (where the contract
/// clamps samples), as opposed to cuts through a larger raster.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RasterEdges {
    /// The raster ends at the left of the window.
    pub left: bool,
    /// The raster ends at the top of the window.
    pub top: bool,
    /// The raster ends at the right of the window.
    pub right: bool,
    /// The raster ends at the bottom of the window.
    pub bottom: bool,
}

impl DemBlock {
    /// Builds the buffer of `block` (raster coordinates) of a raster of `raster_width x
    /// raster_height` cells from `part`: the cells of the raster that fall inside the block's
    /// window (core plus halo, clipped to the raster), row-major. Cells of the window outside
    /// the raster are filled by edge replication.
    ///
    /// Panics if `part` does not have the clipped window's size (a programming error).
    pub fn from_raster_part(
        block: &Block,
        raster_width: usize,
        raster_height: usize,
        part: &[f32],
    ) -> Self {
        Self::from_raster_part_with(block, raster_width, raster_height, part, &Serial)
    }

    /// [`DemBlock::from_raster_part`] with the buffer's rows filled by `rows`.
    pub fn from_raster_part_with(
        block: &Block,
        raster_width: usize,
        raster_height: usize,
        part: &[f32],
        rows: &impl RowLoop,
    ) -> Self {
        let data = vec![0.0; block.buffer_cells()];
        Self::from_raster_part_in(block, raster_width, raster_height, part, data, rows)
    }

    /// [`DemBlock::from_raster_part_with`] into `data`, a buffer of any contents and length
    /// (a reused one: every value is written; it is resized to the block's buffer).
    pub fn from_raster_part_in(
        block: &Block,
        raster_width: usize,
        raster_height: usize,
        part: &[f32],
        mut data: Vec<f32>,
        rows: &impl RowLoop,
    ) -> Self {
        let clip = clipped_window(block, raster_width, raster_height);
        assert_eq!(part.len(), clip.cells(), "raster part has the wrong size");
        let h = block.halo;
        let width = block.core.width + 2 * h;
        let height = block.core.height + 2 * h;
        data.resize(width * height, 0.0);
        // Buffer coordinate of raster cell (c, r) is (c + h - core.col, r + h - core.row).
        let raster = Window::new(
            clip.col + h - block.core.col,
            clip.row + h - block.core.row,
            clip.width,
            clip.height,
        );
        // Pieces of about 64k cells.
        let per = (65_536 / width.max(1)).max(1);
        rows.for_chunks(&mut data, per * width, &|piece, chunk| {
            for (k, dst) in chunk.chunks_exact_mut(width).enumerate() {
                let by = piece * per + k;
                let sy = by.clamp(raster.row, raster.row_end() - 1) - raster.row;
                let src = &part[sy * clip.width..(sy + 1) * clip.width];
                let left = raster.col;
                let right = raster.col_end();
                dst[..left].fill(src[0]);
                dst[left..right].copy_from_slice(src);
                dst[right..].fill(src[clip.width - 1]);
            }
        });
        Self {
            data,
            width,
            height,
            core: Window::new(h, h, block.core.width, block.core.height),
            raster,
            edges: RasterEdges {
                left: clip.col == 0,
                top: clip.row == 0,
                right: clip.col_end() == raster_width,
                bottom: clip.row_end() == raster_height,
            },
            core_in_raster: block.core,
        }
    }

    /// A whole raster as one block with `halo` cells of replicated padding.
    pub fn whole(raster: &[f32], width: usize, height: usize, halo: usize) -> Self {
        let block = Block {
            core: Window::new(0, 0, width, height),
            halo,
        };
        Self::from_raster_part(&block, width, height, raster)
    }

    /// The elevation buffer, for reuse.
    pub fn into_data(self) -> Vec<f32> {
        self.data
    }

    /// The elevation buffer (row-major, `width x height`).
    pub fn data(&self) -> &[f32] {
        &self.data
    }
    /// Buffer width in cells.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Buffer height in cells.
    pub fn height(&self) -> usize {
        self.height
    }
    /// The core window in buffer coordinates.
    pub fn core(&self) -> Window {
        self.core
    }
    /// The real raster cells in buffer coordinates.
    pub fn raster(&self) -> Window {
        self.raster
    }
    /// The core window in the whole raster's coordinates.
    pub fn core_in_raster(&self) -> Window {
        self.core_in_raster
    }
    /// The same block with its core grown by `cells` on every side (clamped to the buffer):
    /// for products that need values around the core, such as blurred masks.
    pub fn with_core_grown(&self, cells: usize) -> DemBlock {
        let c = self.core;
        let col = c.col.saturating_sub(cells);
        let row = c.row.saturating_sub(cells);
        let col_end = (c.col_end() + cells).min(self.width);
        let row_end = (c.row_end() + cells).min(self.height);
        let mut b = self.clone();
        b.core = Window::new(col, row, col_end - col, row_end - row);
        let dc = c.col - col;
        let dr = c.row - row;
        b.core_in_raster = Window::new(
            self.core_in_raster.col.saturating_sub(dc),
            self.core_in_raster.row.saturating_sub(dr),
            b.core.width,
            b.core.height,
        );
        b
    }
    /// Which sides of [`DemBlock::raster`] are edges of the whole raster.
    pub fn edges(&self) -> RasterEdges {
        self.edges
    }
    /// Halo of the block: the smallest margin between core and buffer edge (cells).
    pub fn halo(&self) -> usize {
        self.core
            .col
            .min(self.core.row)
            .min(self.width - self.core.col_end())
            .min(self.height - self.core.row_end())
    }
    /// Whether the block gives its core `need` cells of context on every side where the
    /// raster continues (sides where the raster ends need none: samples clamp there).
    pub fn has_context(&self, need: usize) -> bool {
        let c = self.core;
        (self.edges.left || c.col >= need)
            && (self.edges.top || c.row >= need)
            && (self.edges.right || self.width - c.col_end() >= need)
            && (self.edges.bottom || self.height - c.row_end() >= need)
    }
    /// Elevation at buffer cell (col, row).
    #[inline]
    pub fn at(&self, col: usize, row: usize) -> f32 {
        self.data[row * self.width + col]
    }
}

/// The block's window (core plus halo) clipped to the raster, in raster coordinates.
pub fn clipped_window(block: &Block, raster_width: usize, raster_height: usize) -> Window {
    let c0 = block.core.col.saturating_sub(block.halo);
    let r0 = block.core.row.saturating_sub(block.halo);
    let c1 = (block.core.col_end() + block.halo).min(raster_width);
    let r1 = (block.core.row_end() + block.halo).min(raster_height);
    Window::new(c0, r0, c1 - c0, r1 - r0)
}
