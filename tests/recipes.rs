//! `terrain-ao render` with recipes that cannot be used: a mask raster that is missing or not
//! on the DEM's grid (size, geotransform, CRS), a malformed curve. Each fails at once with one
//! line naming the file, where the recipe gave it and what is wrong, and writes nothing.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::dem_path;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_terrain-ao"))
}

/// `gdal_translate -q ARGS SRC DST`.
fn translate(src: &Path, dst: &Path, args: &[&str]) {
    let mut all = vec!["-q"];
    all.extend_from_slice(args);
    all.push(src.to_str().unwrap());
    all.push(dst.to_str().unwrap());
    common::gdal_tool("gdal_translate", &all);
}

/// A recipe whose second layer is masked by the raster at `mask` (written as given); the
/// `path` key is on line 7.
fn mask_recipe(dir: &Path, mask: &str) -> PathBuf {
    let recipe = dir.join("masked.toml");
    std::fs::write(
        &recipe,
        format!(
            "[[layer]]\nkind = \"hillshade\"\n\n[[layer]]\nkind = \"constant\"\nvalue = 0.3\n\
             mask = {{ source = \"raster\", path = \"{mask}\", from = 300, to = 2300 }}\n"
        ),
    )
    .unwrap();
    recipe
}

/// Renders `recipe` over `dem` into `DIR/out.tif`, expecting a failure with exit code 1 and
/// one line on stderr that starts with `terrain-ao: error: ` and then `first` (where
/// `{render}` stands for the engine's context, `rendering DEM -> OUT`); no output.
fn fails_with(dir: &Path, recipe: &Path, dem: &Path, first: &str) -> String {
    let out = dir.join("out.tif");
    let o: Output = bin()
        .arg("render")
        .arg(recipe)
        .arg(dem)
        .arg(&out)
        .arg("--quiet")
        .env("RUST_BACKTRACE", "1")
        .env("GDAL_PAM_ENABLED", "NO")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert_eq!(stderr.trim_end().lines().count(), 1, "{stderr}");
    let context = format!("rendering {} -> {}", dem.display(), out.display());
    let prefix = format!("terrain-ao: error: {}", first.replace("{render}", &context));
    assert!(
        stderr.starts_with(&prefix),
        "expected the line to start with\n  {prefix}\ngot\n  {stderr}"
    );
    assert!(!out.exists(), "a failed render left {}", out.display());
    stderr
}

/// Renders the [`mask_recipe`] of the mask raster `mask` (written as `written`) over `dem`,
/// expecting it refused in a line naming the file and the recipe's line of its `path`, which
/// goes on with `rest`; returns the line.
fn mask_refused(dir: &Path, dem: &Path, written: &str, mask: &Path, rest: &str) -> String {
    let recipe = mask_recipe(dir, written);
    let first = format!(
        "{{render}}: mask raster {} ({} line 7,{rest}",
        mask.display(),
        recipe.display()
    );
    fails_with(dir, &recipe, dem, &first)
}

#[test]
fn a_missing_mask_raster_names_the_file_the_recipe_line_and_the_cause() {
    let dir = tempfile::tempdir().unwrap();
    let mask = dir.path().join("slope.tif");
    let dem = dem_path("bigtujunga_30m.tif");
    mask_refused(
        dir.path(),
        &dem,
        "slope.tif",
        &mask,
        " key `path` in [layer.mask] of [[layer]] 2): no such file",
    );
    // A file that exists but is no raster says so, naming it.
    std::fs::write(&mask, "not a raster\n").unwrap();
    let line = mask_refused(dir.path(), &dem, "slope.tif", &mask, "");
    assert!(!line.contains("NULL pointer"), "{line}");
}

#[test]
fn a_mask_raster_in_another_crs_is_refused_naming_both() {
    let dir = tempfile::tempdir().unwrap();
    let dem = dem_path("bigtujunga_30m.tif");
    let at = |recipe: &Path| format!("({} line 7, key `path`", recipe.display());

    // Same size and geotransform, the neighbouring UTM zone.
    let zone10 = dir.path().join("zone10.tif");
    translate(&dem, &zone10, &["-a_srs", "EPSG:32610"]);
    let recipe = mask_recipe(dir.path(), zone10.to_str().unwrap());
    let line = fails_with(
        dir.path(),
        &recipe,
        &dem,
        &format!(
            "{{render}}: mask raster {} {}",
            zone10.display(),
            at(&recipe)
        ),
    );
    assert!(
        line.contains("CRS EPSG:32610 differs from the DEM's EPSG:32611"),
        "{line}"
    );

    // No CRS at all on a DEM that has one.
    let bare = dir.path().join("bare.tif");
    translate(&dem, &bare, &[]);
    common::gdal_tool("gdal_edit.py", &["-a_srs", "", bare.to_str().unwrap()]);
    let recipe = mask_recipe(dir.path(), bare.to_str().unwrap());
    let line = fails_with(
        dir.path(),
        &recipe,
        &dem,
        &format!("{{render}}: mask raster {} {}", bare.display(), at(&recipe)),
    );
    assert!(
        line.contains("CRS none differs from the DEM's EPSG:32611"),
        "{line}"
    );

    // The same CRS written another way (a WKT without the EPSG code) is the same CRS.
    let wkt = dir.path().join("utm11.wkt");
    std::fs::write(
        &wkt,
        "PROJCS[\"UTM 11 North on WGS 84\",GEOGCS[\"WGS 84\",DATUM[\"WGS_1984\",\
         SPHEROID[\"WGS 84\",6378137,298.257223563]],PRIMEM[\"Greenwich\",0],\
         UNIT[\"degree\",0.0174532925199433]],PROJECTION[\"Transverse_Mercator\"],\
         PARAMETER[\"latitude_of_origin\",0],PARAMETER[\"central_meridian\",-117],\
         PARAMETER[\"scale_factor\",0.9996],PARAMETER[\"false_easting\",500000],\
         PARAMETER[\"false_northing\",0],UNIT[\"metre\",1]]",
    )
    .unwrap();
    let same = dir.path().join("same.tif");
    translate(&dem, &same, &["-a_srs", wkt.to_str().unwrap()]);
    let recipe = mask_recipe(dir.path(), same.to_str().unwrap());
    let out = dir.path().join("same-out.tif");
    let o = bin()
        .arg("render")
        .arg(&recipe)
        .arg(&dem)
        .arg(&out)
        .args(["--quiet", "--window", "0", "0", "64", "64"])
        .env("GDAL_PAM_ENABLED", "NO")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.is_file());
}

#[test]
fn a_mask_raster_on_another_grid_says_what_differs() {
    let dir = tempfile::tempdir().unwrap();
    let dem = dem_path("bigtujunga_30m.tif");
    let small = dir.path().join("small.tif");
    translate(&dem, &small, &["-srcwin", "0", "0", "100", "90"]);
    let line = mask_refused(dir.path(), &dem, small.to_str().unwrap(), &small, "");
    assert!(
        line.contains("size 100 x 90 cells differs from the DEM's 1197 x 643"),
        "{line}"
    );

    // Same size, shifted by half a kilometre.
    let shifted = dir.path().join("shifted.tif");
    let ds = gdal::Dataset::open(&dem).unwrap();
    let g = ds.geo_transform().unwrap();
    let (x0, y0) = (g[0] + 500.0, g[3]);
    let (x1, y1) = (x0 + 1197.0 * g[1], y0 + 643.0 * g[5]);
    let ullr: Vec<String> = [x0, y0, x1, y1].iter().map(|v| v.to_string()).collect();
    let mut args = vec!["-a_ullr"];
    args.extend(ullr.iter().map(String::as_str));
    translate(&dem, &shifted, &args);
    let line = mask_refused(dir.path(), &dem, shifted.to_str().unwrap(), &shifted, "");
    assert!(
        line.contains(&format!("geotransform [{x0}, 30, 0, {y0}, 0, -30] differs")),
        "{line}"
    );
}

#[test]
fn curve_points_with_three_coordinates_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let recipe = common::write_recipe(
        dir.path(),
        "curve.toml",
        "[[layer]]\nkind = \"hillshade\"\ncurve = [\n  [0, 0],\n  [0.5, 0.7, 9],\n  [1, 1]]\n",
    );
    let dem = dem_path("volcano.tif");
    fails_with(
        dir.path(),
        &recipe,
        &dem,
        &format!(
            "invalid parameter --recipe: {} line 5: `curve` in [[layer]] 1: point 1 has 3 coordinates",
            recipe.display()
        ),
    );
}

/// `details` has one check in the library: a recipe's layer and `--details` refuse the same
/// value with the same reason (the recipe's message adds the file, line and table).
#[test]
fn a_recipe_and_the_command_line_refuse_details_with_the_same_reason() {
    let dir = tempfile::tempdir().unwrap();
    let dem = dem_path("volcano.tif");
    let reason = "2; it must be in [0, 1] (1 = all detail)";

    let out = dir.path().join("ao.tif");
    let o = common::run_ao(&dem, &out, &["--details", "2", "--quiet"]);
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.starts_with(&format!(
            "terrain-ao: error: invalid parameter --details: {reason}"
        )),
        "{stderr}"
    );

    let recipe = common::write_recipe(
        dir.path(),
        "r.toml",
        "[[layer]]\nkind = \"ao\"\ndetails = 2\n",
    );
    fails_with(
        dir.path(),
        &recipe,
        &dem,
        &format!(
            "invalid parameter --recipe: {} line 3: `details` in [[layer]] 1: {reason}",
            recipe.display()
        ),
    );
}
