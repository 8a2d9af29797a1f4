//! Parameter bounds and meaningless inputs at the command line: each refusal is one line that
//! starts with the exact words naming the parameter (or the file) and the value, with a
//! non-zero exit and no output; angles are reduced modulo 360 whatever the command.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::{bin, dem_path};
use gdal::raster::{Buffer, RasterCreationOptions};
use gdal::DriverManager;

/// Runs `terrain-ao ARGS...` without GDAL sidecar files.
fn run(args: &[&std::ffi::OsStr]) -> Output {
    Command::new(bin())
        .args(args)
        .env("RUST_BACKTRACE", "1")
        .env("GDAL_PAM_ENABLED", "NO")
        .output()
        .expect("run terrain-ao")
}

fn os<S: AsRef<std::ffi::OsStr> + ?Sized>(s: &S) -> &std::ffi::OsStr {
    s.as_ref()
}

/// Asserts a refusal: non-zero exit, one line on stderr starting with `first_words`, and no
/// output file.
fn assert_refused(what: &str, o: &Output, first_words: &str, out: &Path) {
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && o.status.code().is_some(),
        "{what}: expected a non-zero exit, got {}; stderr: {stderr}",
        o.status
    );
    assert_eq!(stderr.lines().count(), 1, "{what}: not one line:\n{stderr}");
    assert!(
        stderr.starts_with(first_words),
        "{what}: stderr does not start with {first_words:?}:\n{stderr}"
    );
    assert!(!out.exists(), "{what}: {} was written", out.display());
}

/// `terrain-ao ao DEM OUT ARGS...` must be refused; `{OUT}` in `first_words` stands for OUT.
fn ao_refused(what: &str, dem: &Path, args: &[&str], first_words: &str) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.tif");
    let mut all = vec![os("ao"), dem.as_os_str(), out.as_os_str()];
    all.extend(args.iter().map(os));
    let first_words = first_words.replace("{OUT}", &out.display().to_string());
    assert_refused(what, &run(&all), &first_words, &out);
}

#[test]
fn flat_beyond_its_bound_is_refused() {
    let volcano = dem_path("volcano.tif");
    for v in ["1e9", "3.5e38", "1000001"] {
        let shown = if v == "1000001" { "1.000001e6" } else { v };
        ao_refused(
            &format!("--flat {v}"),
            &volcano,
            &["--flat", v],
            &format!("terrain-ao: error: invalid parameter --flat: {shown};"),
        );
    }
}

#[test]
fn a_step_equal_to_the_radius_is_refused() {
    // With the quadratic falloff the only sample, at d = R, has weight 0: A = 1 everywhere.
    let volcano = dem_path("volcano.tif");
    for (r, s) in [("5", "5"), ("2.5", "2.5"), ("1", "1")] {
        ao_refused(
            &format!("--radius {r} --step {s}"),
            &volcano,
            &["--radius", r, "--step", s],
            &format!("terrain-ao: error: invalid parameter --step: {s} cells"),
        );
    }
}

#[test]
fn huge_zfactors_are_refused_and_printed_readably() {
    let volcano = dem_path("volcano.tif");
    ao_refused(
        "--zfactor 1e300",
        &volcano,
        &["--zfactor", "1e300"],
        "terrain-ao: error: invalid parameter --zfactor: 1e300;",
    );
    // The recipe's hillshade layer has the same bound.
    let dir = tempfile::tempdir().unwrap();
    let recipe = common::write_recipe(
        dir.path(),
        "r.toml",
        "[[layer]]\nkind = \"hillshade\"\nzfactor = 1e300\n",
    );
    let out = dir.path().join("out.tif");
    let o = run(&[
        os("render"),
        recipe.as_os_str(),
        volcano.as_os_str(),
        out.as_os_str(),
    ]);
    assert_refused(
        "recipe zfactor = 1e300",
        &o,
        &format!(
            "terrain-ao: error: invalid parameter --recipe: {} line 3: `zfactor` in [[layer]] 1: \
             1e300;",
            recipe.display()
        ),
        &out,
    );
}

/// A 20 x 20 Float64 geographic (EPSG:4326) DEM whose north edge is at `lat_top`.
fn geographic(path: &Path, lat_top: f64) {
    let n = 20;
    let drv = DriverManager::get_driver_by_name("GTiff").unwrap();
    let mut ds = drv
        .create_with_band_type_with_options::<f64, _>(path, n, n, 1, &RasterCreationOptions::new())
        .unwrap();
    ds.set_geo_transform(&[10.0, 0.001, 0.0, lat_top, 0.0, -0.001])
        .unwrap();
    ds.set_spatial_ref(&gdal::spatial_ref::SpatialRef::from_epsg(4326).unwrap())
        .unwrap();
    let z: Vec<f64> = (0..n * n).map(|i| (i % 7) as f64 * 3.0).collect();
    let mut b = ds.rasterband(1).unwrap();
    b.write((0, 0), (n, n), &mut Buffer::new((n, n), z))
        .unwrap();
}

#[test]
fn latitudes_beyond_the_poles_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    for (name, top, row, lat) in [
        ("north.tif", 91.0, 0, "90.9995"),
        ("south.tif", -89.99, 19, "-90.0095"),
    ] {
        let dem = dir.path().join(name);
        geographic(&dem, top);
        ao_refused(
            name,
            &dem,
            &[],
            &format!(
                "terrain-ao: error: rendering {0} -> {{OUT}}: {0}: latitude {1} of row {2} is \
                 beyond the poles",
                dem.display(),
                lat,
                row
            ),
        );
    }
    // A raster whose edge lies on the pole (cell centres inside) is fine.
    let dem = dir.path().join("pole.tif");
    geographic(&dem, 90.0);
    let out = dir.path().join("pole_ao.tif");
    let o = run(&[os("ao"), dem.as_os_str(), out.as_os_str(), os("--quiet")]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// A VRT over volcano.tif with the band scale and offset given as text.
fn scaled_vrt(path: &Path, scale: &str, offset: &str) -> PathBuf {
    let src = dem_path("volcano.tif").canonicalize().unwrap();
    let xml = format!(
        r#"<VRTDataset rasterXSize="87" rasterYSize="61">
  <GeoTransform>0, 10, 0, 610, 0, -10</GeoTransform>
  <VRTRasterBand dataType="Int16" band="1">
    <Scale>{scale}</Scale>
    <Offset>{offset}</Offset>
    <SimpleSource>
      <SourceFilename relativeToVRT="0">{}</SourceFilename>
      <SourceBand>1</SourceBand>
    </SimpleSource>
  </VRTRasterBand>
</VRTDataset>
"#,
        src.display()
    );
    std::fs::write(path, xml).unwrap();
    path.to_path_buf()
}

#[test]
fn non_finite_band_scale_or_offset_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    for (i, (scale, offset, what)) in [
        ("nan", "0", "scale of NaN"),
        ("inf", "0", "scale of inf"),
        ("1", "nan", "offset of NaN"),
        ("1", "-inf", "offset of -inf"),
    ]
    .into_iter()
    .enumerate()
    {
        let vrt = scaled_vrt(&dir.path().join(format!("s{i}.vrt")), scale, offset);
        ao_refused(
            &format!("scale {scale} offset {offset}"),
            &vrt,
            &[],
            &format!(
                "terrain-ao: error: rendering {0} -> {{OUT}}: {0}: band 1 has a {what};",
                vrt.display()
            ),
        );
    }
}

/// `terrain-ao COMMAND volcano.tif OUT --azimuth=AZ EXTRA...` as f32, read back.
fn with_azimuth(dir: &Path, command: &str, az: &str, extra: &[&str]) -> Vec<f32> {
    let out = dir.join(format!("{command}_{az}.tif"));
    let o = Command::new(bin())
        .arg(command)
        .arg(dem_path("volcano.tif"))
        .arg(&out)
        .args([
            "--quiet",
            "--output-type",
            "f32",
            &format!("--azimuth={az}"),
        ])
        .args(extra)
        .env("GDAL_PAM_ENABLED", "NO")
        .output()
        .expect("run terrain-ao");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    common::read_band_f32(&out)
}

#[test]
fn azimuths_are_reduced_modulo_360_at_the_command_line() {
    // 1e20 is exactly 280 modulo 360 in f64.
    assert_eq!(1e20f64.rem_euclid(360.0), 280.0);
    let dir = tempfile::tempdir().unwrap();
    for (command, extra) in [
        ("ao", &["--radius", "8", "--aperture", "135"][..]),
        ("hillshade", &[][..]),
    ] {
        for (a, b) in [("1e20", "280"), ("-45", "315")] {
            let (x, y) = (
                with_azimuth(dir.path(), command, a, extra),
                with_azimuth(dir.path(), command, b, extra),
            );
            assert_eq!(x.len(), y.len());
            let differ = x
                .iter()
                .zip(&y)
                .filter(|(p, q)| p.to_bits() != q.to_bits())
                .count();
            assert_eq!(
                differ, 0,
                "{command} --azimuth {a} vs {b}: {differ} cells differ"
            );
        }
    }
}
