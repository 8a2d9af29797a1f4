//! Tests of the AO fast path's loop orders: bands against single rows, both sides of the
//! pair-order threshold, and the flat factor's precision (all bit-exact or against `f64`).

use super::job::FlatConsts;
use super::strip::flat_factor;
use super::*;
use crate::kernel::simd::Scalar;
use crate::kernel::{FlatPlan, MAX_FLAT};

/// Bits of A for the core rows `rows` of a whole-raster block, computed `per` rows a call.
fn rows_in_calls(k: &AoKernel, dem: &DemBlock, cells: &[CellSize], per: usize) -> Vec<u32> {
    let w = dem.core().width;
    let h = dem.core().height;
    let prep = k.prepare(dem, cells);
    let mut out = vec![0.0f32; w * h];
    for (i, chunk) in out.chunks_mut(per * w).enumerate() {
        let r0 = i * per;
        k.run_prepared(dem, &prep, cells, r0..r0 + chunk.len() / w, chunk)
            .unwrap();
    }
    out.iter().map(|v| v.to_bits()).collect()
}

#[test]
fn bands_of_rows_give_the_bits_of_rows_taken_one_at_a_time() {
    // A band sweeps several rows per ray and chunk of steps; one row per call can only
    // sweep that row: every back-end, exact with and without the flat reduction (the
    // banded paths), a preset (single-row sweeps with early exit and coarse levels), radii
    // below and above one chunk of steps, and calls of 5 rows (bands cut short).
    let (w, h) = (61, 29);
    let z = crate::synth::mountains(w, h, 7);
    let cells = vec![CellSize { dx: 10.0, dy: 10.0 }; h];
    for backend in Backend::available() {
        for (radius, flat, fast) in [
            (12.0, 1.0, FastOptions::default()),
            (45.0, 3.0, FastOptions::default()),
            (45.0, 1.0, super::super::Quality::Fast.options()),
        ] {
            let params = AoParams {
                radius_cells: radius,
                flat,
                ..AoParams::default()
            };
            let k = AoKernel::with_fast(&params, 10.0, Orientation::default(), fast)
                .unwrap()
                .with_backend(backend);
            let halo = k.halo_for(cells.iter().copied()).min(w.max(h) + 2);
            let dem = DemBlock::whole(&z, w, h, halo);
            let whole = rows_in_calls(&k, &dem, &cells, h);
            let single = rows_in_calls(&k, &dem, &cells, 1);
            let odd = rows_in_calls(&k, &dem, &cells, 5);
            assert!(
                whole == single,
                "{backend:?} r{radius} flat {flat}: bands vs rows"
            );
            assert!(
                whole == odd,
                "{backend:?} r{radius} flat {flat}: bands of 5"
            );
        }
    }
}

#[test]
fn both_sides_of_the_pair_order_threshold_give_the_same_bits() {
    // The same kernel with every pair taken through all its rays at once and with the band
    // sweep, forced at each radius: every back-end, exact with and without the flat
    // reduction, a preset (early exit from 40 steps, coarse levels), rays shorter and
    // longer than one chunk of steps, blocks taken whole and in calls of 3 rows.
    let (w, h) = (67, 23);
    let z = crate::synth::mountains(w, h, 11);
    let cells = vec![CellSize { dx: 10.0, dy: 10.0 }; h];
    for backend in Backend::available() {
        for (radius, flat, fast) in [
            (5.0, 1.0, FastOptions::default()),
            (10.0, 3.0, FastOptions::default()),
            (20.0, 1.0, FastOptions::default()),
            (32.0, 1.0, FastOptions::default()),
            (33.0, 3.0, FastOptions::default()),
            (40.0, 1.0, FastOptions::default()),
            (45.0, 3.0, super::super::Quality::Fast.options()),
            (45.0, 1.0, super::super::Quality::Balanced.options()),
        ] {
            let params = AoParams {
                radius_cells: radius,
                flat,
                ..AoParams::default()
            };
            let k = AoKernel::with_fast(&params, 10.0, Orientation::default(), fast)
                .unwrap()
                .with_backend(backend);
            let halo = k.halo_for(cells.iter().copied()).min(w.max(h) + 2);
            let dem = DemBlock::whole(&z, w, h, halo);
            let pairs = k.clone().with_pair_order_max_steps(usize::MAX);
            let bands = k.clone().with_pair_order_max_steps(0);
            assert!(
                pairs.whole_rays() && !bands.whole_rays(),
                "orders not forced"
            );
            for per in [h, 3] {
                let a = rows_in_calls(&pairs, &dem, &cells, per);
                let b = rows_in_calls(&bands, &dem, &cells, per);
                assert!(
                    a == b,
                    "{backend:?} r{radius} flat {flat} calls of {per} rows: orders differ"
                );
                assert!(a.iter().any(|&v| f32::from_bits(v) < 1.0), "no occlusion");
                let default = rows_in_calls(&k, &dem, &cells, per);
                assert!(a == default, "{backend:?} r{radius}: default order differs");
            }
        }
    }
}

#[test]
fn flat_factor_keeps_its_precision_up_to_the_largest_flat() {
    // W / f against f = 1 + (a - 1)(1 - w) in f64 for the same f32 inputs, at every w of
    // the last 4096 f32 steps below 1 (where `a - (a - 1) w` cancels) and across [0, 1].
    for a in [2.0, 37.5, 1e4, MAX_FLAT] {
        let c = FlatConsts::from(FlatPlan {
            a,
            gmax: 1.0,
            dmax_m: 1.0,
        });
        let near_one = (0..4096u32).map(|k| 1.0 - k as f32 * f32::EPSILON / 2.0);
        let across = (0..=1000u32).map(|k| k as f32 / 1000.0);
        for w_in in near_one.chain(across) {
            let g2 = w_in * w_in;
            let weight = 0.75f32;
            let got = flat_factor::<Scalar>(g2, 0.0, c.a_minus_1, 1.0, weight);
            let w = (g2 + 0.0f32).sqrt().min(1.0) as f64;
            let want = weight as f64 / (1.0 + (a - 1.0) * (1.0 - w));
            let rel = (got as f64 - want).abs() / want;
            assert!(rel <= 1e-6, "a {a:e}, w {w}: {got:e} vs {want:e} ({rel:e})");
        }
        let at_one = flat_factor::<Scalar>(1.0, 0.0, c.a_minus_1, 1.0, 0.75);
        assert_eq!(
            at_one.to_bits(),
            0.75f32.to_bits(),
            "a {a:e}: f(1) is not 1"
        );
    }
}
