//! Tests of the overview pyramid and of [`LevelStep`]'s window reduction against it.

use super::*;

fn build(cfg: PyramidConfig, base: &[u8]) -> Vec<LevelTile<u8>> {
    let mut p = Pyramid::<u8>::new(cfg.clone()).unwrap();
    let mut tiles = Vec::new();
    for r in base.chunks_exact(cfg.width * cfg.bands) {
        p.push_row(r, &mut |t| {
            tiles.push(t);
            Ok::<(), Error>(())
        })
        .unwrap();
    }
    assert!(p.is_complete());
    tiles
}

#[test]
fn sizes_halve_down_until_one_tile() {
    assert_eq!(
        level_sizes(922, 1262, 512, true),
        vec![(922, 1262), (461, 631), (230, 315)]
    );
    assert_eq!(level_sizes(512, 512, 512, true), vec![(512, 512)]);
    assert_eq!(level_sizes(2000, 1, 256, true).last(), Some(&(250, 1)));
    assert_eq!(level_sizes(922, 1262, 512, false).len(), 1);
}

#[test]
fn average_skips_nodata_and_weights_odd_ratios() {
    // 514 x 2 base: level 1 is 257 x 1 (ratio 2): cells average their valid sources.
    let w = 514;
    let mut base = vec![0u8; w * 2];
    base[0] = 10; // (0,0) valid, others of cell 0 nodata -> 10
    base[2] = 1;
    base[3] = 2;
    base[w + 2] = 2;
    base[w + 3] = 2; // cell 1: (1 + 2 + 2 + 2) / 4 = 1.75 -> 2
    let cfg = PyramidConfig {
        width: w,
        height: 2,
        tile: 256,
        nodata: Some(0.0),
        ..Default::default()
    };
    let tiles = build(cfg, &base);
    let l1: Vec<_> = tiles.iter().filter(|t| t.level == 1).collect();
    assert_eq!(l1.len(), 2);
    assert_eq!(&l1[0].samples[..3], &[10, 2, 0]);
    // Padding past the level's edge is the nodata value.
    assert_eq!(l1[1].samples[1], 0);
}

#[test]
fn weights_of_a_non_integer_ratio_match_gdal() {
    // GDAL 3.6 RegenerateOverview AVERAGE of 1, 10, ..., 1e6 (7 cells) into 3:
    // 19, 3314.2856, 472857.16.
    let x = Axis::new(7, 3);
    let v = [1.0, 10.0, 100.0, 1e3, 1e4, 1e5, 1e6];
    let got: Vec<f64> = (0..3)
        .map(|i| {
            let (a, b) = x.span(i);
            let (t, w) = (a..b).fold((0.0, 0.0), |(t, w), s| {
                (t + v[s] * x.weight(i, s), w + x.weight(i, s))
            });
            t / w
        })
        .collect();
    assert!((got[0] - 19.0).abs() < 1e-6, "{got:?}");
    assert!((got[1] - 3314.2857).abs() < 1e-3, "{got:?}");
    assert!((got[2] - 472857.14).abs() < 1e-1, "{got:?}");
}

#[test]
fn rgba_colour_ignores_transparent_pixels() {
    let w = 514;
    let mut base = vec![0u8; w * 2 * 4];
    base[..4].copy_from_slice(&[100, 50, 20, 255]);
    base[4..8].copy_from_slice(&[9, 9, 9, 0]);
    let cfg = PyramidConfig {
        width: w,
        height: 2,
        tile: 256,
        bands: 4,
        ..Default::default()
    };
    let tiles = build(cfg, &base);
    let t = tiles.iter().find(|t| t.level == 1 && t.col == 0).unwrap();
    // Colour and alpha from the one opaque pixel, as GDAL's COG driver does.
    assert_eq!(&t.samples[..4], &[100, 50, 20, 255]);
}

#[test]
fn memory_stays_within_the_bound() {
    // Odd sizes at every level, so that ratios are not exactly 2 and spans reach 3 rows.
    for (w, h, emit_base) in [(3001, 2999, true), (1537, 1025, false)] {
        let cfg = PyramidConfig {
            width: w,
            height: h,
            tile: 256,
            nodata: Some(0.0),
            emit_base,
            ..Default::default()
        };
        let mut p = Pyramid::<u8>::new(cfg).unwrap();
        let bound = p.memory_bound_bytes();
        let per_row = if emit_base { 2 * 256 + 10 } else { 256 + 10 };
        assert!(bound <= w * per_row, "{bound}");
        let row: Vec<u8> = (0..w).map(|i| (i % 200) as u8).collect();
        let mut most = 0;
        for _ in 0..h {
            p.push_row(&row, &mut |_| Ok::<(), Error>(())).unwrap();
            most = most.max(p.held_bytes());
        }
        assert!(most <= bound, "held {most} > bound {bound}");
    }
}

#[test]
fn nearest_takes_a_source_cell() {
    // Base cell values encode their position: every overview cell must be one of them,
    // the one under its centre, cascaded.
    let (w, h) = (1030, 600);
    let base: Vec<u16> = (0..w * h).map(|i| (i % 65521) as u16).collect();
    let cfg = PyramidConfig {
        width: w,
        height: h,
        tile: 256,
        resampling: Resampling::Nearest,
        ..Default::default()
    };
    let mut p = Pyramid::<u16>::new(cfg).unwrap();
    let mut level1 = Vec::new();
    for r in base.chunks_exact(w) {
        p.push_row(r, &mut |t| {
            if t.level == 1 {
                level1.push(t);
            }
            Ok::<(), Error>(())
        })
        .unwrap();
    }
    // Level 1 is 515 x 300 (ratio 2): cell (x, y) is base (2x + 1, 2y + 1).
    let t = level1.iter().find(|t| (t.col, t.row) == (1, 1)).unwrap();
    let (x, y) = (256 + 7, 256 + 3);
    assert_eq!(t.samples[3 * 256 + 7], base[(2 * y + 1) * w + 2 * x + 1]);
}

#[test]
fn every_tile_of_every_level_comes_once() {
    let (w, h) = (1300, 700);
    let base: Vec<u8> = (0..w * h).map(|i| (i % 251) as u8 + 1).collect();
    let cfg = PyramidConfig {
        width: w,
        height: h,
        tile: 256,
        emit_base: true,
        ..Default::default()
    };
    let sizes = level_sizes(w, h, 256, true);
    let tiles = build(cfg, &base);
    let mut seen = std::collections::HashSet::new();
    for t in &tiles {
        assert!(seen.insert((t.level, t.col, t.row)));
    }
    let want: usize = sizes
        .iter()
        .map(|&(a, b)| a.div_ceil(256) * b.div_ceil(256))
        .sum();
    assert_eq!(tiles.len(), want);
    // Base tiles carry the base.
    let t = tiles
        .iter()
        .find(|t| (t.level, t.col, t.row) == (0, 1, 2))
        .unwrap();
    assert_eq!(t.samples[3 * 256 + 5], base[(512 + 3) * w + 256 + 5]);
}

/// Every level as a whole image, from the pyramid's tiles.
fn levels_of<T: Sample>(cfg: &PyramidConfig, tiles: &[LevelTile<T>]) -> Vec<Vec<T>> {
    let sizes = level_sizes(cfg.width, cfg.height, cfg.tile, cfg.overviews);
    let (t, nb) = (cfg.tile, cfg.bands);
    let mut out: Vec<Vec<T>> = sizes
        .iter()
        .map(|&(w, h)| Vec::with_capacity(w * h * nb))
        .collect();
    for (k, &(w, h)) in sizes.iter().enumerate() {
        let mut img = vec![None; w * h * nb];
        for tile in tiles.iter().filter(|x| x.level == k) {
            for y in 0..t.min(h.saturating_sub(tile.row * t)) {
                for x in 0..t.min(w.saturating_sub(tile.col * t)) {
                    for b in 0..nb {
                        let (gx, gy) = (tile.col * t + x, tile.row * t + y);
                        img[(gy * w + gx) * nb + b] = Some(tile.samples[(y * t + x) * nb + b]);
                    }
                }
            }
        }
        out[k] = img.into_iter().map(|v| v.expect("every cell")).collect();
    }
    out
}

#[test]
fn windows_reduce_to_the_pyramids_cells() {
    // Odd sizes (ratios just above 2, spans of 3 cells), nodata, both resamplings, RGBA:
    // any window computed from the level below equals the pyramid's rows, bit for bit.
    for (w, h, bands, resampling) in [
        (1283, 1031, 1, Resampling::Average),
        (1283, 1031, 1, Resampling::Nearest),
        (1024, 768, 4, Resampling::Average),
        (777, 1301, 4, Resampling::Average),
    ] {
        let cfg = PyramidConfig {
            width: w,
            height: h,
            tile: 256,
            bands,
            nodata: (bands == 1).then_some(0.0),
            resampling,
            emit_base: true,
            ..Default::default()
        };
        let base: Vec<u8> = (0..w * h * bands)
            .map(|i| {
                let v = (i * 7919 + i / 13) % 257;
                if v > 240 {
                    0
                } else {
                    v as u8
                }
            })
            .collect();
        let levels = levels_of(&cfg, &build(cfg.clone(), &base));
        assert_eq!(levels[0], base);
        let sizes = level_sizes(w, h, 256, true);
        let steps = LevelStep::all(&sizes, resampling);
        let nodata = cfg.nodata.map(|v| v as u8);
        for (k, step) in steps.iter().enumerate() {
            let (dw, dh) = step.size();
            let (sw, _) = sizes[k];
            for dst in [
                Window::new(0, 0, dw, dh),
                Window::new(0, 0, 256.min(dw), 256.min(dh)),
                Window::new(dw / 3, dh / 2, dw - dw / 3, dh - dh / 2),
                Window::new(dw - 1, dh - 1, 1, 1),
                Window::new(5, 7, 1, dh - 7),
            ] {
                let src_win = step.source_window(dst);
                let mut src = Vec::with_capacity(src_win.cells() * bands);
                for r in src_win.row..src_win.row_end() {
                    let a = (r * sw + src_win.col) * bands;
                    src.extend_from_slice(&levels[k][a..a + src_win.width * bands]);
                }
                let got = step
                    .reduce_window(dst, &src, src_win, bands, nodata, 0)
                    .unwrap();
                for y in 0..dst.height {
                    let a = ((dst.row + y) * dw + dst.col) * bands;
                    assert_eq!(
                        &got[y * dst.width * bands..(y + 1) * dst.width * bands],
                        &levels[k + 1][a..a + dst.width * bands],
                        "{w}x{h} bands {bands} {resampling:?} level {} window {dst} row {y}",
                        k + 1
                    );
                }
                // A source window that misses a row or column it reads is refused.
                if src_win.height > 1 {
                    let short =
                        Window::new(src_win.col, src_win.row, src_win.width, src_win.height - 1);
                    let n = short.cells() * bands;
                    assert!(step
                        .reduce_window(dst, &src[..n], short, bands, nodata, 0)
                        .is_err());
                }
            }
        }
    }
}

/// `n` u16 samples up to the type's top (sums past 2^16), with 0 and 65535 among them.
fn u16_extremes(n: usize) -> Vec<u16> {
    (0..n)
        .map(|i| [0, 1, 65535, 65534, 40000, 7][(i * 7 + i / 5) % 6])
        .collect()
}

/// `n` f32 samples of both signs, every seventh NaN.
fn f32_with_nan(n: usize) -> Vec<f32> {
    (0..n)
        .map(|i| {
            if i % 7 == 0 {
                f32::NAN
            } else {
                (i as f32 * 0.271).sin() * 1e3 + 1e-3
            }
        })
        .collect()
}

#[test]
fn halving_without_weights_is_the_weighted_average_bit_for_bit() {
    // The weightless paths against the weighted one on the same halving step: u8 with and
    // without nodata, u16 near its top, f32 with NaN and fractions, RGBA with transparent
    // pixels.
    fn both<T: Sample + std::fmt::Debug>(
        src: &[T],
        (w, h): (usize, usize),
        nb: usize,
        nodata: Option<T>,
        fill: T,
    ) {
        let fast = LevelStep::new((w, h), (w / 2, h / 2), Resampling::Average);
        assert!(fast.halves());
        let slow = LevelStep {
            halves: false,
            ..fast.clone()
        };
        let all = Window::new(0, 0, w, h);
        for dst in [
            Window::new(0, 0, w / 2, h / 2),
            Window::new(3, 1, w / 2 - 5, h / 2 - 2),
        ] {
            let a = fast.reduce_window(dst, src, all, nb, nodata, fill).unwrap();
            let b = slow.reduce_window(dst, src, all, nb, nodata, fill).unwrap();
            let same = a
                .iter()
                .zip(&b)
                .all(|(x, y)| x == y || (x.to_f64().is_nan() && y.to_f64().is_nan()));
            assert!(same && a.len() == b.len(), "{dst}");
        }
    }
    let (w, h) = (64, 48);
    let u: Vec<u8> = (0..w * h).map(|i| ((i * 37) % 11) as u8 * 23).collect();
    both(&u, (w, h), 1, Some(0u8), 0);
    both(&u, (w, h), 1, None, 0);
    // u16 up to its top (sums past 2^16), nodata 0 and another nodata value.
    let u16s = u16_extremes(w * h);
    both(&u16s, (w, h), 1, Some(0u16), 0);
    both(&u16s, (w, h), 1, Some(65535u16), 65535);
    let f = f32_with_nan(w * h);
    both(&f, (w, h), 1, Some(f32::NAN), f32::NAN);
    let rgba: Vec<u8> = (0..w * h * 4)
        .map(|i| {
            if i % 4 == 3 {
                if (i / 4) % 3 == 0 {
                    0
                } else {
                    255
                }
            } else {
                (i * 13 % 256) as u8
            }
        })
        .collect();
    both(&rgba, (w, h), 4, None, 0);
}

#[test]
fn means_round_half_up_and_clamp() {
    let reference = |m: f64| (m + 0.5).floor().clamp(0.0, 255.0) as u8;
    for m in [
        -3.0,
        -1.0,
        -0.75,
        -0.5,
        -0.25,
        0.0,
        0.25,
        0.4999,
        0.5,
        1.5,
        2.5,
        127.49,
        254.5,
        254.499,
        255.0,
        255.7,
        300.0,
        1e300,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NAN,
    ] {
        assert_eq!(u8::from_mean(m), reference(m), "{m}");
    }
    for i in 0..=(4 * 65536) {
        let m = i as f64 / 4.0 - 1.0;
        let r = (m + 0.5).floor().clamp(0.0, 65535.0) as u16;
        assert_eq!(u16::from_mean(m), r, "{m}");
    }
}

#[test]
fn one_band_weighted_averages_are_the_definitions_bit_for_bit() {
    // The one-band loop of an odd ratio (fractional weights) against the definition in the
    // order the several-band loop sums: row by row of the span, column by column, each valid
    // sample times `wx * wy`. u8 with nodata, u16 with another nodata value, f32 with NaN.
    fn check<T: Sample + std::fmt::Debug>(src: &[T], (w, h): (usize, usize), nodata: Option<T>) {
        let step = LevelStep::new((w, h), (w / 2, h / 2), Resampling::Average);
        assert!(!step.halves());
        let fill = nodata.unwrap_or(T::from_mean(0.0));
        let dst = Window::new(0, 0, w / 2, h / 2);
        let got = step
            .reduce_window(dst, src, Window::new(0, 0, w, h), 1, nodata, fill)
            .unwrap();
        for j in 0..h / 2 {
            for i in 0..w / 2 {
                let (start, end) = step.row_span(j);
                let (c0, wx) = &step.cols[i];
                let (mut tot, mut wt) = (0f64, 0f64);
                for s in start..end {
                    let wy = step.rows.weight(j, s);
                    for (k, &wk) in wx.iter().enumerate() {
                        let v = src[s * w + c0 + k];
                        if nodata.is_none_or(|n| !v.is_nodata(n)) {
                            tot += v.to_f64() * (wk * wy);
                            wt += wk * wy;
                        }
                    }
                }
                let want = if wt > 0.0 {
                    T::from_mean(tot / wt)
                } else {
                    fill
                };
                let g = got[j * (w / 2) + i];
                assert!(
                    g == want || (g.to_f64().is_nan() && want.to_f64().is_nan()),
                    "cell {i},{j}: {g:?} against {want:?}"
                );
            }
        }
    }
    let (w, h) = (67, 51);
    let u: Vec<u8> = (0..w * h).map(|i| ((i * 37) % 11) as u8 * 23).collect();
    check(&u, (w, h), Some(0u8));
    check(&u, (w, h), None);
    let u16s = u16_extremes(w * h);
    check(&u16s, (w, h), Some(65535u16));
    let f = f32_with_nan(w * h);
    check(&f, (w, h), Some(f32::NAN));
}
