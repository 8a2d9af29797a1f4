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
    // A count flag that disagrees with Slurm's is refused; one that agrees is fine.
    let o = slurm(3).args(["--shard-count", "5"]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("--shard-count 5 is not SLURM_ARRAY_TASK_COUNT 3"),
        "{err}"
    );
    run_ok(slurm(3).args(["--shard-count", "3"]));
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
    let child = shard(1)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let status = kill_after_done(child, &parts.join("part-00001-of-00002.journal"), 2);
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

/// Kills `child` once its `journal` records `n` blocks done (or after 20 s); its status.
fn kill_after_done(
    mut child: std::process::Child,
    journal: &Path,
    n: usize,
) -> std::process::ExitStatus {
    let t = std::time::Instant::now();
    while t.elapsed() < Duration::from_secs(20) {
        let done = std::fs::read_to_string(journal)
            .map(|j| j.lines().filter(|l| l.starts_with("done ")).count())
            .unwrap_or(0);
        if done >= n {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap()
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

/// The shard weights' estimate of a block's valid cells (`DemSource::estimate_valid_cells`)
/// is exact for blocks wholly valid or wholly nodata, whatever the input's layout: tiles of
/// 256 and of 16, strips of one row, and with overviews (which GDAL samples instead).
#[test]
fn block_weights_are_exact_for_whole_blocks_in_every_layout() {
    use gdal::raster::{Buffer, RasterCreationOptions};
    use terrain_ao::io::source::DemSource;
    use terrain_ao::Window;
    let dir = tempfile::tempdir().unwrap();
    let (n, block) = (3072usize, 1024usize);
    // Nodata in the top-left 2 x 1 blocks; elsewhere valid but for a disk of nodata inside
    // the bottom-right block (a mixed block).
    let mut z = vec![0f32; n * n];
    for r in 0..n {
        for c in 0..n {
            let (dr, dc) = (r as f64 - 2560.0, c as f64 - 2560.0);
            z[r * n + c] = if (c < 2 * block && r < block) || dr * dr + dc * dc < 300.0 * 300.0 {
                -9999.0
            } else {
                ((r * 7 + c * 3) % 200) as f32
            };
        }
    }
    let base = dir.path().join("base.tif");
    {
        let drv = gdal::DriverManager::get_driver_by_name("GTiff").unwrap();
        let opts =
            RasterCreationOptions::from_iter(["TILED=YES", "BLOCKXSIZE=256", "BLOCKYSIZE=256"]);
        let mut ds = drv
            .create_with_band_type_with_options::<f32, _>(&base, n, n, 1, &opts)
            .unwrap();
        ds.set_geo_transform(&[500_000.0, 1.0, 0.0, 5_000_000.0, 0.0, -1.0])
            .unwrap();
        let mut b = ds.rasterband(1).unwrap();
        b.set_no_data_value(Some(-9999.0)).unwrap();
        b.write((0, 0), (n, n), &mut Buffer::new((n, n), z.clone()))
            .unwrap();
    }
    let layouts: [(&str, &[&str]); 3] = [
        (
            "tiles16.tif",
            &[
                "-co",
                "TILED=YES",
                "-co",
                "BLOCKXSIZE=16",
                "-co",
                "BLOCKYSIZE=16",
            ],
        ),
        ("strips.tif", &["-co", "TILED=NO", "-co", "BLOCKYSIZE=1"]),
        ("overviews.tif", &["-co", "TILED=YES"]),
    ];
    let mut paths = vec![base.clone()];
    for (name, args) in layouts {
        let p = dir.path().join(name);
        common::gdal_convert("gdal_translate", args, &base, &p);
        paths.push(p);
    }
    common::gdal_tool(
        "gdaladdo",
        &[
            "-r",
            "nearest",
            paths[3].to_str().unwrap(),
            "2",
            "4",
            "8",
            "16",
        ],
    );
    for path in &paths {
        let src = DemSource::open(path, 1, 1.0).unwrap();
        let mut one_by_one = Vec::new();
        for br in 0..n / block {
            for bc in 0..n / block {
                let w = Window {
                    col: bc * block,
                    row: br * block,
                    width: block,
                    height: block,
                };
                let valid = (0..block)
                    .flat_map(|r| (0..block).map(move |c| (r, c)))
                    .filter(|&(r, c)| z[(w.row + r) * n + w.col + c] != -9999.0)
                    .count() as u64;
                let est = src.estimate_valid_cells(w).unwrap();
                one_by_one.push((w, est));
                let what = format!("{} block ({bc}, {br}): {est} of {valid}", path.display());
                match valid {
                    0 => assert_eq!(est, 0, "{what}"),
                    v if v == w.cells() as u64 => assert_eq!(est, v, "{what}"),
                    _ => assert!(est <= w.cells() as u64, "{what}"),
                }
            }
        }
        // On threads of their own, the same estimates in the same order.
        let windows: Vec<Window> = one_by_one.iter().map(|&(w, _)| w).collect();
        let expect: Vec<u64> = one_by_one.iter().map(|&(_, e)| e).collect();
        for threads in [1, 2, 4, 64] {
            assert_eq!(
                src.estimate_valid_cells_of(&windows, threads).unwrap(),
                expect,
                "{} on {threads} threads",
                path.display()
            );
        }
    }
}

/// The files of `parts` (names), sorted.
fn files_of(parts: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(parts)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// With blocks of whole tiles a shard is staged in its tile store alone: it leaves its
/// journal and tile pack, no part file and no store; killed, it resumes from the store; run
/// again complete (also with `--resume`), it keeps its pack; with its pack gone, assemble
/// names it and a re-run makes it again (`--resume` refuses, saying why), as it does a
/// damaged pack. Every assembly is the single render's file byte for byte, as is the
/// assembly of shards staged in part files (`TERRAIN_AO_WORKER_TILES=staged`), and of one
/// shard of each kind. The DEM is
/// odd-sized (2401², overview ratios above 2) with a nodata collar wider than a block (so
/// the pack has the nodata tiles of all-nodata blocks, which no worker stores).
#[test]
fn a_shard_staged_in_its_tile_store_leaves_only_its_pack_and_resumes() {
    let Some(hgt) = common::shared_dem("N44E005.hgt") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let dem = dir.path().join("collar.tif");
    common::gdal_convert(
        "gdal_translate",
        &[
            "-q",
            "-srcwin",
            "-600",
            "-600",
            "2401",
            "2401",
            "-a_nodata",
            "-32768",
        ],
        &hgt,
        &dem,
    );
    let args = ["--radius", "20", "--block", "512", "--blocksize", "256"];
    let single = dir.path().join("single.tif");
    run_ok(ao(&dem, &single, &args).arg("--quiet"));
    let same_file = |a: &Path, b: &Path| std::fs::read(a).unwrap() == std::fs::read(b).unwrap();
    let parts = dir.path().join("parts");
    let shard = |i: usize| {
        let mut c = ao(&dem, &parts, &args);
        c.args(["--shard", &format!("{i}/2")])
            .args(["--checkpoint-secs", "0", "--threads", "1"]);
        c
    };
    let stem = |i: usize| format!("part-0000{i}-of-00002");
    run_ok(&mut shard(0));
    assert_eq!(
        files_of(&parts),
        [format!("{}.journal", stem(0)), format!("{}.tiles", stem(0))],
        "a complete shard's files"
    );
    // Shard 1 killed part-way: its store and journal stay for the resume, and assemble
    // names the shard to re-run.
    let child = shard(1)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let status = kill_after_done(child, &parts.join(format!("{}.journal", stem(1))), 2);
    assert!(!status.success(), "shard 1 finished before it was killed");
    let out = dir.path().join("assembled.tif");
    assert!(parts.join(format!("{}.partial.tiles", stem(1))).exists());
    assemble_refused(&parts, &out, "re-run shard 1");
    let stderr = run_ok(&mut shard(1));
    assert!(!stderr.contains(" 0 resumed"), "{stderr}");
    assert!(
        files_of(&parts)
            .iter()
            .all(|f| !f.ends_with(".tif") && !f.contains("partial")),
        "{:?}",
        files_of(&parts)
    );
    run_ok(assemble(&parts, &out).arg("--quiet"));
    assert!(same_file(&out, &single), "assembled from the packs");

    // Run again complete: nothing computed, the pack kept as it is.
    use std::os::unix::fs::MetadataExt;
    let pack0 = parts.join(format!("{}.tiles", stem(0)));
    let before = std::fs::metadata(&pack0).unwrap();
    let stderr = run_ok(&mut shard(0));
    assert!(
        stderr.contains("already done") && stderr.contains(" 0 computed"),
        "{stderr}"
    );
    let after = std::fs::metadata(&pack0).unwrap();
    assert_eq!(
        (before.ino(), before.mtime_nsec()),
        (after.ino(), after.mtime_nsec())
    );
    let stderr = run_ok(shard(0).arg("--resume"));
    assert!(
        stderr.contains("already done") && stderr.contains(" 0 computed"),
        "{stderr}"
    );
    // Its pack gone (or another render's): named, then made again by a re-run (which
    // `--resume` refuses, saying so).
    std::fs::remove_file(&pack0).unwrap();
    std::fs::remove_file(&out).unwrap();
    assemble_refused(&parts, &out, "re-run shard 0/2");
    let o = shard(0).arg("--resume").output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("run without --resume to compute the shard again"),
        "{err}"
    );
    let stderr = run_ok(&mut shard(0));
    assert!(stderr.contains(" 0 resumed"), "{stderr}");
    run_ok(assemble(&parts, &out).arg("--quiet"));
    assert!(same_file(&out, &single), "assembled after the re-run");
    // A damaged pack (a byte of a tile flipped) is not kept by a re-run either.
    let mut bytes = std::fs::read(&pack0).unwrap();
    bytes[100] ^= 0x40;
    std::fs::write(&pack0, &bytes).unwrap();
    let stderr = run_ok(&mut shard(0));
    assert!(stderr.contains(" 0 resumed"), "{stderr}");
    std::fs::remove_file(&out).unwrap();
    run_ok(assemble(&parts, &out).arg("--quiet"));
    assert!(
        same_file(&out, &single),
        "assembled after the damaged pack's re-run"
    );

    // Staged in part files, as shards of blocks that do not hold whole tiles are: the
    // same COG.
    let staged = dir.path().join("staged");
    for i in 0..2 {
        run_ok(
            ao(&dem, &staged, &args)
                .args(["--shard", &format!("{i}/2"), "--quiet"])
                .env("TERRAIN_AO_WORKER_TILES", "staged"),
        );
    }
    assert!(staged.join(format!("{}.tif", stem(1))).exists());
    let out = dir.path().join("staged.tif");
    run_ok(assemble(&staged, &out).arg("--quiet"));
    assert!(same_file(&out, &single), "assembled from part files");
    // Its part file gone, a shard staged in one is named, and a re-run computes it again
    // (its pack alone does not make it complete).
    std::fs::remove_file(staged.join(format!("{}.tif", stem(1)))).unwrap();
    std::fs::remove_file(&out).unwrap();
    assemble_refused(&staged, &out, "re-run shard 1/2");
    let stderr = run_ok(
        ao(&dem, &staged, &args)
            .args(["--shard", "1/2"])
            .env("TERRAIN_AO_WORKER_TILES", "staged"),
    );
    assert!(stderr.contains(" 0 resumed"), "{stderr}");
    run_ok(assemble(&staged, &out).arg("--quiet"));
    assert!(
        same_file(&out, &single),
        "assembled after the part file's re-run"
    );
    // One shard of each kind in one directory (as on nodes run with other settings).
    std::fs::remove_file(parts.join(format!("{}.journal", stem(1)))).unwrap();
    std::fs::remove_file(parts.join(format!("{}.tiles", stem(1)))).unwrap();
    run_ok(
        ao(&dem, &parts, &args)
            .args(["--shard", "1/2", "--quiet"])
            .env("TERRAIN_AO_WORKER_TILES", "staged"),
    );
    assert!(parts.join(format!("{}.tif", stem(1))).exists());
    assert!(!parts.join(format!("{}.tif", stem(0))).exists());
    let out = dir.path().join("mixed.tif");
    run_ok(assemble(&parts, &out).arg("--quiet"));
    assert!(
        same_file(&out, &single),
        "assembled from a pack and a part file"
    );
    // A complete shard run again staged the other way (another `--memory` can do that)
    // is still complete: nothing computed.
    for (i, env) in [(0, "staged"), (1, "1")] {
        let stderr = run_ok(shard(i).env("TERRAIN_AO_WORKER_TILES", env));
        assert!(stderr.contains(" 0 computed"), "shard {i}, {env}: {stderr}");
    }
}
