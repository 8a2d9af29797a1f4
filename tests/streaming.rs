//! Integration tests of the out-of-core streaming engine (`terrain-ao ao` through the block
//! pipeline): any block size and thread count gives the same raster cell for cell, the output
//! is a valid COG whatever the block/tile alignment, windows and extents are crops of the full
//! render, a VRT mosaic renders like its source, all-nodata blocks are skipped without changing
//! the result, and a finished run leaves nothing but its output behind.
//!
//! Every check decodes the rasters (gdal crate, gdalinfo, the COG validator); no file bytes
//! are compared.

mod common;

use common::{read_raster, render, run_ao, Raster};

use std::path::{Path, PathBuf};
use std::process::Command;

use common::dem_path;
use gdal::Dataset;

const PYTHON: &str = "/usr/bin/python3";

/// Output tile size of the COG.
const TILE: usize = 512;

/// The final summary line of a run without `--quiet`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Summary {
    width: usize,
    height: usize,
    blocks: usize,
    computed: usize,
    empty: usize,
    resumed: usize,
}

/// Parses `wrote OUT (W x H cells, N blocks: X computed, Y all-nodata, Z resumed) in ...`.
fn parse_summary(stderr: &str) -> Option<Summary> {
    let line = stderr.lines().rev().find(|l| l.starts_with("wrote "))?;
    let cells = line.find(" cells, ")?;
    let open = line[..cells].rfind('(')?;
    let inner = &line[open + 1..];
    let inner = &inner[..inner.find(')')?];
    // "W x H cells, N blocks: X computed, Y all-nodata, Z resumed"
    let nums: Vec<usize> = inner
        .split(|c: char| !c.is_ascii_digit())
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().ok())
        .collect::<Option<_>>()?;
    if nums.len() != 6
        || !inner.contains("cells,")
        || !inner.contains("blocks:")
        || !inner.contains("computed,")
        || !inner.contains("all-nodata,")
        || !inner.contains("resumed")
    {
        return None;
    }
    Some(Summary {
        width: nums[0],
        height: nums[1],
        blocks: nums[2],
        computed: nums[3],
        empty: nums[4],
        resumed: nums[5],
    })
}

/// Runs the binary without `--quiet` (stderr is a pipe, so a summary line, no bar), asserts
/// success, and returns the parsed summary.
fn render_with_summary(dem: &Path, out: &Path, args: &[&str]) -> Summary {
    let stderr = common::ao_succeeds(dem, out, args);
    let s = parse_summary(&stderr)
        .unwrap_or_else(|| panic!("no parsable summary line on stderr of {args:?}: {stderr}"));
    assert_eq!(
        s.computed + s.empty + s.resumed,
        s.blocks,
        "summary counts do not add up: {stderr}"
    );
    s
}

/// Names of the entries of `dir`, sorted.
fn dir_entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .expect("read temp dir")
        .map(|e| {
            e.expect("dir entry")
                .file_name()
                .to_string_lossy()
                .into_owned()
        })
        .collect();
    v.sort();
    v
}

fn usize_arg(v: usize) -> String {
    v.to_string()
}

/// `--window COL ROW WIDTH HEIGHT` for `win`.
fn window_flag(win: &[usize; 4]) -> Vec<String> {
    let mut v = vec!["--window".to_string()];
    v.extend(win.iter().map(|&x| usize_arg(x)));
    v
}

// ---- reading rasters ---------------------------------------------------------------------

/// Nodata cells of an input DEM window: NaN or equal to the band's nodata value.
fn input_nodata(path: &Path, col: usize, row: usize, w: usize, h: usize) -> Vec<bool> {
    let ds = Dataset::open(path).expect("open input");
    let band = ds.rasterband(1).expect("band 1");
    let nd = band.no_data_value();
    band.read_as::<f64>((col as isize, row as isize), (w, h), (w, h), None)
        .expect("read input")
        .into_shape_and_vec()
        .1
        .iter()
        .map(|&v| v.is_nan() || nd.is_some_and(|nd| v == nd))
        .collect()
}

fn raster_size(path: &Path) -> (usize, usize) {
    Dataset::open(path).expect("open").raster_size()
}

fn geotransform(path: &Path) -> [f64; 6] {
    Dataset::open(path)
        .expect("open")
        .geo_transform()
        .expect("geotransform")
}

/// Asserts `a == b` cell for cell (bit for bit, any NaN equals any NaN).
fn assert_same(a: &[f32], b: &[f32], width: usize, what: &str) {
    assert_cells_equal(a, b, width, what, |x, y| {
        x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan())
    });
}

fn assert_same_u8(a: &[u8], b: &[u8], width: usize, what: &str) {
    assert_cells_equal(a, b, width, what, |x, y| x == y);
}

/// Asserts that `same` holds for every pair of cells of `a` and `b` (rasters `width` cells
/// wide), naming the first cells where it does not.
fn assert_cells_equal<T: Copy + std::fmt::Debug>(
    a: &[T],
    b: &[T],
    width: usize,
    what: &str,
    same: impl Fn(T, T) -> bool,
) {
    assert_eq!(a.len(), b.len(), "{what}: sizes differ");
    let bad: Vec<(usize, usize, T, T)> = a
        .iter()
        .zip(b)
        .enumerate()
        .filter(|(_, (x, y))| !same(**x, **y))
        .map(|(i, (x, y))| (i % width, i / width, *x, *y))
        .collect();
    assert!(
        bad.is_empty(),
        "{what}: {} of {} cells differ; first (col, row, a, b): {:?}",
        bad.len(),
        a.len(),
        &bad[..bad.len().min(8)]
    );
}

/// The result is not trivially empty: enough valid cells and a real spread of values.
fn assert_plausible(r: &Raster, what: &str) {
    let valid: Vec<f32> = r.data.iter().copied().filter(|v| !v.is_nan()).collect();
    assert!(
        valid.len() * 2 > r.data.len(),
        "{what}: only {} of {} cells are valid",
        valid.len(),
        r.data.len()
    );
    let lo = valid.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = valid.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    assert!(
        (0.0..=1.0).contains(&lo) && (0.0..=1.0).contains(&hi) && hi - lo > 0.1,
        "{what}: A range [{lo}, {hi}] is implausible"
    );
}

fn assert_gt_close(a: [f64; 6], b: [f64; 6], what: &str) {
    for i in 0..6 {
        let tol = 1e-9 * a[i].abs().max(b[i].abs()).max(1.0);
        assert!(
            (a[i] - b[i]).abs() <= tol,
            "{what}: geotransform differs at [{i}]: {a:?} vs {b:?}"
        );
    }
}

// ---- 1. seamless matrix ---------------------------------------------------------------------

const PARAMS_A: &[&str] = &["--radius", "12"];
const PARAMS_B: &[&str] = &[
    "--radius",
    "8",
    "--aperture",
    "135",
    "--flat",
    "3",
    "--step",
    "0.7",
];

/// Renders window `win` (None = whole raster) of `name` with every block size and thread
/// count of the matrix and both parameter sets; all results must be identical.
fn seamless(name: &str, win: Option<[usize; 4]>, expect_nodata: bool) {
    let Some(input) = common::shared_dem(name) else {
        return;
    };
    let (rw, rh) = raster_size(&input);
    let [c, r, w, h] = win.unwrap_or([0, 0, rw, rh]);
    let holes = input_nodata(&input, c, r, w, h);
    let n_holes = holes.iter().filter(|&&x| x).count();
    if expect_nodata {
        assert!(
            n_holes > 0,
            "{name}: the window {win:?} has no nodata cells"
        );
    }
    let win_args: Vec<String> = match win {
        Some(w) => window_flag(&w),
        None => vec![],
    };
    let dir = tempfile::tempdir().expect("tempdir");

    for (pi, params) in [PARAMS_A, PARAMS_B].iter().enumerate() {
        // (block, threads); the one-block render with 1 thread is the reference.
        let runs: [(usize, usize); 6] = [
            (65536, 1),
            (65536, 2),
            (64, 1),
            (64, 2),
            (200, 2),
            (1024, 1),
        ];
        let mut reference: Option<Raster> = None;
        for (block, threads) in runs {
            let file = format!("p{pi}_b{block}_t{threads}.tif");
            let out = dir.path().join(&file);
            let (b, t) = (usize_arg(block), usize_arg(threads));
            let mut args: Vec<&str> = params.to_vec();
            args.extend(["--output-type", "f32", "--block", &b, "--threads", &t]);
            args.extend(win_args.iter().map(String::as_str));
            let s = render_with_summary(&input, &out, &args);
            let what =
                format!("{name} {win:?} params {params:?} --block {block} --threads {threads}");
            assert_eq!((s.width, s.height), (w, h), "{what}: summary size");
            assert_eq!(
                s.blocks,
                w.div_ceil(block) * h.div_ceil(block),
                "{what}: number of blocks"
            );
            assert_eq!(s.resumed, 0, "{what}: a fresh render resumed blocks");
            let got = read_raster(&out);
            assert_eq!((got.width, got.height), (w, h), "{what}: output size");
            match &reference {
                None => {
                    assert_plausible(&got, &what);
                    // NaN exactly at the input's nodata cells.
                    let wrong: Vec<usize> = got
                        .data
                        .iter()
                        .zip(&holes)
                        .enumerate()
                        .filter(|(_, (v, &hole))| v.is_nan() != hole)
                        .map(|(i, _)| i)
                        .collect();
                    assert!(
                        wrong.is_empty(),
                        "{what}: NaN differs from input nodata at {} cells (first at col {}, row {})",
                        wrong.len(),
                        wrong[0] % w,
                        wrong[0] / w
                    );
                    reference = Some(got);
                }
                Some(reference) => {
                    assert_same(
                        &reference.data,
                        &got.data,
                        w,
                        &format!("{what} vs one block"),
                    );
                    assert_eq!(
                        reference.geotransform, got.geotransform,
                        "{what}: geotransform"
                    );
                }
            }
        }
    }

    // u8 output for two block sizes: values and mask identical.
    let mut u8s = Vec::new();
    for block in [64usize, 65536] {
        let file = format!("u8_b{block}.tif");
        let out = dir.path().join(&file);
        let b = usize_arg(block);
        let mut args: Vec<&str> = PARAMS_A.to_vec();
        args.extend(["--output-type", "u8", "--block", &b]);
        args.extend(win_args.iter().map(String::as_str));
        render(&input, &out, &args);
        u8s.push(read_raster(&out));
    }
    let (a, b) = (&u8s[0], &u8s[1]);
    let what = format!("{name} {win:?} u8 --block 64 vs one block");
    assert_eq!((a.width, a.height), (w, h), "{what}: size");
    assert_same(&a.data, &b.data, w, &what);
    assert_same_u8(&a.mask, &b.mask, w, &format!("{what} (mask)"));
    let mask_holes = a.mask.iter().filter(|&&m| m == 0).count();
    assert_eq!(
        mask_holes, n_holes,
        "{what}: masked cells vs input nodata cells"
    );
}

#[test]
fn seamless_bigtujunga_projected() {
    // The whole raster: 1197 x 643, no nodata.
    seamless("bigtujunga_30m.tif", None, false);
}

#[test]
fn seamless_n44e005_geographic_with_voids() {
    // Geographic (per-row cell sizes and halos) with SRTM voids, away from the raster edges.
    seamless("N44E005.hgt", Some([560, 40, 520, 420]), true);
}

#[test]
fn seamless_slovenia_nan_holes() {
    // NaN holes in a float DEM; the window touches the west edge.
    seamless("slovenia_lidar_1m_nan.tif", Some([0, 230, 470, 390]), true);
}

// ---- 2. COG structure of a multi-block output ----------------------------------------------

fn gdalinfo(path: &Path) -> String {
    common::gdalinfo(path, &[])
}

/// The lines of gdalinfo's text output between `start` and the first line starting with
/// `end` (exclusive).
fn gdalinfo_section(info: &str, start: &str, end: &str) -> String {
    let mut out = String::new();
    let mut inside = false;
    for line in info.lines() {
        if inside && line.starts_with(end) {
            break;
        }
        if line.starts_with(start) {
            inside = true;
        }
        if inside {
            out.push_str(line);
            out.push('\n');
        }
    }
    out
}

fn gdalinfo_line<'a>(info: &'a str, prefix: &str) -> Option<&'a str> {
    info.lines().map(str::trim).find(|l| l.starts_with(prefix))
}

/// BLOCK_OFFSET_x_y of band 1 at full resolution, row-major (y outer), via GDAL's Python API.
fn tile_offsets(path: &Path, tiles_x: usize, tiles_y: usize) -> Vec<u64> {
    let script = format!(
        "import sys\nfrom osgeo import gdal\nds = gdal.Open(sys.argv[1])\nb = ds.GetRasterBand(1)\n\
         for y in range({tiles_y}):\n    for x in range({tiles_x}):\n        \
         v = b.GetMetadataItem('BLOCK_OFFSET_%d_%d' % (x, y), 'TIFF')\n        \
         print(v if v is not None else 'MISSING')\n"
    );
    let o = common::run_success(
        Command::new(PYTHON).arg("-c").arg(&script).arg(path),
        "python tile offsets",
    );
    let text = String::from_utf8(o.stdout).expect("utf-8");
    let offs: Vec<u64> = text
        .lines()
        .enumerate()
        .map(|(i, l)| {
            l.trim().parse().unwrap_or_else(|_| {
                panic!(
                    "tile ({}, {}) has no BLOCK_OFFSET: {l:?}",
                    i % tiles_x,
                    i / tiles_x
                )
            })
        })
        .collect();
    assert_eq!(offs.len(), tiles_x * tiles_y, "tile offset count");
    offs
}

fn check_cog(input: &Path, out: &Path, f32_output: bool) {
    let what = format!(
        "{} ({})",
        out.display(),
        if f32_output { "f32" } else { "u8" }
    );
    // The validator.
    if let Some(validator) = common::cog_validator() {
        common::assert_valid_cog(validator, out, &what);
    } else {
        eprintln!("skipping the COG validator: not installed");
    }

    let ii = gdalinfo(input);
    let io = gdalinfo(out);
    assert_eq!(
        gdalinfo_line(&io, "Size is"),
        gdalinfo_line(&ii, "Size is"),
        "{what}: size"
    );
    for key in ["Origin =", "Pixel Size ="] {
        let line = gdalinfo_line(&io, key);
        assert!(
            line.is_some(),
            "{what}: gdalinfo has no {key:?} line:\n{io}"
        );
        assert_eq!(line, gdalinfo_line(&ii, key), "{what}: {key}");
    }
    let crs_in = gdalinfo_section(&ii, "Coordinate System is:", "Data axis");
    let crs_out = gdalinfo_section(&io, "Coordinate System is:", "Data axis");
    assert!(crs_out.len() > 40, "{what}: no CRS in gdalinfo:\n{io}");
    assert_eq!(crs_out, crs_in, "{what}: CRS differs");
    assert_gt_close(geotransform(out), geotransform(input), &what);

    let is = gdalinfo_section(&io, "Image Structure Metadata:", "Corner Coordinates");
    assert!(
        is.lines().any(|l| l.trim() == "LAYOUT=COG"),
        "{what}: IMAGE_STRUCTURE lacks LAYOUT=COG:\n{is}"
    );
    let band = gdalinfo_section(&io, "Band 1 ", "Band 2 ");
    assert!(
        gdalinfo_line(&band, "Overviews:").is_some(),
        "{what}: band 1 has no overviews:\n{band}"
    );
    if f32_output {
        assert!(
            gdalinfo_line(&band, "NoData Value=nan").is_some(),
            "{what}: no `NoData Value=nan`:\n{band}"
        );
    } else {
        // Nodata is the value 0 (valid cells are at least 1), with no mask band.
        assert!(
            gdalinfo_line(&band, "NoData Value=0").is_some(),
            "{what}: no `NoData Value=0`:\n{band}"
        );
        assert!(
            gdalinfo_line(&band, "Mask Flags: PER_DATASET").is_none(),
            "{what}: u8 output has a mask band as well as a nodata value:\n{band}"
        );
    }

    // Full-resolution tiles of band 1: all present, in row-major order.
    let (w, h) = raster_size(out);
    let (tx, ty) = (w.div_ceil(TILE), h.div_ceil(TILE));
    let offs = tile_offsets(out, tx, ty);
    for (i, &o) in offs.iter().enumerate() {
        assert!(
            o > 0,
            "{what}: tile ({}, {}) is missing (offset 0)",
            i % tx,
            i / tx
        );
    }
    for i in 1..offs.len() {
        assert!(
            offs[i] > offs[i - 1],
            "{what}: tile offsets are not increasing in row-major order at tile ({}, {}): {offs:?}",
            i % tx,
            i / tx
        );
    }
}

#[test]
fn multi_block_output_is_a_valid_cog() {
    let input = dem_path("bigtujunga_30m.tif");
    let dir = tempfile::tempdir().expect("tempdir");
    let f = dir.path().join("ao_f32.tif");
    let s = render_with_summary(
        &input,
        &f,
        &["--radius", "12", "--output-type", "f32", "--block", "200"],
    );
    // 1197 x 643 in blocks of 200: 6 x 4 blocks, over 3 x 2 tiles of 512 (not aligned).
    assert_eq!(s.blocks, 24, "{s:?}");
    check_cog(&input, &f, true);
    let rf = read_raster(&f);
    assert_plausible(&rf, "f32 COG");

    let b = dir.path().join("ao_u8.tif");
    render(
        &input,
        &b,
        &["--radius", "12", "--output-type", "u8", "--block", "200"],
    );
    check_cog(&input, &b, false);
    // The u8 output decodes to round(255 A) of the f32 output, all cells valid.
    let rb = read_raster(&b);
    assert!(
        rb.mask.iter().all(|&m| m == 255),
        "u8: masked cells in a DEM without nodata"
    );
    let bad = rf
        .data
        .iter()
        .zip(&rb.data)
        .position(|(a, q)| (*a as f64 * 255.0).round() as f32 != *q);
    assert_eq!(bad, None, "u8 is not round(255 A) of the f32 output");
}

// ---- 3. --window and --extent ---------------------------------------------------------------

#[test]
fn window_and_extent_are_crops_of_the_full_render() {
    let input = dem_path("bigtujunga_30m.tif");
    let (rw, rh) = raster_size(&input);
    let gt = geotransform(&input);
    let dir = tempfile::tempdir().expect("tempdir");
    let common_args = ["--radius", "12", "--output-type", "f32"];
    let full_path = dir.path().join("full.tif");
    let mut full_args = common_args.to_vec();
    full_args.extend(["--block", "200"]);
    render(&input, &full_path, &full_args);
    let full = read_raster(&full_path);
    assert_eq!((full.width, full.height), (rw, rh));

    let check = |label: &str, out: &Path, [c, r, w, h]: [usize; 4]| {
        let got = read_raster(out);
        assert_eq!(
            (got.width, got.height),
            (w, h),
            "{label}: output size for window {c} {r} {w} {h}"
        );
        assert_same(&full.crop(c, r, w, h), &got.data, w, label);
        let expect = [
            gt[0] + c as f64 * gt[1],
            gt[1],
            0.0,
            gt[3] + r as f64 * gt[5],
            0.0,
            gt[5],
        ];
        assert_gt_close(got.geotransform, expect, label);
    };

    let windows: [(&str, [usize; 4]); 4] = [
        ("top-right corner", [rw - 300, 0, 300, 250]),
        ("bottom-left corner", [0, rh - 200, 250, 200]),
        ("middle", [401, 203, 333, 177]),
        ("full-height strip at the east edge", [rw - 77, 0, 77, rh]),
    ];
    for (i, (label, win)) in windows.iter().enumerate() {
        let file = format!("win{i}.tif");
        let out = dir.path().join(&file);
        let wargs = window_flag(win);
        let mut args: Vec<&str> = common_args.to_vec();
        args.extend(wargs.iter().map(String::as_str));
        // A block size that does not divide the window, so the window has several blocks.
        args.extend(["--block", "64"]);
        render(&input, &out, &args);
        check(&format!("--window {win:?} ({label})"), &out, *win);
    }

    // --extent in map units: cells that intersect the rectangle, clipped to the raster.
    // (x0, x1, y0, y1) in fractional cell coordinates (col, row); rows grow southwards.
    let extents: [(&str, [f64; 4]); 3] = [
        ("fractional edges", [100.3, 420.6, 50.2, 300.8]),
        ("whole-cell edges", [37.0, 512.0, 11.0, 400.0]),
        (
            "overhanging the south-east corner",
            [1000.5, rw as f64 + 40.0, 500.5, rh as f64 + 25.0],
        ),
    ];
    for (i, (label, [c0, c1, r0, r1])) in extents.iter().enumerate() {
        let xmin = gt[0] + c0 * gt[1];
        let xmax = gt[0] + c1 * gt[1];
        let ymax = gt[3] + r0 * gt[5];
        let ymin = gt[3] + r1 * gt[5];
        // Expected window, computed back from the map coordinates.
        let fc0 = ((xmin - gt[0]) / gt[1]).floor().max(0.0) as usize;
        let fc1 = (((xmax - gt[0]) / gt[1]).ceil() as usize).min(rw);
        let fr0 = ((ymax - gt[3]) / gt[5]).floor().max(0.0) as usize;
        let fr1 = (((ymin - gt[3]) / gt[5]).ceil() as usize).min(rh);
        let win = [fc0, fr0, fc1 - fc0, fr1 - fr0];
        // Whole-cell edges must not be widened by float noise.
        if *label == "whole-cell edges" {
            assert_eq!(win, [37, 11, 475, 389], "expected window for {label}");
        }
        let file = format!("ext{i}.tif");
        let out = dir.path().join(&file);
        let e: Vec<String> = [xmin, ymin, xmax, ymax]
            .iter()
            .map(|v| format!("{v}"))
            .collect();
        let mut args: Vec<&str> = common_args.to_vec();
        args.extend(["--block", "200", "--extent"]);
        args.extend(e.iter().map(String::as_str));
        render(&input, &out, &args);
        check(
            &format!("--extent {e:?} ({label}), window {win:?}"),
            &out,
            win,
        );
    }
}

#[test]
fn geographic_window_is_a_crop_of_the_full_render() {
    // Geographic input: per-row cell sizes; the reference cell (radius in cells) comes from
    // the raster's middle row, so a window must still be an exact crop of the full render.
    let name = "N44E005.hgt";
    let Some(input) = common::shared_dem(name) else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let args = ["--radius", "8", "--rays", "12", "--output-type", "f32"];
    let full_path = dir.path().join("full.tif");
    render(&input, &full_path, &args);
    let full = read_raster(&full_path);
    let gt = full.geotransform;
    let win = [613usize, 97, 300, 260];
    let out = dir.path().join("win.tif");
    let wargs = window_flag(&win);
    let mut a: Vec<&str> = args.to_vec();
    a.extend(wargs.iter().map(String::as_str));
    a.extend(["--block", "100"]);
    render(&input, &out, &a);
    let got = read_raster(&out);
    assert_eq!((got.width, got.height), (win[2], win[3]));
    assert!(got.data.iter().any(|v| v.is_nan()), "window has no voids");
    assert_same(
        &full.crop(win[0], win[1], win[2], win[3]),
        &got.data,
        win[2],
        "N44E005 --window 613 97 300 260",
    );
    let expect = [
        gt[0] + win[0] as f64 * gt[1],
        gt[1],
        0.0,
        gt[3] + win[1] as f64 * gt[5],
        0.0,
        gt[5],
    ];
    assert_gt_close(got.geotransform, expect, "N44E005 window geotransform");
}

// ---- 4. VRT mosaic input ---------------------------------------------------------------------

fn run_tool(cmd: &mut Command) {
    let what = format!("{cmd:?}");
    common::run_success(cmd, &what);
}

#[test]
fn vrt_mosaic_renders_like_its_source() {
    let input = dem_path("bigtujunga_30m.tif");
    let (rw, rh) = raster_size(&input);
    let dir = tempfile::tempdir().expect("tempdir");
    let tiles_dir = dir.path().join("tiles");
    std::fs::create_dir(&tiles_dir).unwrap();
    // 3 x 2 tiles of unequal sizes, with seams that align with neither blocks nor COG tiles.
    let cols = [0usize, 377, 802, rw];
    let rows = [0usize, 290, rh];
    let mut tiles: Vec<PathBuf> = Vec::new();
    for r in 0..2 {
        for c in 0..3 {
            let t = tiles_dir.join(format!("t{r}{c}.tif"));
            let (x, y, w, h) = (
                cols[c],
                rows[r],
                cols[c + 1] - cols[c],
                rows[r + 1] - rows[r],
            );
            run_tool(
                Command::new("gdal_translate")
                    .arg("-q")
                    .arg("-srcwin")
                    .args([x, y, w, h].map(usize_arg))
                    .arg(&input)
                    .arg(&t),
            );
            tiles.push(t);
        }
    }
    let vrt = dir.path().join("mosaic.vrt");
    run_tool(
        Command::new("gdalbuildvrt")
            .arg("-q")
            .arg(&vrt)
            .args(&tiles),
    );
    // The fixture is what it claims: same grid as the source.
    assert_eq!(raster_size(&vrt), (rw, rh), "VRT size");
    assert_gt_close(geotransform(&vrt), geotransform(&input), "VRT geotransform");

    let out_dir = dir.path().join("out");
    std::fs::create_dir(&out_dir).unwrap();
    for (pi, params) in [PARAMS_A, PARAMS_B].iter().enumerate() {
        let mut args: Vec<&str> = params.to_vec();
        args.extend(["--output-type", "f32", "--block", "200"]);
        let a = out_dir.join(format!("orig{pi}.tif"));
        let b = out_dir.join(format!("vrt{pi}.tif"));
        render(&input, &a, &args);
        render(&vrt, &b, &args);
        let (ra, rb) = (read_raster(&a), read_raster(&b));
        assert_eq!((rb.width, rb.height), (rw, rh));
        assert_plausible(&ra, "original");
        assert_same(
            &ra.data,
            &rb.data,
            rw,
            &format!("VRT mosaic vs original, {params:?}"),
        );
        assert_gt_close(rb.geotransform, ra.geotransform, "VRT output geotransform");
    }
}

// ---- 5. all-nodata blocks ---------------------------------------------------------------------

#[test]
fn all_nodata_blocks_are_skipped_without_changing_the_result() {
    let name = "ventoux_srtm_utm31_90m.tif";
    let Some(input) = common::shared_dem(name) else {
        return;
    };
    let (w, h) = raster_size(&input);
    let holes = input_nodata(&input, 0, 0, w, h);
    // Blocks of 64 whose cells are all nodata in the input.
    let bs = 64;
    let mut expected_empty = 0;
    for br in 0..h.div_ceil(bs) {
        for bc in 0..w.div_ceil(bs) {
            let all = (br * bs..((br + 1) * bs).min(h))
                .all(|r| (bc * bs..((bc + 1) * bs).min(w)).all(|c| holes[r * w + c]));
            expected_empty += all as usize;
        }
    }
    assert!(expected_empty > 0, "fixture: no all-nodata 64-cell block");

    let dir = tempfile::tempdir().expect("tempdir");
    let args = ["--radius", "8", "--rays", "12", "--output-type", "f32"];
    let small = dir.path().join("b64.tif");
    let mut a = args.to_vec();
    a.extend(["--block", "64"]);
    let s = render_with_summary(&input, &small, &a);
    assert_eq!((s.width, s.height), (w, h), "{s:?}");
    assert_eq!(s.blocks, w.div_ceil(bs) * h.div_ceil(bs), "{s:?}");
    assert_eq!(s.resumed, 0, "{s:?}");
    assert!(s.empty > 0, "no all-nodata block was skipped: {s:?}");
    assert_eq!(s.empty, expected_empty, "all-nodata blocks: {s:?}");

    let big = dir.path().join("b1024.tif");
    let mut a = args.to_vec();
    a.extend(["--block", "1024"]);
    let s2 = render_with_summary(&input, &big, &a);
    assert_eq!(s2.blocks, w.div_ceil(1024) * h.div_ceil(1024), "{s2:?}");

    let (rs, rb) = (read_raster(&small), read_raster(&big));
    assert_eq!((rs.width, rs.height), (w, h));
    assert_same(&rb.data, &rs.data, w, "ventoux --block 64 vs --block 1024");
    let wrong: Vec<(usize, usize, bool, f32)> = rs
        .data
        .iter()
        .zip(&holes)
        .enumerate()
        .filter(|(_, (v, &hole))| v.is_nan() != hole)
        .map(|(i, (v, &hole))| (i % w, i / w, hole, *v))
        .collect();
    assert!(
        wrong.is_empty(),
        "NaN differs from input nodata at {} cells; first (col, row, input nodata, A): {:?}",
        wrong.len(),
        &wrong[..wrong.len().min(8)]
    );
    // Skipped blocks read back as nodata in the mask too (sparse tiles).
    let masked = rs.mask.iter().filter(|&&m| m == 0).count();
    assert_eq!(
        masked,
        holes.iter().filter(|&&x| x).count(),
        "f32 mask vs nodata"
    );

    // The u8 output of the skipping run: mask 0 exactly at nodata, values as --block 1024.
    let u8_small = dir.path().join("u8_b64.tif");
    let u8_big = dir.path().join("u8_b1024.tif");
    render(
        &input,
        &u8_small,
        &["--radius", "8", "--rays", "12", "--block", "64"],
    );
    render(
        &input,
        &u8_big,
        &["--radius", "8", "--rays", "12", "--block", "1024"],
    );
    let (us, ub) = (read_raster(&u8_small), read_raster(&u8_big));
    assert_same(&ub.data, &us.data, w, "ventoux u8 --block 64 vs 1024");
    assert_same_u8(&ub.mask, &us.mask, w, "ventoux u8 mask --block 64 vs 1024");
    let mask_wrong = us
        .mask
        .iter()
        .zip(&holes)
        .position(|(&m, &hole)| (m == 0) != hole);
    assert_eq!(mask_wrong, None, "u8 mask differs from input nodata");
}

// ---- 6. nothing left behind ---------------------------------------------------------------

#[test]
fn successful_runs_leave_only_the_output() {
    // Each case renders into its own directory, which must then hold exactly the output: no
    // staging file, journal, finishing COG or sidecar (`*.partial*`). The first two commit
    // (close, fsync, reopen, journal append) after every block, with blocks that cut COG
    // tiles, so tiles are written partly, committed and merged after a reopen; their data
    // must equal a one-block render. All cases run before the directories are checked, so
    // one failure does not hide another.
    let input = dem_path("bigtujunga_30m.tif");
    let base = ["--radius", "10", "--rays", "12"];
    let cases: [(&str, &str, &[&str]); 4] = [
        (
            "f32",
            "ao.tif",
            &["--block", "200", "--checkpoint-secs", "0"],
        ),
        (
            "u8",
            "ao.tif",
            &["--block", "200", "--checkpoint-secs", "0"],
        ),
        (
            "u16",
            "ao.tif",
            &["--block", "64", "--window", "300", "100", "400", "300"],
        ),
        // An output name with several dots, in a directory with a dot (names without
        // .tif/.tiff are refused since GDAL would take them for another format).
        (
            "u8",
            "a.b/shade.v2.tif",
            &["--block", "300", "--window", "50", "60", "700", "500"],
        ),
    ];
    let mut problems = Vec::new();
    let mut dirs = Vec::new();
    for (ty, name, extra) in cases {
        let dir = tempfile::tempdir().expect("tempdir");
        let out = dir.path().join(name);
        let out_dir = out.parent().unwrap().to_path_buf();
        std::fs::create_dir_all(&out_dir).unwrap();
        let mut args: Vec<&str> = base.to_vec();
        args.extend(["--output-type", ty]);
        args.extend(extra);
        let s = render_with_summary(&input, &out, &args);
        assert_eq!(s.resumed, 0, "{args:?}: {s:?}");
        if extra.contains(&"--checkpoint-secs") {
            assert_eq!((s.blocks, s.computed), (24, 24), "{args:?}: {s:?}");
            let ref_dir = tempfile::tempdir().expect("tempdir");
            let reference = ref_dir.path().join("ref.tif");
            let mut ra: Vec<&str> = base.to_vec();
            ra.extend(["--output-type", ty, "--block", "65536"]);
            render(&input, &reference, &ra);
            let (a, b) = (read_raster(&out), read_raster(&reference));
            let what = format!("{ty}: committed-per-block render vs one block");
            assert_same(&b.data, &a.data, a.width, &what);
            assert_same_u8(&b.mask, &a.mask, a.width, &format!("{what} (mask)"));
        }
        let file = out.file_name().unwrap().to_string_lossy().into_owned();
        let entries = dir_entries(&out_dir);
        if entries != [file.clone()] {
            problems.push(format!(
                "--output-type {ty} {extra:?}: {} holds {entries:?}, expected only {file:?}",
                out_dir.display()
            ));
        }
        dirs.push(dir);
    }
    assert!(
        problems.is_empty(),
        "successful runs left files behind:\n{}",
        problems.join("\n")
    );
}

#[test]
fn summary_parser_reads_the_documented_line() {
    let s = parse_summary(
        "resuming: 1 of 2 blocks already done\nwrote /tmp/x (1197 x 643 cells, 24 blocks: 20 computed, 3 all-nodata, 1 resumed) in 0.29 s; kernel 0.03 s busy, 0.05 CPU-s on 2 threads (5.30 G samples/s); reader 0.01 CPU-s, encoding 0.00 CPU-s, writer 0.02 CPU-s\n",
    )
    .unwrap();
    assert_eq!(
        s,
        Summary {
            width: 1197,
            height: 643,
            blocks: 24,
            computed: 20,
            empty: 3,
            resumed: 1
        }
    );
    assert_eq!(parse_summary("wrote nothing"), None);
}

/// The staging file's codec (`--staging`) changes how the partial output is stored, never the
/// result: zstd, none and auto give the same cells and mask, with blocks that share tiles.
#[test]
fn staging_codec_does_not_change_the_output() {
    let dem = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/bigtujunga_30m.tif");
    let dir = tempfile::tempdir().unwrap();
    let mut outputs = Vec::new();
    for codec in ["zstd", "none", "auto"] {
        for out_type in ["u8", "f32"] {
            let out = dir.path().join(format!("{codec}_{out_type}.tif"));
            let o = run_ao(
                &dem,
                &out,
                &[
                    "--staging",
                    codec,
                    "--output-type",
                    out_type,
                    "--block",
                    "200",
                    "-q",
                ],
            );
            assert!(
                o.status.success(),
                "{codec}: {}",
                String::from_utf8_lossy(&o.stderr)
            );
            outputs.push((codec, out_type, read_raster(&out)));
        }
    }
    for (codec, out_type, r) in &outputs[2..] {
        let (_, _, first) = outputs.iter().find(|(_, t, _)| t == out_type).unwrap();
        assert_eq!(r.mask, first.mask, "{codec} {out_type}: mask");
        let same = r
            .data
            .iter()
            .zip(&first.data)
            .all(|(a, b)| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()));
        assert!(
            same,
            "{codec} {out_type}: cells differ from the zstd staging run"
        );
    }
}
