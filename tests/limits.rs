//! Engine limits on the command line: extreme `--shard`, `--threads`, `--window`, `--extent`,
//! `--memory` and `--checkpoint-secs` values are refused with one line that starts with the
//! expected words, a non-zero exit code, quickly, and without leaving a file behind; values
//! at the bounds still render.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use common::{bin, dem_path};

/// `terrain-ao SUBCOMMAND ARGS...`, killed (and reported as a failure) after `limit`: a
/// bound that does not hold must not hang the test suite or starve the machine.
fn run_with_limit(args: &[&std::ffi::OsStr], limit: Duration) -> Output {
    let mut child = Command::new(bin())
        .args(args)
        .env("RUST_BACKTRACE", "1")
        .env("GDAL_PAM_ENABLED", "NO")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run terrain-ao");
    let t = Instant::now();
    while child.try_wait().expect("wait").is_none() {
        if t.elapsed() > limit {
            let _ = child.kill();
            let o = child.wait_with_output().expect("collect output");
            panic!(
                "`terrain-ao {args:?}` still ran after {limit:?}; stderr so far: {}",
                String::from_utf8_lossy(&o.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().expect("collect output")
}

/// Runs `terrain-ao ao DEM OUT ARGS...` (at most 60 s).
fn run_ao(dem: &Path, out: &Path, args: &[&str]) -> Output {
    let mut all: Vec<&std::ffi::OsStr> = vec!["ao".as_ref(), dem.as_os_str(), out.as_os_str()];
    all.extend(args.iter().map(std::ffi::OsStr::new));
    run_with_limit(&all, Duration::from_secs(60))
}

/// Runs `terrain-ao ao DEM OUT ARGS...` ([`run_ao`]), asserting success.
fn ao_ok(dem: &Path, out: &Path, args: &[&str]) {
    let o = run_ao(dem, out, args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// Asserts a failed run: exit code 1, exactly one line on stderr starting with `first_words`,
/// no panic. Returns the line.
fn assert_refused(what: &str, o: &Output, first_words: &str) -> String {
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(
        o.status.code(),
        Some(1),
        "{what}: expected exit code 1, got {}; stderr: {stderr}",
        o.status
    );
    let lines: Vec<&str> = stderr.lines().collect();
    assert_eq!(lines.len(), 1, "{what}: expected one line, got:\n{stderr}");
    assert!(
        lines[0].starts_with(first_words),
        "{what}: expected the line to start with\n  {first_words}\ngot\n  {}",
        lines[0]
    );
    assert!(!stderr.contains("panicked"), "{what}: {stderr}");
    lines[0].to_string()
}

/// Every file under `dir` (recursively).
fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut v = Vec::new();
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                v.extend(files_under(&p));
            } else {
                v.push(p);
            }
        }
    }
    v
}

fn assert_no_files(what: &str, dir: &Path) {
    let left = files_under(dir);
    assert!(left.is_empty(), "{what}: files left behind: {left:?}");
}

/// `ao DEM OUT FLAG VALUES... --quiet` is refused with `first_words` and leaves no file in
/// OUT's directory.
fn refused_leaving_no_file(dem: &Path, out: &Path, flag: &str, values: &[&str], first_words: &str) {
    let mut args = vec![flag];
    args.extend(values);
    args.push("--quiet");
    let what = format!("{flag} {values:?}");
    assert_refused(&what, &run_ao(dem, out, &args), first_words);
    assert_no_files(&what, out.parent().expect("OUT is in a directory"));
}

/// The "rendering DEM -> OUT: " context the CLI puts before errors found once the DEM is open.
fn rendering(dem: &Path, out: &Path) -> String {
    format!(
        "terrain-ao: error: rendering {} -> {}: ",
        dem.display(),
        out.display()
    )
}

const SMALL: &str = "volcano.tif"; // 87 x 61 cells

#[test]
fn shard_counts_beyond_the_plan_are_refused_without_allocating_per_shard() {
    let dem = dem_path(SMALL);
    // 87 x 61 cells in blocks of 16: 6 x 4 = 24 blocks.
    for count in ["18446744073709551615", "4000000000", "100000000", "25"] {
        let dir = tempfile::tempdir().unwrap();
        let parts = dir.path().join("parts");
        let shard = format!("0/{count}");
        let o = run_ao(
            &dem,
            &parts,
            &["--block", "16", "--shard", &shard, "--quiet"],
        );
        let line = assert_refused(
            &format!("--shard {shard}"),
            &o,
            &format!(
                "{}invalid parameter --shard: {shard}; {count} shards for a plan of 24 blocks",
                rendering(&dem, &parts)
            ),
        );
        assert!(line.contains("--block"), "{line}");
        assert_no_files(&format!("--shard {shard}"), dir.path());
        // Not even the shards' directory: a refused run creates nothing.
        assert!(
            !parts.exists(),
            "--shard {shard} created {}",
            parts.display()
        );
    }
    // As many shards as blocks is fine, the last one included.
    let dir = tempfile::tempdir().unwrap();
    let parts = dir.path().join("parts");
    ao_ok(
        &dem,
        &parts,
        &["--block", "16", "--shard", "23/24", "--quiet"],
    );
    assert!(parts.join("part-00023-of-00024.journal").is_file());
}

#[test]
fn threads_are_bounded_by_the_machine() {
    let dem = dem_path(SMALL);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.tif");
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let max = 4 * cores;
    for n in [
        "10000".to_string(),
        (max + 1).to_string(),
        usize::MAX.to_string(),
    ] {
        let o = run_ao(&dem, &out, &["--threads", &n, "--quiet"]);
        let line = assert_refused(
            &format!("--threads {n}"),
            &o,
            &format!("terrain-ao: error: invalid parameter --threads: {n}; it must be between 1 and {max}"),
        );
        assert!(line.contains(&format!("{cores} ")), "{line}");
        assert_no_files(&format!("--threads {n}"), dir.path());
    }
    let o = run_ao(&dem, &out, &["--threads", "0", "--quiet"]);
    assert_refused(
        "--threads 0",
        &o,
        "terrain-ao: error: invalid parameter --threads: 0; it must be between 1 and",
    );
    // The bound itself renders.
    ao_ok(&dem, &out, &["--threads", &max.to_string(), "--quiet"]);
}

#[test]
fn windows_whose_end_overflows_are_refused_before_any_file() {
    let dem = dem_path(SMALL);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.tif");
    // col + width wraps round to 30 (inside the raster) without checked arithmetic.
    for w in [
        ["18446744073709551566", "0", "80", "20"],
        ["0", "18446744073709551566", "20", "80"],
        ["18446744073709551516", "0", "200", "200"],
    ] {
        refused_leaving_no_file(
            &dem,
            &out,
            "--window",
            &w,
            &format!(
                "terrain-ao: error: invalid parameter --window: col {} row {} size {}x{} ends beyond",
                w[0], w[1], w[2], w[3]
            ),
        );
    }
    // Inside the limits of usize but outside the raster: named against the raster.
    let o = run_ao(&dem, &out, &["--window", "80", "0", "8", "10", "--quiet"]);
    assert_refused(
        "--window past the edge",
        &o,
        &format!(
            "{}invalid parameter --window: col 80 row 0 size 8x10 is empty or not inside the raster (87 x 61)",
            rendering(&dem, &out)
        ),
    );
    assert_no_files("--window past the edge", dir.path());
}

#[test]
fn extents_inverted_refused_and_huge_clipped_to_the_raster() {
    let dem = dem_path(SMALL);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.tif");
    for e in [["10", "10", "5", "20"], ["10", "20", "50", "5"]] {
        refused_leaving_no_file(
            &dem,
            &out,
            "--extent",
            &e,
            &format!(
                "terrain-ao: error: invalid parameter --extent: {} {} {} {}; it must be finite XMIN YMIN XMAX YMAX with XMIN < XMAX and YMIN < YMAX",
                e[0], e[1], e[2], e[3]
            ),
        );
    }
    // The largest finite extent covers the whole raster.
    ao_ok(
        &dem,
        &out,
        &[
            "--extent", "-1.7e308", "-1.7e308", "1.7e308", "1.7e308", "--quiet",
        ],
    );
    let ds = gdal::Dataset::open(&out).unwrap();
    assert_eq!(ds.raster_size(), (87, 61));
}

#[test]
fn memory_messages_say_what_the_budget_holds_and_the_minimum_renders() {
    let dem = dem_path("bigtujunga_30m.tif");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.tif");
    let args = |mib: &str| -> Vec<String> {
        [
            "--memory", mib, "--block", "1024", "--radius", "5", "--quiet",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let run = |mib: &str| {
        let a = args(mib);
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        run_ao(&dem, &out, &a)
    };
    // 64 MiB is all fixed part: GDAL's smallest cache and the overhead.
    let line = assert_refused(
        "--memory 64",
        &run("64"),
        &format!(
            "{}invalid parameter --memory: 64 MiB; the fixed part (GDAL cache 16 MiB + 48 MiB overhead) leaves 0 MiB for",
            rendering(&dem, &out)
        ),
    );
    assert_no_files("--memory 64", dir.path());
    // The minimum it names is the real one: it renders, one MiB less does not.
    let min: usize = line
        .split("at least ")
        .nth(1)
        .and_then(|s| s.split(" MiB").next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no minimum in {line}"));
    assert!(line.contains("--block 1024"), "{line}");
    assert_refused(
        "one MiB under the minimum",
        &run(&(min - 1).to_string()),
        &format!(
            "{}invalid parameter --memory: {} MiB; the fixed part (GDAL cache",
            rendering(&dem, &out),
            min - 1
        ),
    );
    assert_no_files("one MiB under the minimum", dir.path());
    let o = run(&min.to_string());
    assert!(
        o.status.success(),
        "--memory {min}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    std::fs::remove_file(&out).unwrap();
    // Budgets whose byte count does not fit are refused, not wrapped (2^44 MiB is 2^64 bytes).
    for mib in ["17592186044416", "18446744073709551615"] {
        let o = run(mib);
        assert_refused(
            &format!("--memory {mib}"),
            &o,
            &format!(
                "terrain-ao: error: invalid parameter --memory: {mib} MiB; it must be at most"
            ),
        );
        assert_no_files(&format!("--memory {mib}"), dir.path());
    }
}

#[test]
fn assemble_refuses_a_memory_budget_that_overflows() {
    let dir = tempfile::tempdir().unwrap();
    let parts = dir.path().join("parts");
    std::fs::create_dir(&parts).unwrap();
    let out = dir.path().join("out.tif");
    let o = run_with_limit(
        &[
            "assemble".as_ref(),
            parts.as_os_str(),
            out.as_os_str(),
            "--memory".as_ref(),
            "17592186044416".as_ref(),
        ],
        Duration::from_secs(60),
    );
    assert_refused(
        "assemble --memory 2^44",
        &o,
        "terrain-ao: error: invalid parameter --memory: 17592186044416 MiB; it must be at most",
    );
    assert_no_files("assemble --memory 2^44", dir.path());
}

#[test]
fn checkpoint_seconds_are_bounded() {
    let dem = dem_path(SMALL);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.tif");
    for s in ["1e300", "86401", "inf", "NaN", "-1"] {
        let o = run_ao(&dem, &out, &["--checkpoint-secs", s, "--quiet"]);
        assert_refused(
            &format!("--checkpoint-secs {s}"),
            &o,
            "terrain-ao: error: invalid parameter --checkpoint-secs: ",
        );
        let line = String::from_utf8_lossy(&o.stderr);
        assert!(
            line.contains("it must be between 0 and 86400 seconds") && line.len() < 200,
            "{line}"
        );
        assert_no_files(&format!("--checkpoint-secs {s}"), dir.path());
    }
    let o = run_ao(&dem, &out, &["--checkpoint-secs", "1e300", "--quiet"]);
    assert!(String::from_utf8_lossy(&o.stderr).contains(": 1e300;"));
    ao_ok(&dem, &out, &["--checkpoint-secs", "86400", "--quiet"]);
}

#[test]
fn assemble_names_missing_shards_without_one_entry_per_shard() {
    let dem = dem_path(SMALL);
    let dir = tempfile::tempdir().unwrap();
    let parts = dir.path().join("parts");
    ao_ok(
        &dem,
        &parts,
        &["--block", "16", "--shard", "0/2", "--quiet"],
    );
    // A journal whose name claims a huge shard count (its manifest cannot: TOML integers
    // are 64-bit signed; the missing shards are named before any journal's own shard).
    let n = usize::MAX;
    std::fs::rename(
        parts.join("part-00000-of-00002.journal"),
        parts.join(format!("part-00000-of-{n}.journal")),
    )
    .unwrap();
    let out = dir.path().join("out.tif");
    let o = run_with_limit(
        &["assemble".as_ref(), parts.as_os_str(), out.as_os_str()],
        Duration::from_secs(60),
    );
    let line = assert_refused(
        "assemble of a huge shard count",
        &o,
        &format!(
            "terrain-ao: error: assembling {} -> {}: writing {}: shard(s) 1, 2, 3, 4, 5, 6, 7, 8, ... ({} in all) of {n} missing",
            parts.display(),
            out.display(),
            parts.display(),
            n - 1
        ),
    );
    assert!(line.len() < 400, "{line}");
    assert!(!out.exists());
}
