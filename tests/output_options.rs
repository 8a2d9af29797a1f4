//! The output as other tools see it: nodata that GDAL's statistics, `gdalwarp` (and rasterio,
//! where installed) honour, the provenance in the GDAL metadata, and the COG's creation
//! options (`--compress`, `--level`, `--blocksize`, `--overviews`, `--resampling`), also
//! through shards and `assemble`, and in the resume manifest.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{
    assert_full_cog, bin, dem_path, gdal_convert, gdalinfo, read_band_f32, read_whole, render,
    run_success,
};

/// Runs the binary with `args` (no GDAL side files), returning the output.
fn run(args: &[&str]) -> std::process::Output {
    Command::new(bin())
        .args(args)
        .env("GDAL_PAM_ENABLED", "NO")
        .env("RUST_BACKTRACE", "1")
        .output()
        .expect("run terrain-ao")
}

fn run_ok(args: &[&str]) {
    let o = run(args);
    assert!(
        o.status.success(),
        "terrain-ao {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// The value of the first `KEY=` item in a gdalinfo listing.
fn item<'a>(info: &'a str, key: &str) -> Option<&'a str> {
    let prefix = format!("{key}=");
    info.lines().find_map(|l| {
        let l = l.trim();
        l.strip_prefix(&prefix)
            .map(|v| v.split(',').next().unwrap_or(v).trim())
    })
}

fn number(info: &str, key: &str) -> f64 {
    item(info, key)
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no {key} in {info}"))
}

/// The overview sizes gdalinfo lists for band 1 ("" when none).
fn overviews(info: &str) -> Vec<String> {
    info.lines()
        .find_map(|l| l.trim().strip_prefix("Overviews: "))
        .map(|v| v.split(", ").map(str::to_string).collect())
        .unwrap_or_default()
}

/// The bundled mountain DEM with a nodata collar 40 cells wide on the left, 30 on top and
/// 40 / 30 on the right and bottom (outside the source window), nodata -9999: 14.26 % of
/// its cells.
fn collar_dem(dir: &Path) -> PathBuf {
    let out = dir.join("collar.tif");
    let src = dem_path("bigtujunga_30m.tif");
    let args = [
        "-q",
        "-a_nodata",
        "-9999",
        "-srcwin",
        "-40",
        "-30",
        "1277",
        "703",
    ];
    gdal_convert("gdal_translate", &args, &src, &out);
    out
}

/// Cells of `path`'s band 1 that are the nodata value -9999.
fn collar_cells(path: &Path) -> Vec<bool> {
    read_band_f32(path).iter().map(|&v| v == -9999.0).collect()
}

const FAST: [&str; 4] = ["--radius", "8", "--rays", "8"];

/// `path` warped to EPSG:3857 by `gdalwarp` (its defaults: nearest, the source's nodata or
/// alpha carried), as `warped.tif` in `dir`.
fn warp_to_3857(dir: &Path, path: &Path) -> PathBuf {
    let warped = dir.join("warped.tif");
    gdal_convert("gdalwarp", &["-q", "-t_srs", "EPSG:3857"], path, &warped);
    warped
}

/// `dem` rendered by [`RGB_RECIPE`] as `rgb.tif` in `dir`.
fn render_rgb(dir: &Path, dem: &Path) -> PathBuf {
    let recipe = dir.join("rgb.toml");
    std::fs::write(&recipe, RGB_RECIPE).unwrap();
    let out = dir.join("rgb.tif");
    run_ok(&[
        "render",
        recipe.to_str().unwrap(),
        dem.to_str().unwrap(),
        out.to_str().unwrap(),
        "--quiet",
    ]);
    out
}

/// `terrain-ao CMD INPUT OUTPUT --quiet ARGS...` (no GDAL side files).
fn quiet_command(cmd: &str, input: &Path, output: &Path, args: &[&str]) -> Command {
    let mut c = Command::new(bin());
    c.args([
        cmd,
        input.to_str().unwrap(),
        output.to_str().unwrap(),
        "--quiet",
    ])
    .args(args)
    .env("RUST_BACKTRACE", "1")
    .env("GDAL_PAM_ENABLED", "NO");
    c
}

/// [`quiet_command`] run, returning its output.
fn run_quiet(cmd: &str, input: &Path, output: &Path, args: &[&str]) -> std::process::Output {
    quiet_command(cmd, input, output, args)
        .output()
        .expect("run terrain-ao")
}

/// [`quiet_command`] run, asserting success.
fn run_quiet_ok(cmd: &str, input: &Path, output: &Path, args: &[&str]) {
    let what = format!("terrain-ao {cmd} {args:?}");
    run_success(&mut quiet_command(cmd, input, output, args), &what);
}

#[test]
fn integer_outputs_have_a_nodata_value_that_gdal_statistics_honour() {
    let dir = tempfile::tempdir().unwrap();
    let dem = collar_dem(dir.path());
    let holes = collar_cells(&dem);
    let n_holes = holes.iter().filter(|&&h| h).count();
    assert!(n_holes > 0 && n_holes < holes.len());
    let valid_percent = 100.0 * (holes.len() - n_holes) as f64 / holes.len() as f64;
    for ty in ["u8", "u16"] {
        let out = dir.path().join(format!("{ty}.tif"));
        let mut args = FAST.to_vec();
        args.extend(["--output-type", ty]);
        render(&dem, &out, &args);
        let info = gdalinfo(&out, &["-stats"]);
        assert_eq!(item(&info, "NoData Value"), Some("0"), "{ty}: {info}");
        assert!(
            !info.contains("Mask Flags: PER_DATASET"),
            "{ty}: a mask band is left: {info}"
        );
        let pct = number(&info, "STATISTICS_VALID_PERCENT");
        assert!(
            (pct - valid_percent).abs() < 0.01,
            "{ty}: {pct} % valid, the DEM has {valid_percent} %"
        );
        assert!(number(&info, "Minimum") >= 1.0, "{ty}: {info}");
        // Exactly the DEM's nodata cells hold 0.
        let v = read_band_f32(&out);
        let wrong = v
            .iter()
            .zip(&holes)
            .filter(|(&v, &h)| (v == 0.0) != h)
            .count();
        assert_eq!(wrong, 0, "{ty}: cells where 0 is not the DEM's nodata");
        assert_full_cog(&out);
    }
}

#[test]
fn gdalwarp_keeps_the_nodata_of_a_u8_output() {
    let dir = tempfile::tempdir().unwrap();
    let dem = collar_dem(dir.path());
    let out = dir.path().join("ao.tif");
    render(&dem, &out, &FAST);
    let warped = warp_to_3857(dir.path(), &out);
    let info = gdalinfo(&warped, &["-stats"]);
    assert_eq!(item(&info, "NoData Value"), Some("0"), "{info}");
    assert!(
        number(&info, "Minimum") >= 1.0,
        "real zeros after the warp: {info}"
    );
    let pct = number(&info, "STATISTICS_VALID_PERCENT");
    assert!(pct < 90.0 && pct > 50.0, "{pct} % valid after the warp");
    // The top-left corner lies in the collar: nodata, not data.
    let v = read_band_f32(&warped);
    assert_eq!(v[0], 0.0);
}

const RGB_RECIPE: &str = "[output]\n\
mode = \"rgb\"\n\
light = [250, 245, 230]\n\
shadow = [20, 30, 60]\n\
\n\
[[layer]]\n\
kind = \"ao\"\n\
blend = \"normal\"\n\
radius = 8\n\
rays = 8\n";

/// Band `b` (1-based) of `path` as bytes.
fn read_band_u8(path: &Path, b: usize) -> Vec<u8> {
    let ds = gdal::Dataset::open(path).expect("open");
    read_whole(&ds.rasterband(b).expect("band"))
}

#[test]
fn rgb_outputs_have_an_alpha_band_that_gdalwarp_carries() {
    let dir = tempfile::tempdir().unwrap();
    let dem = collar_dem(dir.path());
    let holes = collar_cells(&dem);
    let out = render_rgb(dir.path(), &dem);
    let info = gdalinfo(&out, &[]);
    assert!(
        info.contains("Band 4 Block=512x512 Type=Byte, ColorInterp=Alpha"),
        "{info}"
    );
    assert!(info.contains("Mask Flags: PER_DATASET ALPHA"), "{info}");
    let alpha = read_band_u8(&out, 4);
    let wrong = alpha
        .iter()
        .zip(&holes)
        .filter(|(&a, &h)| a != if h { 0 } else { 255 })
        .count();
    assert_eq!(
        wrong, 0,
        "alpha cells that are not 0 at nodata, 255 elsewhere"
    );
    assert_full_cog(&out);

    let warped = warp_to_3857(dir.path(), &out);
    let info = gdalinfo(&warped, &[]);
    assert!(
        info.contains("ColorInterp=Alpha"),
        "no alpha after the warp: {info}"
    );
    let alpha = read_band_u8(&warped, 4);
    let red = read_band_u8(&warped, 1);
    assert_eq!(alpha[0], 0, "the collar is not transparent after the warp");
    let opaque = alpha.iter().filter(|&&a| a == 255).count();
    let clear = alpha.iter().filter(|&&a| a == 0).count();
    assert!(
        opaque > alpha.len() / 2 && clear > 0,
        "{opaque} opaque, {clear} clear"
    );
    // Opaque cells carry colours between the shadow's and the light's red.
    assert!(red
        .iter()
        .zip(&alpha)
        .all(|(&r, &a)| a != 255 || (20..=250).contains(&r)));
}

#[test]
fn rasterio_reads_the_nodata_as_masked_where_it_is_installed() {
    // rasterio is not a requirement of the suite: this runs only where `import rasterio`
    // works (pip install rasterio).
    let has = Command::new("python3")
        .args(["-c", "import rasterio"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !has {
        eprintln!("skipping: rasterio is not installed for python3");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let dem = collar_dem(dir.path());
    let n_holes = collar_cells(&dem).iter().filter(|&&h| h).count();
    let out = dir.path().join("ao.tif");
    render(&dem, &out, &FAST);
    let rgb = render_rgb(dir.path(), &dem);
    let script = "import sys, rasterio\n\
                  for f in sys.argv[1:]:\n\
                  \x20   with rasterio.open(f) as d:\n\
                  \x20       print(int((d.read_masks(1) == 0).sum()))\n";
    let o = Command::new("python3")
        .args(["-c", script])
        .arg(&out)
        .arg(&rgb)
        .output()
        .expect("python3");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let counts: Vec<usize> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| l.trim().parse().unwrap())
        .collect();
    assert_eq!(counts, vec![n_holes, n_holes], "masked cells (u8, rgb)");
}

/// A `TERRAIN_AO_PARAMS` value (an inline TOML table) parsed.
fn parse_params(params: &str) -> toml::Value {
    let mut parsed: toml::Table = toml::from_str(&format!("p = {params}")).unwrap();
    parsed.remove("p").unwrap()
}

/// The four provenance items of `path`.
fn provenance(path: &Path) -> [String; 4] {
    let info = gdalinfo(path, &[]);
    [
        "TERRAIN_AO_PRODUCT",
        "TERRAIN_AO_PARAMS",
        "TERRAIN_AO_INPUT",
        "TERRAIN_AO_VERSION",
    ]
    .map(|k| {
        let prefix = format!("  {k}=");
        info.lines()
            .find_map(|l| l.strip_prefix(&prefix))
            .unwrap_or_else(|| panic!("no {k} in {info}"))
            .to_string()
    })
}

/// The product table of the manifest in the journal at `path`.
fn manifest_product(path: &Path) -> toml::Table {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.splitn(3, '\n');
    assert!(lines.next().unwrap().starts_with("terrain-ao journal "));
    let len: usize = lines
        .next()
        .unwrap()
        .strip_prefix("manifest ")
        .unwrap()
        .parse()
        .unwrap();
    let rest = lines.next().unwrap();
    let manifest: toml::Table = toml::from_str(&rest[..len]).unwrap();
    manifest["product"].as_table().unwrap().clone()
}

#[test]
fn the_output_records_its_product_parameters_and_version() {
    let dem = dem_path("bigtujunga_30m.tif");
    let dir = tempfile::tempdir().unwrap();
    let version = env!("CARGO_PKG_VERSION");
    let ao = dir.path().join("ao.tif");
    render(&dem, &ao, &["--radius", "7", "--rays", "6", "--flat", "3"]);
    let [product, params, input, v] = provenance(&ao);
    assert_eq!((product.as_str(), v.as_str()), ("ao", version));
    let input = parse_params(&input);
    assert_eq!(input["band"].as_integer(), Some(1), "{input}");
    assert_eq!(input["zfactor"].as_float(), Some(1.0), "{input}");
    let p = &parse_params(&params)["params"];
    assert_eq!(p["radius_cells"].as_float(), Some(7.0));
    assert_eq!(p["rays"].as_integer(), Some(6));
    assert_eq!(p["flat"].as_float(), Some(3.0));

    let hs = dir.path().join("hs.tif");
    run_quiet_ok(
        "hillshade",
        &dem,
        &hs,
        &["--azimuth", "300", "--zfactor", "5"],
    );
    let [product, params, input, _] = provenance(&hs);
    assert_eq!(product, "hillshade");
    assert_eq!(parse_params(&params)["azimuth_deg"].as_float(), Some(300.0));
    // The z-factor is applied to the elevations as they are read: the input item has it.
    assert_eq!(parse_params(&input)["zfactor"].as_float(), Some(5.0));

    // Two shards and their assembly: the same items as the single render, and the params are
    // the manifest's canonical form.
    let parts = dir.path().join("parts");
    for shard in ["0/2", "1/2"] {
        let args = [
            "--radius", "7", "--rays", "6", "--flat", "3", "--shard", shard,
        ];
        run_quiet_ok("ao", &dem, &parts, &args);
    }
    let product_table = manifest_product(&parts.join("part-00000-of-00002.journal"));
    let assembled = dir.path().join("assembled.tif");
    run_quiet_ok("assemble", &parts, &assembled, &[]);
    let got = provenance(&assembled);
    assert_eq!(
        got,
        provenance(&ao),
        "assembled vs single-process provenance"
    );
    assert_eq!(
        parse_params(&got[1]),
        product_table["Ao"],
        "params vs the manifest"
    );
}

/// Renders the bundled DEM as u8 with `extra` options, returning the path and gdalinfo.
fn render_with(dir: &Path, name: &str, extra: &[&str]) -> (PathBuf, String) {
    let dem = dem_path("bigtujunga_30m.tif");
    let out = dir.join(name);
    let mut args = FAST.to_vec();
    args.extend_from_slice(extra);
    render(&dem, &out, &args);
    let info = gdalinfo(&out, &[]);
    (out, info)
}

#[test]
fn compress_and_level_are_the_cogs() {
    let dir = tempfile::tempdir().unwrap();
    for (flag, shown) in [
        ("deflate", Some("DEFLATE")),
        ("zstd", Some("ZSTD")),
        ("LZW", Some("LZW")),
        ("ZsTd", Some("ZSTD")),
        ("none", None),
    ] {
        let (out, info) = render_with(dir.path(), &format!("{flag}.tif"), &["--compress", flag]);
        assert_eq!(
            item(&info, "COMPRESSION"),
            shown,
            "--compress {flag}: {info}"
        );
        assert_full_cog(&out);
    }
    // A level reaches the codec: DEFLATE's fastest level compresses least; ZSTD's sizes
    // on this raster are not monotonic in the level (GDAL's own COG of it with LEVEL=1, 9
    // and 22 is 652.8, 659.1 and 652.0 kB), so there each level only gives another file.
    let size = |codec: &str, level: Option<&str>| {
        let mut extra = vec!["--compress", codec];
        extra.extend(level.map(|l| ["--level", l]).into_iter().flatten());
        // ZSTD's top level holds more per encoding thread than the default budget leaves
        // the finish (refused, below): it takes a larger one.
        if level == Some("22") {
            extra.extend(["--memory", "1100"]);
        }
        let name = format!("{codec}-{}.tif", level.unwrap_or("default"));
        let (out, _) = render_with(dir.path(), &name, &extra);
        std::fs::metadata(out).unwrap().len()
    };
    let (d1, d12) = (size("deflate", Some("1")), size("deflate", Some("12")));
    assert!(d1 > d12, "deflate: level 1 {d1} B, level 12 {d12} B");
    let z = [None, Some("1"), Some("22")].map(|l| size("zstd", l));
    assert!(
        z[0] != z[1] && z[1] != z[2] && z[0] != z[2],
        "zstd: default, level 1 and level 22 give {z:?} B"
    );
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_terrain-ao"))
        .arg("ao")
        .arg(dem_path("bigtujunga_30m.tif"))
        .arg(dir.path().join("z22-512.tif"))
        .args([
            "--compress",
            "zstd",
            "--level",
            "22",
            "--memory",
            "512",
            "--quiet",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && !dir.path().join("z22-512.tif").exists());
    assert!(
        err.contains("invalid parameter --level: ZSTD level 22 holds")
            && err.contains("raise --memory to at least"),
        "{err}"
    );
}

#[test]
fn blocksize_and_overviews_shape_the_cog() {
    let dir = tempfile::tempdir().unwrap();
    // 1197 x 643: halving until one tile holds a level.
    for (size, levels) in [("256", 3), ("512", 2), ("1024", 1)] {
        let (out, info) = render_with(dir.path(), &format!("b{size}.tif"), &["--blocksize", size]);
        assert!(
            info.contains(&format!("Block={size}x{size} ")),
            "--blocksize {size}: {info}"
        );
        assert_eq!(overviews(&info).len(), levels, "--blocksize {size}: {info}");
        assert_full_cog(&out);
    }
    let (out, info) = render_with(dir.path(), "none.tif", &["--overviews", "none"]);
    assert!(overviews(&info).is_empty(), "--overviews none: {info}");
    assert_full_cog(&out);
    let (_, info) = render_with(dir.path(), "auto.tif", &["--overviews", "AUTO"]);
    assert_eq!(overviews(&info), vec!["598x321", "299x160"]);
}

/// Band 1 of `path` and of its first overview, with their widths.
fn base_and_overview(path: &Path) -> (Vec<u8>, usize, Vec<u8>, usize, usize) {
    let ds = gdal::Dataset::open(path).unwrap();
    let band = ds.rasterband(1).unwrap();
    let ov = band.overview(0).unwrap();
    let ((w, _), (ow, oh)) = (band.size(), ov.size());
    (read_whole(&band), w, read_whole(&ov), ow, oh)
}

#[test]
fn overview_resampling_is_nearest_or_average() {
    let dir = tempfile::tempdir().unwrap();
    // 1024 x 512 cells: the first overview halves exactly, each cell has a 2 x 2 source.
    let window = ["--window", "0", "0", "1024", "512"];
    let (near, _) = render_with(
        dir.path(),
        "near.tif",
        &[&window[..], &["--resampling", "nearest"]].concat(),
    );
    let (avg, _) = render_with(
        dir.path(),
        "avg.tif",
        &[&window[..], &["--resampling", "average"]].concat(),
    );
    let (base, w, on, ow, oh) = base_and_overview(&near);
    let (base2, _, oa, _, _) = base_and_overview(&avg);
    assert_eq!((w, ow, oh), (1024, 512, 256));
    assert_eq!(
        base, base2,
        "the full resolution does not depend on --resampling"
    );
    let (mut off_near, mut off_avg, mut differ) = (0, 0, 0);
    for r in 0..oh {
        for c in 0..ow {
            let src: Vec<u8> = [(0, 0), (1, 0), (0, 1), (1, 1)]
                .iter()
                .map(|(dc, dr)| base[(2 * r + dr) * w + 2 * c + dc])
                .collect();
            let (n, a) = (on[r * ow + c], oa[r * ow + c]);
            if !src.contains(&n) {
                off_near += 1;
            }
            let mean = src.iter().map(|&v| v as f64).sum::<f64>() / 4.0;
            if (a as f64 - mean).abs() > 1.0 {
                off_avg += 1;
            }
            differ += usize::from(n != a);
        }
    }
    assert_eq!(
        off_near, 0,
        "nearest overview cells that are none of their sources"
    );
    assert_eq!(
        off_avg, 0,
        "average overview cells more than 1 from their sources' mean"
    );
    assert!(
        differ > 1000,
        "nearest and average overviews differ at {differ} cells only"
    );
}

#[test]
fn bad_output_options_are_refused_in_one_line_before_any_file() {
    let dem = dem_path("bigtujunga_30m.tif");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.tif");
    for (args, message) in [
        (
            vec!["--level", "13"],
            "invalid parameter --level: 13; it must be between 1 and 12 for --compress deflate",
        ),
        (
            vec!["--compress", "zstd", "--level", "0"],
            "invalid parameter --level: 0; it must be between 1 and 22 for --compress zstd",
        ),
        (
            vec!["--compress", "lzw", "--level", "3"],
            "invalid parameter --level: 3; --compress lzw has no compression level",
        ),
        (
            vec!["--compress", "none", "--level", "1"],
            "invalid parameter --level: 1; --compress none has no compression level",
        ),
        (
            vec!["--blocksize", "300"],
            "invalid parameter --blocksize: 300; it must be one of 256, 512, 1024",
        ),
    ] {
        let mut all = vec!["ao", dem.to_str().unwrap(), out.to_str().unwrap()];
        all.extend(args.iter().copied());
        let o = run(&all);
        assert!(!o.status.success(), "{args:?} accepted");
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert_eq!(
            stderr.trim(),
            format!("terrain-ao: error: {message}"),
            "{args:?}"
        );
    }
    let o = run(&[
        "ao",
        dem.to_str().unwrap(),
        out.to_str().unwrap(),
        "--compress",
        "jpeg",
    ]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("[possible values: deflate, zstd, lzw, none]")
    );
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        0,
        "files were written"
    );
}

#[test]
fn output_options_are_in_the_manifest_resume_and_assemble_use_them() {
    let dem = dem_path("bigtujunga_30m.tif");
    let dir = tempfile::tempdir().unwrap();
    let parts = dir.path().join("parts");
    let shard = |shard: &str, extra: &[&str]| {
        let fixed = [
            "--radius", "6", "--rays", "4", "--block", "256", "--shard", shard,
        ];
        run_quiet("ao", &dem, &parts, &[&fixed[..], extra].concat())
    };
    let opts = [
        "--compress",
        "zstd",
        "--blocksize",
        "256",
        "--overviews",
        "none",
    ];
    for i in ["0/2", "1/2"] {
        let o = shard(i, &opts);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    // A resume with other output options is refused, naming the option.
    // `opts` with the value after `flag` replaced.
    let with = |flag: &str, value: &'static str| -> Vec<&str> {
        let mut a = opts.to_vec();
        let at = a.iter().position(|&f| f == flag).unwrap() + 1;
        a[at] = value;
        a
    };
    for (other, named) in [
        (
            with("--compress", "deflate"),
            "compress changed zstd -> deflate",
        ),
        (with("--blocksize", "512"), "blocksize changed 256 -> 512"),
        (opts[..4].to_vec(), "overviews changed none -> auto"),
        (
            [opts.as_slice(), &["--level", "5"]].concat(),
            "level changed default -> 5",
        ),
        (
            [opts.as_slice(), &["--resampling", "nearest"]].concat(),
            "resampling changed average -> nearest",
        ),
    ] {
        let mut a = other.clone();
        a.push("--resume");
        let o = shard("1/2", &a);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{other:?} resumed: {stderr}");
        assert!(stderr.contains(named), "{other:?}: {stderr}");
        assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    }
    // The assembly is laid out as the shards' manifest says.
    let out = dir.path().join("assembled.tif");
    run_quiet_ok("assemble", &parts, &out, &[]);
    let info = gdalinfo(&out, &[]);
    assert_eq!(item(&info, "COMPRESSION"), Some("ZSTD"), "{info}");
    assert!(info.contains("Block=256x256 "), "{info}");
    assert!(overviews(&info).is_empty(), "{info}");
    assert_full_cog(&out);
}
