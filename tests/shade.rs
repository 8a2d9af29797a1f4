//! `kernel::shade` against `gdaldem hillshade` and `gdaldem slope` (GDAL 3.6) on real DEMs in
//! projected CRSs (where gdaldem's resolution, with `-s 1`, is the cell size in metres).
//!
//! Compared everywhere except the raster's outer ring and cells whose 3 x 3 window touches
//! nodata (gdaldem writes nodata there, we compute with the edge and nodata rules); at nodata
//! centres both must write 0.

mod common;

use std::path::Path;
use std::process::Command;

use common::{dem_path, have_shared, Crop};
use gdal::Dataset;
use terrain_ao::kernel::shade::{
    hillshade_rows, shade_to_byte, slope_rows, GradientAlg, HillshadeParams, ShadeMode, SHADE_HALO,
};
use terrain_ao::kernel::DemBlock;

/// Projected DEMs (metres horizontally and vertically), with and without nodata.
const DEMS: [&str; 5] = [
    "bigtujunga_30m.tif", // Int16, 30 m, square cells (gdaldem's integer SSE path)
    "slovenia_lidar_1m.tif", // Float32, 1 m lidar
    "slovenia_lidar_1m_nan.tif", // the same with NaN holes
    "oso_landslide_1p8m.tif", // Float32, 1.8288 m, non-square cells, nodata -3.4e38
    "ventoux_srtm_utm31_90m.tif", // Int16, 90 m, nodata -32768
];

fn available() -> Vec<&'static str> {
    let dems: Vec<_> = DEMS.iter().copied().filter(|d| have_shared(d)).collect();
    assert!(!dems.is_empty(), "no test DEM found");
    dems
}

/// Runs `gdaldem MODE DEM OUT ARGS...` and reads band 1 of OUT as f64.
fn gdaldem(dir: &Path, mode: &str, dem: &str, tag: &str, args: &[&str]) -> Vec<f64> {
    let out = dir.join(format!("{}_{tag}.tif", dem.trim_end_matches(".tif")));
    common::run_success(
        Command::new("gdaldem")
            .arg(mode)
            .arg(dem_path(dem))
            .arg(&out)
            .args(args)
            .arg("-q"),
        &format!("gdaldem {mode} {dem} {args:?}"),
    );
    let ds = Dataset::open(&out).expect("open gdaldem output");
    let (w, h) = ds.raster_size();
    ds.rasterband(1)
        .expect("band 1")
        .read_as::<f64>((0, 0), (w, h), (w, h), None)
        .expect("read gdaldem output")
        .into_shape_and_vec()
        .1
}

/// Cells to compare: not on the outer ring, and no nodata in the 3 x 3 window.
fn comparable(c: &Crop) -> Vec<bool> {
    let (w, h) = (c.width, c.height);
    let mut ok = vec![false; w * h];
    for r in 1..h.saturating_sub(1) {
        for col in 1..w.saturating_sub(1) {
            ok[r * w + col] =
                (r - 1..=r + 1).all(|rr| (col - 1..=col + 1).all(|cc| !c.z[rr * w + cc].is_nan()));
        }
    }
    ok
}

fn ours_shade(c: &Crop, p: &HillshadeParams) -> Vec<f32> {
    let dem = DemBlock::whole(&c.z, c.width, c.height, SHADE_HALO);
    let mut out = vec![0.0f32; c.width * c.height];
    hillshade_rows(&dem, &c.cells, 0..c.height, p, &mut out);
    out
}

struct Diff {
    max: f64,
    differing: usize,
    compared: usize,
}

/// Max |ours - gdaldem| over comparable cells, and how many differ at all (by more than
/// `tol`); asserts that nodata centres are nodata (0 / NaN) in both.
fn diff(c: &Crop, ours: &[f64], theirs: &[f64], nodata_ours: f64, tol: f64) -> Diff {
    let ok = comparable(c);
    let (mut max, mut differing, mut compared) = (0.0f64, 0usize, 0usize);
    for i in 0..ours.len() {
        if c.z[i].is_nan() {
            let t = theirs[i];
            assert!(
                t == 0.0 || t == -9999.0,
                "cell {i}: nodata centre, gdaldem wrote {t}"
            );
            assert!(
                ours[i] == nodata_ours || (nodata_ours.is_nan() && ours[i].is_nan()),
                "cell {i}: nodata centre, ours is {}",
                ours[i]
            );
            continue;
        }
        if !ok[i] {
            continue;
        }
        let d = (ours[i] - theirs[i]).abs();
        max = max.max(d);
        if d > tol {
            differing += 1;
        }
        compared += 1;
    }
    Diff {
        max,
        differing,
        compared,
    }
}

#[test]
fn hillshade_matches_gdaldem() {
    let dir = tempfile::tempdir().expect("tempdir");
    let horn = HillshadeParams::default();
    let zt = HillshadeParams {
        alg: GradientAlg::ZevenbergenThorne,
        ..horn
    };
    let cases: Vec<(&str, Vec<&str>, HillshadeParams)> = vec![
        ("default", vec![], horn),
        ("zt", vec!["-alg", "ZevenbergenThorne"], zt),
        (
            "multi",
            vec!["-multidirectional"],
            HillshadeParams {
                mode: ShadeMode::Multidirectional,
                ..horn
            },
        ),
        (
            "multi_zt",
            vec!["-multidirectional", "-alg", "ZevenbergenThorne"],
            HillshadeParams {
                mode: ShadeMode::Multidirectional,
                ..zt
            },
        ),
        (
            "combined",
            vec!["-combined"],
            HillshadeParams {
                mode: ShadeMode::Combined,
                ..horn
            },
        ),
        (
            "combined_zt",
            vec!["-combined", "-alg", "ZevenbergenThorne"],
            HillshadeParams {
                mode: ShadeMode::Combined,
                ..zt
            },
        ),
        (
            "az100_alt30_z2",
            vec!["-az", "100", "-alt", "30", "-z", "2"],
            HillshadeParams {
                azimuth_deg: 100.0,
                altitude_deg: 30.0,
                zfactor: 2.0,
                ..horn
            },
        ),
        (
            "multi_alt60_z3",
            vec!["-multidirectional", "-alt", "60", "-z", "3"],
            HillshadeParams {
                mode: ShadeMode::Multidirectional,
                altitude_deg: 60.0,
                zfactor: 3.0,
                ..horn
            },
        ),
    ];
    let dems = available();
    let mut failures = Vec::new();
    for dem in &dems {
        let crop = Crop::load(dem, None);
        for (tag, args, p) in &cases {
            p.validate().unwrap();
            let theirs = gdaldem(dir.path(), "hillshade", dem, tag, args);
            let ours: Vec<f64> = ours_shade(&crop, p)
                .iter()
                .map(|&v| f64::from(shade_to_byte(v)))
                .collect();
            let d = diff(&crop, &ours, &theirs, 0.0, 0.0);
            println!(
                "{dem:28} {tag:16} max |diff| {} grey level(s); {} of {} cells differ by 1",
                d.max, d.differing, d.compared
            );
            // Off-by-one cells come from rounding at the .5 boundary: gdaldem sums Float32
            // elevations in f32 and uses an approximate 1/sqrt, we use f64. They must stay
            // rare; a systematic error (sign, rounding rule) would hit a large share.
            if d.max > 1.0 || d.differing * 100 > d.compared {
                failures.push(format!(
                    "{dem} {tag}: max |diff| {}, {} of {} cells differ",
                    d.max, d.differing, d.compared
                ));
            }
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// Largest slope difference accepted, degrees.
const SLOPE_TOL_DEG: f64 = 5e-3;

#[test]
fn slope_matches_gdaldem() {
    let dir = tempfile::tempdir().expect("tempdir");
    for dem in available() {
        let crop = Crop::load(dem, None);
        let block = DemBlock::whole(&crop.z, crop.width, crop.height, SHADE_HALO);
        for (alg, tag, args) in [
            (GradientAlg::Horn, "slope", vec![]),
            (
                GradientAlg::ZevenbergenThorne,
                "slope_zt",
                vec!["-alg", "ZevenbergenThorne"],
            ),
        ] {
            let theirs = gdaldem(dir.path(), "slope", dem, tag, &args);
            let mut out = vec![0.0f32; crop.width * crop.height];
            slope_rows(&block, &crop.cells, 0..crop.height, alg, &mut out);
            let ours: Vec<f64> = out.iter().map(|&v| f64::from(v)).collect();
            // gdaldem sums Float32 elevations in f32 (about 1e-4 m of rounding on 300 m
            // values, 2e-3 degrees on 1 m cells); Int16 DEMs agree to f32 rounding.
            let d = diff(&crop, &ours, &theirs, f64::NAN, SLOPE_TOL_DEG);
            println!(
                "{dem:28} {tag:10} max |diff| {:.2e} degrees over {} cells",
                d.max, d.compared
            );
            assert!(
                d.max <= SLOPE_TOL_DEG,
                "{dem} {tag}: max |diff| {} degrees",
                d.max
            );
        }
    }
}

/// Splitting the rows (as the pipeline does over threads) or the raster into blocks with a
/// one-cell halo gives the same values as one call over the whole raster.
#[test]
fn rows_and_blocks_do_not_change_the_result() {
    use terrain_ao::grid::{Block, Window};
    let name = "bigtujunga_30m.tif";
    let crop = Crop::load(name, Some(Window::new(100, 50, 301, 203)));
    let p = HillshadeParams {
        mode: ShadeMode::Multidirectional,
        ..Default::default()
    };
    let whole = ours_shade(&crop, &p);
    let (w, h) = (crop.width, crop.height);
    // Rows in uneven chunks.
    let dem = DemBlock::whole(&crop.z, w, h, SHADE_HALO);
    let mut split = vec![0.0f32; w * h];
    let mut start = 0;
    for len in [1usize, 7, 50, 100, 45] {
        let end = (start + len).min(h);
        hillshade_rows(
            &dem,
            &crop.cells,
            start..end,
            &p,
            &mut split[start * w..end * w],
        );
        start = end;
    }
    assert_eq!(start, h);
    assert_eq!(
        whole.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        split.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
    // Blocks of 64 x 48 with a one-cell halo.
    for row in (0..h).step_by(48) {
        for col in (0..w).step_by(64) {
            let block = Block {
                core: Window::new(col, row, 64.min(w - col), 48.min(h - row)),
                halo: SHADE_HALO,
            };
            let clip = terrain_ao::kernel::clipped_window(&block, w, h);
            let part: Vec<f32> = (clip.row..clip.row_end())
                .flat_map(|r| crop.z[r * w + clip.col..r * w + clip.col_end()].to_vec())
                .collect();
            let b = DemBlock::from_raster_part(&block, w, h, &part);
            assert!(b.has_context(SHADE_HALO));
            let cells = &crop.cells[block.core.row..block.core.row_end()];
            let mut out = vec![0.0f32; block.core.cells()];
            hillshade_rows(&b, cells, 0..block.core.height, &p, &mut out);
            for r in 0..block.core.height {
                for c in 0..block.core.width {
                    let got = out[r * block.core.width + c];
                    let want = whole[(row + r) * w + col + c];
                    assert_eq!(got.to_bits(), want.to_bits(), "block at ({col}, {row})");
                }
            }
        }
    }
}
