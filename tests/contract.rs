//! The AO contract, checked: analytic cases, symmetry, rotation, nodata, and the fast path
//! against the in-crate f64 reference on crops of real DEMs.

mod common;

use common::{ao_square, compare, have_shared, max_abs_diff, reference_of, Crop};
use terrain_ao::grid::{Orientation, Window};
use terrain_ao::kernel::Backend;
use terrain_ao::kernel::{AoKernel, AoParams, Falloff, FastOptions, Quality};

/// Fast-path AO of a synthetic raster with square cells of `cell` metres.
fn fast(z: &[f32], w: usize, h: usize, cell: f64, p: &AoParams) -> Vec<f32> {
    let k = AoKernel::new(p, cell, Orientation::default()).unwrap();
    ao_square(&k, z, w, h, cell)
}

const BOUND_MAX: f64 = 5e-4;
const BOUND_MEAN: f64 = 5e-5;

#[test]
fn flat_plane_is_exactly_one() {
    let (w, h) = (80, 70);
    for elevation in [0.0f32, 312.5, 8848.0] {
        let z = vec![elevation; w * h];
        for p in [
            AoParams::default(),
            AoParams {
                flat: 3.0,
                aperture_deg: 135.0,
                ..AoParams::default()
            },
            AoParams {
                falloff: Falloff::None,
                radius_cells: 5.0,
                step_cells: 0.5,
                ..AoParams::default()
            },
        ] {
            let a = fast(&z, w, h, 10.0, &p);
            assert!(a.iter().all(|&v| v == 1.0 && v.is_sign_positive()), "{p:?}");
            let r = reference_of(&z, w, h, 10.0, &p);
            assert!(r.iter().all(|&v| v == 1.0));
        }
    }
}

/// Expected A on an infinite uniform slope of gradient gamma (rise/run), away from edges.
fn slope_expected(p: &AoParams, gamma: f64, uphill_az_deg: f64) -> f64 {
    let n = p.rays;
    let k = (p.radius_cells / p.step_cells).floor() as usize;
    let mut wao = 0.0;
    for j in 0..n {
        let theta = p.azimuth_deg + 180.0 - p.aperture_deg / 2.0
            + (j as f64 + 0.5) * p.aperture_deg / n as f64;
        let alpha = (theta - uphill_az_deg).to_radians();
        let gc = gamma * alpha.cos();
        // Every sample has the same sine, so only the first one raises the horizon.
        let sin = (gc / (1.0 + gc * gc).sqrt()).max(0.0);
        let s = p.step_cells;
        let weight = match p.falloff {
            Falloff::Quadratic => 1.0 - (s / p.radius_cells).powi(2),
            Falloff::None => 1.0,
            // `Falloff` is non-exhaustive: a new falloff needs its own oracle here.
            other => panic!("no oracle for the falloff {other}"),
        };
        let _ = k;
        wao += weight * sin;
    }
    1.0 - wao / n as f64
}

#[test]
fn uniform_slope_matches_the_closed_form() {
    let (w, h) = (160, 160);
    let cell = 5.0;
    for (gamma, uphill) in [(0.3f64, 0.0f64), (1.0, 90.0), (2.5, 45.0), (0.7, 200.0)] {
        // z rises by gamma per metre towards azimuth `uphill`.
        let (ue, un) = (uphill.to_radians().sin(), uphill.to_radians().cos());
        let z: Vec<f32> = (0..w * h)
            .map(|i| {
                let (c, r) = ((i % w) as f64, (i / w) as f64);
                let (east, north) = (c * cell, -r * cell);
                (gamma * (ue * east + un * north) + 1000.0) as f32
            })
            .collect();
        for p in [
            AoParams {
                radius_cells: 20.0,
                ..AoParams::default()
            },
            AoParams {
                radius_cells: 20.0,
                aperture_deg: 135.0,
                rays: 9,
                ..AoParams::default()
            },
            AoParams {
                radius_cells: 12.0,
                falloff: Falloff::None,
                ..AoParams::default()
            },
        ] {
            let expect = slope_expected(&p, gamma, uphill);
            let a = fast(&z, w, h, cell, &p);
            let m = 25; // beyond the radius from every edge
            for r in m..h - m {
                for c in m..w - m {
                    let v = a[r * w + c] as f64;
                    assert!(
                        (v - expect).abs() < 2e-4,
                        "gamma {gamma} uphill {uphill} {p:?}: {v} vs {expect} at ({c},{r})"
                    );
                }
            }
        }
    }
}

#[test]
fn symmetric_v_valley_is_symmetric() {
    let (w, h) = (121, 60);
    let z: Vec<f32> = (0..w * h)
        .map(|i| ((i % w) as f32 - 60.0).abs().min(40.0) * 3.0)
        .collect();
    // Rays symmetric about north-south: azimuth 0 with a full circle and an even count.
    let p = AoParams {
        rays: 16,
        azimuth_deg: 0.0,
        radius_cells: 15.0,
        ..AoParams::default()
    };
    let a = fast(&z, w, h, 10.0, &p);
    for r in 0..h {
        for c in 0..w {
            let (x, y) = (a[r * w + c], a[r * w + (w - 1 - c)]);
            assert!((x - y).abs() < 1e-6, "row {r} col {c}: {x} vs {y}");
        }
    }
    // The valley floor is darker than the flanks, and those darker than the flat rim.
    let row = 30 * w;
    assert!(a[row + 60] < a[row + 50], "{} {}", a[row + 60], a[row + 50]);
    assert!(a[row + 50] < a[row + 5], "{} {}", a[row + 50], a[row + 5]);
    assert_eq!(a[row + 5], 1.0);
}

#[test]
fn rotating_the_dem_and_azimuth_rotates_the_result() {
    if !have_shared("bigtujunga_30m.tif") {
        return;
    }
    let crop = Crop::load("bigtujunga_30m.tif", Some(Window::new(300, 200, 90, 70)));
    let (w, h) = (crop.width, crop.height);
    // Rotate 90 degrees clockwise: new (col, row) = (h - 1 - row, col); new size h x w.
    let mut rot = vec![0.0f32; w * h];
    for r in 0..h {
        for c in 0..w {
            rot[c * h + (h - 1 - r)] = crop.z[r * w + c];
        }
    }
    for p in [
        AoParams {
            radius_cells: 12.0,
            aperture_deg: 135.0,
            ..AoParams::default()
        },
        AoParams {
            radius_cells: 10.0,
            rays: 8,
            flat: 3.0,
            ..AoParams::default()
        },
    ] {
        let a = fast(&crop.z, w, h, 30.0, &p);
        let pr = AoParams {
            azimuth_deg: p.azimuth_deg + 90.0,
            ..p
        };
        let b = fast(&rot, h, w, 30.0, &pr);
        for r in 0..h {
            for c in 0..w {
                let (x, y) = (a[r * w + c], b[c * h + (h - 1 - r)]);
                assert!((x - y).abs() < 1e-5, "{p:?} ({c},{r}): {x} vs {y}");
            }
        }
    }
}

/// The parameter sets every real-DEM comparison runs.
fn parameter_sets() -> Vec<AoParams> {
    vec![
        AoParams {
            radius_cells: 12.0,
            ..AoParams::default()
        },
        AoParams {
            radius_cells: 10.0,
            aperture_deg: 135.0,
            azimuth_deg: 315.0,
            ..AoParams::default()
        },
        AoParams {
            radius_cells: 9.0,
            rays: 7,
            step_cells: 0.7,
            flat: 3.0,
            ..AoParams::default()
        },
        AoParams {
            radius_cells: 8.0,
            flat: 2.0,
            flat_gradient: Some(0.2),
            flat_distance_cells: Some(3.0),
            azimuth_deg: 100.0,
            aperture_deg: 200.0,
            ..AoParams::default()
        },
        AoParams {
            radius_cells: 6.5,
            rays: 5,
            step_cells: 1.5,
            falloff: Falloff::None,
            ..AoParams::default()
        },
    ]
}

fn check_crop(name: &str, window: Window) {
    if !have_shared(name) {
        eprintln!("skipping {name}: not present");
        return;
    }
    let crop = Crop::load(name, Some(window));
    for p in parameter_sets() {
        let r = crop.reference(&p);
        for backend in common::backends(name) {
            let f = crop.run(&common::on_backend(
                crop.kernel(&p, FastOptions::default()),
                backend,
            ));
            let (max, mean) = compare(&f, &r);
            assert!(
                max <= BOUND_MAX && mean <= BOUND_MEAN,
                "{name} {backend:?} {p:?}: max {max:e} mean {mean:e}"
            );
        }
    }
}

#[test]
fn fast_matches_reference_projected_lidar() {
    check_crop("slovenia_lidar_1m.tif", Window::new(400, 300, 96, 80));
}

#[test]
fn fast_matches_reference_nan_holes() {
    // This window of the _nan variant holds several of its NaN cells.
    check_crop("slovenia_lidar_1m_nan.tif", Window::new(0, 0, 120, 90));
}

#[test]
fn fast_matches_reference_geographic_hgt_with_voids() {
    // Steep terrain around SRTM voids of the Ventoux tile (Int16, big-endian HGT).
    check_crop("N44E005.hgt", Window::new(600, 850, 100, 80));
}

#[test]
fn fast_matches_reference_integer_srtm() {
    check_crop("bigtujunga_30m.tif", Window::new(500, 300, 100, 90));
}

#[test]
fn fast_matches_reference_high_latitude_and_extreme_relief() {
    check_crop("N57E011.hgt", Window::new(200, 300, 90, 70));
    check_crop("baltoro_srtm3.tif", Window::new(300, 150, 90, 80));
}

#[test]
fn fast_matches_reference_small_nodata_masks() {
    check_crop("hugo_site.asc", Window::new(0, 0, 76, 55));
    check_crop("west_bijou_gully.asc", Window::new(0, 0, 43, 89));
}

#[test]
fn early_exit_preserves_the_exact_result() {
    for (name, window) in [
        ("bigtujunga_30m.tif", Window::new(300, 150, 160, 130)),
        ("slovenia_lidar_1m_nan.tif", Window::new(0, 0, 150, 140)),
    ] {
        if !have_shared(name) {
            continue;
        }
        let crop = Crop::load(name, Some(window));
        for p in [
            AoParams {
                radius_cells: 60.0,
                ..AoParams::default()
            },
            AoParams {
                radius_cells: 50.0,
                flat: 3.0,
                aperture_deg: 135.0,
                rays: 9,
                ..AoParams::default()
            },
        ] {
            let exact = crop.fast(&p);
            let early = crop.run(&crop.kernel(
                &p,
                FastOptions {
                    early_exit: true,
                    ..FastOptions::default()
                },
            ));
            let worst = max_abs_diff(&exact, &early);
            assert!(
                worst <= 1e-6,
                "{name} {p:?}: early exit changed A by {worst}"
            );
        }
    }
}

/// With the approximate sines the early exit still never skips a rise (its bound is widened by
/// their error), and the approximate sines move A by at most twice their relative error.
#[test]
fn approximate_sines_keep_the_exit_exact_and_stay_within_their_bound() {
    use terrain_ao::kernel::simd::APPROX_SINE_REL_ERR;
    let name = "bigtujunga_30m.tif";
    if !have_shared(name) {
        return;
    }
    let crop = Crop::load(name, Some(Window::new(300, 150, 160, 130)));
    let p = AoParams {
        radius_cells: 60.0,
        ..AoParams::default()
    };
    let run = |fast: FastOptions| crop.run(&crop.kernel(&p, fast));
    let worst = max_abs_diff;
    let exact = run(FastOptions::default());
    let approx = run(FastOptions {
        approx_sine: true,
        ..FastOptions::default()
    });
    let approx_exit = run(FastOptions {
        approx_sine: true,
        early_exit: true,
        ..FastOptions::default()
    });
    let w = worst(&approx, &approx_exit);
    assert!(
        w <= 1e-6,
        "early exit with approximate sines changed A by {w}"
    );
    let w = worst(&approx, &exact);
    assert!(
        w <= 2.0 * APPROX_SINE_REL_ERR,
        "approximate sines moved A by {w}"
    );
}

/// Every vector back-end gives the scalar back-end's result on the fast presets too (coarse
/// levels, early exit, interleaving), on the interior path (a wide crop) and the gathered
/// one (a crop narrower than a vector, and a halo capped at the raster size).
#[test]
fn fast_presets_agree_across_backends() {
    for (name, window) in [
        ("slovenia_lidar_1m.tif", Window::new(300, 200, 150, 120)),
        ("N44E005.hgt", Window::new(500, 500, 12, 90)),
    ] {
        if !have_shared(name) {
            eprintln!("skipping {name}: not present");
            continue;
        }
        let crop = Crop::load(name, Some(window));
        for q in [
            Quality::High,
            Quality::Balanced,
            Quality::Fast,
            Quality::Draft,
        ] {
            for radius in [20.0, 80.0] {
                let p = AoParams {
                    radius_cells: radius,
                    ..AoParams::default()
                };
                let run = |backend: Backend| {
                    crop.run(&common::on_backend(crop.kernel(&p, q.options()), backend))
                };
                let scalar: Vec<f64> = run(Backend::Scalar).iter().map(|&v| v as f64).collect();
                // With `approx_sine` (fast, draft) the vector back-ends use the unrefined
                // reciprocal square root, the scalar one the exact one: every sine is off by
                // at most APPROX_SINE_REL_ERR, and A (a weighted sum of horizon rises, the
                // rises of one ray adding up to its final horizon) by at most twice that.
                let bound = if q.options().approx_sine {
                    2.0 * terrain_ao::kernel::simd::APPROX_SINE_REL_ERR as f64
                } else {
                    1e-5
                };
                for backend in common::backends(name) {
                    let (max, _) = compare(&run(backend), &scalar);
                    assert!(
                        max <= bound,
                        "{name} {q:?} r {radius} {backend:?}: max {max:e} > {bound:e}"
                    );
                }
            }
        }
    }
}

/// The kernel's constructors choose the back-end from the CPU alone: `TERRAIN_AO_SIMD` is
/// read by the caller (the CLI's engine, through [`Backend::detect`]) and passed in with
/// `with_backend`. Checked in a child process, so that no other test shares the variable.
#[test]
fn kernel_constructors_do_not_read_the_environment() {
    const NAME: &str = "kernel_constructors_do_not_read_the_environment";
    if std::env::var_os("TERRAIN_AO_TEST_CHILD").is_none() {
        let out = std::process::Command::new(std::env::current_exe().expect("test binary"))
            .args(["--exact", NAME, "--nocapture", "--test-threads=1"])
            .env("TERRAIN_AO_TEST_CHILD", "1")
            .env("TERRAIN_AO_SIMD", "scalar")
            .output()
            .expect("run the test binary");
        assert!(
            out.status.success(),
            "child failed: {}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        return;
    }
    assert_eq!(
        Backend::detect(),
        Backend::Scalar,
        "detect honours the variable"
    );
    let p = AoParams::default();
    let k = AoKernel::new(&p, 10.0, Orientation::default()).unwrap();
    assert_eq!(k.backend(), Backend::best(), "AoKernel::new");
    let k = AoKernel::with_fast(&p, 10.0, Orientation::default(), Quality::Fast.options()).unwrap();
    assert_eq!(k.backend(), Backend::best(), "AoKernel::with_fast");
}

/// The CLI still honours `TERRAIN_AO_SIMD`: forcing the scalar back-end gives the same
/// output twice and (on a CPU with a vector back-end) not the vector back-end's rounding.
#[test]
fn cli_honours_terrain_ao_simd() {
    let dir = tempfile::tempdir().unwrap();
    let dem = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("data/bigtujunga_30m.tif");
    let run = |simd: &str, name: &str| {
        let out = dir.path().join(name);
        common::run_success(
            std::process::Command::new(common::bin())
                .arg("ao")
                .arg(&dem)
                .arg(&out)
                .args(["--quiet", "--output-type", "f32", "--radius", "10"])
                .env("TERRAIN_AO_SIMD", simd),
            &format!("TERRAIN_AO_SIMD={simd}"),
        );
        common::read_raster(&out).data
    };
    let scalar = run("scalar", "s1.tif");
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&scalar), bits(&run("scalar", "s2.tif")));
    let vector: Vec<Backend> = Backend::available()
        .into_iter()
        .filter(|&b| b != Backend::Scalar)
        .collect();
    if vector.is_empty() {
        eprintln!("cli_honours_terrain_ao_simd: this CPU has no vector back-end to tell apart");
    }
    for b in vector {
        let name = format!("{b:?}").to_ascii_lowercase();
        let v = run(&name, &format!("{name}.tif"));
        assert_ne!(
            bits(&scalar),
            bits(&v),
            "TERRAIN_AO_SIMD={name} gave the scalar output"
        );
        eprintln!("cli_honours_terrain_ao_simd: ran scalar and {name}");
    }
}

/// The back-end matrix says what it can run here: `/proc/cpuinfo`'s flags are the oracle for
/// which back-ends run and which the CPU lacks; a kernel asked for a lacking one runs (and
/// reports) the scalar one, never the one it was asked for.
#[test]
fn backend_matrix_says_what_ran_and_what_the_cpu_lacks() {
    let ran = common::backends("backend_matrix_says_what_ran_and_what_the_cpu_lacks");
    let lacked = Backend::lacking();
    for b in Backend::ALL {
        assert!(
            ran.contains(&b) != lacked.contains(&b),
            "{} is either run or lacked",
            b.name()
        );
    }
    if let Ok(info) = std::fs::read_to_string("/proc/cpuinfo") {
        let flags: Vec<&str> = info
            .lines()
            .find(|l| l.starts_with("flags"))
            .map(|l| l.split_whitespace().collect())
            .unwrap_or_default();
        if !flags.is_empty() && cfg!(target_arch = "x86_64") {
            let has = |f: &str| flags.contains(&f);
            assert_eq!(Backend::Avx2.is_supported(), has("avx2") && has("fma"));
            assert_eq!(Backend::Avx512.is_supported(), has("avx512f"));
        }
    }
    let k = AoKernel::new(&AoParams::default(), 10.0, Orientation::default()).unwrap();
    for b in Backend::ALL {
        let runs = k.clone().with_backend(b).backend();
        if ran.contains(&b) {
            assert_eq!(runs, b);
        } else {
            assert_eq!(runs, Backend::Scalar, "{} lacked, yet claimed", b.name());
        }
    }
}
