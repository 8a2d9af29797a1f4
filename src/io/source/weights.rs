//! The shard weights' estimate of a block's valid cells ([`DemSource::estimate_valid_cells`]):
//! a sample of the input that decodes few of its storage blocks (tiles or strips), since
//! every shard weighs every block of the plan.

use super::DemSource;
use crate::error::{Error, Result};
use crate::grid::Window;
use crate::io::gdal_message;

impl DemSource {
    /// Estimated number of valid (non-nodata) cells in `window`, from a nearest-neighbour
    /// sample of at most 16 x 16 cells. Used to weigh blocks when sharding; deterministic
    /// for a given file.
    ///
    /// With overviews GDAL reads the sample from them. Without, a sample spread evenly over
    /// the window would decode every storage block (tile or strip) under it: each shard
    /// weighs every block of the plan, so that would decode the whole input once per shard.
    /// The sample is taken instead from a few of the storage blocks the window spans
    /// (`sample_spans`), each read once, densely (a sixteenth or less of them where the
    /// window spans four or more along both axes).
    pub fn estimate_valid_cells(&self, window: Window) -> Result<u64> {
        let rb = self
            .dataset
            .rasterband(self.band)
            .map_err(|e| Error::Read {
                path: self.path.clone(),
                window,
                message: gdal_message(e),
            })?;
        let overviews = rb.overview_count().unwrap_or(0) > 0;
        let (bx, by) = rb.block_size();
        let (cols, rows) = match overviews {
            true => (
                vec![(window.col, window.width, window.width.min(16))],
                vec![(window.row, window.height, window.height.min(16))],
            ),
            false => (
                sample_spans(window.col, window.width, bx),
                sample_spans(window.row, window.height, by),
            ),
        };
        let (mut valid, mut samples) = (0u64, 0u64);
        let mut buf = Vec::new();
        for &(row, height, ky) in &rows {
            for &(col, width, kx) in &cols {
                let part = Window {
                    col,
                    row,
                    width,
                    height,
                };
                buf.resize(kx * ky, 0.0);
                self.read_resampled(part, (kx, ky), &mut buf)?;
                valid += buf.iter().filter(|v| !v.is_nan()).count() as u64;
                samples += buf.len() as u64;
            }
        }
        Ok(valid * window.cells() as u64 / samples.max(1))
    }

    /// [`DemSource::estimate_valid_cells`] of each of `windows`, on up to `threads` threads
    /// (each with a dataset of its own, [`DemSource::reopen`]), in order: the same values as
    /// one thread gives.
    pub fn estimate_valid_cells_of(&self, windows: &[Window], threads: usize) -> Result<Vec<u64>> {
        let chunk = windows.len().div_ceil(threads.max(1)).max(1);
        if windows.len() <= chunk {
            return windows
                .iter()
                .map(|&w| self.estimate_valid_cells(w))
                .collect();
        }
        let sources = windows
            .chunks(chunk)
            .skip(1)
            .map(|_| self.reopen())
            .collect::<Result<Vec<_>>>()?;
        std::thread::scope(|scope| {
            let mut chunks = windows.chunks(chunk);
            let first = chunks.next().unwrap_or(&[]);
            let mut others = Vec::new();
            for (part, src) in chunks.zip(sources) {
                let spawned = std::thread::Builder::new()
                    .name("ao-weights".into())
                    .spawn_scoped(scope, move || {
                        part.iter()
                            .map(|&w| src.estimate_valid_cells(w))
                            .collect::<Result<Vec<u64>>>()
                    });
                // Without the thread its windows are weighed here.
                others.push(spawned.map_err(|_| part));
            }
            let mut all = first
                .iter()
                .map(|&w| self.estimate_valid_cells(w))
                .collect::<Result<Vec<u64>>>();
            // Every thread is joined before any result is looked at.
            let joined: Vec<Result<Vec<u64>>> = others
                .into_iter()
                .map(|h| match h {
                    Ok(h) => h.join().unwrap_or_else(|_| {
                        Err(Error::Internal {
                            stage: "block weights",
                            message: "the thread panicked".into(),
                        })
                    }),
                    Err(part) => part.iter().map(|&w| self.estimate_valid_cells(w)).collect(),
                })
                .collect();
            if let Ok(all) = all.as_mut() {
                for part in joined {
                    all.extend(part?);
                }
            }
            all
        })
    }
}

/// Where [`DemSource::estimate_valid_cells`] samples the span `start..start + len` of one
/// axis whose storage blocks are `block` cells long: `(start, len, samples)` runs, each
/// inside one storage block, at most 16 samples in all. Of the `n` blocks the span
/// crosses, `n / 4` (1 to 16) spread evenly are sampled (one: the block at the span's
/// centre), each as densely as the total allows; a span inside one block (strips along
/// their rows) is sampled 16 times in it.
fn sample_spans(start: usize, len: usize, block: usize) -> Vec<(usize, usize, usize)> {
    const SAMPLES: usize = 16;
    let block = block.max(1);
    if len == 0 {
        return Vec::new();
    }
    let end = start + len;
    let (first, last) = (start / block, (end - 1) / block);
    let n = last - first + 1;
    let picked = (n / 4).clamp(1, SAMPLES);
    let per = SAMPLES / picked;
    (0..picked)
        .map(|i| {
            let b = match picked {
                1 => (start + len / 2) / block,
                _ => first + (2 * i + 1) * n / (2 * picked),
            };
            let (s, e) = ((b * block).max(start), ((b + 1) * block).min(end));
            (s, e - s, per.min(e - s))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn block_weights_sample_few_storage_blocks_each_once() {
        // (start, len, block): tiles of 256 under a 2048 block, of 512, of 16, strips of
        // one row, a span inside one tile, a span crossing 2 and 3 tiles, a raster edge.
        let cases = [
            (0, 2048, 256),
            (2048, 2048, 512),
            (100, 2048, 16),
            (4096, 2048, 1),
            (0, 2048, 10_000),
            (200, 300, 256),
            (500, 600, 256),
            (9_984, 16, 256),
        ];
        for (start, len, block) in cases {
            let spans = sample_spans(start, len, block);
            let n = (start + len - 1) / block - start / block + 1;
            assert_eq!(spans.len(), (n / 4).clamp(1, 16), "{start} {len} {block}");
            let samples: usize = spans.iter().map(|s| s.2).sum();
            assert!(
                samples <= 16 && samples >= spans.len(),
                "{start} {len} {block}"
            );
            let mut blocks = Vec::new();
            for &(s, l, k) in &spans {
                assert!(
                    s >= start && s + l <= start + len && l > 0,
                    "{s} {l} in {start}+{len}"
                );
                assert_eq!(s / block, (s + l - 1) / block, "one storage block: {s} {l}");
                assert!(k >= 1 && k <= l);
                blocks.push(s / block);
            }
            assert!(blocks.windows(2).all(|w| w[0] < w[1]), "{blocks:?}");
        }
        // Both axes of a 2048 block over 256 tiles: 2 x 2 of its 64 tiles, 8 x 8 samples each.
        assert_eq!(
            sample_spans(0, 2048, 256),
            vec![(512, 256, 8), (1536, 256, 8)]
        );
        assert_eq!(sample_spans(0, 2048, 4096), vec![(0, 2048, 16)]);
        assert!(sample_spans(0, 0, 256).is_empty());
        // One block sampled: the one at the span's centre, not a sliver at its end.
        assert_eq!(sample_spans(250, 10, 256), vec![(250, 6, 6)]);
    }
}
