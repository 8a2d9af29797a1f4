//! Assembly from the shards' tile packs (`assemble::pack`, `io::tiff::tiling`): each shard
//! encodes the tiles wholly its own once, `assemble` copies them undecoded and makes only
//! those straddling shards, and the COG is the single render's byte for byte, whatever the
//! block size (aligned with the tiles or not, shards splitting block rows), tile size, odd
//! raster sizes (overview ratios above 2), output type, overviews and codec; with the packs
//! gone (the fallback: every tile made from the part files) it is the same again; shards
//! of blocks of whole tiles leave no part file at all (their packs are sealed from their
//! tile stores). A pack
//! that does not belong to its journal is not used; a damaged one is an error naming it,
//! with nothing written; a complete shard run again keeps its valid pack, or writes a
//! missing one.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

fn assemble(parts: &Path, out: &Path) -> std::process::Output {
    Command::new(common::bin())
        .arg("assemble")
        .arg(parts)
        .arg(out)
        .env("GDAL_PAM_ENABLED", "NO")
        .output()
        .expect("run assemble")
}

fn shard(dem: &Path, parts: &Path, args: &[&str], i: usize, n: usize) {
    shard_with(dem, parts, args, i, n, false);
}

/// Shard `i` of `n`; `workers`: its workers encode their blocks' base tiles into the pack
/// as they go (`TERRAIN_AO_WORKER_TILES=1`), else the shard makes every tile at its end.
fn shard_with(dem: &Path, parts: &Path, args: &[&str], i: usize, n: usize, workers: bool) {
    let shard = format!("{i}/{n}");
    let o = Command::new(common::bin())
        .arg("ao")
        .arg(dem)
        .arg(parts)
        .args(args)
        .args(["--shard", &shard, "--quiet"])
        .env("RUST_BACKTRACE", "1")
        .env("GDAL_PAM_ENABLED", "NO")
        .env("TERRAIN_AO_WORKER_TILES", if workers { "1" } else { "0" })
        .output()
        .expect("run terrain-ao");
    assert!(o.status.success(), "shard {shard} {args:?}: {o:?}");
}

fn shards(dem: &Path, parts: &Path, args: &[&str], n: usize) {
    for i in 0..n {
        shard(dem, parts, args, i, n);
    }
}

fn packs(parts: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(parts)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "tiles"))
        .collect();
    v.sort();
    v
}

fn same_file(a: &Path, b: &Path) -> bool {
    std::fs::read(a).unwrap() == std::fs::read(b).unwrap()
}

#[test]
fn assembled_from_packs_or_from_parts_alone_it_is_the_single_render() {
    let dir = tempfile::tempdir().expect("tempdir");
    for (dem, shard_count, args) in [
        // Aligned blocks, shards splitting block rows, odd sizes (ratios above 2).
        (
            "ventoux_srtm_utm31_90m.tif",
            5,
            vec!["--radius", "5", "--block", "256", "--blocksize", "256"],
        ),
        // Unaligned blocks: base tiles straddle blocks, and so shards.
        (
            "oso_landslide_1p8m.tif",
            3,
            vec![
                "--radius",
                "5",
                "--block",
                "300",
                "--output-type",
                "f32",
                "--compress",
                "zstd",
            ],
        ),
        // u16, NEAREST overviews, LZW, nodata in the DEM.
        (
            "slovenia_lidar_1m_nan.tif",
            4,
            vec![
                "--radius",
                "4",
                "--block",
                "512",
                "--blocksize",
                "256",
                "--output-type",
                "u16",
                "--resampling",
                "nearest",
                "--compress",
                "lzw",
            ],
        ),
        // No overviews, no compression, 1024 tiles.
        (
            "bigtujunga_30m.tif",
            2,
            vec![
                "--radius",
                "4",
                "--block",
                "1024",
                "--blocksize",
                "1024",
                "--overviews",
                "none",
                "--compress",
                "none",
            ],
        ),
    ] {
        let what = format!("{dem} {shard_count} shards {args:?}");
        let dem = common::dem_path(dem);
        let whole = dir.path().join("whole.tif");
        let parts = dir.path().join("parts");
        let assembled = dir.path().join("assembled.tif");
        for p in [&whole, &assembled] {
            let _ = std::fs::remove_file(p);
        }
        let _ = std::fs::remove_dir_all(&parts);
        common::render(&dem, &whole, &args);
        shards(&dem, &parts, &args, shard_count);
        assert_eq!(
            packs(&parts).len(),
            shard_count,
            "{what}: one pack per shard"
        );
        let o = assemble(&parts, &assembled);
        assert!(o.status.success(), "{what}: assemble: {o:?}");
        let said = String::from_utf8_lossy(&o.stderr);
        assert!(said.contains("copied from"), "{what}: {said}");
        assert!(
            same_file(&whole, &assembled),
            "{what}: differs from the single render"
        );

        // Shards whose workers encoded their tiles as the blocks came: the same packs'
        // tiles, the same bytes. With blocks of whole tiles they are staged in their tile
        // stores alone and leave their packs and journals only (no part file, no store).
        let parts_w = dir.path().join("parts-workers");
        let _ = std::fs::remove_dir_all(&parts_w);
        for i in 0..shard_count {
            shard_with(&dem, &parts_w, &args, i, shard_count, true);
        }
        let value = |flag: &str, default: usize| {
            args.windows(2)
                .find(|a| a[0] == flag)
                .map_or(default, |a| a[1].parse().unwrap())
        };
        let aligned = value("--block", 1024) % value("--blocksize", 512) == 0;
        let left: Vec<String> = std::fs::read_dir(&parts_w)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| !n.ends_with(".journal") && !n.ends_with(".tiles"))
            .collect();
        assert_eq!(
            left.is_empty(),
            aligned,
            "{what}: files besides the journals and packs: {left:?}"
        );
        let assembled_w = dir.path().join("assembled-workers.tif");
        let _ = std::fs::remove_file(&assembled_w);
        let o = assemble(&parts_w, &assembled_w);
        assert!(
            o.status.success(),
            "{what}: assemble (workers' packs): {o:?}"
        );
        assert!(
            same_file(&whole, &assembled_w),
            "{what}: with the workers' packs, differs from the single render"
        );

        // Without the packs every tile is made from the part files: the same bytes.
        for p in packs(&parts) {
            std::fs::remove_file(p).unwrap();
        }
        std::fs::remove_file(&assembled).unwrap();
        let o = assemble(&parts, &assembled);
        assert!(o.status.success(), "{what}: assemble without packs: {o:?}");
        assert!(
            same_file(&whole, &assembled),
            "{what}: without packs, differs from the single render"
        );
    }
}

#[test]
fn packs_that_are_not_their_journals_are_not_used_and_damaged_ones_are_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let dem = common::dem_path("ventoux_srtm_utm31_90m.tif");
    let args = ["--radius", "5", "--block", "512"];
    let whole = dir.path().join("whole.tif");
    common::render(&dem, &whole, &args);
    let parts = dir.path().join("parts");
    shards(&dem, &parts, &args, 2);
    let other = dir.path().join("other");
    shards(&dem, &other, &["--radius", "7", "--block", "512"], 2);

    // The pack of another render under shard 0's name: its digest is not shard 0's
    // journal's, so it is not used, and the tiles are made from the part file.
    let pack0 = packs(&parts)[0].clone();
    let kept = dir.path().join("pack0");
    std::fs::copy(&pack0, &kept).unwrap();
    std::fs::copy(&packs(&other)[0], &pack0).unwrap();
    let out = dir.path().join("a.tif");
    let o = assemble(&parts, &out);
    assert!(o.status.success(), "{o:?}");
    assert!(same_file(&whole, &out), "a foreign pack was used");
    std::fs::remove_file(&out).unwrap();

    // A flipped byte inside a tile of a valid pack: the assembly fails naming the pack, and
    // writes nothing.
    let mut bytes = std::fs::read(&kept).unwrap();
    bytes[100] ^= 0x40;
    std::fs::write(&pack0, &bytes).unwrap();
    let o = assemble(&parts, &out);
    assert!(!o.status.success(), "a damaged pack was accepted");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&*pack0.to_string_lossy()) && err.contains("damaged"),
        "{err}"
    );
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(!out.exists());
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("a.tif"))
        .collect();
    assert!(left.is_empty(), "{left:?}");

    // Running the complete shard again writes its pack anew (nothing is computed), and the
    // assembly then copies it.
    std::fs::remove_file(&pack0).unwrap();
    let partial = PathBuf::from(format!("{}.partial", pack0.display()));
    std::fs::write(&partial, b"a pack cut short").unwrap();
    shard(&dem, &parts, &args, 0, 2);
    assert!(!partial.exists(), "the cut-short pack was left");
    assert!(pack0.exists());
    // The same tiles (their order in the file is the order the workers made them in).
    assert_eq!(
        std::fs::metadata(&pack0).unwrap().len(),
        std::fs::metadata(&kept).unwrap().len(),
        "the rewritten pack differs"
    );
    let o = assemble(&parts, &out);
    assert!(o.status.success(), "{o:?}");
    assert!(same_file(&whole, &out));

    // And a valid pack is kept as it is: same file, not rewritten.
    use std::os::unix::fs::MetadataExt;
    let before = std::fs::metadata(&pack0).unwrap();
    shard(&dem, &parts, &args, 0, 2);
    let after = std::fs::metadata(&pack0).unwrap();
    assert_eq!(
        (before.ino(), before.mtime_nsec()),
        (after.ino(), after.mtime_nsec())
    );
}
