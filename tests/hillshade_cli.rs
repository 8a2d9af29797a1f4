//! `terrain-ao hillshade` against `gdaldem hillshade` on real projected DEMs, through the
//! block engine (several block sizes), within 1 grey level except the 1-cell border.

mod common;

use std::path::Path;
use std::process::Command;

use common::dem_path;

fn read_u8(path: &Path) -> (Vec<u8>, usize, usize) {
    let ds = gdal::Dataset::open(path).unwrap();
    let (w, h) = ds.raster_size();
    let v = ds
        .rasterband(1)
        .unwrap()
        .read_as::<u8>((0, 0), (w, h), (w, h), None)
        .unwrap()
        .data()
        .to_vec();
    (v, w, h)
}

fn run(cmd: &mut Command) {
    let o = cmd.output().unwrap();
    assert!(
        o.status.success(),
        "{cmd:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn matches_gdaldem_on_real_dems() {
    let dir = tempfile::tempdir().unwrap();
    let dems = [
        dem_path("bigtujunga_30m.tif"),
        dem_path("slovenia_lidar_1m.tif"),
        dem_path("oso_landslide_1p8m.tif"),
    ];
    let cases: [(&[&str], &[&str]); 3] = [
        (&[], &[]),
        (&["--multidirectional"], &["-multidirectional"]),
        (
            &["--azimuth", "100", "--altitude", "30", "--zfactor", "2"],
            &["-az", "100", "-alt", "30", "-z", "2"],
        ),
    ];
    let names = [
        "bigtujunga_30m.tif",
        "slovenia_lidar_1m.tif",
        "oso_landslide_1p8m.tif",
    ];
    let present: Vec<bool> = names.iter().map(|n| common::have_shared(n)).collect();
    for dem in dems
        .iter()
        .zip(&present)
        .filter(|(_, &p)| p)
        .map(|(d, _)| d)
    {
        for (ours, theirs) in cases {
            let g = dir.path().join("gdal.tif");
            run(Command::new("gdaldem")
                .arg("hillshade")
                .arg("-q")
                .args(theirs)
                .arg(dem)
                .arg(&g));
            let (gv, w, h) = read_u8(&g);
            for block in ["200", "65536"] {
                let o = dir.path().join(format!("ours{block}.tif"));
                run(Command::new(env!("CARGO_BIN_EXE_terrain-ao"))
                    .arg("hillshade")
                    .arg(dem)
                    .arg(&o)
                    .args(ours)
                    .args(["--block", block, "--quiet"]));
                let (ov, ow, oh) = read_u8(&o);
                assert_eq!((ow, oh), (w, h));
                let mut worst = 0;
                for r in 1..h - 1 {
                    for c in 1..w - 1 {
                        let (a, b) = (ov[r * w + c] as i32, gv[r * w + c] as i32);
                        if b == 0 {
                            continue; // gdaldem's nodata (a nodata neighbour)
                        }
                        worst = worst.max((a - b).abs());
                    }
                }
                assert!(
                    worst <= 1,
                    "{} {ours:?} block {block}: {worst} grey levels",
                    dem.display()
                );
            }
        }
    }
}
