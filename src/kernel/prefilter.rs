//! Block-level preparation for the fast paths: the prefiltered elevation levels that
//! distance-adaptive sampling reads, the detail-reducing pre-smoothing, and the tile maxima
//! behind the exact early exit. Pure functions over a [`DemBlock`]'s buffer.
//!
//! The filters clamp indices to the raster window (the edge rule), skip nodata cells and
//! renormalise. Sums are accumulated in `f64` in a fixed order, so a value does not depend on
//! the block layout.

use super::{DemBlock, RowLoop};

/// One level of distance-adaptive sampling: the elevations averaged over `factor x factor`
/// cells aligned to the whole raster (coarse cell `c` covers raster cells
/// `c * factor .. (c + 1) * factor` on each axis), stored two ways:
///
/// - `means`: the coarse cells themselves (mean of the valid cells, NaN if none), for the
///   coarse columns that touch the block's buffer plus one more on each side, and the coarse
///   rows the level's samples reach ([`LevelSpec`]; at most those touching the buffer plus
///   one more on each side);
/// - `upsampled`: every coarse row interpolated linearly along x (between coarse cell
///   centres) at every column of the block's buffer, so a row of samples is still a
///   contiguous load and the kernel's shared-offset interpolation applies unchanged.
///
/// A sample at raster position `(x, y)` (cells, fractional) interpolates bilinearly between
/// the upsampled values at columns `floor(x)`, `floor(x) + 1` and the coarse rows around
/// `(y + 0.5) / factor - 0.5`. Beyond the raster the coarse cells average the raster's edge
/// replication (replicate, then average; not the coarse value at the clamped position), the
/// same in every block, so every block computes the same value for the same position:
/// seamless. Levels are at most `1 / factor` of the buffer's height, which keeps far
/// samples in cache and makes the levels cheap to build.
#[derive(Debug, Clone)]
pub struct CoarseLevel {
    /// Cells per coarse cell side (a power of two, at least 2).
    pub factor: usize,
    /// Coarse row (of the whole raster) of the first stored row.
    pub row0: isize,
    /// Stored coarse rows.
    pub rows: usize,
    /// Coarse column (of the whole raster) of the first column of `means`.
    pub col0: isize,
    /// Columns of `means`.
    pub cols: usize,
    /// Coarse means, `rows x cols`.
    pub means: Vec<f32>,
    /// Raster column of buffer column 0.
    pub gx0: isize,
    /// Buffer width: the row length of `upsampled`.
    pub width: usize,
    /// `rows x width`: coarse rows interpolated at every buffer column.
    pub upsampled: Vec<f32>,
    /// Whether rows above / below the stored ones were left out because no sample reaches
    /// them (then clamping a row there would not be the edge replication).
    pub cut: [bool; 2],
}

impl CoarseLevel {
    /// Stored coarse row `i` at raster column `gx` (any integer: coarse columns clamp to the
    /// stored ones, whose outermost lie wholly beyond the raster on its edges, so clamping
    /// gives the edge replication). The upsampled buffer holds exactly these values.
    #[inline]
    pub fn along_row(&self, i: usize, gx: isize) -> f32 {
        let row = &self.means[i * self.cols..(i + 1) * self.cols];
        blend(row, self.columns_at(gx))
    }

    /// The stored coarse columns on either side of raster column `gx` (clamped) and the
    /// weight of the second.
    #[inline]
    fn columns_at(&self, gx: isize) -> (usize, usize, f32) {
        let u = (gx as f64 + 0.5) / self.factor as f64 - 0.5;
        let c = u.floor();
        let t = (u - c) as f32;
        let last = self.cols as isize - 1;
        let c = c as isize - self.col0;
        (
            c.clamp(0, last) as usize,
            (c + 1).clamp(0, last) as usize,
            t,
        )
    }

    /// Stored row index (may lie outside `0..rows`) and fraction of raster row position `y`.
    #[inline]
    pub fn row_of(&self, y: f64) -> (isize, f32) {
        let v = (y + 0.5) / self.factor as f64 - 0.5;
        let c = v.floor();
        (c as isize - self.row0, (v - c) as f32)
    }
}

/// Linear interpolation between `row[a]` and `row[b]` with weight `t` on `b` (`row[a]` itself
/// when `t` is 0, so a nodata neighbour with no weight is not read).
#[inline]
fn blend(row: &[f32], (a, b, t): (usize, usize, f32)) -> f32 {
    let v = row[a];
    if t == 0.0 {
        v
    } else {
        v + t * (row[b] - v)
    }
}

/// Floor division for a positive divisor.
fn floor_div(a: isize, b: usize) -> isize {
    a.div_euclid(b as isize)
}

/// Sum and number of valid cells of one coarse cell.
#[derive(Debug, Clone, Copy, Default)]
struct Acc {
    sum: f64,
    count: u32,
}

/// A range of coarse cells of one factor: rows `row0 .. row0 + rows` and columns
/// `col0 .. col0 + cols` (coarse indices of the whole raster).
#[derive(Debug, Clone, Copy)]
struct Extent {
    row0: isize,
    rows: usize,
    col0: isize,
    cols: usize,
}

impl Extent {
    /// The coarse cells of factor `f` touching buffer rows `gy0 .. gy0 + h` and columns
    /// `gx0 .. gx0 + w` (raster coordinates), plus one on every side.
    fn of_buffer(f: usize, gx0: isize, gy0: isize, w: usize, h: usize) -> Self {
        let row0 = floor_div(gy0, f) - 1;
        let col0 = floor_div(gx0, f) - 1;
        let rows = (floor_div(gy0 + h as isize - 1, f) + 1 - row0 + 1) as usize;
        let cols = (floor_div(gx0 + w as isize - 1, f) + 1 - col0 + 1) as usize;
        Self {
            row0,
            rows,
            col0,
            cols,
        }
    }

    /// The rows `keep` (indices into this extent's rows) as an extent of their own, and
    /// whether rows were left out above / below them.
    fn keep(&self, keep: std::ops::Range<usize>) -> (Extent, [bool; 2]) {
        let cut = [keep.start > 0, keep.end < self.rows];
        let ext = Extent {
            row0: self.row0 + keep.start as isize,
            rows: keep.len(),
            ..*self
        };
        (ext, cut)
    }

    /// Index (into this extent's rows or columns, clamped) of child `d` (0 or 1) of coarse
    /// index `c` of the factor twice as large.
    #[inline]
    fn child(c: isize, d: isize, base: isize, lim: usize) -> usize {
        (2 * c + d - base).clamp(0, lim as isize - 1) as usize
    }
}

/// Sums and valid counts of one pyramid level over an extent of coarse cells.
struct Sums {
    ext: Extent,
    acc: Vec<Acc>,
}

/// Rows per parallel piece for rows of `len` elements (pieces of about 16k elements).
fn rows_per_piece(len: usize) -> usize {
    (16_384 / len.max(1)).max(1)
}

/// What one coarse level must serve: its factor and how far its samples reach, in raster
/// rows beyond the block's core on either side (fractions and origin shifts included).
/// Only the coarse rows those samples interpolate between are stored; a reach past the
/// buffer stores every row the buffer touches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LevelSpec {
    /// Cells per coarse cell side (a power of two, at least 2).
    pub factor: usize,
    /// Raster rows beyond the core, on either side, that samples of the level reach.
    pub reach_rows: usize,
}

/// The factor-2 sums of one coarse row: the 2 x 2 cells of buffer `z` (`w` wide, `h` high,
/// raster row of buffer row 0 `gy0`) under coarse row `c` and the coarse columns `ccols`
/// (their two buffer columns each, clamped), in a fixed order, nodata skipped.
fn pair_sums(
    z: &[f32],
    w: usize,
    h: usize,
    gy0: isize,
    c: isize,
    ccols: &[[usize; 2]],
    out: &mut [Acc],
) {
    let (r0, r1) = (Extent::child(c, 0, gy0, h), Extent::child(c, 1, gy0, h));
    let (a, b) = (&z[r0 * w..(r0 + 1) * w], &z[r1 * w..(r1 + 1) * w]);
    for (acc, &[x0, x1]) in out.iter_mut().zip(ccols) {
        let mut t = Acc::default();
        for v in [a[x0], a[x1], b[x0], b[x1]] {
            if !v.is_nan() {
                t.sum += v as f64;
                t.count += 1;
            }
        }
        *acc = t;
    }
}

/// The mean of a coarse cell's valid cells, NaN if it has none.
#[inline]
fn mean(a: Acc) -> f32 {
    if a.count == 0 {
        f32::NAN
    } else {
        (a.sum / a.count as f64) as f32
    }
}

/// The coarse levels of `specs` (factors powers of two, at least 2, in any order) for the
/// block's buffer `z` (the block's elevations or a smoothed copy with the same edge
/// replication), in the order of `specs`.
///
/// Built as a pyramid: factor 2 sums the 2 x 2 raster cells (buffer indices clamped, which
/// is the edge replication where the buffer's side is a raster edge), each further factor
/// sums the 4 cells of the one below in a fixed order, in `f64` with valid counts (nodata
/// skipped). A coarse cell therefore gets the same bits in every block whose buffer holds
/// it; cells cut by a buffer side inside the raster are wrong but never sampled, because the
/// halo covers the ray reach plus two coarse cells ([`super::AoKernel::halo_for`]).
///
/// Factor 2, the largest level, is never stored whole: its sums are made row by row where
/// factor 4 needs them and where its own samples reach, and each level keeps only the rows
/// its own samples reach ([`LevelSpec::reach_rows`]).
pub fn coarse_levels(
    dem: &DemBlock,
    z: &[f32],
    specs: &[LevelSpec],
    rows: &impl RowLoop,
) -> Vec<CoarseLevel> {
    let Some(top) = specs.iter().map(|s| s.factor).max() else {
        return Vec::new();
    };
    assert!(
        specs
            .iter()
            .all(|s| s.factor.is_power_of_two() && s.factor >= 2),
        "level factors must be powers of two >= 2"
    );
    let (w, h) = (dem.width(), dem.height());
    assert_eq!(z.len(), w * h, "level source has the block's size");
    let core = dem.core();
    let cr = dem.core_in_raster();
    let gx0 = cr.col as isize - core.col as isize;
    let gy0 = cr.row as isize - core.row as isize;
    // Coarse rows (indices into `ext`'s rows) a level of factor `f` must store: those the
    // samples within `reach` rows of the core interpolate between, plus one on each side.
    let kept = |f: usize, reach: usize, ext: &Extent| {
        let reach = reach.min(w + h) as isize;
        let lo = floor_div(cr.row as isize - reach - 1, f) - 1 - ext.row0;
        let hi = floor_div(cr.row_end() as isize + reach, f) + 2 - ext.row0;
        lo.clamp(0, ext.rows as isize) as usize..hi.clamp(0, ext.rows as isize) as usize
    };
    let mut out: Vec<Option<CoarseLevel>> = vec![None; specs.len()];
    let e2 = Extent::of_buffer(2, gx0, gy0, w, h);
    let ccols2: Vec<[usize; 2]> = (0..e2.cols)
        .map(|j| {
            let c = e2.col0 + j as isize;
            [Extent::child(c, 0, gx0, w), Extent::child(c, 1, gx0, w)]
        })
        .collect();
    for (slot, spec) in out.iter_mut().zip(specs).filter(|(_, s)| s.factor == 2) {
        let keep = kept(2, spec.reach_rows, &e2);
        let mut means = vec![0.0f32; keep.len() * e2.cols];
        let per = rows_per_piece(e2.cols);
        let first = keep.start;
        rows.for_chunks(&mut means, per * e2.cols, &|piece, chunk| {
            let mut acc = vec![Acc::default(); e2.cols];
            for (k, m) in chunk.chunks_exact_mut(e2.cols).enumerate() {
                let c = e2.row0 + (first + piece * per + k) as isize;
                pair_sums(z, w, h, gy0, c, &ccols2, &mut acc);
                for (v, a) in m.iter_mut().zip(&acc) {
                    *v = mean(*a);
                }
            }
        });
        *slot = Some(level_from_means(2, e2.keep(keep), means, gx0, w, rows));
    }
    let mut prev: Option<Sums> = None;
    let mut f = 4;
    while f <= top {
        let ext = Extent::of_buffer(f, gx0, gy0, w, h);
        let mut acc = vec![Acc::default(); ext.rows * ext.cols];
        // The two children of every coarse row and column: in factor 2's extent for factor 4
        // (whose rows are made here), in the stored level below otherwise; clamped.
        let below = prev.as_ref().map_or(e2, |p| p.ext);
        let ccols: Vec<[usize; 2]> = (0..ext.cols)
            .map(|j| {
                let c = ext.col0 + j as isize;
                [
                    Extent::child(c, 0, below.col0, below.cols),
                    Extent::child(c, 1, below.col0, below.cols),
                ]
            })
            .collect();
        let per = rows_per_piece(ext.cols);
        let prev_ref = prev.as_ref();
        let ccols2 = &ccols2;
        rows.for_chunks(&mut acc, per * ext.cols, &|piece, chunk| {
            let mut pair = match prev_ref {
                None => vec![Acc::default(); 2 * below.cols],
                Some(_) => Vec::new(),
            };
            for (k, out_row) in chunk.chunks_exact_mut(ext.cols).enumerate() {
                let c = ext.row0 + (piece * per + k) as isize;
                let (r0, r1) = (
                    Extent::child(c, 0, below.row0, below.rows),
                    Extent::child(c, 1, below.row0, below.rows),
                );
                let (a, b): (&[Acc], &[Acc]) = match prev_ref {
                    None => {
                        let (pa, pb) = pair.split_at_mut(below.cols);
                        pair_sums(z, w, h, gy0, below.row0 + r0 as isize, ccols2, pa);
                        pair_sums(z, w, h, gy0, below.row0 + r1 as isize, ccols2, pb);
                        (&pair[..below.cols], &pair[below.cols..])
                    }
                    Some(p) => (
                        &p.acc[r0 * below.cols..(r0 + 1) * below.cols],
                        &p.acc[r1 * below.cols..(r1 + 1) * below.cols],
                    ),
                };
                for (acc, &[x0, x1]) in out_row.iter_mut().zip(&ccols) {
                    let q = [a[x0], a[x1], b[x0], b[x1]];
                    *acc = Acc {
                        sum: q[0].sum + q[1].sum + q[2].sum + q[3].sum,
                        count: q[0].count + q[1].count + q[2].count + q[3].count,
                    };
                }
            }
        });
        let s = Sums { ext, acc };
        for (slot, spec) in out.iter_mut().zip(specs).filter(|(_, sp)| sp.factor == f) {
            let keep = kept(f, spec.reach_rows, &s.ext);
            let means = s.acc[keep.start * ext.cols..keep.end * ext.cols]
                .iter()
                .map(|a| mean(*a))
                .collect();
            *slot = Some(level_from_means(f, ext.keep(keep), means, gx0, w, rows));
        }
        prev = Some(s);
        f *= 2;
    }
    out.into_iter().flatten().collect()
}

/// A level from its stored coarse means (`ext.rows x ext.cols`): the means and the rows
/// upsampled at every buffer column (`w` of them, raster column of the first `gx0`).
fn level_from_means(
    f: usize,
    (ext, cut): (Extent, [bool; 2]),
    means: Vec<f32>,
    gx0: isize,
    w: usize,
    rows: &impl RowLoop,
) -> CoarseLevel {
    let mut level = CoarseLevel {
        factor: f,
        row0: ext.row0,
        rows: ext.rows,
        col0: ext.col0,
        cols: ext.cols,
        means,
        gx0,
        width: w,
        upsampled: Vec::new(),
        cut,
    };
    // Per buffer column: the two coarse columns and the weight `along_row` uses (the same
    // for every row), then the same interpolation.
    let cols: Vec<(usize, usize, f32)> = (0..w)
        .map(|bx| level.columns_at(gx0 + bx as isize))
        .collect();
    let mut up = vec![0.0f32; ext.rows * w];
    let per = rows_per_piece(w);
    let means = &level.means;
    rows.for_chunks(&mut up, per * w, &|piece, chunk| {
        for (k, row) in chunk.chunks_exact_mut(w).enumerate() {
            let i = piece * per + k;
            let m = &means[i * ext.cols..(i + 1) * ext.cols];
            for (v, &c) in row.iter_mut().zip(&cols) {
                *v = blend(m, c);
            }
        }
    });
    level.upsampled = up;
    level
}

/// Gaussian smoothing of the block's elevations with `sigma` cells (taps to 3 sigma),
/// clamped to the raster window, renormalised over valid cells; NaN at nodata cells.
pub fn gaussian(dem: &DemBlock, sigma: f64) -> Vec<f32> {
    let (w, h) = (dem.width(), dem.height());
    let z = dem.data();
    let ras = dem.raster();
    let (x0, x1) = (ras.col as isize, ras.col_end() as isize - 1);
    let (y0, y1) = (ras.row as isize, ras.row_end() as isize - 1);
    let r = (3.0 * sigma).ceil().max(1.0) as isize;
    let wts: Vec<f64> = (-r..=r)
        .map(|o| (-0.5 * (o as f64 / sigma).powi(2)).exp())
        .collect();
    let mut hn = vec![0.0f64; w * h];
    let mut hd = vec![0.0f64; w * h];
    for y in 0..h {
        let row = &z[y * w..(y + 1) * w];
        for x in 0..w as isize {
            let (mut n, mut d) = (0.0, 0.0);
            for (k, wt) in wts.iter().enumerate() {
                let v = row[(x + k as isize - r).clamp(x0, x1) as usize];
                if !v.is_nan() {
                    n += wt * v as f64;
                    d += wt;
                }
            }
            hn[y * w + x as usize] = n;
            hd[y * w + x as usize] = d;
        }
    }
    let mut out = vec![f32::NAN; w * h];
    for y in 0..h as isize {
        for x in 0..w {
            if z[y as usize * w + x].is_nan() {
                continue;
            }
            let (mut n, mut d) = (0.0, 0.0);
            for (k, wt) in wts.iter().enumerate() {
                let i = (y + k as isize - r).clamp(y0, y1) as usize * w + x;
                n += wt * hn[i];
                d += wt * hd[i];
            }
            out[y as usize * w + x] = (n / d) as f32;
        }
    }
    out
}

/// Overwrites every cell of `z` (a buffer of the block's size) outside the block's raster
/// window with the nearest cell inside it: the same edge replication the block's elevations
/// carry, so that a filtered level read in the padding equals the level at the clamped
/// position (the contract's edge rule), whichever way the kernel reads it.
pub fn replicate_padding(dem: &DemBlock, z: &mut [f32]) {
    let (w, h) = (dem.width(), dem.height());
    let ras = dem.raster();
    for y in 0..h {
        let sy = y.clamp(ras.row, ras.row_end() - 1);
        for x in 0..w {
            let sx = x.clamp(ras.col, ras.col_end() - 1);
            if (sx, sy) != (x, y) {
                z[y * w + x] = z[sy * w + sx];
            }
        }
    }
}

/// Side of the square tiles of [`TileMax`], in cells.
pub const TILE: usize = 16;

/// Maximum elevation of every `TILE x TILE` tile of a buffer (nodata ignored; -inf for an
/// all-nodata tile): a conservative bound on every sample any filtered level can produce.
#[derive(Debug, Clone)]
pub struct TileMax {
    cols: usize,
    rows: usize,
    max: Vec<f32>,
}

impl TileMax {
    /// Tile maxima of a `width x height` buffer.
    pub fn new(z: &[f32], width: usize, height: usize) -> Self {
        let cols = width.div_ceil(TILE);
        let rows = height.div_ceil(TILE);
        let mut max = vec![f32::NEG_INFINITY; cols * rows];
        for y in 0..height {
            let tr = y / TILE;
            for (x, &v) in z[y * width..(y + 1) * width].iter().enumerate() {
                let m = &mut max[tr * cols + x / TILE];
                if v > *m {
                    *m = v;
                }
            }
        }
        Self { cols, rows, max }
    }

    /// Maximum over the buffer rectangle `[x0, x1] x [y0, y1]` (inclusive, clamped to the
    /// buffer), rounded up to whole tiles.
    pub fn max_in(&self, x0: isize, x1: isize, y0: isize, y1: isize) -> f32 {
        let c0 = (x0.max(0) as usize / TILE).min(self.cols - 1);
        let c1 = (x1.max(0) as usize / TILE).min(self.cols - 1);
        let r0 = (y0.max(0) as usize / TILE).min(self.rows - 1);
        let r1 = (y1.max(0) as usize / TILE).min(self.rows - 1);
        let mut m = f32::NEG_INFINITY;
        for r in r0..=r1 {
            for v in &self.max[r * self.cols + c0..=r * self.cols + c1] {
                m = m.max(*v);
            }
        }
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Levels of these factors storing every row their buffer touches.
    fn whole_levels(factors: &[usize]) -> Vec<LevelSpec> {
        factors
            .iter()
            .map(|&factor| LevelSpec {
                factor,
                reach_rows: usize::MAX,
            })
            .collect()
    }

    #[test]
    fn coarse_levels_and_tile_max() {
        let z: Vec<f32> = (0..36).map(|v| v as f32).collect(); // 6 x 6
        let b = DemBlock::whole(&z, 6, 6, 4);
        let levels = coarse_levels(&b, b.data(), &whole_levels(&[4, 2]), &super::super::Serial);
        assert_eq!(levels.len(), 2);
        let l2 = &levels[1];
        assert_eq!(l2.factor, 2);
        // Coarse cell (0, 0) is the mean of raster cells 0, 1, 6, 7 (3.5), centred at x = 0.5;
        // column 0 lies between it and coarse column -1 (replicated column 0: mean 3).
        let (i, fy) = l2.row_of(0.5);
        assert_eq!(fy, 0.0);
        assert_eq!(l2.along_row(i as usize, 0), 3.0 + 0.75 * 0.5);
        // Beyond the top-left corner everything is cell (0, 0)'s replication.
        let (i, _) = l2.row_of(-10.0);
        assert_eq!(l2.along_row(i.max(0) as usize, -9), 0.0);
        // Factor 4: coarse cell (0, 0) (rows/cols 0..4) has mean 10.5, its left neighbour
        // (replicated column 0, rows 0..4) 9; column 1 lies 7/8 of the way between them.
        let l4 = &levels[0];
        let (i, fy) = l4.row_of(1.5);
        assert_eq!(fy, 0.0);
        assert_eq!(l4.along_row(i as usize, 1), 9.0 + 0.875 * 1.5);
        // The upsampled rows are along_row at every buffer column.
        for i in 0..l4.rows {
            for bx in 0..l4.width {
                let v = l4.upsampled[i * l4.width + bx];
                assert_eq!(v.to_bits(), l4.along_row(i, l4.gx0 + bx as isize).to_bits());
            }
        }
        let t = TileMax::new(&z, 6, 6);
        assert_eq!(t.max_in(0, 5, 0, 5), 35.0);
        let g = gaussian(&b, 1.0);
        let c = b.core();
        assert!((g[(c.row + 2) * b.width() + c.col + 2] - 14.0).abs() < 0.6);
    }

    #[test]
    fn levels_keep_only_the_rows_their_samples_reach() {
        let (w, h) = (40usize, 30usize);
        let z: Vec<f32> = (0..w * h)
            .map(|i| ((i % w) as f32 * 0.7).sin() * 10.0 + (i / w) as f32 * 0.3)
            .collect();
        let b = DemBlock::whole(&z, w, h, 40);
        let all = coarse_levels(
            &b,
            b.data(),
            &whole_levels(&[2, 4, 8]),
            &super::super::Serial,
        );
        let reach = [3usize, 7, 12];
        let specs: Vec<LevelSpec> = [2usize, 4, 8]
            .iter()
            .zip(reach)
            .map(|(&factor, reach_rows)| LevelSpec { factor, reach_rows })
            .collect();
        let near = coarse_levels(&b, b.data(), &specs, &super::super::Serial);
        for ((a, n), r) in all.iter().zip(&near).zip(reach) {
            assert_eq!(a.factor, n.factor);
            assert!(
                n.rows < a.rows,
                "factor {}: {} of {} rows",
                n.factor,
                n.rows,
                a.rows
            );
            assert_eq!(n.upsampled.len(), n.rows * n.width);
            // Every sample within reach of the core rows finds both its coarse rows stored,
            // with the same values as in the level that stores every row.
            let r = r as f64;
            let mut y = -r;
            while y <= h as f64 - 1.0 + r {
                let ((ia, fa), (i, f)) = (a.row_of(y), n.row_of(y));
                assert_eq!(fa, f);
                assert!(
                    i >= 0 && i + 1 < n.rows as isize,
                    "y {y}: row {i} of {}",
                    n.rows
                );
                for d in 0..2 {
                    for x in -45..w as isize + 45 {
                        let (va, v) = (
                            a.along_row((ia + d) as usize, x),
                            n.along_row((i + d) as usize, x),
                        );
                        assert_eq!(va.to_bits(), v.to_bits(), "({x}, {y})");
                    }
                    let bx = 45usize;
                    assert_eq!(
                        n.upsampled[(i + d) as usize * n.width + bx].to_bits(),
                        n.along_row((i + d) as usize, n.gx0 + bx as isize).to_bits()
                    );
                }
                y += 0.25;
            }
        }
    }

    #[test]
    fn coarse_levels_do_not_depend_on_the_block() {
        // The same coarse sample from a whole-raster block and from a block cut out of it.
        let (w, h) = (40usize, 30usize);
        let z: Vec<f32> = (0..w * h)
            .map(|i| ((i % w) as f32 * 0.7).sin() * 10.0 + (i / w) as f32)
            .collect();
        let whole = DemBlock::whole(&z, w, h, 8);
        let lw = coarse_levels(
            &whole,
            whole.data(),
            &whole_levels(&[4]),
            &super::super::Serial,
        );
        let block = crate::grid::Block {
            core: crate::grid::Window::new(16, 12, 8, 8),
            halo: 9,
        };
        let clip = super::super::clipped_window(&block, w, h);
        let part: Vec<f32> = (clip.row..clip.row_end())
            .flat_map(|r| z[r * w + clip.col..r * w + clip.col_end()].to_vec())
            .collect();
        let cut = DemBlock::from_raster_part(&block, w, h, &part);
        let lc = coarse_levels(&cut, cut.data(), &whole_levels(&[4]), &super::super::Serial);
        for y in 14..26 {
            for x in 14..26isize {
                let (iw, _) = lw[0].row_of(y as f64);
                let (ic, _) = lc[0].row_of(y as f64);
                assert_eq!(
                    lw[0].along_row(iw as usize, x).to_bits(),
                    lc[0].along_row(ic as usize, x).to_bits(),
                    "({x}, {y})"
                );
            }
        }
    }
}
