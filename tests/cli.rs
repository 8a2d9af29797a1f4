//! End-to-end tests of `terrain-ao ao DEM OUT [flags]`: the binary is run as a user would run
//! it, and its output is read back with gdalinfo, the COG validator and the gdal crate.

mod common;

use common::{assert_one_line_failure, read_raster, render, run_ao};

use std::path::{Path, PathBuf};

use common::dem_path;
use gdal::Dataset;

/// Files in `dir` whose name ends with `.partial.tif`.
fn partial_files(dir: &Path) -> Vec<PathBuf> {
    std::fs::read_dir(dir)
        .expect("read temp dir")
        .map(|e| e.expect("dir entry").path())
        .filter(|p| p.to_string_lossy().ends_with(".partial.tif"))
        .collect()
}

/// Runs a case that must fail and checks the message and that nothing was left behind.
fn expect_failure(what: &str, dem: &Path, args: &[&str], needles: &[&str]) {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("out.tif");
    let o = run_ao(dem, &out, args);
    assert_one_line_failure(what, &o, needles);
    assert!(
        !out.exists(),
        "{what}: {} was created by a failed run",
        out.display()
    );
    assert!(
        partial_files(dir.path()).is_empty(),
        "{what}: partial files left behind: {:?}",
        partial_files(dir.path())
    );
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        0,
        "{what}: the failed run left files in the output directory"
    );
}

/// A VRT over `src` with a rotated/sheared geotransform.
fn write_rotated_vrt(src: &Path, vrt: &Path) {
    let ds = Dataset::open(src).expect("open source of the VRT");
    let (w, h) = ds.raster_size();
    let xml = format!(
        r#"<VRTDataset rasterXSize="{w}" rasterYSize="{h}">
  <GeoTransform>1000.0, 10.0, 2.5, 2000.0, 1.5, -10.0</GeoTransform>
  <VRTRasterBand dataType="Float32" band="1">
    <SimpleSource>
      <SourceFilename relativeToVRT="0">{}</SourceFilename>
      <SourceBand>1</SourceBand>
      <SrcRect xOff="0" yOff="0" xSize="{w}" ySize="{h}"/>
      <DstRect xOff="0" yOff="0" xSize="{w}" ySize="{h}"/>
    </SimpleSource>
  </VRTRasterBand>
</VRTDataset>
"#,
        src.canonicalize().expect("canonical source path").display()
    );
    std::fs::write(vrt, xml).expect("write VRT");
    // The fixture must really be what the test claims: readable, rotated.
    let v = Dataset::open(vrt).expect("open rotated VRT");
    let gt = v.geo_transform().expect("VRT geotransform");
    assert!(gt[2] != 0.0 && gt[4] != 0.0, "VRT is not rotated: {gt:?}");
    assert_eq!(v.raster_size(), (w, h));
}

#[test]
fn bad_inputs_fail_with_one_line_naming_the_problem() {
    let volcano = dem_path("volcano.tif");
    let scratch = tempfile::tempdir().expect("tempdir");

    let missing = scratch.path().join("no_such_dem.tif");
    expect_failure(
        "missing input",
        &missing,
        &[],
        &[&missing.display().to_string(), "not found"],
    );

    let text = scratch.path().join("not_a_raster.txt");
    std::fs::write(&text, "this is not a raster\n1 2 3\n").unwrap();
    expect_failure(
        "text file input",
        &text,
        &[],
        &["as a raster", "not a raster", "not recognized"],
    );

    expect_failure("--band 2 on 1 band", &volcano, &["--band", "2"], &["band"]);

    let vrt = scratch.path().join("rotated.vrt");
    write_rotated_vrt(&volcano, &vrt);
    expect_failure("rotated geotransform", &vrt, &[], &["rotat"]);

    for (args, flag) in [
        (&["--radius", "0.5"][..], "--radius"),
        (&["--radius", "20000"][..], "--radius"),
        (&["--rays", "0"][..], "--rays"),
        (&["--aperture", "0"][..], "--aperture"),
        (&["--aperture", "400"][..], "--aperture"),
        (&["--step", "0"][..], "--step"),
        (&["--step=-1"][..], "--step"),
        (&["--flat", "0.5"][..], "--flat"),
    ] {
        expect_failure(&format!("{args:?}"), &volcano, args, &[flag]);
    }

    // Output path that is an existing directory: it must stay an empty directory.
    let dir = tempfile::tempdir().expect("tempdir");
    let out_dir = dir.path().join("existing_dir");
    std::fs::create_dir(&out_dir).unwrap();
    let o = run_ao(&volcano, &out_dir, &[]);
    assert_one_line_failure("output is a directory", &o, &["directory"]);
    assert!(out_dir.is_dir());
    assert_eq!(std::fs::read_dir(&out_dir).unwrap().count(), 0);
    assert!(partial_files(dir.path()).is_empty());
    assert!(partial_files(&out_dir).is_empty());
}

/// `--step -1` (a space, as users type it) must be rejected like `--step=-1`: one line that
/// names `--step`, not clap's multi-line "unexpected argument '-1'".
#[test]
fn negative_step_with_space_fails_with_one_line_naming_the_flag() {
    expect_failure(
        "--step -1",
        &dem_path("volcano.tif"),
        &["--step", "-1"],
        &["--step"],
    );
}

// ---- minimal gdalinfo -json access (no JSON dependency) ----------------------------------

fn gdalinfo_json(path: &Path) -> String {
    common::gdalinfo(path, &["-json"])
}

/// The numbers of the first top-level-looking array `"key":[...]`.
fn json_numbers(json: &str, key: &str) -> Option<Vec<f64>> {
    let pat = format!("\"{key}\":[");
    let start = json.find(&pat)? + pat.len();
    let end = start + json[start..].find(']')?;
    Some(
        json[start..end]
            .split(',')
            .map(|s| s.trim().parse::<f64>().expect("number in array"))
            .collect(),
    )
}

/// The raw (still escaped) string value of the first `"key":"..."`.
fn json_string(json: &str, key: &str) -> Option<String> {
    let pat = format!("\"{key}\":\"");
    let start = json.find(&pat)? + pat.len();
    let mut escaped = false;
    for (i, c) in json[start..].char_indices() {
        match c {
            '\\' if !escaped => escaped = true,
            '"' if !escaped => return Some(json[start..start + i].to_string()),
            _ => escaped = false,
        }
    }
    None
}

/// The `"IMAGE_STRUCTURE":{...}` object of the dataset metadata.
fn image_structure(json: &str) -> Option<&str> {
    let pat = "\"IMAGE_STRUCTURE\":{";
    let start = json.find(pat)? + pat.len();
    let end = start + json[start..].find('}')?;
    Some(&json[start..end])
}

fn check_cog_like_input(name: &str) {
    let input = dem_path(name);
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("ao.tif");
    render(&input, &out, &["--radius", "10", "--rays", "8"]);
    assert!(partial_files(dir.path()).is_empty());

    let ji = gdalinfo_json(&input);
    let jo = gdalinfo_json(&out);
    assert_eq!(
        json_numbers(&jo, "size"),
        json_numbers(&ji, "size"),
        "{name}: size"
    );
    let (gi, go) = (
        json_numbers(&ji, "geoTransform").expect("input geotransform"),
        json_numbers(&jo, "geoTransform").expect("output geotransform"),
    );
    assert_eq!(go, gi, "{name}: geotransform");
    assert_eq!(
        json_string(&jo, "wkt"),
        json_string(&ji, "wkt"),
        "{name}: CRS"
    );
    let is = image_structure(&jo).expect("IMAGE_STRUCTURE metadata");
    assert!(
        is.contains("\"LAYOUT\":\"COG\""),
        "{name}: IMAGE_STRUCTURE lacks LAYOUT=COG: {is}"
    );

    let Some(validator) = common::cog_validator() else {
        common::skip("the COG validator (python3-gdal) is not installed");
        return;
    };
    common::assert_valid_cog(validator, &out, name);
}

#[test]
fn volcano_renders_a_valid_cog_with_the_input_georeferencing() {
    check_cog_like_input("volcano.tif");
}

#[test]
fn bigtujunga_renders_a_valid_cog_with_the_input_georeferencing() {
    check_cog_like_input("bigtujunga_30m.tif");
}

// ---- reading outputs back ---------------------------------------------------------------

/// Input nodata cells: NaN or equal to the band's nodata value (read as f64, so that large
/// sentinels compare exactly).
fn input_nodata(path: &Path) -> (usize, usize, Vec<bool>) {
    let ds = Dataset::open(path).expect("open input");
    let (w, h) = ds.raster_size();
    let band = ds.rasterband(1).expect("band 1");
    let nd = band.no_data_value();
    let raw = band
        .read_as::<f64>((0, 0), (w, h), (w, h), None)
        .expect("read input")
        .into_shape_and_vec()
        .1;
    let holes = raw
        .iter()
        .map(|&v| v.is_nan() || nd.is_some_and(|nd| v == nd))
        .collect();
    (w, h, holes)
}

#[test]
fn integer_outputs_are_the_rounded_f32_output() {
    let input = dem_path("bigtujunga_30m.tif");
    let dir = tempfile::tempdir().expect("tempdir");
    let args = ["--radius", "10", "--rays", "8"];
    let mut outs = Vec::new();
    for ty in ["f32", "u8", "u16"] {
        let out = dir.path().join(format!("ao_{ty}.tif"));
        let mut a = args.to_vec();
        a.extend_from_slice(&["--output-type", ty]);
        render(&input, &out, &a);
        outs.push(read_raster(&out));
    }
    let (f, b, s) = (&outs[0], &outs[1], &outs[2]);
    for r in [b, s] {
        assert_eq!((r.width, r.height), (f.width, f.height));
        assert_eq!(r.geotransform, f.geotransform);
    }
    let (mut lo, mut hi, mut valid) = (f32::INFINITY, f32::NEG_INFINITY, 0usize);
    // (col, row, A, expected, got); 255 A and 65535 A are exact in f64.
    let (mut bad8, mut bad16) = (Vec::new(), Vec::new());
    for i in 0..f.data.len() {
        let a = f.data[i];
        if a.is_nan() {
            assert_eq!(b.mask[i], 0, "u8 mask at f32-NaN cell {i}");
            assert_eq!(s.mask[i], 0, "u16 mask at f32-NaN cell {i}");
            assert_eq!(
                (b.data[i], s.data[i]),
                (0.0, 0.0),
                "nodata value at cell {i}"
            );
            continue;
        }
        valid += 1;
        assert!((0.0..=1.0).contains(&a), "f32 value {a} at cell {i}");
        lo = lo.min(a);
        hi = hi.max(a);
        assert_eq!(b.mask[i], 255, "u8 mask at valid cell {i}");
        assert_eq!(s.mask[i], 255, "u16 mask at valid cell {i}");
        // Valid cells are at least 1: 0 is the nodata value.
        let (e8, e16) = (
            (255.0 * a as f64).round().max(1.0),
            (65535.0 * a as f64).round().max(1.0),
        );
        let (col, row) = (i % f.width, i / f.width);
        if b.data[i] as f64 != e8 {
            bad8.push((col, row, a, e8, b.data[i]));
        }
        if s.data[i] as f64 != e16 {
            bad16.push((col, row, a, e16, s.data[i]));
        }
    }
    assert!(valid > 0, "no valid cells");
    assert!(
        bad8.is_empty() && bad16.is_empty(),
        "of {valid} valid cells, {} u8 cells differ from max(1, round(255 A)) and {} u16 cells \
         from max(1, round(65535 A)); first (col, row, A, expected, got): u8 {:?}, u16 {:?}",
        bad8.len(),
        bad16.len(),
        &bad8[..bad8.len().min(3)],
        &bad16[..bad16.len().min(3)]
    );
    // Sanity: a mountain DEM gives a real spread of values, not a constant.
    assert!(
        hi - lo > 0.2,
        "f32 range [{lo}, {hi}] is suspiciously narrow"
    );
}

fn check_nodata(name: &str) {
    let Some(input) = common::shared_dem(name) else {
        return;
    };
    let (w, h, holes) = input_nodata(&input);
    let n_holes = holes.iter().filter(|&&x| x).count();
    assert!(n_holes > 0, "{name}: fixture has no nodata cells");
    let dir = tempfile::tempdir().expect("tempdir");
    // The render as `output_type`, of the input's size.
    let rendered = |output_type: &str| {
        let out = dir.path().join(format!("ao_{output_type}.tif"));
        let args = [
            "--radius",
            "10",
            "--rays",
            "8",
            "--output-type",
            output_type,
        ];
        render(&input, &out, &args);
        let r = read_raster(&out);
        assert_eq!((r.width, r.height), (w, h));
        r
    };

    let f = rendered("f32");
    let mut wrong = Vec::new();
    for (i, (&v, &hole)) in f.data.iter().zip(&holes).enumerate() {
        if v.is_nan() != hole {
            wrong.push((i % w, i / w, hole, v));
        }
    }
    assert!(
        wrong.is_empty(),
        "{name}: f32 NaN differs from input nodata at {} cells, first (col, row, input nodata, \
         value): {:?}",
        wrong.len(),
        &wrong[..wrong.len().min(5)]
    );

    let b = rendered("u8");
    let mut wrong = Vec::new();
    for (i, (&m, &hole)) in b.mask.iter().zip(&holes).enumerate() {
        let expected = if hole { 0 } else { 255 };
        if m != expected {
            wrong.push((i % w, i / w, hole, m));
        }
    }
    assert!(
        wrong.is_empty(),
        "{name}: u8 mask wrong at {} cells, first (col, row, input nodata, mask): {:?}",
        wrong.len(),
        &wrong[..wrong.len().min(5)]
    );
}

#[test]
fn nodata_nan_holes_propagate() {
    check_nodata("slovenia_lidar_1m_nan.tif");
}

#[test]
fn nodata_sentinel_ascii_grid_propagates() {
    check_nodata("hugo_site.asc");
}

#[test]
fn geographic_input_keeps_epsg4326_and_geotransform() {
    let Some(input) = common::shared_dem("N44E005.hgt") else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("ao.tif");
    render(&input, &out, &["--radius", "5", "--output-type", "f32"]);
    let src = Dataset::open(&input).expect("open input");
    let r = read_raster(&out);
    assert_eq!((r.width, r.height), src.raster_size());
    assert_eq!(r.geotransform, src.geo_transform().unwrap());
    assert_eq!(r.epsg, Some(4326), "output CRS is not EPSG:4326");
    let jo = gdalinfo_json(&out);
    assert!(
        jo.contains("\"proj:epsg\":4326"),
        "gdalinfo does not report EPSG:4326 for the output"
    );
    let valid: Vec<f32> = r.data.iter().copied().filter(|v| !v.is_nan()).collect();
    assert!(!valid.is_empty(), "all cells are NaN");
    assert!(valid.iter().all(|v| (0.0..=1.0).contains(v)));
    let (lo, hi) = valid
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &v| {
            (l.min(v), h.max(v))
        });
    assert!(
        hi - lo > 0.2,
        "f32 range [{lo}, {hi}] is suspiciously narrow"
    );
}

#[test]
fn thread_count_does_not_change_the_result() {
    let input = dem_path("bigtujunga_30m.tif");
    let dir = tempfile::tempdir().expect("tempdir");
    let mut results = Vec::new();
    for threads in ["1", "2"] {
        let out = dir.path().join(format!("ao_t{threads}.tif"));
        render(
            &input,
            &out,
            &[
                "--radius",
                "15",
                "--rays",
                "12",
                "--flat",
                "3",
                "--output-type",
                "f32",
                "--threads",
                threads,
            ],
        );
        results.push(read_raster(&out));
    }
    let (a, b) = (&results[0], &results[1]);
    assert_eq!((a.width, a.height), (b.width, b.height));
    let diff = a
        .data
        .iter()
        .zip(&b.data)
        .position(|(x, y)| x.to_bits() != y.to_bits() && !(x.is_nan() && y.is_nan()));
    assert_eq!(
        diff,
        None,
        "--threads 1 and --threads 2 differ at cell {:?}",
        diff.map(|i| (i % a.width, i / a.width, a.data[i], b.data[i]))
    );
}
