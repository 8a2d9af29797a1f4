//! Helpers shared by the integration tests: real DEM crops, the reference, comparisons.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use terrain_ao::engine::{ao_in_memory, NoProgress};
use terrain_ao::grid::{CellSize, Orientation, Window};
use terrain_ao::io::source::DemSource;
use terrain_ao::kernel::reference::{self, RasterRef};
use terrain_ao::kernel::{AoKernel, AoParams, Backend, FastOptions};
use terrain_ao::units::Georef;

/// `../shared/dem` next to the repository (the project's real test DEMs), or the bundled
/// `data/` directory for the files copied there.
pub fn dem_path(name: &str) -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let bundled = root.join("data").join(name);
    if bundled.exists() {
        return bundled;
    }
    root.join("..").join("shared").join("dem").join(name)
}

/// Whether CI runs these tests (`CI` set, as CI services and `.ci/run` do): there a missing
/// fixture or oracle is a failure, never a skip, so no case vanishes from a green run.
pub fn under_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| !v.is_empty() && v != "false" && v != "0")
}

/// A test that cannot run here for `why`: outside CI it says so on stderr and the caller
/// returns; under CI it fails.
pub fn skip(why: &str) {
    assert!(!under_ci(), "under CI nothing is skipped: {why}");
    eprintln!("skipping: {why}");
}

/// Whether the shared DEM `name` is present (it is on project machines and in CI). Under CI a
/// missing one fails the test instead of skipping it.
pub fn have_shared(name: &str) -> bool {
    present_or_fail(&dem_path(name), under_ci())
}

/// The path of the shared DEM `name`, or `None` (said on stderr, and the caller returns) when
/// it is absent outside CI; under CI a missing one fails the test.
pub fn shared_dem(name: &str) -> Option<PathBuf> {
    if have_shared(name) {
        Some(dem_path(name))
    } else {
        eprintln!("skipping {name}: not present");
        None
    }
}

/// Whether `path` exists; when `strict`, a missing one panics instead.
pub fn present_or_fail(path: &Path, strict: bool) -> bool {
    let there = path.exists();
    assert!(
        there || !strict,
        "test DEM {} is missing (under CI a missing test DEM is a failure)",
        path.display()
    );
    there
}

/// A crop of a real DEM in metres, with its per-row cell sizes and georeferencing.
pub struct Crop {
    pub z: Vec<f32>,
    pub width: usize,
    pub height: usize,
    pub cells: Vec<CellSize>,
    pub georef: Georef,
    pub reference_cell_m: f64,
}

impl Crop {
    pub fn load(name: &str, window: Option<Window>) -> Crop {
        let src = DemSource::open(&dem_path(name), 1, 1.0).expect("open DEM");
        let w = window.unwrap_or(Window::new(0, 0, src.width(), src.height()));
        let z = src.read_window(w).expect("read");
        let georef = *src.georef();
        let cells = (w.row..w.row_end()).map(|r| georef.cell_size(r)).collect();
        Crop {
            z,
            width: w.width,
            height: w.height,
            cells,
            reference_cell_m: georef.reference_cell_m(),
            georef,
        }
    }

    pub fn raster_ref(&self) -> RasterRef<'_> {
        RasterRef {
            z: &self.z,
            width: self.width,
            height: self.height,
            cells: &self.cells,
            orientation: self.georef.orientation(),
            reference_cell_m: self.reference_cell_m,
        }
    }

    pub fn fast(&self, params: &AoParams) -> Vec<f32> {
        self.run(&self.kernel(params, FastOptions::default()))
    }

    /// A kernel for this crop's reference cell size and orientation.
    pub fn kernel(&self, params: &AoParams, fast: FastOptions) -> AoKernel {
        AoKernel::with_fast(
            params,
            self.reference_cell_m,
            self.georef.orientation(),
            fast,
        )
        .unwrap()
    }

    /// The whole crop through `kernel` in memory, as one block.
    pub fn run(&self, kernel: &AoKernel) -> Vec<f32> {
        ao_in_memory(
            kernel,
            &self.z,
            self.width,
            self.height,
            &self.cells,
            &NoProgress,
        )
        .unwrap()
        .0
    }

    pub fn reference(&self, params: &AoParams) -> Vec<f64> {
        reference::ambient_occlusion(&self.raster_ref(), params).unwrap()
    }
}

/// AO by `k` of a synthetic `w x h` raster with square cells of `cell` metres, in memory.
pub fn ao_square(k: &AoKernel, z: &[f32], w: usize, h: usize, cell: f64) -> Vec<f32> {
    let cells = vec![CellSize { dx: cell, dy: cell }; h];
    ao_in_memory(k, z, w, h, &cells, &NoProgress).unwrap().0
}

/// The f64 reference AO of a synthetic `w x h` raster with square cells of `cell` metres.
pub fn reference_of(z: &[f32], w: usize, h: usize, cell: f64, p: &AoParams) -> Vec<f64> {
    let cells = vec![CellSize { dx: cell, dy: cell }; h];
    let r = RasterRef {
        z,
        width: w,
        height: h,
        cells: &cells,
        orientation: Orientation::default(),
        reference_cell_m: cell,
    };
    reference::ambient_occlusion(&r, p).unwrap()
}

/// Largest absolute difference over cells that are not nodata in both.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .filter(|(x, y)| !(x.is_nan() && y.is_nan()))
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max)
}

/// Max and mean absolute difference over cells valid in both; panics if nodata differs.
pub fn compare(fast: &[f32], reference: &[f64]) -> (f64, f64) {
    assert_eq!(fast.len(), reference.len());
    let (mut max, mut sum, mut n) = (0.0f64, 0.0f64, 0usize);
    for (i, (f, r)) in fast.iter().zip(reference).enumerate() {
        assert_eq!(
            f.is_nan(),
            r.is_nan(),
            "nodata differs at cell {i}: {f} vs {r}"
        );
        if r.is_nan() {
            continue;
        }
        let d = (*f as f64 - r).abs();
        max = max.max(d);
        sum += d;
        n += 1;
    }
    (max, sum / n.max(1) as f64)
}

/// Float output (so comparisons are exact A values) in blocks of 128 cells, with a durable
/// commit after every block: the flags of the renders that are killed, resumed or starved.
pub const F32_COMMIT_EVERY_BLOCK: [&str; 6] = [
    "--output-type",
    "f32",
    "--block",
    "128",
    "--checkpoint-secs",
    "0",
];

/// [`F32_COMMIT_EVERY_BLOCK`] followed by `more`.
pub fn committing_args(more: &[&'static str]) -> Vec<&'static str> {
    [&F32_COMMIT_EVERY_BLOCK[..], more].concat()
}

/// The binary under test.
pub fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_terrain-ao")
}

/// Runs `terrain-ao ao DEM OUT ARGS...` with backtraces enabled (so a panic cannot pass for
/// a one-line error) and without GDAL sidecar files.
pub fn run_ao(dem: &Path, out: &Path, args: &[&str]) -> std::process::Output {
    std::process::Command::new(bin())
        .arg("ao")
        .arg(dem)
        .arg(out)
        .args(args)
        .env("RUST_BACKTRACE", "1")
        .env("GDAL_PAM_ENABLED", "NO")
        .output()
        .expect("run terrain-ao")
}

/// Runs the binary with `--quiet`, asserting success, an empty stderr and an output file.
pub fn render(dem: &Path, out: &Path, args: &[&str]) {
    let mut all = vec!["--quiet"];
    all.extend_from_slice(args);
    let stderr = ao_succeeds(dem, out, &all);
    assert!(
        stderr.trim().is_empty(),
        "--quiet run printed on stderr: {stderr}"
    );
}

/// Runs `terrain-ao ao DEM OUT ARGS...` ([`run_ao`]), asserting success and an output file;
/// returns its stderr.
pub fn ao_succeeds(dem: &Path, out: &Path, args: &[&str]) -> String {
    let o = run_ao(dem, out, args);
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(
        o.status.success(),
        "terrain-ao ao {} {} {args:?} failed ({}): {stderr}",
        dem.display(),
        out.display(),
        o.status
    );
    assert!(out.is_file(), "{} was not written", out.display());
    stderr
}

/// GDAL's COG validator script (python3-gdal ships it in one of two places), or `None` when
/// absent. In CI (`CI` set) a missing validator is a failure, not a skip.
pub fn cog_validator() -> Option<&'static str> {
    const PLACES: [&str; 2] = [
        "/usr/share/doc/python3-gdal/examples/validate_cloud_optimized_geotiff.py",
        "/usr/lib/python3/dist-packages/osgeo_utils/samples/validate_cloud_optimized_geotiff.py",
    ];
    let found = PLACES.into_iter().find(|p| Path::new(p).exists());
    if found.is_none() && std::env::var_os("CI").is_some() {
        panic!("the COG validator of python3-gdal is missing (looked in {PLACES:?})");
    }
    found
}

/// A decoded single-band output: values, mask and georeferencing.
#[derive(Debug, Clone)]
pub struct Raster {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
    /// Mask band values (all 255 when the band has no mask).
    pub mask: Vec<u8>,
    pub geotransform: [f64; 6],
    pub epsg: Option<i32>,
}

impl Raster {
    /// The window `col, row, w, h` of this raster.
    pub fn crop(&self, col: usize, row: usize, w: usize, h: usize) -> Vec<f32> {
        assert!(col + w <= self.width && row + h <= self.height);
        (row..row + h)
            .flat_map(|r| self.data[r * self.width + col..r * self.width + col + w].to_vec())
            .collect()
    }
}

/// Reads band 1 (as f32) and its mask band of `path`.
pub fn read_raster(path: &Path) -> Raster {
    let ds = gdal::Dataset::open(path).unwrap_or_else(|e| panic!("open {}: {e}", path.display()));
    let (width, height) = ds.raster_size();
    let band = ds.rasterband(1).expect("band 1");
    let size = (width, height);
    let data = band
        .read_as::<f32>((0, 0), size, size, None)
        .expect("read band")
        .into_shape_and_vec()
        .1;
    let mask = band
        .open_mask_band()
        .expect("mask band")
        .read_as::<u8>((0, 0), size, size, None)
        .expect("read mask")
        .into_shape_and_vec()
        .1;
    Raster {
        width,
        height,
        data,
        mask,
        geotransform: ds.geo_transform().expect("geotransform"),
        epsg: ds.spatial_ref().ok().and_then(|s| s.auth_code().ok()),
    }
}

/// The back-ends a matrix test runs here: every one this CPU supports, scalar first (it
/// always runs). Prints them and the ones the CPU lacks, so that a log says what was not
/// checked on this machine.
pub fn backends(test: &str) -> Vec<Backend> {
    let ran = Backend::available();
    assert_eq!(
        ran.first(),
        Some(&Backend::Scalar),
        "{test}: the scalar back-end always runs"
    );
    let names = |v: &[Backend]| match v {
        [] => "none".to_string(),
        v => v.iter().map(|b| b.name()).collect::<Vec<_>>().join(", "),
    };
    eprintln!(
        "{test}: back-ends run: {}; this CPU lacks: {}",
        names(&ran),
        names(&Backend::lacking())
    );
    ran
}

/// `kernel` on `backend`, asserting that this is the back-end that runs: a kernel given one
/// the CPU lacks runs the scalar one, which must not pass for it.
pub fn on_backend(kernel: AoKernel, backend: Backend) -> AoKernel {
    let k = kernel.with_backend(backend);
    assert_eq!(
        k.backend().name(),
        backend.name(),
        "asked for the {} back-end",
        backend.name()
    );
    k
}

/// Runs a GDAL command-line tool quietly (no `.aux.xml` side files), asserting success.
pub fn gdal_tool(tool: &str, args: &[&str]) {
    run_success(
        std::process::Command::new(tool).args(args),
        &format!("{tool} {args:?}"),
    );
}

/// Runs the GDAL tool `tool ARGS... SRC DST` without side files, asserting success.
pub fn gdal_convert(tool: &str, args: &[&str], src: &Path, dst: &Path) {
    run_success(
        Command::new(tool).args(args).arg(src).arg(dst),
        &format!("{tool} {args:?} {} {}", src.display(), dst.display()),
    );
}

/// Runs `cmd` without GDAL sidecar files (`.aux.xml`), asserting that it succeeds; the failure
/// message names it as `what` and carries its stdout and stderr. Returns its output.
pub fn run_success(cmd: &mut Command, what: &str) -> Output {
    let o = cmd
        .env("GDAL_PAM_ENABLED", "NO")
        .output()
        .unwrap_or_else(|e| panic!("run {what}: {e}"));
    assert!(
        o.status.success(),
        "{what} failed ({}): {}{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

/// Runs GDAL's COG validator script `validator` on `path`, asserting that it passes.
pub fn assert_valid_cog(validator: &str, path: &Path, what: &str) {
    run_success(
        Command::new("/usr/bin/python3").arg(validator).arg(path),
        &format!("{what}: COG validator"),
    );
}

/// `gdalinfo ARGS PATH` (text, or JSON with `-json`), asserting success.
pub fn gdalinfo(path: &Path, args: &[&str]) -> String {
    let o = run_success(
        Command::new("gdalinfo").args(args).arg(path),
        &format!("gdalinfo {args:?} {}", path.display()),
    );
    String::from_utf8(o.stdout).expect("gdalinfo output is UTF-8")
}

/// Asserts a failed run: non-zero exit, exactly one error line on stderr (GDAL's warnings,
/// which the tool passes through like GDAL's own tools, may stand before it), no panic or
/// backtrace, and the line contains at least one of `needles` (case-insensitive). Returns
/// the line.
pub fn assert_one_line_failure(what: &str, o: &Output, needles: &[&str]) -> String {
    let stderr = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(
        !o.status.success(),
        "{what}: expected failure, got {}; stderr: {stderr}",
        o.status
    );
    let lines: Vec<&str> = stderr
        .lines()
        .filter(|l| !l.starts_with("terrain-ao: GDAL warning: "))
        .collect();
    assert_eq!(
        lines.len(),
        1,
        "{what}: expected exactly one line on stderr, got {}:\n{stderr}",
        lines.len()
    );
    let lower = stderr.to_lowercase();
    for bad in ["panicked", "backtrace", "rust_backtrace"] {
        assert!(
            !lower.contains(bad),
            "{what}: stderr mentions {bad:?}: {stderr}"
        );
    }
    assert!(
        needles.iter().any(|n| lower.contains(&n.to_lowercase())),
        "{what}: stderr does not mention any of {needles:?}: {stderr}"
    );
    lines[0].trim().to_string()
}

/// Band 1 of the raster `path`, as f32.
pub fn read_band_f32(path: &Path) -> Vec<f32> {
    let ds = gdal::Dataset::open(path).expect("open raster");
    read_whole(&ds.rasterband(1).expect("band 1"))
}

/// All of `band` (a band or one of its overviews) as `T`, row-major.
pub fn read_whole<T: gdal::raster::GdalType + Copy>(band: &gdal::raster::RasterBand) -> Vec<T> {
    let size = band.size();
    band.read_as::<T>((0, 0), size, size, None)
        .expect("read band")
        .into_shape_and_vec()
        .1
}

/// GDAL's COG validator with `--full-check=yes` (tiles and overviews read, not only the
/// layout) on `path`: it must exit 0 and call the file a valid cloud optimized GeoTIFF.
/// Without python3-gdal this is a skip ([`cog_validator`] makes it a failure under CI).
pub fn assert_full_cog(path: &Path) {
    let Some(validator) = cog_validator() else {
        skip("the COG validator (python3-gdal) is not installed");
        return;
    };
    let o = run_success(
        Command::new("/usr/bin/python3")
            .arg(validator)
            .arg("--full-check=yes")
            .arg(path),
        &format!("COG validator (--full-check=yes) on {}", path.display()),
    );
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("is a valid cloud optimized GeoTIFF"),
        "{}: {stdout}",
        path.display()
    );
}

/// Writes `text` as the recipe `name` in `dir`; returns its path.
pub fn write_recipe(dir: &Path, name: &str, text: &str) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap_or_else(|e| panic!("write {}: {e}", path.display()));
    path
}
