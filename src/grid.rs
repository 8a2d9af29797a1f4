//! Raster geometry: windows, blocks with halos, geotransforms and per-row cell sizes.
//!
//! Conventions used everywhere in the crate:
//! - a raster is row-major, row 0 at the top (north for north-up rasters), column 0 at the left;
//! - `Window { col, row, width, height }` is a rectangle of cells in some raster's cell grid;
//! - cell sizes are in **metres** ([`CellSize`]); radii and halos are in **cells**.

use std::fmt;

/// A rectangle of cells: top-left corner (`col`, `row`) and size, all in cells.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Window {
    /// Left column.
    pub col: usize,
    /// Top row.
    pub row: usize,
    /// Width in cells.
    pub width: usize,
    /// Height in cells.
    pub height: usize,
}

impl Window {
    /// A window from its corner and size.
    pub const fn new(col: usize, row: usize, width: usize, height: usize) -> Self {
        Self {
            col,
            row,
            width,
            height,
        }
    }

    /// Number of cells.
    pub const fn cells(&self) -> usize {
        self.width * self.height
    }

    /// One past the right column.
    pub const fn col_end(&self) -> usize {
        self.col + self.width
    }

    /// One past the bottom row.
    pub const fn row_end(&self) -> usize {
        self.row + self.height
    }

    /// One past the right column, `None` where `col + width` does not fit in a `usize`.
    pub const fn checked_col_end(&self) -> Option<usize> {
        self.col.checked_add(self.width)
    }

    /// One past the bottom row, `None` where `row + height` does not fit in a `usize`.
    pub const fn checked_row_end(&self) -> Option<usize> {
        self.row.checked_add(self.height)
    }

    /// Whether `other` lies entirely inside `self`. A window whose end does not fit in a
    /// `usize` lies inside nothing (wrapped, its end could look inside).
    pub const fn contains(&self, other: &Window) -> bool {
        let (Some(oc), Some(or), Some(sc), Some(sr)) = (
            other.checked_col_end(),
            other.checked_row_end(),
            self.checked_col_end(),
            self.checked_row_end(),
        ) else {
            return false;
        };
        other.col >= self.col && other.row >= self.row && oc <= sc && or <= sr
    }
}

impl fmt::Display for Window {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "col {} row {} size {}x{}",
            self.col, self.row, self.width, self.height
        )
    }
}

/// A unit of work: a core window of the raster plus `halo` cells of context on every side.
///
/// The halo may leave the raster; the part outside is filled by the edge rule (replication of
/// the outermost cells), see [`crate::kernel::DemBlock`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Block {
    /// The cells this block computes, in raster coordinates.
    pub core: Window,
    /// Context cells on every side of the core.
    pub halo: usize,
}

impl Block {
    /// Cells of the block's buffer: the core with the halo on every side (outside the
    /// raster too, where the buffer is padded).
    pub fn buffer_cells(&self) -> usize {
        (self.core.width + 2 * self.halo) * (self.core.height + 2 * self.halo)
    }
}

/// Size of one cell in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CellSize {
    /// East-west extent of a cell (metres).
    pub dx: f64,
    /// North-south extent of a cell (metres).
    pub dy: f64,
}

/// Which way the raster's axes point on the ground.
///
/// North-up rasters (the usual case) have columns increasing east and rows increasing south.
/// A negative pixel width or a positive pixel height flips the corresponding axis; the ray
/// geometry honours that, so directions on the ground stay right.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Orientation {
    /// Columns increase towards the east (pixel width > 0).
    pub cols_east: bool,
    /// Rows increase towards the south (pixel height < 0).
    pub rows_south: bool,
}

impl Default for Orientation {
    fn default() -> Self {
        Self {
            cols_east: true,
            rows_south: true,
        }
    }
}

/// An affine geotransform in GDAL's order:
/// `x = gt[0] + col * gt[1] + row * gt[2]`, `y = gt[3] + col * gt[4] + row * gt[5]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeoTransform(pub [f64; 6]);

impl GeoTransform {
    /// Whether there are no rotation or shear terms.
    pub fn is_north_up(&self) -> bool {
        self.0[2] == 0.0 && self.0[4] == 0.0
    }

    /// Map y coordinate of the centre of `row`.
    pub fn row_center_y(&self, row: usize) -> f64 {
        self.0[3] + (row as f64 + 0.5) * self.0[5]
    }

    /// The geotransform of a window of this raster.
    pub fn for_window(&self, w: &Window) -> GeoTransform {
        let g = self.0;
        GeoTransform([
            g[0] + w.col as f64 * g[1] + w.row as f64 * g[2],
            g[1],
            g[2],
            g[3] + w.col as f64 * g[4] + w.row as f64 * g[5],
            g[4],
            g[5],
        ])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_containment_and_ends() {
        let outer = Window::new(0, 0, 10, 5);
        assert!(outer.contains(&Window::new(2, 1, 8, 4)));
        assert!(!outer.contains(&Window::new(2, 1, 9, 4)));
        assert_eq!(outer.col_end(), 10);
        assert_eq!(outer.row_end(), 5);
        assert_eq!(outer.cells(), 50);
    }

    #[test]
    fn a_window_whose_end_overflows_is_inside_nothing() {
        let raster = Window::new(0, 0, 200, 200);
        // col + width is 2^64 + 100: wrapped, it would end at column 100.
        let wrapped = Window::new(usize::MAX - 99, 0, 200, 200);
        assert!(!raster.contains(&wrapped));
        assert!(!raster.contains(&Window::new(0, usize::MAX - 99, 200, 200)));
        assert!(!Window::new(usize::MAX, usize::MAX, 1, 1).contains(&wrapped));
        assert_eq!(wrapped.checked_col_end(), None);
        assert_eq!(Window::new(5, 7, 10, 20).checked_col_end(), Some(15));
        assert_eq!(Window::new(5, 7, 10, 20).checked_row_end(), Some(27));
        assert_eq!(Window::new(0, usize::MAX, 1, 2).checked_row_end(), None);
        // The largest window that ends exactly at usize::MAX is fine.
        let edge = Window::new(usize::MAX - 10, 0, 10, 1);
        assert_eq!(edge.checked_col_end(), Some(usize::MAX));
        assert!(Window::new(usize::MAX - 20, 0, 20, 1).contains(&edge));
    }

    #[test]
    fn window_geotransform_moves_origin() {
        let gt = GeoTransform([100.0, 2.0, 0.0, 50.0, 0.0, -3.0]);
        let w = gt.for_window(&Window::new(5, 10, 1, 1));
        assert_eq!(w.0, [110.0, 2.0, 0.0, 20.0, 0.0, -3.0]);
        assert_eq!(gt.row_center_y(0), 48.5);
    }
}
