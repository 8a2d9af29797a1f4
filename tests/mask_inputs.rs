//! A recipe's mask raster is read by the engine's reader with the DEM's rules (band scale and
//! offset, nodata), not by the product on a worker thread with rules of its own.

mod common;

use std::path::Path;

use common::{dem_path, read_raster};

/// Renders a recipe whose second layer is masked by `mask` (elevations 300 to 2300 m).
fn render_masked(dir: &Path, dem: &Path, mask: &Path, out: &Path) {
    let recipe = dir.join(format!(
        "{}.toml",
        out.file_stem().unwrap().to_string_lossy()
    ));
    std::fs::write(
        &recipe,
        format!(
            "[[layer]]\nkind = \"hillshade\"\n\n[[layer]]\nkind = \"constant\"\nvalue = 0.3\n\
             mask = {{ source = \"raster\", path = \"{}\", from = 300, to = 2300 }}\n",
            mask.display()
        ),
    )
    .unwrap();
    let bin = env!("CARGO_BIN_EXE_terrain-ao");
    let args = [
        "render",
        recipe.to_str().unwrap(),
        dem.to_str().unwrap(),
        out.to_str().unwrap(),
        "--quiet",
        "--output-type",
        "f32",
        "--block",
        "256",
    ];
    common::gdal_tool(bin, &args);
}

#[test]
fn a_mask_rasters_band_scale_is_applied_as_the_dems_is() {
    let dir = tempfile::tempdir().expect("tempdir");
    let dem = dem_path("bigtujunga_30m.tif");
    let d = dir.path();
    let (plain, scaled) = (d.join("plain.tif"), d.join("scaled.tif"));
    let s = |p: &Path| p.to_str().unwrap().to_string();
    common::gdal_tool(
        "gdal_translate",
        &["-q", "-ot", "Float32", &s(&dem), &s(&plain)],
    );
    // The same values stored halved, with a band scale of 2 that says so.
    common::gdal_tool(
        "gdal_translate",
        &[
            "-q",
            "-ot",
            "Float32",
            "-scale",
            "0",
            "100000",
            "0",
            "50000",
            "-a_scale",
            "2",
            &s(&dem),
            &s(&scaled),
        ],
    );
    let (a, b) = (d.join("a.tif"), d.join("b.tif"));
    render_masked(d, &dem, &plain, &a);
    render_masked(d, &dem, &scaled, &b);
    let (a, b) = (read_raster(&a), read_raster(&b));
    assert_eq!((a.width, a.height), (b.width, b.height));
    let differ = a
        .data
        .iter()
        .zip(&b.data)
        .filter(|(x, y)| x.to_bits() != y.to_bits())
        .count();
    assert_eq!(
        differ, 0,
        "cells that differ between the plain and the scaled mask"
    );
}
