//! Which writer makes the COG: terrain-ao's own (`io::tiff`) when its rows fit in the memory
//! budget, else GDAL's COG driver; both give the same cells and a valid COG.

mod common;

use std::path::Path;

use gdal::raster::Buffer;
use gdal::spatial_ref::SpatialRef;
use gdal::DriverManager;

const GDAL_SAID: &str = "COG by GDAL's driver";

/// A synthetic f32 DEM, wide for its height, in UTM 31N with 10 m cells.
fn wide_dem(path: &Path, width: usize, height: usize) {
    let z = terrain_ao::synth::mountains(width, height, 7);
    let driver = DriverManager::get_driver_by_name("GTiff").expect("GTiff driver");
    let mut ds = driver
        .create_with_band_type::<f32, _>(path, width, height, 1)
        .expect("create DEM");
    ds.set_geo_transform(&[500_000.0, 10.0, 0.0, 5_000_000.0, 0.0, -10.0])
        .expect("geotransform");
    let srs = SpatialRef::from_epsg(32631).expect("EPSG:32631");
    ds.set_spatial_ref(&srs).expect("CRS");
    let mut band = ds.rasterband(1).expect("band 1");
    let mut buf = Buffer::new((width, height), z);
    band.write((0, 0), (width, height), &mut buf)
        .expect("write DEM");
}

#[test]
fn a_cog_too_wide_for_the_budget_is_made_by_gdal_with_the_same_cells() {
    let dir = tempfile::tempdir().expect("tempdir");
    let dem = dir.path().join("wide.tif");
    // f32, 6000 cells wide: the own writer holds about 6000 * 4 * (6 * 512 + 10) bytes
    // (74 MB), more than --memory 80 leaves beside GDAL's 20 MiB cache, less than 1024 does.
    wide_dem(&dem, 6000, 200);
    let (own, gdal) = (dir.path().join("own.tif"), dir.path().join("gdal.tif"));
    let common = [
        "--radius",
        "8",
        "--rays",
        "8",
        "--output-type",
        "f32",
        "--block",
        "256",
    ];
    let said_own = common::ao_succeeds(&dem, &own, &common);
    let mut small = common.to_vec();
    small.extend(["--memory", "80"]);
    let said_gdal = common::ao_succeeds(&dem, &gdal, &small);
    assert!(!said_own.contains(GDAL_SAID), "default budget: {said_own}");
    assert!(said_gdal.contains(GDAL_SAID), "--memory 80: {said_gdal}");
    if let Some(v) = common::cog_validator() {
        common::assert_valid_cog(v, &own, "own writer's COG");
        common::assert_valid_cog(v, &gdal, "GDAL's COG");
    } else {
        common::skip("the COG validator is not installed");
    }
    let (a, b) = (common::read_raster(&own), common::read_raster(&gdal));
    assert_eq!((a.width, a.height), (b.width, b.height));
    assert_eq!(a.geotransform, b.geotransform);
    assert_eq!(a.epsg, b.epsg);
    let differ = a
        .data
        .iter()
        .zip(&b.data)
        .filter(|(x, y)| x.to_bits() != y.to_bits() && !(x.is_nan() && y.is_nan()))
        .count();
    assert_eq!(differ, 0, "cells differ between the two writers");
    let overviews = |p: &Path| {
        common::gdalinfo(p, &[])
            .lines()
            .find(|l| l.trim_start().starts_with("Overviews:"))
            .map(str::to_string)
    };
    assert_eq!(overviews(&own), overviews(&gdal));
    assert!(overviews(&own).is_some(), "the COG has overviews");
}
