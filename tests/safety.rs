//! The tool never destroys an input and never finishes a corrupt output: an output path that
//! names an input (directly, through `./`, a hard link or a symlink, a VRT's source, a recipe's
//! mask, a part file, or a file the tool writes beside OUT), a special file at OUT, an output
//! name GDAL would write another format for, and a second render to the same OUT are refused
//! with one line, leaving every file as it was; a failed `assemble` leaves nothing behind.
//!
//! Each case runs the binary in a temporary directory (relative paths, so the messages are
//! exact) and compares the whole directory before and after, byte for byte.

mod common;

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::dem_path;

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_terrain-ao"));
    c.env("RUST_BACKTRACE", "1").env("GDAL_PAM_ENABLED", "NO");
    c
}

/// What a run ended with.
struct Ran {
    success: bool,
    code: Option<i32>,
    stderr: String,
}

/// Waits for `child` to end and reads its piped stderr.
fn wait_with_stderr(child: &mut Child) -> (std::process::ExitStatus, String) {
    let status = child.wait().expect("wait");
    let mut stderr = String::new();
    child
        .stderr
        .take()
        .expect("piped stderr")
        .read_to_string(&mut stderr)
        .expect("read stderr");
    (status, stderr)
}

/// Runs `args` in `dir`; a run that has not ended after `limit` is killed and reported as a
/// failure of the test (a render that waits on a FIFO would otherwise hang the suite).
fn run_in(dir: &Path, args: &[&str], limit: Duration) -> Ran {
    let mut child = bin()
        .args(args)
        .current_dir(dir)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn terrain-ao");
    let t0 = Instant::now();
    loop {
        if child.try_wait().expect("try_wait").is_some() {
            let (status, stderr) = wait_with_stderr(&mut child);
            return Ran {
                success: status.success(),
                code: status.code(),
                stderr,
            };
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "`terrain-ao {}` did not end within {limit:?}",
                args.join(" ")
            );
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn run(dir: &Path, args: &[&str]) -> Ran {
    run_in(dir, args, Duration::from_secs(120))
}

fn run_ok(dir: &Path, args: &[&str]) {
    let r = run(dir, args);
    assert!(
        r.success,
        "`terrain-ao {}` failed: {}",
        args.join(" "),
        r.stderr
    );
}

/// Everything under `dir`: regular files by content, symlinks by target, other files by
/// type (never opened: reading a FIFO would block).
fn snapshot(dir: &Path) -> BTreeMap<PathBuf, String> {
    use std::os::unix::fs::FileTypeExt;
    let mut all = BTreeMap::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).expect("read dir") {
            let p = e.expect("dir entry").path();
            let t = std::fs::symlink_metadata(&p).expect("lstat").file_type();
            let what = if t.is_symlink() {
                format!("symlink to {}", std::fs::read_link(&p).unwrap().display())
            } else if t.is_dir() {
                todo.push(p.clone());
                "directory".to_string()
            } else if t.is_file() {
                let bytes = std::fs::read(&p).expect("read file");
                format!("{} bytes, FNV {:016x}", bytes.len(), fnv(&bytes))
            } else if t.is_fifo() {
                "fifo".to_string()
            } else if t.is_socket() {
                "socket".to_string()
            } else {
                "other".to_string()
            };
            all.insert(p.strip_prefix(dir).unwrap().to_path_buf(), what);
        }
    }
    all
}

fn fnv(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// Runs a command that must be refused: non-zero exit (1, not clap's 2), one line on stderr
/// that starts with `prefix`, and every file under `dir` exactly as before.
fn refused(what: &str, dir: &Path, args: &[&str], prefix: &str) {
    let before = snapshot(dir);
    let r = run_in(dir, args, Duration::from_secs(60));
    let after = snapshot(dir);
    assert!(
        !r.success,
        "{what}: `terrain-ao {}` exited 0; the directory went from {before:#?} to {after:#?}",
        args.join(" ")
    );
    assert_eq!(r.code, Some(1), "{what}: exit code; stderr: {}", r.stderr);
    let lines: Vec<&str> = r.stderr.lines().collect();
    assert_eq!(lines.len(), 1, "{what}: one line expected:\n{}", r.stderr);
    assert!(
        lines[0].starts_with(prefix),
        "{what}: the error line\n  {}\ndoes not start with\n  {prefix}",
        lines[0]
    );
    assert_eq!(before, after, "{what}: files changed by a refused run");
}

/// A temporary directory holding a copy of the small volcano DEM as `name`.
fn dir_with_dem(name: &str) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(dem_path("volcano.tif"), dir.path().join(name)).unwrap();
    dir
}

const PLAIN_RECIPE: &str = "[[layer]]\nkind = \"ao\"\nradius = 5\n";

#[test]
fn an_output_that_is_the_dem_is_refused() {
    let dir = dir_with_dem("dem.tif");
    let d = dir.path();
    let same = "terrain-ao: error: rendering dem.tif -> dem.tif: the output dem.tif is the \
                input DEM dem.tif; choose another output name";
    refused("ao", d, &["ao", "dem.tif", "dem.tif"], same);
    refused(
        "ao ./",
        d,
        &["ao", "./dem.tif", "dem.tif"],
        "terrain-ao: error: rendering ./dem.tif -> dem.tif: the output dem.tif is the input \
         DEM ./dem.tif; choose another output name",
    );
    refused("hillshade", d, &["hillshade", "dem.tif", "dem.tif"], same);
    std::fs::write(d.join("r.toml"), PLAIN_RECIPE).unwrap();
    refused(
        "render",
        d,
        &["render", "r.toml", "dem.tif", "dem.tif"],
        same,
    );
    // The same file under another name: a hard link and a symlink.
    std::fs::hard_link(d.join("dem.tif"), d.join("hard.tif")).unwrap();
    std::os::unix::fs::symlink("dem.tif", d.join("soft.tif")).unwrap();
    refused(
        "hard link",
        d,
        &["ao", "dem.tif", "hard.tif"],
        "terrain-ao: error: rendering dem.tif -> hard.tif: the output hard.tif is the input \
         DEM dem.tif",
    );
    refused(
        "symlink",
        d,
        &["ao", "soft.tif", "dem.tif"],
        "terrain-ao: error: rendering soft.tif -> dem.tif: the output dem.tif is the input \
         DEM soft.tif",
    );
}

#[test]
fn an_output_that_is_a_source_of_a_vrt_is_refused() {
    let dir = dir_with_dem("dem.tif");
    let d = dir.path();
    let gdal = |args: &[&str]| {
        let o = Command::new(args[0])
            .args(&args[1..])
            .current_dir(d)
            .output()
            .unwrap();
        assert!(o.status.success(), "{args:?}: {:?}", o);
    };
    gdal(&[
        "gdal_translate",
        "-q",
        "-srcwin",
        "0",
        "0",
        "50",
        "61",
        "dem.tif",
        "tileA.tif",
    ]);
    gdal(&[
        "gdal_translate",
        "-q",
        "-srcwin",
        "50",
        "0",
        "37",
        "61",
        "dem.tif",
        "tileB.tif",
    ]);
    gdal(&["gdalbuildvrt", "-q", "m.vrt", "tileA.tif", "tileB.tif"]);
    // A VRT of a VRT (named .tif: GDAL goes by the content): the sources of the inner one
    // count too.
    std::fs::copy(d.join("m.vrt"), d.join("inner.tif")).unwrap();
    gdal(&["gdalbuildvrt", "-q", "mm.vrt", "inner.tif"]);
    refused(
        "VRT source",
        d,
        &["ao", "m.vrt", "tileA.tif"],
        "terrain-ao: error: rendering m.vrt -> tileA.tif: the output tileA.tif is tileA.tif, \
         a file GDAL reads for the input DEM m.vrt; choose another output name",
    );
    refused(
        "nested VRT source",
        d,
        &["ao", "mm.vrt", "tileB.tif"],
        "terrain-ao: error: rendering mm.vrt -> tileB.tif: the output tileB.tif is tileB.tif, \
         a file GDAL reads for the input DEM mm.vrt",
    );
    refused(
        "the inner VRT",
        d,
        &["ao", "mm.vrt", "inner.tif"],
        "terrain-ao: error: rendering mm.vrt -> inner.tif: the output inner.tif is inner.tif, \
         a file GDAL reads for the input DEM mm.vrt",
    );
}

#[test]
fn an_input_named_like_a_partial_file_of_the_output_is_refused() {
    for (name, what) in [
        ("out.tif.partial.tif", "partial output"),
        ("out.tif.partial.journal", "journal"),
        ("out.tif.partial.cog.tif", "partial COG"),
    ] {
        let dir = dir_with_dem(name);
        refused(
            name,
            dir.path(),
            &["ao", name, "out.tif"],
            &format!(
                "terrain-ao: error: rendering {name} -> out.tif: the {what} {name} is the \
                 input DEM {name}; choose another output name"
            ),
        );
    }
}

#[test]
fn a_preview_that_is_an_input_or_the_output_is_refused() {
    let dir = dir_with_dem("dem.tif");
    let d = dir.path();
    std::fs::write(d.join("r.toml"), PLAIN_RECIPE).unwrap();
    // GDAL opens a GeoTIFF by its content, whatever its name.
    std::fs::copy(d.join("dem.tif"), d.join("dem.png")).unwrap();
    refused(
        "preview = DEM",
        d,
        &[
            "render",
            "r.toml",
            "dem.png",
            "out.tif",
            "--preview",
            "dem.png",
        ],
        "terrain-ao: error: rendering dem.png -> out.tif: the preview dem.png is the input \
         DEM dem.png; choose another preview name",
    );
    refused(
        "preview = DEM.tif",
        d,
        &[
            "render",
            "r.toml",
            "dem.tif",
            "out.tif",
            "--preview",
            "dem.tif",
        ],
        "terrain-ao: error: rendering dem.tif -> out.tif: the preview dem.tif must end in .png",
    );
    // A finished output of an earlier run must survive a preview aimed at it.
    run_ok(d, &["render", "r.toml", "dem.tif", "out.tif", "--quiet"]);
    refused(
        "preview = OUT",
        d,
        &[
            "render",
            "r.toml",
            "dem.tif",
            "out.tif",
            "--preview",
            "out.tif",
        ],
        "terrain-ao: error: rendering dem.tif -> out.tif: the preview out.tif must end in .png",
    );
    std::os::unix::fs::symlink("out.tif", d.join("look.png")).unwrap();
    refused(
        "preview -> OUT",
        d,
        &[
            "render",
            "r.toml",
            "dem.tif",
            "out.tif",
            "--preview",
            "look.png",
        ],
        "terrain-ao: error: rendering dem.tif -> out.tif: the preview look.png is the output \
         out.tif; choose another preview name",
    );
    // The preview's temporary name counts too.
    std::fs::copy(d.join("dem.tif"), d.join("p.png.partial.png")).unwrap();
    refused(
        "preview temporary = DEM",
        d,
        &[
            "render",
            "r.toml",
            "p.png.partial.png",
            "o.tif",
            "--preview",
            "p.png",
        ],
        "terrain-ao: error: rendering p.png.partial.png -> o.tif: the preview's temporary \
         file p.png.partial.png is the input DEM p.png.partial.png",
    );
}

#[test]
fn an_output_that_is_a_mask_raster_of_the_recipe_is_refused() {
    let dir = dir_with_dem("dem.tif");
    let d = dir.path();
    std::fs::copy(d.join("dem.tif"), d.join("m.tif")).unwrap();
    std::fs::write(
        d.join("r.toml"),
        "[[layer]]\nkind = \"ao\"\nradius = 5\n[layer.mask]\nsource = \"raster\"\npath = \"m.tif\"\n",
    )
    .unwrap();
    refused(
        "mask",
        d,
        &["render", "r.toml", "dem.tif", "m.tif"],
        "terrain-ao: error: rendering dem.tif -> m.tif: the output m.tif is the mask raster \
         m.tif; choose another output name",
    );
}

#[test]
fn assembling_into_a_part_file_is_refused() {
    let dir = dir_with_dem("dem.tif");
    let d = dir.path();
    for i in 0..2 {
        let shard = format!("{i}/2");
        run_ok(
            d,
            &[
                "ao", "dem.tif", "parts", "--block", "32", "--radius", "5", "--shard", &shard,
                "--quiet",
            ],
        );
    }
    let part = "parts/part-00000-of-00002.tif";
    refused(
        "part file",
        d,
        &["assemble", "parts", part],
        &format!(
            "terrain-ao: error: assembling parts -> {part}: the output {part} is the part file \
             {part}; choose another output name"
        ),
    );
    // The journals are read too (a name ending in .tif that links to one).
    std::os::unix::fs::symlink("parts/part-00001-of-00002.journal", d.join("j.tif")).unwrap();
    refused(
        "part journal",
        d,
        &["assemble", "parts", "j.tif"],
        "terrain-ao: error: assembling parts -> j.tif: the output j.tif is the part journal \
         parts/part-00001-of-00002.journal; choose another output name",
    );
    // And the tile packs.
    std::os::unix::fs::symlink("parts/part-00001-of-00002.tiles", d.join("k.tif")).unwrap();
    refused(
        "tile pack",
        d,
        &["assemble", "parts", "k.tif"],
        "terrain-ao: error: assembling parts -> k.tif: the output k.tif is the tile pack \
         parts/part-00001-of-00002.tiles; choose another output name",
    );
}

#[test]
fn assembling_into_an_input_of_the_shards_is_refused() {
    let dir = dir_with_dem("dem.tif");
    let d = dir.path();
    let shards = |dem: &str, parts: &str| {
        for i in 0..2 {
            let shard = format!("{i}/2");
            run_ok(
                d,
                &[
                    "ao", dem, parts, "--block", "32", "--radius", "5", "--shard", &shard,
                    "--quiet",
                ],
            );
        }
    };
    shards("dem.tif", "parts");
    // `assemble parts dem.tif`, a slip of the hand, must not replace the DEM.
    let canonical = |name: &str| std::fs::canonicalize(d.join(name)).unwrap();
    refused(
        "the shards' DEM",
        d,
        &["assemble", "parts", "dem.tif"],
        &format!(
            "terrain-ao: error: assembling parts -> dem.tif: the output dem.tif is {}, an \
             input of the render these parts are of; choose another output name",
            canonical("dem.tif").display()
        ),
    );
    // Nor the DEM under another path (as a node that mounts the data elsewhere sees it):
    // the same inode, size and modification time.
    std::fs::rename(d.join("dem.tif"), d.join("moved.tif")).unwrap();
    refused(
        "the shards' DEM, moved",
        d,
        &["assemble", "parts", "moved.tif"],
        &format!(
            "terrain-ao: error: assembling parts -> moved.tif: the output moved.tif is {}, an \
             input of the render these parts are of (the same inode, size and modification \
             time)",
            d.canonicalize().unwrap().join("dem.tif").display()
        ),
    );
    std::fs::rename(d.join("moved.tif"), d.join("dem.tif")).unwrap();
    // Nor a file GDAL read for it: a VRT's source.
    let o = Command::new("gdalbuildvrt")
        .args(["-q", "m.vrt", "dem.tif"])
        .current_dir(d)
        .output()
        .unwrap();
    assert!(o.status.success(), "gdalbuildvrt: {o:?}");
    shards("m.vrt", "vparts");
    refused(
        "a VRT source of the shards' DEM",
        d,
        &["assemble", "vparts", "dem.tif"],
        &format!(
            "terrain-ao: error: assembling vparts -> dem.tif: the output dem.tif is {}, an \
             input of the render these parts are of",
            canonical("dem.tif").display()
        ),
    );
}

#[test]
fn an_output_or_preview_that_is_the_recipe_is_refused() {
    let dir = dir_with_dem("dem.tif");
    let d = dir.path();
    // GDAL goes by content, the recipe reader by nothing but the text: any name will do.
    std::fs::write(d.join("r.tif"), PLAIN_RECIPE).unwrap();
    std::fs::write(d.join("r.png"), PLAIN_RECIPE).unwrap();
    refused(
        "output = recipe",
        d,
        &["render", "r.tif", "dem.tif", "r.tif"],
        "terrain-ao: error: rendering dem.tif -> r.tif: the output r.tif is the recipe r.tif; \
         choose another output name",
    );
    refused(
        "preview = recipe",
        d,
        &[
            "render",
            "r.png",
            "dem.tif",
            "out.tif",
            "--preview",
            "r.png",
        ],
        "terrain-ao: error: rendering dem.tif -> out.tif: the preview r.png is the recipe \
         r.png; choose another preview name",
    );
}

#[test]
fn special_files_at_the_output_are_refused() {
    use std::os::unix::fs::symlink;
    let dir = dir_with_dem("dem.tif");
    let d = dir.path();
    let mkfifo = |name: &str| {
        let o = Command::new("mkfifo").arg(d.join(name)).output().unwrap();
        assert!(o.status.success(), "mkfifo {name}: {o:?}");
    };
    mkfifo("fifo.tif");
    refused(
        "fifo",
        d,
        &["ao", "dem.tif", "fifo.tif"],
        "terrain-ao: error: rendering dem.tif -> fifo.tif: the output fifo.tif is a FIFO, not \
         a regular file",
    );
    let _socket = std::os::unix::net::UnixListener::bind(d.join("sock.tif")).unwrap();
    refused(
        "socket",
        d,
        &["ao", "dem.tif", "sock.tif"],
        "terrain-ao: error: rendering dem.tif -> sock.tif: the output sock.tif is a socket, \
         not a regular file",
    );
    // Symlinks are followed: a link to a character device is a character device. (The device
    // itself is not named here: as root, a failing run would replace /dev/null.)
    symlink("/dev/null", d.join("null.tif")).unwrap();
    refused(
        "character device",
        d,
        &["ao", "dem.tif", "null.tif"],
        "terrain-ao: error: rendering dem.tif -> null.tif: the output null.tif is a character \
         device, not a regular file",
    );
    // The files written beside OUT and the preview follow the same rule.
    mkfifo("o.tif.partial.journal");
    refused(
        "fifo journal",
        d,
        &["ao", "dem.tif", "o.tif"],
        "terrain-ao: error: rendering dem.tif -> o.tif: the journal o.tif.partial.journal is \
         a FIFO, not a regular file",
    );
    mkfifo("p.png");
    std::fs::write(d.join("r.toml"), PLAIN_RECIPE).unwrap();
    refused(
        "fifo preview",
        d,
        &["render", "r.toml", "dem.tif", "q.tif", "--preview", "p.png"],
        "terrain-ao: error: rendering dem.tif -> q.tif: the preview p.png is a FIFO, not a \
         regular file",
    );
}

#[test]
fn outputs_named_for_another_format_are_refused() {
    let dir = dir_with_dem("dem.tif");
    let d = dir.path();
    std::fs::write(d.join("r.toml"), PLAIN_RECIPE).unwrap();
    for name in ["x.png", "x.jpg", "x.vrt", "x", "x.tif.bak"] {
        refused(
            name,
            d,
            &["ao", "dem.tif", name],
            &format!(
                "terrain-ao: error: rendering dem.tif -> {name}: the output {name} must end in \
                 .tif or .tiff"
            ),
        );
    }
    refused(
        "hillshade",
        d,
        &["hillshade", "dem.tif", "x.png"],
        "terrain-ao: error: rendering dem.tif -> x.png: the output x.png must end in .tif",
    );
    refused(
        "render",
        d,
        &["render", "r.toml", "dem.tif", "x.jpg"],
        "terrain-ao: error: rendering dem.tif -> x.jpg: the output x.jpg must end in .tif",
    );
    refused(
        "preview",
        d,
        &["render", "r.toml", "dem.tif", "x.tif", "--preview", "x.jpg"],
        "terrain-ao: error: rendering dem.tif -> x.tif: the preview x.jpg must end in .png",
    );
    run_ok(
        d,
        &[
            "ao", "dem.tif", "parts", "--shard", "0/1", "--radius", "5", "--quiet",
        ],
    );
    refused(
        "assemble",
        d,
        &["assemble", "parts", "x.png"],
        "terrain-ao: error: assembling parts -> x.png: the output x.png must end in .tif",
    );
    // Any case of .tif and .tiff is a GeoTIFF name.
    for name in ["UP.TIF", "up.Tiff"] {
        run_ok(d, &["ao", "dem.tif", name, "--radius", "5", "--quiet"]);
        assert!(d.join(name).is_file(), "{name} not written");
    }
}

#[test]
fn a_failed_assemble_leaves_nothing_and_a_missing_part_is_named() {
    let dir = dir_with_dem("dem.tif");
    let d = dir.path();
    let shard = |i: usize| {
        let s = format!("{i}/2");
        run_ok(
            d,
            &[
                "ao", "dem.tif", "parts", "--block", "32", "--radius", "5", "--shard", &s,
                "--quiet",
            ],
        );
    };
    shard(0);
    shard(1);
    // A part whose tiles no longer match its journal: found while copying, after the staging
    // file was created.
    {
        let ds = gdal::Dataset::open_ex(
            d.join("parts/part-00001-of-00002.tif"),
            gdal::DatasetOptions {
                open_flags: gdal::GdalOpenFlags::GDAL_OF_UPDATE
                    | gdal::GdalOpenFlags::GDAL_OF_RASTER,
                ..Default::default()
            },
        )
        .unwrap();
        let (w, h) = ds.raster_size();
        let mut band = ds.rasterband(1).unwrap();
        let mut buf = gdal::raster::Buffer::new((1, 1), vec![7u8]);
        band.write((w as isize - 1, h as isize - 1), (1, 1), &mut buf)
            .unwrap();
    }
    refused(
        "damaged part",
        d,
        &["assemble", "parts", "out.tif"],
        "terrain-ao: error: assembling parts -> out.tif: writing parts: block ",
    );
    shard(1);
    // An interrupted render of the same OUT left files to resume: not assemble's to replace.
    std::fs::write(d.join("out.tif.partial.tif"), b"staging of a killed render").unwrap();
    std::fs::write(d.join("out.tif.partial.journal"), b"its journal").unwrap();
    refused(
        "a render's partial files",
        d,
        &["assemble", "parts", "out.tif"],
        "terrain-ao: error: assembling parts -> out.tif: writing out.tif: out.tif.partial.tif \
         is the partial output of an interrupted render of out.tif",
    );
    std::fs::remove_file(d.join("out.tif.partial.tif")).unwrap();
    std::fs::remove_file(d.join("out.tif.partial.journal")).unwrap();
    // Journal present, part file gone.
    std::fs::remove_file(d.join("parts/part-00001-of-00002.tif")).unwrap();
    refused(
        "missing part",
        d,
        &["assemble", "parts", "out.tif"],
        "terrain-ao: error: assembling parts -> out.tif: part file \
         parts/part-00001-of-00002.tif is missing: re-run shard 1/2",
    );
}

// ---- the lock -------------------------------------------------------------------------------

/// A render of a few seconds in small blocks, committed after every block.
fn slow_args() -> Option<(PathBuf, Vec<&'static str>)> {
    Some((
        common::shared_dem("N44E005.hgt")?,
        common::committing_args(&["--threads", "1", "--quiet"]),
    ))
}

/// The [`slow_args`] render (at `radius`) into `out.tif` of a new directory, started and
/// past its first journal entry: the DEM, the arguments, the directory and the child.
fn first_render_running(
    radius: &str,
) -> Option<(PathBuf, Vec<&'static str>, tempfile::TempDir, Child)> {
    let (dem, args) = slow_args()?;
    let dir = tempfile::tempdir().unwrap();
    let mut first = spawn_render(dir.path(), &dem, "out.tif", &args, radius);
    wait_for(&mut first, &dir.path().join("out.tif.partial.journal"));
    Some((dem, args, dir, first))
}

fn spawn_render(dir: &Path, dem: &Path, out: &str, args: &[&str], radius: &str) -> Child {
    bin()
        .arg("ao")
        .arg(dem)
        .arg(out)
        .args(args)
        .args(["--radius", radius])
        .current_dir(dir)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn terrain-ao")
}

/// Waits until `path` exists (the render has started writing), or panics.
fn wait_for(child: &mut Child, path: &Path) {
    let t0 = Instant::now();
    while !path.exists() {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the render ended before {} appeared",
            path.display()
        );
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "{} never appeared",
            path.display()
        );
        std::thread::sleep(Duration::from_millis(2));
    }
}

fn read_f32(path: &Path) -> Vec<u32> {
    let ds = gdal::Dataset::open(path).unwrap();
    let (w, h) = ds.raster_size();
    let band = ds.rasterband(1).unwrap();
    let v = band.read_as::<f32>((0, 0), (w, h), (w, h), None).unwrap();
    v.data().iter().map(|x| x.to_bits()).collect()
}

#[test]
fn a_second_render_to_the_same_output_fails_at_once_and_the_first_finishes_clean() {
    let Some((dem, args, dir, mut first)) = first_render_running("40") else {
        return;
    };
    let d = dir.path();
    let t0 = Instant::now();
    let mut second = spawn_render(d, &dem, "out.tif", &args, "20");
    let (status, stderr) = wait_with_stderr(&mut second);
    let took = t0.elapsed();
    let first_running = first.try_wait().unwrap().is_none();
    assert!(
        !status.success(),
        "the second render to out.tif exited 0 after {took:?} (the first still running: \
         {first_running})"
    );
    assert_eq!(status.code(), Some(1), "{stderr}");
    let want = format!(
        "terrain-ao: error: rendering {} -> out.tif: another terrain-ao render is writing \
         out.tif (pid {})",
        dem.display(),
        first.id()
    );
    assert_eq!(stderr.lines().collect::<Vec<_>>(), vec![want.as_str()]);
    assert!(took < Duration::from_secs(5), "the refusal took {took:?}");
    assert!(
        first_running,
        "the first render ended before the second was refused"
    );
    let done = first.wait().unwrap();
    assert!(done.success(), "the first render failed");
    // The first render's result is that of a render alone; nothing of the lock is left.
    let alone = tempfile::tempdir().unwrap();
    let mut clean = spawn_render(alone.path(), &dem, "out.tif", &args, "40");
    assert!(clean.wait().unwrap().success());
    assert!(
        read_f32(&d.join("out.tif")) == read_f32(&alone.path().join("out.tif")),
        "the first render's output differs from a render alone"
    );
    let left: Vec<_> = std::fs::read_dir(d)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(
        left,
        vec![std::ffi::OsString::from("out.tif")],
        "files left: {left:?}"
    );
}

#[test]
fn a_killed_renders_lock_does_not_block_the_resume() {
    let Some((dem, args, dir, mut first)) = first_render_running("30") else {
        return;
    };
    let d = dir.path();
    // The lock is held while the render runs, the holder's pid in it.
    let lock = d.join("out.tif.partial.lock");
    assert!(
        lock.is_file(),
        "no lock file {} while rendering",
        lock.display()
    );
    std::thread::sleep(Duration::from_millis(300));
    first.kill().unwrap(); // SIGKILL: no cleanup runs
    first.wait().unwrap();
    assert!(
        lock.is_file(),
        "the kill left no lock file (nothing to test)"
    );
    let mut again = spawn_render(d, &dem, "out.tif", &args, "30");
    let (status, stderr) = wait_with_stderr(&mut again);
    assert!(status.success(), "the resume after a kill failed: {stderr}");
    assert!(d.join("out.tif").is_file());
    assert!(!lock.exists(), "the finished render left its lock file");
}

#[test]
fn a_held_lock_refuses_a_shard_and_an_assembly_and_leaves_their_files() {
    use terrain_ao::io::guard::OutputLock;
    let dir = dir_with_dem("dem.tif");
    let d = dir.path();
    let shard = |i: usize| format!("{i}/2");
    let shard_args = |s: &str| -> Vec<String> {
        [
            "ao", "dem.tif", "parts", "--block", "32", "--radius", "5", "--shard", s, "--quiet",
        ]
        .map(String::from)
        .to_vec()
    };
    for i in 0..2 {
        let a = shard_args(&shard(i));
        run_ok(d, &a.iter().map(String::as_str).collect::<Vec<_>>());
    }
    let pid = std::process::id();
    // Each shard locks its own part: shard 0 is refused, shard 1 is not.
    let part_lock = OutputLock::acquire(
        &d.join("parts/part-00000-of-00002.lock"),
        Path::new("parts/part-00000-of-00002.tif"),
    )
    .unwrap();
    let a = shard_args(&shard(0));
    refused(
        "shard",
        d,
        &a.iter().map(String::as_str).collect::<Vec<_>>(),
        &format!(
            "terrain-ao: error: rendering dem.tif -> parts: another terrain-ao render is \
             writing parts/part-00000-of-00002.tif (pid {pid})"
        ),
    );
    let a = shard_args(&shard(1));
    run_ok(d, &a.iter().map(String::as_str).collect::<Vec<_>>());
    drop(part_lock);
    // `assemble` locks its output as a render does.
    let out_lock =
        OutputLock::acquire(&d.join("out.tif.partial.lock"), Path::new("out.tif")).unwrap();
    refused(
        "assemble",
        d,
        &["assemble", "parts", "out.tif"],
        &format!(
            "terrain-ao: error: assembling parts -> out.tif: another terrain-ao render is \
             writing out.tif (pid {pid})"
        ),
    );
    refused(
        "render",
        d,
        &["ao", "dem.tif", "out.tif"],
        &format!(
            "terrain-ao: error: rendering dem.tif -> out.tif: another terrain-ao render is \
             writing out.tif (pid {pid})"
        ),
    );
    drop(out_lock);
    run_ok(d, &["assemble", "parts", "out.tif", "--quiet"]);
    assert!(d.join("out.tif").is_file());
    assert!(
        !d.join("out.tif.partial.lock").exists(),
        "assemble left its lock"
    );
}
