//! Sharded renders: N separate processes each render their shard into a shared directory,
//! `assemble` makes the COG, and the result equals a single-process render cell for cell.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use common::dem_path;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_terrain-ao"))
}

fn same(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .all(|(x, y)| x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()))
}

/// `terrain-ao ao DEM OUT ARGS...`, to be run.
fn ao(dem: &Path, out: &Path, args: &[&str]) -> Command {
    let mut c = bin();
    c.arg("ao").arg(dem).arg(out).args(args);
    c
}

/// `terrain-ao assemble PARTS OUT`, to be run.
fn assemble(parts: &Path, out: &Path) -> Command {
    let mut c = bin();
    c.arg("assemble").arg(parts).arg(out);
    c
}

/// `assemble PARTS OUT` fails saying `words` and writes no OUT; returns its stderr.
fn assemble_refused(parts: &Path, out: &Path, words: &str) -> String {
    let o = assemble(parts, out).output().unwrap();
    let msg = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success() && msg.contains(words), "{msg}");
    assert!(!out.exists(), "a refused assemble wrote {}", out.display());
    msg
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{cmd:?} failed: {stderr}");
    stderr
}

const ARGS: [&str; 6] = ["--radius", "9", "--block", "128", "--output-type", "f32"];

/// The DEM of the shard tests, a temporary directory and the single-process render of the
/// DEM with [`ARGS`] in it (`single.tif`).
fn single_process_render() -> (PathBuf, tempfile::TempDir, PathBuf) {
    let dem = dem_path("bigtujunga_30m.tif");
    let dir = tempfile::tempdir().unwrap();
    let single = dir.path().join("single.tif");
    run_ok(ao(&dem, &single, &ARGS).arg("--quiet"));
    (dem, dir, single)
}

#[test]
fn shards_assemble_to_the_single_process_result() {
    let (dem, dir, single) = single_process_render();
    let expect = common::read_band_f32(&single);
    for n in [1usize, 3, 4] {
        let parts = dir.path().join(format!("parts{n}"));
        // Separate processes, started together.
        let children: Vec<_> = (0..n)
            .map(|i| {
                ao(&dem, &parts, &ARGS)
                    .args(["--shard", &format!("{i}/{n}"), "--quiet", "--threads", "1"])
                    .spawn()
                    .unwrap()
            })
            .collect();
        for mut c in children {
            assert!(c.wait().unwrap().success());
        }
        let out = dir.path().join(format!("assembled{n}.tif"));
        run_ok(assemble(&parts, &out).arg("--quiet"));
        assert!(
            same(&common::read_band_f32(&out), &expect),
            "{n} shards differ from one process"
        );
    }
}

#[test]
fn shard_index_from_slurm_environment() {
    let (dem, dir, single) = single_process_render();
    let parts = dir.path().join("parts");
    // Slurm arrays may start at any index: --array=5-6 gives IDs 5 and 6 with MIN 5.
    for id in [5, 6] {
        run_ok(
            ao(&dem, &parts, &ARGS)
                .args(["--shard", "auto", "--quiet"])
                .env("SLURM_ARRAY_TASK_ID", id.to_string())
                .env("SLURM_ARRAY_TASK_MIN", "5")
                .env("SLURM_ARRAY_TASK_COUNT", "2"),
        );
    }
    let out = dir.path().join("assembled.tif");
    run_ok(assemble(&parts, &out).arg("--quiet"));
    assert!(same(
        &common::read_band_f32(&out),
        &common::read_band_f32(&single)
    ));
    // A stepped array, --array=3-7:2: IDs 3, 5 and 7 are shards 0, 1 and 2.
    let stepped = dir.path().join("stepped");
    let slurm = |id: usize| {
        let mut c = ao(&dem, &stepped, &ARGS);
        c.args(["--shard", "auto", "--quiet"])
            .env("SLURM_ARRAY_TASK_ID", id.to_string())
            .env("SLURM_ARRAY_TASK_MIN", "3")
            .env("SLURM_ARRAY_TASK_STEP", "2")
            .env("SLURM_ARRAY_TASK_COUNT", "3");
        c
    };
    for id in [3, 5, 7] {
        run_ok(&mut slurm(id));
    }
    let out = dir.path().join("stepped.tif");
    run_ok(assemble(&stepped, &out).arg("--quiet"));
    assert!(same(
        &common::read_band_f32(&out),
        &common::read_band_f32(&single)
    ));
    // An ID off the step is refused, naming the variables.
    let o = slurm(4).output().unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("SLURM_ARRAY_TASK_STEP 2"), "{err}");
    // Kubernetes Indexed Jobs need the count flag.
    let o = ao(&dem, &dir.path().join("k8s"), &["--shard", "auto"])
        .env_remove("SLURM_ARRAY_TASK_ID")
        .env("JOB_COMPLETION_INDEX", "0")
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--shard-count"));
    // A count besides an explicit I/N would be ignored: refused instead.
    let o = ao(
        &dem,
        &dir.path().join("mixed"),
        &["--shard", "0/2", "--shard-count", "3"],
    )
    .output()
    .unwrap();
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr)
            .contains("invalid parameter --shard-count: it goes with --shard auto"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(!dir.path().join("mixed").exists());
}

#[test]
fn a_killed_shard_resumes_and_a_missing_shard_is_named() {
    let Some(dem) = common::shared_dem("N44E005.hgt") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let args = ["--radius", "14", "--block", "64", "--output-type", "f32"];
    let single = dir.path().join("single.tif");
    run_ok(ao(&dem, &single, &args).arg("--quiet"));
    let parts = dir.path().join("parts");
    let shard = |i: usize| {
        let mut c = ao(&dem, &parts, &args);
        c.args(["--shard", &format!("{i}/2")])
            .args(["--checkpoint-secs", "0", "--threads", "1"]);
        c
    };
    run_ok(&mut shard(0));
    // Assemble with shard 1 absent names it.
    let out = dir.path().join("assembled.tif");
    assemble_refused(&parts, &out, "shard(s) 1 of 2 missing");
    // Shard 1 killed part-way: assemble names the missing blocks and the shard to re-run.
    let mut child = shard(1)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let journal = parts.join("part-00001-of-00002.journal");
    let t = std::time::Instant::now();
    while t.elapsed() < Duration::from_secs(20) {
        let done = std::fs::read_to_string(&journal)
            .map(|j| j.lines().filter(|l| l.starts_with("done ")).count())
            .unwrap_or(0);
        if done >= 2 {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap();
    let status = child.wait().unwrap();
    if !status.success() {
        assemble_refused(&parts, &out, "re-run shard 1");
    }
    // Restarted, it resumes from its journal.
    let stderr = run_ok(&mut shard(1));
    if !status.success() {
        assert!(!stderr.contains(" 0 resumed"), "{stderr}");
    }
    run_ok(assemble(&parts, &out).arg("--quiet"));
    assert!(same(
        &common::read_band_f32(&out),
        &common::read_band_f32(&single)
    ));
}

#[test]
fn parts_of_different_renders_are_refused() {
    let dem = dem_path("bigtujunga_30m.tif");
    let dir = tempfile::tempdir().unwrap();
    let parts = dir.path().join("parts");
    run_ok(&mut ao(
        &dem,
        &parts,
        &["--radius", "5", "--shard", "0/2", "--quiet"],
    ));
    run_ok(&mut ao(
        &dem,
        &parts,
        &["--radius", "6", "--shard", "1/2", "--quiet"],
    ));
    let msg = assemble_refused(&parts, &dir.path().join("o.tif"), "another render");
    assert_eq!(msg.lines().count(), 1, "{msg}");
}
