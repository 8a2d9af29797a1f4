//! The render manifest a resume is decided on: after a kill -9, a changed input file (the DEM
//! with its modification time put back, a VRT's source tile, a recipe's mask raster) makes the
//! render start over, and `--resume` refuse naming the file; a recipe that only gained a
//! comment, or the same recipe named `./r.toml`, still resumes; a changed parameter is named
//! in one short line.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use common::dem_path;
use gdal::{Dataset, DatasetOptions, GdalOpenFlags};

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_terrain-ao")
}

/// The engine options of every render here: small blocks, a commit after each, f32.
const ENGINE: [&str; 6] = [
    "--block",
    "128",
    "--checkpoint-secs",
    "0",
    "--output-type",
    "f32",
];

/// `terrain-ao ARGS...` run in `dir` (so that relative paths are the user's own).
fn command(dir: &Path, args: &[&str]) -> Command {
    let mut c = Command::new(bin());
    c.current_dir(dir)
        .args(args)
        .env("RUST_BACKTRACE", "1")
        .env("GDAL_PAM_ENABLED", "NO");
    c
}

fn run(dir: &Path, args: &[&str]) -> Output {
    command(dir, args).output().expect("run terrain-ao")
}

fn stderr_of(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

/// Blocks recorded done in the journal of `out`.
fn done_blocks(out: &Path) -> usize {
    let mut j = out.as_os_str().to_owned();
    j.push(".partial.journal");
    std::fs::read(PathBuf::from(j))
        .map(|b| {
            String::from_utf8_lossy(&b)
                .lines()
                .filter(|l| l.starts_with("done "))
                .count()
        })
        .unwrap_or(0)
}

fn journal_bytes(out: &Path) -> Vec<u8> {
    let mut j = out.as_os_str().to_owned();
    j.push(".partial.journal");
    std::fs::read(PathBuf::from(j)).expect("journal")
}

/// Starts the render and kills it (SIGKILL) once its journal records two blocks.
fn kill_after_two_blocks(dir: &Path, args: &[&str], out: &Path) {
    let mut child = command(dir, args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn terrain-ao");
    let t0 = Instant::now();
    loop {
        if child.try_wait().expect("try_wait").is_some() {
            panic!("`{}` finished before the kill", args.join(" "));
        }
        if done_blocks(out) >= 2 {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "no block done in 120 s"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    let _ = child.kill();
    let _ = child.wait();
    assert!(!out.exists(), "the killed render left {}", out.display());
}

/// A failure with one error line (GDAL's warnings aside) that starts with `first_words`;
/// returns the line.
fn one_line_failure(what: &str, o: &Output, first_words: &str) -> String {
    let stderr = stderr_of(o);
    assert!(!o.status.success(), "{what}: expected failure: {stderr}");
    assert_ne!(o.status.code(), Some(0), "{what}: exit code");
    let lines: Vec<&str> = stderr
        .lines()
        .filter(|l| !l.starts_with("terrain-ao: GDAL warning: "))
        .collect();
    assert_eq!(lines.len(), 1, "{what}: expected one line: {stderr}");
    assert!(
        lines[0].starts_with(first_words),
        "{what}: the error line does not start with {first_words:?}: {}",
        lines[0]
    );
    lines[0].to_string()
}

/// Runs `ARGS --resume`, expecting the one-line refusal of the render; returns the line.
fn resume_refused(dir: &Path, args: &[&str], what: &str) -> String {
    let mut resume = args.to_vec();
    resume.push("--resume");
    let o = run(dir, &resume);
    one_line_failure(what, &o, "terrain-ao: error: rendering")
}

/// The number of blocks the summary line says were resumed.
fn resumed(stderr: &str) -> usize {
    let line = stderr
        .lines()
        .find(|l| l.contains(" resumed)"))
        .unwrap_or_else(|| panic!("no summary line: {stderr}"));
    let before = &line[..line.find(" resumed)").unwrap_or(0)];
    before
        .rsplit(' ')
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no resumed count in {line}"))
}

fn tool(program: &str, args: &[&str]) {
    let o = Command::new(program).args(args).output().expect(program);
    assert!(
        o.status.success(),
        "{program} {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// An uncompressed copy of the bundled DEM at `to` (so that values can change in place
/// without changing the file's size).
fn plain_copy(to: &Path, srcwin: Option<[usize; 4]>) {
    let dem = dem_path("bigtujunga_30m.tif");
    let mut args = vec!["-q".to_string(), "-co".into(), "COMPRESS=NONE".into()];
    if let Some(w) = srcwin {
        args.push("-srcwin".into());
        args.extend(w.iter().map(|v| v.to_string()));
    }
    args.push(dem.display().to_string());
    args.push(to.display().to_string());
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    tool("gdal_translate", &args);
}

/// Adds 500 to the first rows of band 1 of `path` in place (same size) and puts its
/// modification time back, as `os.utime` would.
fn edit_values_keep_mtime(path: &Path) {
    let before = std::fs::metadata(path).expect("metadata");
    {
        let options = DatasetOptions {
            open_flags: GdalOpenFlags::GDAL_OF_UPDATE | GdalOpenFlags::GDAL_OF_RASTER,
            ..Default::default()
        };
        let ds = Dataset::open_ex(path, options).expect("open for update");
        let w = ds.raster_size().0;
        let mut band = ds.rasterband(1).expect("band 1");
        let mut rows = band
            .read_as::<f32>((0, 0), (w, 40), (w, 40), None)
            .expect("read");
        for v in rows.data_mut() {
            *v += 500.0;
        }
        band.write((0, 0), (w, 40), &mut rows).expect("write");
    }
    let after = std::fs::metadata(path).expect("metadata");
    assert_eq!(after.len(), before.len(), "the edit changed the size");
    let f = std::fs::File::options()
        .write(true)
        .open(path)
        .expect("open");
    f.set_modified(before.modified().expect("mtime"))
        .expect("set mtime");
    drop(f);
    assert_eq!(
        std::fs::metadata(path).unwrap().modified().unwrap(),
        before.modified().unwrap()
    );
}

/// Interrupts the render of `args` in `dir` (into `out.tif`), edits the values of the input
/// `edited` with its mtime restored, and checks [`refuses_then_starts_over`].
fn edited_input_is_not_resumed(dir: &Path, args: &[&str], edited: &str) {
    let out = dir.join("out.tif");
    kill_after_two_blocks(dir, args, &out);
    edit_values_keep_mtime(&dir.join(edited));
    refuses_then_starts_over(dir, args, &out, edited);
}

/// After an input changed under an interrupted render: `--resume` refuses in one line naming
/// `named` and leaves the journal alone; without it the render starts over.
fn refuses_then_starts_over(dir: &Path, args: &[&str], out: &Path, named: &str) {
    let journal = journal_bytes(out);
    let line = resume_refused(dir, args, "--resume after an input changed");
    assert!(
        line.contains("cannot resume out.tif: input ") && line.contains(named),
        "the refusal does not name {named}: {line}"
    );
    assert!(line.len() < 400, "the refusal is not short: {line}");
    assert_eq!(
        journal_bytes(out),
        journal,
        "the refusal changed the journal"
    );
    let o = run(dir, args);
    let stderr = stderr_of(&o);
    assert!(o.status.success(), "the render failed: {stderr}");
    assert!(
        stderr.contains("starting over"),
        "no starting-over note: {stderr}"
    );
    assert_eq!(resumed(&stderr), 0, "blocks were resumed: {stderr}");
}

#[test]
fn dem_edited_with_its_mtime_restored_is_not_resumed() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    plain_copy(&d.join("dem.tif"), None);
    let mut args = vec!["ao", "dem.tif", "out.tif", "--radius", "60"];
    args.extend(ENGINE);
    edited_input_is_not_resumed(d, &args, "dem.tif");
}

#[test]
fn vrt_source_tile_edited_is_not_resumed() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    plain_copy(&d.join("tileA.tif"), Some([0, 0, 600, 643]));
    plain_copy(&d.join("tileB.tif"), Some([600, 0, 597, 643]));
    let vrt = d.join("dem.vrt");
    tool(
        "gdalbuildvrt",
        &[
            "-q",
            &vrt.display().to_string(),
            &d.join("tileA.tif").display().to_string(),
            &d.join("tileB.tif").display().to_string(),
        ],
    );
    let mut args = vec!["ao", "dem.vrt", "out.tif", "--radius", "60"];
    args.extend(ENGINE);
    edited_input_is_not_resumed(d, &args, "tileB.tif");
}

const MASKED_RECIPE: &str = "[[layer]]\n\
kind = \"ao\"\n\
radius = 60\n\
\n\
[layer.mask]\n\
source = \"raster\"\n\
path = \"mask.tif\"\n\
from = 200.0\n\
to = 2000.0\n";

/// A directory with `dem.tif`, `mask.tif` (on its grid) and the recipe `r.toml` masking an AO
/// layer with it.
fn masked_recipe_dir() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    plain_copy(&dir.path().join("dem.tif"), None);
    plain_copy(&dir.path().join("mask.tif"), None);
    std::fs::write(dir.path().join("r.toml"), MASKED_RECIPE).unwrap();
    dir
}

/// `render r.toml dem.tif out.tif` in a [`masked_recipe_dir`], in the engine's small blocks.
fn masked_render_args() -> Vec<&'static str> {
    let mut args = vec!["render", "r.toml", "dem.tif", "out.tif"];
    args.extend(&ENGINE[..4]);
    args
}

#[test]
fn recipe_mask_raster_rewritten_is_not_resumed() {
    let dir = masked_recipe_dir();
    let d = dir.path();
    let args = masked_render_args();
    edited_input_is_not_resumed(d, &args, "mask.tif");
}

#[test]
fn recipe_with_a_comment_or_named_with_dot_slash_still_resumes() {
    let dir = masked_recipe_dir();
    let d = dir.path();
    let args = masked_render_args();
    let out = d.join("out.tif");
    kill_after_two_blocks(d, &args, &out);
    // A comment at the top moves every line of the recipe; the render is the same.
    std::fs::write(
        d.join("r.toml"),
        format!("# the same render, with a note\n{MASKED_RECIPE}"),
    )
    .unwrap();
    let mut resume = vec!["render", "./r.toml", "dem.tif", "out.tif", "--resume"];
    resume.extend(&ENGINE[..4]);
    let o = run(d, &resume);
    let stderr = stderr_of(&o);
    assert!(
        o.status.success(),
        "--resume of the same recipe failed: {stderr}"
    );
    assert!(stderr.contains("resuming"), "no resuming note: {stderr}");
    assert!(resumed(&stderr) >= 2, "nothing resumed: {stderr}");
}

#[test]
fn refusal_names_the_changed_parameter_in_one_short_line() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let dem = dem_path("bigtujunga_30m.tif").display().to_string();
    let mut args = vec![
        "ao",
        dem.as_str(),
        "out.tif",
        "--radius",
        "30",
        "--rays",
        "64",
    ];
    args.extend(ENGINE);
    let out = d.join("out.tif");
    kill_after_two_blocks(d, &args, &out);
    let mut changed = args.clone();
    changed[4] = "40";
    let line = resume_refused(d, &changed, "--resume with another --radius");
    assert!(
        line.ends_with("cannot resume out.tif: radius changed 30 -> 40"),
        "the refusal does not name the change: {line}"
    );
}
