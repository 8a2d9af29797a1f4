//! Numerical stability at the extremes, for the exact path and every fast preset: huge
//! elevations on tiny cells, cliffs, spikes, degenerate raster shapes, constant and all-nodata
//! rasters, non-finite and sentinel values, extreme latitudes and z-factors.

mod common;

use std::path::Path;
use std::process::Command;

use common::{ao_square, compare, reference_of};
use gdal::raster::{Buffer, RasterCreationOptions};
use gdal::DriverManager;
use terrain_ao::grid::Orientation;
use terrain_ao::kernel::{AoKernel, AoParams, Falloff, Quality, MAX_FLAT};
use terrain_ao::Error;

const PRESETS: [Quality; 5] = [
    Quality::Exact,
    Quality::High,
    Quality::Balanced,
    Quality::Fast,
    Quality::Draft,
];

fn run(z: &[f32], w: usize, h: usize, cell: f64, p: &AoParams, q: Quality) -> Vec<f32> {
    let mut fast = q.options();
    fast.interleave = fast.interleave.min(p.rays);
    // The faster presets run with anti-aliasing too, so every path meets the extremes.
    if matches!(q, Quality::Fast | Quality::Draft) {
        fast.antialias = 2;
    }
    let k = AoKernel::with_fast(p, cell, Orientation::default(), fast).unwrap();
    ao_square(&k, z, w, h, cell)
}

/// The shared DEMs `a` and `b`, or `None` when either is absent ([`common::shared_dem`]).
fn shared_pair(a: &str, b: &str) -> Option<(std::path::PathBuf, std::path::PathBuf)> {
    Some((common::shared_dem(a)?, common::shared_dem(b)?))
}

/// The exact path is within the contract's bounds of the reference (max 5e-4, mean 5e-5) on
/// `z` (square cells of `cell` metres), and every preset's output is sane.
fn exact_matches_reference_and_presets_are_sane(
    z: &[f32],
    w: usize,
    h: usize,
    cell: f64,
    p: &AoParams,
) {
    let r = reference_of(z, w, h, cell, p);
    let a = run(z, w, h, cell, p, Quality::Exact);
    let (max, mean) = compare(&a, &r);
    assert!(
        max <= 5e-4 && mean <= 5e-5,
        "{p:?}: max {max:e} mean {mean:e}"
    );
    for q in PRESETS {
        assert_sane(&run(z, w, h, cell, p, q), z, &format!("{q:?} {p:?}"));
    }
}

/// Every valid output is a finite value in [0, 1]; NaN exactly where `z` is NaN.
fn assert_sane(a: &[f32], z: &[f32], what: &str) {
    for (i, (v, e)) in a.iter().zip(z).enumerate() {
        if e.is_nan() {
            assert!(v.is_nan(), "{what}: cell {i} should be nodata");
        } else {
            assert!(
                v.is_finite() && (0.0..=1.0).contains(v),
                "{what}: cell {i} = {v}"
            );
        }
    }
}

fn bumpy(w: usize, h: usize, base: f32, relief: f32) -> Vec<f32> {
    (0..w * h)
        .map(|i| {
            let (c, r) = ((i % w) as f32, (i / w) as f32);
            base + relief * ((c * 0.37).sin() * (r * 0.23).cos() + 0.3 * ((c + r) * 0.11).sin())
        })
        .collect()
}

#[test]
fn everest_on_decimetre_cells_keeps_the_relief() {
    // 0.1 m cells, 2 m of relief at 8,850 m, given to the kernel as absolute f32 elevations:
    // the f32 kernel must agree with the f64 reference on the same input (interpolating
    // absolute elevations would lose half a millimetre per sample, 0.5 % of a cell).
    let (w, h) = (90, 80);
    for p in [
        AoParams {
            radius_cells: 12.0,
            ..AoParams::default()
        },
        AoParams {
            radius_cells: 7.0,
            step_cells: 0.7,
            flat: 3.0,
            ..AoParams::default()
        },
    ] {
        let high: Vec<f32> = bumpy(w, h, 0.0, 2.0).iter().map(|v| v + 8850.0).collect();
        let (max, mean) = compare(
            &run(&high, w, h, 0.1, &p, Quality::Exact),
            &reference_of(&high, w, h, 0.1, &p),
        );
        assert!(
            max <= 5e-4 && mean <= 5e-5,
            "8850 m on 0.1 m cells: max {max:e} mean {mean:e}"
        );
    }
}

fn write_f64_tif(path: &Path, z: &[f64], w: usize, h: usize, cell: f64) {
    let drv = DriverManager::get_driver_by_name("GTiff").unwrap();
    let mut ds = drv
        .create_with_band_type_with_options::<f64, _>(path, w, h, 1, &RasterCreationOptions::new())
        .unwrap();
    ds.set_geo_transform(&[500_000.0, cell, 0.0, 5_000_000.0, 0.0, -cell])
        .unwrap();
    ds.set_spatial_ref(&gdal::spatial_ref::SpatialRef::from_epsg(32631).unwrap())
        .unwrap();
    let mut b = ds.rasterband(1).unwrap();
    b.write((0, 0), (w, h), &mut Buffer::new((w, h), z.to_vec()))
        .unwrap();
}

fn ao_cli(input: &Path, out: &Path, extra: &[&str]) {
    let o = Command::new(env!("CARGO_BIN_EXE_terrain-ao"))
        .arg("ao")
        .arg(input)
        .arg(out)
        .args(["--output-type", "f32", "--quiet"])
        .args(extra)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn a_1e5_m_offset_in_a_float64_dem_loses_nothing() {
    // f32 alone would quantise 100,000 m to 7.8 mm steps, i.e. 8 % of a 0.1 m cell.
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (70, 60);
    let relief: Vec<f64> = bumpy(w, h, 0.0, 1.5).iter().map(|&v| v as f64).collect();
    let shifted: Vec<f64> = relief.iter().map(|v| v + 1.0e5 + 8850.0).collect();
    let (a, b) = (dir.path().join("a.tif"), dir.path().join("b.tif"));
    write_f64_tif(&a, &relief, w, h, 0.1);
    write_f64_tif(&b, &shifted, w, h, 0.1);
    for quality in ["exact", "fast"] {
        let (oa, ob) = (dir.path().join("oa.tif"), dir.path().join("ob.tif"));
        ao_cli(&a, &oa, &["--radius", "10", "--quality", quality]);
        ao_cli(&b, &ob, &["--radius", "10", "--quality", quality]);
        let (ra, rb) = (common::read_band_f32(&oa), common::read_band_f32(&ob));
        let worst = ra
            .iter()
            .zip(&rb)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(worst <= 5e-4, "{quality}: offset changes A by {worst}");
    }
}

#[test]
fn cliffs_spikes_and_pits_match_the_reference() {
    let (w, h) = (60, 50);
    let mut z = bumpy(w, h, 500.0, 3.0);
    for r in 0..h {
        for c in 30..w {
            z[r * w + c] += 1000.0; // a 1-cell vertical cliff of 1,000 m
        }
    }
    z[10 * w + 10] += 400.0; // spike
    z[40 * w + 12] -= 300.0; // pit
    for p in [
        AoParams {
            radius_cells: 8.0,
            ..AoParams::default()
        },
        // Radius 1 with step 1: only without the falloff does its one sample weigh anything.
        AoParams {
            radius_cells: 1.0,
            falloff: Falloff::None,
            ..AoParams::default()
        },
        AoParams {
            radius_cells: 200.0,
            step_cells: 2.0,
            ..AoParams::default()
        }, // > raster
        AoParams {
            radius_cells: 6.0,
            flat: 4.0,
            aperture_deg: 90.0,
            ..AoParams::default()
        },
    ] {
        exact_matches_reference_and_presets_are_sane(&z, w, h, 2.0, &p);
    }
}

#[test]
fn degenerate_shapes() {
    let p = AoParams {
        radius_cells: 5.0,
        rays: 8,
        ..AoParams::default()
    };
    for (w, h) in [(1, 1), (1, 17), (17, 1), (2, 2), (3, 40)] {
        let z = bumpy(w, h, 100.0, 20.0);
        let r = reference_of(&z, w, h, 5.0, &p);
        let a = run(&z, w, h, 5.0, &p, Quality::Exact);
        let (max, _) = compare(&a, &r);
        assert!(max <= 5e-4, "{w}x{h}: {max:e}");
        for q in PRESETS {
            assert_sane(&run(&z, w, h, 5.0, &p, q), &z, &format!("{q:?} {w}x{h}"));
        }
    }
}

#[test]
fn constant_rasters_are_exactly_one_and_all_nodata_stays_nodata() {
    let (w, h) = (40, 30);
    let p = AoParams {
        radius_cells: 9.0,
        flat: 2.0,
        ..AoParams::default()
    };
    for q in PRESETS {
        for v in [0.0f32, -0.0, 1.0, -431.5, 8848.86] {
            let a = run(&vec![v; w * h], w, h, 1.0, &p, q);
            assert!(
                a.iter().all(|x| x.to_bits() == 1.0f32.to_bits()),
                "{q:?} constant {v}: not exactly +1.0"
            );
        }
        let a = run(&vec![f32::NAN; w * h], w, h, 1.0, &p, q);
        assert!(a.iter().all(|x| x.is_nan()), "{q:?} all-nodata");
    }
}

#[test]
fn non_finite_and_sentinel_elevations_are_nodata() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (40, 30);
    let mut z: Vec<f64> = bumpy(w, h, 200.0, 10.0).iter().map(|&v| v as f64).collect();
    let holes = [(5, 5), (20, 12), (39, 29), (0, 0)];
    let sentinels = [f64::INFINITY, f64::NEG_INFINITY, -3.4028235e38, 1e30];
    for ((c, r), v) in holes.iter().zip(sentinels) {
        z[r * w + c] = v;
    }
    let input = dir.path().join("s.tif");
    write_f64_tif(&input, &z, w, h, 10.0);
    let out = dir.path().join("o.tif");
    ao_cli(&input, &out, &["--radius", "6"]);
    let a = common::read_band_f32(&out);
    for (i, v) in a.iter().enumerate() {
        let hole = holes.iter().any(|&(c, r)| r * w + c == i);
        assert_eq!(v.is_nan(), hole, "cell {i}: {v}");
        assert!(v.is_nan() || (0.0..=1.0).contains(v));
    }
}

#[test]
fn zfactor_zero_is_one_and_huge_zfactors_saturate_without_nan() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (50, 40);
    let z: Vec<f64> = bumpy(w, h, 300.0, 40.0).iter().map(|&v| v as f64).collect();
    let input = dir.path().join("z.tif");
    write_f64_tif(&input, &z, w, h, 10.0);
    let out = dir.path().join("o.tif");
    ao_cli(&input, &out, &["--zfactor", "0"]);
    assert!(common::read_band_f32(&out).iter().all(|v| *v == 1.0));
    ao_cli(&input, &out, &["--zfactor", "1000000", "--radius", "8"]);
    let a = common::read_band_f32(&out);
    assert!(a.iter().all(|v| v.is_finite() && (0.0..=1.0).contains(v)));
    assert!(
        a.iter().any(|v| *v < 0.6),
        "a huge z-factor should darken the valleys"
    );
    let o = Command::new(env!("CARGO_BIN_EXE_terrain-ao"))
        .args(["ao"])
        .arg(&input)
        .arg(&out)
        .args(["--zfactor", "1e9"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--zfactor"));
}

#[test]
fn a_float64_dem_far_beyond_1e7_m_keeps_its_relief() {
    // Every elevation near 1e9 m, undeclared sentinels beyond the magnitude bound at both ends
    // of the range: the origin must come from the valid data, and the sentinels stay nodata.
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (70, 60);
    let relief: Vec<f64> = bumpy(w, h, 0.0, 40.0).iter().map(|&v| v as f64).collect();
    let holes = [(5, 5), (33, 20), (69, 59)];
    let sentinels = [-3.4028235e38, 1e16, f64::INFINITY];
    let with_holes = |base: f64| {
        let mut z: Vec<f64> = relief.iter().map(|v| v + base).collect();
        for ((c, r), v) in holes.iter().zip(sentinels) {
            z[r * w + c] = v;
        }
        z
    };
    let (a, b) = (dir.path().join("a.tif"), dir.path().join("b.tif"));
    write_f64_tif(&a, &with_holes(0.0), w, h, 10.0);
    write_f64_tif(&b, &with_holes(1e9), w, h, 10.0);
    for quality in ["exact", "fast"] {
        let (oa, ob) = (dir.path().join("oa.tif"), dir.path().join("ob.tif"));
        ao_cli(&a, &oa, &["--radius", "10", "--quality", quality]);
        ao_cli(&b, &ob, &["--radius", "10", "--quality", quality]);
        let (ra, rb) = (common::read_band_f32(&oa), common::read_band_f32(&ob));
        for (i, (x, y)) in ra.iter().zip(&rb).enumerate() {
            let hole = holes.iter().any(|&(c, r)| r * w + c == i);
            assert_eq!(x.is_nan(), hole, "{quality} +0: cell {i} = {x}");
            assert_eq!(y.is_nan(), hole, "{quality} +1e9: cell {i} = {y}");
        }
        let worst = ra
            .iter()
            .zip(&rb)
            .filter(|(x, _)| !x.is_nan())
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(worst <= 5e-4, "{quality}: +1e9 m changes A by {worst}");
        assert!(
            ra.iter().any(|v| *v < 0.9),
            "{quality}: the relief should occlude"
        );
    }
}

#[test]
fn flat_at_its_bound_matches_the_reference_and_beyond_is_refused() {
    let (w, h) = (60, 50);
    let z = bumpy(w, h, 500.0, 30.0);
    for p in [
        AoParams {
            radius_cells: 10.0,
            flat: MAX_FLAT,
            ..AoParams::default()
        },
        AoParams {
            radius_cells: 8.0,
            step_cells: 0.7,
            rays: 9,
            flat: MAX_FLAT,
            flat_gradient: Some(0.05),
            flat_distance_cells: Some(3.0),
            ..AoParams::default()
        },
    ] {
        exact_matches_reference_and_presets_are_sane(&z, w, h, 5.0, &p);
    }
    for flat in [MAX_FLAT.next_up(), 16_777_216.0, 1e9, 3.5e38, f64::MAX] {
        let p = AoParams {
            flat,
            ..AoParams::default()
        };
        match p.validate() {
            Err(Error::InvalidParameter { name: "flat", .. }) => {}
            other => panic!("--flat {flat:e}: expected a refusal, got {other:?}"),
        }
    }
}

#[test]
fn azimuths_are_reduced_modulo_360_before_use() {
    // 1e20 is exactly 280 modulo 360 in f64; -45 is 315.
    assert_eq!(1e20f64.rem_euclid(360.0), 280.0);
    let (w, h) = (50, 40);
    let z = bumpy(w, h, 300.0, 25.0);
    for (big, residue) in [(1e20, 280.0), (-45.0, 315.0), (-1e20, 80.0), (1080.5, 0.5)] {
        for aperture_deg in [360.0, 135.0] {
            let p = |azimuth_deg| AoParams {
                radius_cells: 8.0,
                rays: 12,
                aperture_deg,
                azimuth_deg,
                flat: 2.0,
                ..AoParams::default()
            };
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            for q in [Quality::Exact, Quality::Fast] {
                assert_eq!(
                    bits(&run(&z, w, h, 3.0, &p(big), q)),
                    bits(&run(&z, w, h, 3.0, &p(residue), q)),
                    "{q:?} azimuth {big:e} vs {residue} (aperture {aperture_deg})"
                );
            }
            let (rb, rr) = (
                reference_of(&z, w, h, 3.0, &p(big)),
                reference_of(&z, w, h, 3.0, &p(residue)),
            );
            assert!(
                rb.iter().zip(&rr).all(|(x, y)| x.to_bits() == y.to_bits()),
                "reference azimuth {big:e} vs {residue} (aperture {aperture_deg})"
            );
        }
    }
}

/// A geographic DEM of `n x n` cells of `deg` degrees whose north edge is at `lat_top`.
fn geographic(path: &Path, n: usize, deg: f64, lat_top: f64, z: &[f64]) {
    let drv = DriverManager::get_driver_by_name("GTiff").unwrap();
    let mut ds = drv
        .create_with_band_type_with_options::<f64, _>(path, n, n, 1, &RasterCreationOptions::new())
        .unwrap();
    ds.set_geo_transform(&[10.0, deg, 0.0, lat_top, 0.0, -deg])
        .unwrap();
    ds.set_spatial_ref(&gdal::spatial_ref::SpatialRef::from_epsg(4326).unwrap())
        .unwrap();
    let mut b = ds.rasterband(1).unwrap();
    b.write((0, 0), (n, n), &mut Buffer::new((n, n), z.to_vec()))
        .unwrap();
}

#[test]
fn extreme_latitudes_stay_finite() {
    let dir = tempfile::tempdir().unwrap();
    let n = 48;
    let z: Vec<f64> = bumpy(n, n, 50.0, 30.0).iter().map(|&v| v as f64).collect();
    for lat in [0.02, 60.0, 85.0, 89.9, 90.0] {
        let input = dir.path().join(format!("g{lat}.tif"));
        geographic(&input, n, 0.0005, lat, &z);
        let out = dir.path().join(format!("o{lat}.tif"));
        for q in ["exact", "draft"] {
            ao_cli(&input, &out, &["--radius", "6", "--quality", q]);
            let a = common::read_band_f32(&out);
            assert!(
                a.iter().all(|v| v.is_finite() && (0.0..=1.0).contains(v)),
                "latitude {lat} {q}"
            );
        }
    }
}

fn gdal_cmd(args: &[&str]) {
    let o = Command::new(args[0]).args(&args[1..]).output().unwrap();
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// Mean and 95th percentile of |a - b| over cells valid in both.
fn diff_stats(a: &[f32], b: &[f32]) -> (f64, f64) {
    let mut d: Vec<f64> = a
        .iter()
        .zip(b)
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .map(|(x, y)| (x - y).abs() as f64)
        .collect();
    d.sort_by(f64::total_cmp);
    let mean = d.iter().sum::<f64>() / d.len().max(1) as f64;
    (mean, d[(d.len() as f64 * 0.95) as usize])
}

#[test]
fn geographic_and_projected_dems_of_the_same_terrain_agree() {
    // N44E005.hgt (3" geographic, 44.5 N) and CNES's UTM 31N resampling of it at 90 m: AO at
    // the same ground radius (1800 m), the geographic result warped onto the UTM grid.
    let Some((geo, utm)) = shared_pair("N44E005.hgt", "ventoux_srtm_utm31_90m.tif") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n);
    ao_cli(&utm, &d("utm.tif"), &["--radius", "20"]);
    ao_cli(&geo, &d("geo.tif"), &["--radius", "19.44"]); // dy = 92.6 m at 44.5 N
    let ds = gdal::Dataset::open(d("utm.tif")).unwrap();
    let gt = ds.geo_transform().unwrap();
    let (w, h) = ds.raster_size();
    let te = [
        gt[0],
        gt[3] + h as f64 * gt[5],
        gt[0] + w as f64 * gt[1],
        gt[3],
    ]
    .map(|v| v.to_string());
    let warp = |src: &Path, dst: &Path| {
        let (s, t) = (
            src.to_string_lossy().into_owned(),
            dst.to_string_lossy().into_owned(),
        );
        gdal_cmd(&[
            "gdalwarp",
            "-q",
            "-overwrite",
            "-t_srs",
            "EPSG:32631",
            "-te",
            &te[0],
            &te[1],
            &te[2],
            &te[3],
            "-tr",
            "90",
            "90",
            "-r",
            "bilinear",
            "-dstnodata",
            "nan",
            &s,
            &t,
        ]);
    };
    warp(&d("geo.tif"), &d("geo_on_utm.tif"));
    let reference = common::read_band_f32(&d("utm.tif"));
    let (mean, p95) = diff_stats(&common::read_band_f32(&d("geo_on_utm.tif")), &reference);
    eprintln!("geographic vs projected: mean |dA| {mean:.4}, p95 {p95:.4}");
    assert!(mean < 0.008 && p95 < 0.022, "mean {mean} p95 {p95}");
    // Control: the same tile treated as square 92.6 m cells (ignoring that a degree of
    // longitude is only 71 % of a degree of latitude there) must do clearly worse, or this
    // test could not tell right from wrong.
    let (g, f) = (
        geo.to_string_lossy().into_owned(),
        d("fake.tif").to_string_lossy().into_owned(),
    );
    gdal_cmd(&[
        "gdal_translate",
        "-q",
        "-a_srs",
        "EPSG:32631",
        "-a_ullr",
        "0",
        "111213",
        "111213",
        "0",
        &g,
        &f,
    ]);
    ao_cli(&d("fake.tif"), &d("fake_ao.tif"), &["--radius", "19.44"]);
    let (fa, fg) = (
        d("fake_ao.tif").to_string_lossy().into_owned(),
        d("fake_geo.tif").to_string_lossy().into_owned(),
    );
    gdal_cmd(&[
        "gdal_translate",
        "-q",
        "-a_srs",
        "EPSG:4326",
        "-a_ullr",
        "4.9995833",
        "45.0004167",
        "6.0004167",
        "43.9995833",
        &fa,
        &fg,
    ]);
    warp(&d("fake_geo.tif"), &d("fake_on_utm.tif"));
    let (wrong_mean, _) = diff_stats(&common::read_band_f32(&d("fake_on_utm.tif")), &reference);
    assert!(
        wrong_mean > 2.0 * mean,
        "isotropic cells: {wrong_mean} vs {mean}"
    );
}

#[test]
fn us_survey_feet_dem_matches_its_metric_twin() {
    // The Oso landslide lidar grid published twice: 6 US-survey-foot cells with elevations in
    // feet (CRS in ftUS, no band unit), and 1.8288 m cells in metres. Same terrain, same grid:
    // once units are handled, the same AO.
    let Some((m, ft)) = shared_pair("oso_landslide_1p8m.tif", "oso_landslide_6ft_usft.tif") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (om, oft) = (dir.path().join("m.tif"), dir.path().join("ft.tif"));
    ao_cli(&m, &om, &["--radius", "15", "--flat", "2"]);
    ao_cli(&ft, &oft, &["--radius", "15", "--flat", "2"]);
    let (a, b) = (common::read_band_f32(&om), common::read_band_f32(&oft));
    assert_eq!(a.len(), b.len());
    let worst = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-4, "feet vs metres: {worst}");
    // And a unit error would show: treating the feet file's elevations as metres changes A.
    let wrong = dir.path().join("wrong.tif");
    ao_cli(
        &ft,
        &wrong,
        &["--radius", "15", "--flat", "2", "--zfactor", "3.2808333"],
    );
    let c = common::read_band_f32(&wrong);
    let off = a
        .iter()
        .zip(&c)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(
        off > 0.01,
        "a 3.28x elevation error should be visible: {off}"
    );
}
