//! Tests of the kernel parameters, their validation, the ray plan and block padding.

use super::rays::samples_per_ray;
use super::*;
use crate::grid::{Orientation, Window};

#[test]
fn rays_follow_the_contract_formula() {
    let p = AoParams {
        rays: 4,
        aperture_deg: 360.0,
        azimuth_deg: 0.0,
        ..AoParams::default()
    };
    let plan = RayPlan::new(&p, 1.0, Orientation::default()).unwrap();
    let az: Vec<f64> = plan.rays.iter().map(|r| r.azimuth_deg).collect();
    // theta_j = 0 + 180 - 180 + (j + 0.5) 90
    assert_eq!(az, vec![45.0, 135.0, 225.0, 315.0]);
    let p = AoParams {
        rays: 3,
        aperture_deg: 90.0,
        azimuth_deg: 315.0,
        ..AoParams::default()
    };
    let plan = RayPlan::new(&p, 1.0, Orientation::default()).unwrap();
    let az: Vec<f64> = plan.rays.iter().map(|r| r.azimuth_deg).collect();
    // Fan around 135 (opposite the NW light): 90 + 15, +45, +75.
    for (a, e) in az.iter().zip([105.0, 135.0, 165.0]) {
        assert!((a - e).abs() < 1e-9, "{a} vs {e}");
    }
}

#[test]
fn samples_per_ray_absorbs_rounding() {
    assert_eq!(samples_per_ray(30.0, 1.0), 30);
    assert_eq!(samples_per_ray(3.0, 0.1), 30);
    assert_eq!(samples_per_ray(30.0, 0.7), 42);
    assert_eq!(samples_per_ray(1.0, 1.0), 1);
}

#[test]
fn split_offset_snaps_near_integers() {
    assert_eq!(split_offset(-2.4e-15), (0, 0.0));
    assert_eq!(split_offset(3.0 - 1e-12), (3, 0.0));
    assert_eq!(split_offset(-0.25), (-1, 0.75));
    let (i, f) = split_offset(2.5);
    assert_eq!((i, f), (2, 0.5));
}

#[test]
fn padding_replicates_edges() {
    let raster: Vec<f32> = (0..6).map(|v| v as f32).collect(); // 3 x 2
    let b = DemBlock::whole(&raster, 3, 2, 2);
    assert_eq!(b.width(), 7);
    assert_eq!(b.height(), 6);
    assert_eq!(b.raster(), Window::new(2, 2, 3, 2));
    assert_eq!(b.at(0, 0), 0.0);
    assert_eq!(b.at(6, 0), 2.0);
    assert_eq!(b.at(0, 5), 3.0);
    assert_eq!(b.at(6, 5), 5.0);
    assert_eq!(b.at(3, 3), 4.0);
}

#[test]
fn validation_names_the_flag() {
    let bad = [
        (
            AoParams {
                radius_cells: 0.5,
                ..Default::default()
            },
            "radius",
        ),
        (
            AoParams {
                radius_cells: 20_000.0,
                ..Default::default()
            },
            "radius",
        ),
        (
            AoParams {
                rays: 0,
                ..Default::default()
            },
            "rays",
        ),
        (
            AoParams {
                aperture_deg: 0.0,
                ..Default::default()
            },
            "aperture",
        ),
        (
            AoParams {
                aperture_deg: 361.0,
                ..Default::default()
            },
            "aperture",
        ),
        (
            AoParams {
                step_cells: 0.0,
                ..Default::default()
            },
            "step",
        ),
        (
            AoParams {
                step_cells: -1.0,
                ..Default::default()
            },
            "step",
        ),
        (
            AoParams {
                flat: 0.5,
                ..Default::default()
            },
            "flat",
        ),
    ];
    for (p, name) in bad {
        match p.validate() {
            Err(Error::InvalidParameter { name: n, .. }) => assert_eq!(n, name),
            other => panic!("{p:?}: expected an error for {name}, got {other:?}"),
        }
    }
    AoParams::default().validate().unwrap();
}

fn refusal(p: AoParams) -> (&'static str, String) {
    match p.validate() {
        Err(e @ Error::InvalidParameter { name, .. }) => (name, e.to_string()),
        other => panic!("{p:?}: expected a refusal, got {other:?}"),
    }
}

#[test]
fn flat_is_bounded_and_the_message_prints_the_value_readably() {
    for flat in [MAX_FLAT.next_up(), 1e9, 3.5e38, f64::MAX] {
        let (name, m) = refusal(AoParams {
            flat,
            ..Default::default()
        });
        assert_eq!(name, "flat");
        // No 300-digit numbers.
        assert!(m.len() < 100, "{m}");
    }
    let (_, m) = refusal(AoParams {
        flat: 1e9,
        ..Default::default()
    });
    assert!(m.starts_with("invalid parameter --flat: 1e9; "), "{m}");
    AoParams {
        flat: MAX_FLAT,
        ..Default::default()
    }
    .validate()
    .unwrap();
}

#[test]
fn a_step_whose_every_sample_weighs_nothing_is_refused() {
    // Quadratic falloff: the one sample, at d = R, has W = 0.
    for (r, s) in [(5.0, 5.0), (1.0, 1.0), (2.5, 2.5), (7.3, 7.3)] {
        let (name, m) = refusal(AoParams {
            radius_cells: r,
            step_cells: s,
            ..Default::default()
        });
        assert_eq!(name, "step", "{m}");
        assert!(
            m.starts_with(&format!("invalid parameter --step: {s} cells")),
            "{m}"
        );
    }
    // Without the falloff the sample counts; a step just below the radius keeps a weight.
    for p in [
        AoParams {
            radius_cells: 5.0,
            step_cells: 5.0,
            falloff: Falloff::None,
            ..Default::default()
        },
        AoParams {
            radius_cells: 5.0,
            step_cells: 4.9,
            ..Default::default()
        },
    ] {
        p.validate().unwrap();
        let plan = RayPlan::new(&p, 2.0, Orientation::default()).unwrap();
        assert!(plan.steps.iter().any(|s| s.weight > 0.0), "{p:?}");
    }
}

#[test]
fn ray_azimuths_are_reduced_before_use() {
    for (big, residue) in [(1e20, 280.0), (-45.0, 315.0), (-1e20, 80.0)] {
        let plan = |azimuth_deg| {
            RayPlan::new(
                &AoParams {
                    azimuth_deg,
                    aperture_deg: 90.0,
                    rays: 5,
                    ..Default::default()
                },
                1.0,
                Orientation::default(),
            )
            .unwrap()
        };
        assert_eq!(plan(big).rays, plan(residue).rays, "{big:e} vs {residue}");
    }
}

#[test]
fn names_parse_back_and_unknown_names_are_refused() {
    for name in Quality::NAMES {
        let q: Quality = name.parse().unwrap();
        assert_eq!(q.name(), *name);
        assert_eq!(q.to_string(), *name);
    }
    for name in Falloff::NAMES {
        assert_eq!(name.parse::<Falloff>().unwrap().name(), *name);
    }
    assert_eq!(Quality::default().name(), "exact");
    assert_eq!(Falloff::default().name(), "quadratic");
    let e = "Exact".parse::<Quality>().unwrap_err().to_string();
    assert_eq!(
        e,
        "invalid parameter --quality: \"Exact\"; it must be one of exact, high, balanced, fast, draft"
    );
    let e = "off".parse::<Falloff>().unwrap_err().to_string();
    assert!(e.starts_with("invalid parameter --falloff: \"off\""), "{e}");
}

#[test]
fn a_preset_smooths_by_the_details_and_interleaves_no_more_than_the_rays() {
    let params = AoParams {
        rays: 2,
        radius_cells: 30.0,
        ..AoParams::default()
    };
    let fast = FastOptions::for_preset(Quality::Draft, 0.5, &params).unwrap();
    assert_eq!(fast.interleave, 2);
    assert_eq!(fast.smoothing_cells, 1.5);
    assert_eq!(fast.antialias, 1);
    assert_eq!(
        FastOptions::for_preset(Quality::Exact, DEFAULT_DETAILS, &AoParams::default()).unwrap(),
        FastOptions::default()
    );
    for bad in [-0.1, 1.5, f64::NAN, f64::INFINITY] {
        let e = FastOptions::for_preset(Quality::Fast, bad, &params).unwrap_err();
        assert!(
            e.to_string().starts_with("invalid parameter --details: "),
            "{e}"
        );
    }
}

#[test]
fn antialias_is_bounded() {
    assert!(validate_antialias(1).is_ok());
    assert!(validate_antialias(MAX_ANTIALIAS).is_ok());
    for bad in [0, MAX_ANTIALIAS + 1, usize::MAX] {
        let e = validate_antialias(bad).unwrap_err().to_string();
        assert_eq!(
            e,
            format!("invalid parameter --antialias: {bad}; it must be between 1 and 8")
        );
    }
}
