//! Crash safety and resume of `terrain-ao ao`: runs killed with SIGKILL at many points resume
//! to exactly the clean result, `--resume` refuses what it cannot resume, and bad input or a
//! bad output directory (read-only, full) fail with one line and never leave a file under the
//! final name.
//!
//! Every check that matters compares with a clean render cell for cell (NaN == NaN): a journal
//! that records blocks the staging file does not hold would make a resumed run skip them, and
//! they would read back as NaN. The journal is also checked directly after every kill: each
//! block it lists must already read back from `OUT.partial.tif` as in the clean render, and
//! each tile it lists must already be in the tile store `OUT.partial.tiles` with the bytes
//! it records (at every block size: the store's tiles are written once, never rewritten).

mod common;

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use common::{assert_one_line_failure, committing_args, dem_path, have_shared};
use gdal::{Dataset, Metadata};

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_terrain-ao")
}

std::thread_local! {
    /// Environment set for every render a test thread runs (each test runs on its own
    /// thread): a measurement switch such as `TERRAIN_AO_WORKER_TILES`.
    static RENDER_ENV: std::cell::RefCell<Vec<(&'static str, &'static str)>> =
        const { std::cell::RefCell::new(Vec::new()) };
}

/// Runs `f` with `env` set for the renders of this thread ([`ao_command`]).
fn with_render_env<R>(env: &[(&'static str, &'static str)], f: impl FnOnce() -> R) -> R {
    let before = RENDER_ENV.with(|e| std::mem::replace(&mut *e.borrow_mut(), env.to_vec()));
    let r = f();
    RENDER_ENV.with(|e| *e.borrow_mut() = before);
    r
}

/// `terrain-ao ao DEM OUT ARGS...` as a user would type it (backtraces on, so a panic could
/// not pass for a one-line error).
fn ao_command(dem: &Path, out: &Path, args: &[&str]) -> Command {
    let mut c = Command::new(bin());
    c.arg("ao")
        .arg(dem)
        .arg(out)
        .args(args)
        .env("RUST_BACKTRACE", "1")
        .env("GDAL_PAM_ENABLED", "NO");
    RENDER_ENV.with(|e| {
        for (k, v) in e.borrow().iter() {
            c.env(k, v);
        }
    });
    c
}

fn run_ao(dem: &Path, out: &Path, args: &[&str]) -> Output {
    ao_command(dem, out, args).output().expect("run terrain-ao")
}

fn describe(dem: &Path, out: &Path, args: &[&str]) -> String {
    format!(
        "terrain-ao ao {} {} {}",
        dem.display(),
        out.display(),
        args.join(" ")
    )
}

fn journal_of(out: &Path) -> PathBuf {
    suffixed(out, ".partial.journal")
}

fn staging_of(out: &Path) -> PathBuf {
    suffixed(out, ".partial.tif")
}

fn suffixed(out: &Path, suffix: &str) -> PathBuf {
    let mut s = out.as_os_str().to_owned();
    s.push(suffix);
    PathBuf::from(s)
}

/// Every `OUT.partial*` file next to `out`.
fn partial_files(out: &Path) -> Vec<PathBuf> {
    let dir = out.parent().expect("output has a directory");
    let prefix = format!("{}.partial", out.file_name().unwrap().to_string_lossy());
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .expect("read output directory")
        .map(|e| e.expect("dir entry").path())
        .filter(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with(&prefix)
        })
        .collect();
    v.sort();
    v
}

/// The blocks a journal lists as done (complete lines only, as the binary reads it), or
/// `None` when there is no journal.
fn journal_done(out: &Path) -> Option<BTreeSet<usize>> {
    let bytes = std::fs::read(journal_of(out)).ok()?;
    let text = String::from_utf8_lossy(&bytes);
    let complete = match text.rfind('\n') {
        Some(i) => &text[..i + 1],
        None => "",
    };
    Some(
        complete
            .lines()
            .filter_map(|l| l.strip_prefix("done "))
            .map(|i| {
                // `done INDEX CHECKSUM`
                i.split_whitespace()
                    .next()
                    .and_then(|i| i.parse().ok())
                    .expect("block index in journal")
            })
            .collect(),
    )
}

/// The counts of the summary line `wrote OUT (W x H cells, B blocks: C computed, E
/// all-nodata, K resumed) in ...`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Summary {
    blocks: usize,
    computed: usize,
    empty: usize,
    resumed: usize,
}

fn summary(stderr: &str) -> Option<Summary> {
    let line = stderr.lines().find(|l| l.starts_with("wrote "))?;
    let before = |token: &str| -> Option<usize> {
        let end = line.find(token)?;
        let digits: String = line[..end]
            .chars()
            .rev()
            .take_while(|c| c.is_ascii_digit())
            .collect::<Vec<_>>()
            .into_iter()
            .rev()
            .collect();
        digits.parse().ok()
    };
    Some(Summary {
        blocks: before(" blocks: ")?,
        computed: before(" computed, ")?,
        empty: before(" all-nodata, ")?,
        resumed: before(" resumed)")?,
    })
}

/// A single-band f32 raster read back into memory.
#[derive(Debug, Clone)]
struct Raster {
    width: usize,
    height: usize,
    data: Vec<f32>,
}

impl Raster {
    fn read(path: &Path) -> Raster {
        Self::try_read(path).unwrap_or_else(|e| panic!("read {}: {e}", path.display()))
    }

    fn try_read(path: &Path) -> Result<Raster, String> {
        let ds = Dataset::open(path).map_err(|e| e.to_string())?;
        let (width, height) = ds.raster_size();
        let data = read_window(&ds, 0, 0, width, height)?;
        Ok(Raster {
            width,
            height,
            data,
        })
    }
}

fn read_window(
    ds: &Dataset,
    col: usize,
    row: usize,
    w: usize,
    h: usize,
) -> Result<Vec<f32>, String> {
    let band = ds.rasterband(1).map_err(|e| e.to_string())?;
    let buf = band
        .read_as::<f32>((col as isize, row as isize), (w, h), (w, h), None)
        .map_err(|e| e.to_string())?;
    Ok(buf.into_shape_and_vec().1)
}

fn same(a: f32, b: f32) -> bool {
    a == b || (a.is_nan() && b.is_nan())
}

/// Asserts `got` equals `want` cell for cell (NaN == NaN), naming the first differences.
fn assert_same(what: &str, got: &Raster, want: &Raster) {
    if let Some(msg) = differences(got, want) {
        panic!("{what}: {msg}");
    }
}

fn differences(got: &Raster, want: &Raster) -> Option<String> {
    if (got.width, got.height) != (want.width, want.height) {
        return Some(format!(
            "size {} x {} instead of {} x {}",
            got.width, got.height, want.width, want.height
        ));
    }
    let bad: Vec<usize> = (0..got.data.len())
        .filter(|&i| !same(got.data[i], want.data[i]))
        .collect();
    if bad.is_empty() {
        return None;
    }
    let nan = bad.iter().filter(|&&i| got.data[i].is_nan()).count();
    let first: Vec<String> = bad
        .iter()
        .take(5)
        .map(|&i| {
            format!(
                "(col {}, row {}): {} instead of {}",
                i % got.width,
                i / got.width,
                got.data[i],
                want.data[i]
            )
        })
        .collect();
    Some(format!(
        "{} of {} cells differ from the clean render ({nan} of them NaN, i.e. never written); first: {}",
        bad.len(),
        got.data.len(),
        first.join("; ")
    ))
}

/// The core window (col, row, width, height) of block `index` of a whole-raster plan
/// (row-major blocks of `block` cells, the last row and column smaller).
fn block_window(
    index: usize,
    block: usize,
    width: usize,
    height: usize,
) -> (usize, usize, usize, usize) {
    let cols = width.div_ceil(block);
    let (col, row) = ((index % cols) * block, (index / cols) * block);
    (col, row, block.min(width - col), block.min(height - row))
}

/// The journal's promise: every block it lists is in the staging file, as in the clean render.
/// Returns a description of the first broken promise.
fn journal_promise_broken(out: &Path, block: usize, reference: &Raster) -> Option<String> {
    let done = journal_done(out)?;
    if done.is_empty() {
        return None;
    }
    let staging = staging_of(out);
    if !staging.exists() && suffixed(out, ".partial.tiles").exists() {
        return tiles_only_promise_broken(out, &done, block, reference);
    }
    let ds = match Dataset::open(&staging) {
        Ok(ds) => ds,
        Err(e) => {
            return Some(format!(
                "the journal lists {} done blocks but {} does not open: {e}",
                done.len(),
                staging.display()
            ))
        }
    };
    let (w, h) = (reference.width, reference.height);
    let n_blocks = w.div_ceil(block) * h.div_ceil(block);
    for &i in &done {
        if i >= n_blocks {
            return Some(format!(
                "the journal lists block {i} of a {n_blocks}-block plan"
            ));
        }
        let (c, r, bw, bh) = block_window(i, block, w, h);
        let got = match read_window(&ds, c, r, bw, bh) {
            Ok(v) => v,
            Err(e) => {
                return Some(format!(
                    "the journal lists block {i} (col {c} row {r} size {bw}x{bh}) as done but it does not read back from {}: {e}",
                    staging.display()
                ))
            }
        };
        for y in 0..bh {
            for x in 0..bw {
                let (g, want) = (got[y * bw + x], reference.data[(r + y) * w + c + x]);
                if !same(g, want) {
                    return Some(format!(
                        "the journal lists block {i} (col {c} row {r} size {bw}x{bh}) as done but {} holds {g} instead of {want} at col {} row {}",
                        staging.display(),
                        c + x,
                        r + y
                    ));
                }
            }
        }
    }
    None
}

/// The tile store's side of the journal's promise (strict, at every block size): every
/// `tile LEVEL COL ROW OFFSET LEN CHECKSUM` line it lists lies inside `OUT.partial.tiles`
/// and those bytes have that checksum. Returns the tiles listed, or how the promise broke.
fn journal_tiles_broken(out: &Path) -> Result<usize, String> {
    let Ok(bytes) = std::fs::read(journal_of(out)) else {
        return Ok(0);
    };
    let text = String::from_utf8_lossy(&bytes);
    let complete = &text[..text.rfind('\n').map_or(0, |i| i + 1)];
    let lines: Vec<&str> = complete
        .lines()
        .filter_map(|l| l.strip_prefix("tile "))
        .collect();
    if lines.is_empty() {
        return Ok(0);
    }
    let store_path = suffixed(out, ".partial.tiles");
    let store = std::fs::read(&store_path).map_err(|e| {
        format!(
            "the journal lists {} tiles but {} does not read: {e}",
            lines.len(),
            store_path.display()
        )
    })?;
    for line in &lines {
        let f: Vec<&str> = line.split_whitespace().collect();
        let (offset, len): (usize, usize) = match (f.get(3), f.get(4)) {
            (Some(o), Some(l)) => (o.parse().unwrap(), l.parse().unwrap()),
            _ => return Err(format!("malformed tile line `tile {line}`")),
        };
        let want = u64::from_str_radix(f[5], 16).unwrap();
        let Some(tile) = store.get(offset..offset + len) else {
            return Err(format!(
                "the journal lists `tile {line}` past the end of the store ({} bytes)",
                store.len()
            ));
        };
        let mut h = terrain_ao::io::cog::LaneHash::new();
        h.part(tile);
        if h.finish() != want {
            return Err(format!("the store's bytes of `tile {line}` do not match"));
        }
    }
    Ok(lines.len())
}

/// The promise of a render staged in its tile store alone (no staging GeoTIFF): every block
/// the journal lists that has data in the clean render has all its base tiles listed too
/// (whose bytes [`journal_tiles_broken`] checks).
fn tiles_only_promise_broken(
    out: &Path,
    done: &BTreeSet<usize>,
    block: usize,
    reference: &Raster,
) -> Option<String> {
    let text = std::fs::read_to_string(journal_of(out)).ok()?;
    // The COG's tile size, from the manifest's `[plan.cog]` table.
    let tile: usize = text
        .split("[plan.cog]")
        .nth(1)?
        .lines()
        .find_map(|l| l.strip_prefix("block_size = ")?.trim().parse().ok())?;
    let complete = &text[..text.rfind('\n').map_or(0, |i| i + 1)];
    let listed: BTreeSet<(usize, usize)> = complete
        .lines()
        .filter_map(|l| {
            let f: Vec<usize> = l
                .strip_prefix("tile 0 ")?
                .split_whitespace()
                .take(2)
                .map(|v| v.parse().ok())
                .collect::<Option<_>>()?;
            Some((f[0], f[1]))
        })
        .collect();
    let (w, h) = (reference.width, reference.height);
    for &i in done {
        let (c, r, bw, bh) = block_window(i, block, w, h);
        let has_data =
            (r..r + bh).any(|y| (c..c + bw).any(|x| !reference.data[y * w + x].is_nan()));
        for tr in r / tile..(r + bh).div_ceil(tile) {
            for tc in c / tile..(c + bw).div_ceil(tile) {
                if has_data && !listed.contains(&(tc, tr)) {
                    return Some(format!(
                        "the journal lists block {i} as done but not its base tile {tc},{tr}"
                    ));
                }
            }
        }
    }
    None
}

/// Runs a render that must succeed and returns its summary (runs are not --quiet: stderr is
/// not a terminal, so the binary prints notes and one summary line).
fn render_ok(what: &str, dem: &Path, out: &Path, args: &[&str]) -> (Summary, String) {
    let o = run_ao(dem, out, args);
    let stderr = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(
        o.status.success(),
        "{what}: `{}` failed ({}): {stderr}",
        describe(dem, out, args),
        o.status
    );
    assert!(out.is_file(), "{what}: {} was not written", out.display());
    let s =
        summary(&stderr).unwrap_or_else(|| panic!("{what}: no summary line on stderr: {stderr}"));
    assert_eq!(
        s.computed + s.empty + s.resumed,
        s.blocks,
        "{what}: summary counts do not add up: {stderr}"
    );
    let left = partial_files(out);
    assert!(
        left.is_empty(),
        "{what}: a successful run left partial files: {left:?}"
    );
    (s, stderr)
}

// ---- clean references ---------------------------------------------------------------------

/// A clean render and how long it took.
struct Reference {
    raster: Raster,
    /// The file, overviews and all.
    bytes: Vec<u8>,
    secs: f64,
}

/// The clean render of `dem` with `args` (computed once per test process, into its own
/// directory).
fn reference(dem: &Path, args: &[&str]) -> Arc<Reference> {
    static CACHE: OnceLock<Mutex<HashMap<String, Arc<Reference>>>> = OnceLock::new();
    let env = RENDER_ENV.with(|e| format!("{:?}", e.borrow()));
    let key = format!("{}|{}|{env}", dem.display(), args.join(" "));
    let mut cache = CACHE.get_or_init(Default::default).lock().unwrap();
    if let Some(r) = cache.get(&key) {
        return r.clone();
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("clean.tif");
    let t = Instant::now();
    render_ok("clean reference run", dem, &out, args);
    let secs = t.elapsed().as_secs_f64();
    let r = Arc::new(Reference {
        raster: Raster::read(&out),
        bytes: std::fs::read(&out).expect("clean output"),
        secs,
    });
    cache.insert(key, r.clone());
    r
}

// ---- killing ------------------------------------------------------------------------------

/// When to send SIGKILL.
#[derive(Debug, Clone, Copy)]
enum Kill {
    /// After this long.
    After(Duration),
    /// As soon as the journal lists at least this many done blocks.
    Done(usize),
    /// As soon as the finish's file (`OUT.partial.cog.tif`) exists: every block is in.
    Finishing,
}

/// What a killed run left.
#[derive(Debug)]
struct Killed {
    /// The process had exited on its own (successfully) before the kill.
    finished: bool,
    /// Done blocks in the journal after the kill (`None`: no journal).
    done: Option<BTreeSet<usize>>,
}

/// Spawns the render, kills it at `when` (SIGKILL: `Child::kill` on Unix), reaps it.
fn spawn_and_kill(dem: &Path, out: &Path, args: &[&str], when: Kill) -> Killed {
    let mut child: Child = ao_command(dem, out, args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn terrain-ao");
    let t0 = Instant::now();
    let deadline = Duration::from_secs(120);
    let exited = loop {
        if child.try_wait().expect("try_wait").is_some() {
            break true;
        }
        let due = match when {
            Kill::After(d) => t0.elapsed() >= d,
            Kill::Done(k) => journal_done(out).is_some_and(|d| d.len() >= k),
            Kill::Finishing => suffixed(out, ".partial.cog.tif").exists(),
        };
        if due {
            break false;
        }
        if t0.elapsed() > deadline {
            let _ = child.kill();
            panic!(
                "`{}` neither finished nor reached {when:?} in {deadline:?}",
                describe(dem, out, args)
            );
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    if !exited {
        // An error here means it exited in between; wait() tells.
        let _ = child.kill();
    }
    let o = child.wait_with_output().expect("wait for terrain-ao");
    if exited || o.status.code().is_some() {
        assert!(
            o.status.success(),
            "`{}` failed on its own before the kill ({}): {}",
            describe(dem, out, args),
            o.status,
            String::from_utf8_lossy(&o.stderr)
        );
    }
    Killed {
        finished: o.status.success(),
        done: journal_done(out),
    }
}

/// Spawns the render, waits until `ready` (or its exit, or a minute: a failure), takes
/// `look` there, then kills and reaps it. Returns what `look` saw and whether the render
/// had finished (successfully, or with `OUT` in place) before the kill.
fn look_then_kill<R>(
    dem: &Path,
    out: &Path,
    args: &[&str],
    ready: impl Fn() -> bool,
    look: impl FnOnce() -> R,
) -> (R, bool) {
    let mut child = ao_command(dem, out, args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn terrain-ao");
    let t0 = Instant::now();
    while !ready() && child.try_wait().expect("try_wait").is_none() {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "`{}` never got ready",
            describe(dem, out, args)
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    let seen = look();
    let _ = child.kill();
    let status = child.wait().expect("wait for terrain-ao");
    (seen, status.success() || out.exists())
}

/// The state a kill must leave: no final output; a journal only next to a staging file, with
/// only blocks that the staging file really holds.
/// Checks the state a kill left and returns how a journaled block fails to read back, if one
/// does. That can happen only where blocks share a 512 x 512 tile (blocks not aligned to the
/// tiles): a later block's write into the shared tile, cut short by the kill, can damage the
/// tile after the earlier block was committed. The journal's checksums exist for exactly this:
/// the resume must detect such blocks and compute them again (checked by the caller).
fn check_killed_state(
    what: &str,
    out: &Path,
    k: &Killed,
    block: usize,
    reference: &Raster,
) -> Option<String> {
    assert!(
        !out.exists(),
        "{what}: the killed run left {} under the final name",
        out.display()
    );
    if k.done.is_some() {
        assert!(
            staging_of(out).is_file() || suffixed(out, ".partial.tiles").is_file(),
            "{what}: journal without staging file {} or tile store",
            staging_of(out).display()
        );
    }
    if let Err(msg) = journal_tiles_broken(out) {
        panic!("{what}: journal ahead of the tile store: {msg}");
    }
    let broken = journal_promise_broken(out, block, reference);
    if let Some(msg) = &broken {
        // Only a staging file shares tiles between blocks: a tile store has no excuse.
        assert!(
            staging_of(out).exists(),
            "{what}: journal ahead of the tile store: {msg}"
        );
        assert!(
            !block.is_multiple_of(512),
            "{what}: journal ahead of the file with tile-aligned blocks: {msg}"
        );
        eprintln!("{what}: a journaled block was damaged by the kill (shared tile): {msg}");
    }
    broken
}

// ---- fixtures -----------------------------------------------------------------------------

/// The DEM of the kill tests and its arguments: a few seconds of work in small blocks, a
/// durable commit after every block, float output (so comparisons are exact A values).
fn kill_fixture() -> (PathBuf, Vec<&'static str>, usize) {
    let block = 128;
    if have_shared("N44E005.hgt") {
        (
            dem_path("N44E005.hgt"),
            committing_args(&["--radius", "40"]),
            block,
        )
    } else {
        (
            dem_path("bigtujunga_30m.tif"),
            committing_args(&["--radius", "60"]),
            block,
        )
    }
}

fn with_arg<'a>(args: &[&'a str], flag: &str, value: &'a str) -> Vec<&'a str> {
    let mut v = args.to_vec();
    let i = v.iter().position(|a| *a == flag).expect("flag present");
    v[i + 1] = value;
    v
}

fn n_blocks(r: &Raster, block: usize) -> usize {
    r.width.div_ceil(block) * r.height.div_ceil(block)
}

// ---- 1. kill and resume -------------------------------------------------------------------

/// SIGKILL at many points of a render (before the journal exists, after a few blocks, part-way,
/// twice in a row, after the last block during the COG); each time no final output exists,
/// the journal holds only blocks that are in the staging file, and re-running the same command
/// (with or without `--resume`) skips exactly the journaled blocks and gives the clean result.
#[test]
fn killed_render_resumes_to_the_clean_result() {
    kill_and_resume("none");
}

/// The same with the compressed staging file (what `--staging auto` picks on small disks).
#[test]
fn killed_render_resumes_to_the_clean_result_with_compressed_staging() {
    kill_and_resume("zstd");
}

fn kill_and_resume(staging: &'static str) {
    let (dem, mut args, block) = kill_fixture();
    args.extend(["--staging", staging]);
    let clean = reference(&dem, &args);
    let n = n_blocks(&clean.raster, block);
    let t = clean.secs;
    eprintln!("kill fixture: {} blocks, clean run {t:.2} s", n);
    let after = |f: f64| Kill::After(Duration::from_secs_f64(f * t));
    let trials: Vec<(&str, Vec<Kill>, bool)> = vec![
        (
            "very early",
            vec![Kill::After(Duration::from_millis(20))],
            true,
        ),
        ("after 3 blocks", vec![Kill::Done(3)], true),
        ("at 35% of the run time", vec![after(0.35)], false),
        (
            "twice: at n/3 and again at 2n/3 blocks",
            vec![Kill::Done(n / 3), Kill::Done(2 * n / 3)],
            true,
        ),
        ("at 70% of the run time", vec![after(0.7)], false),
        (
            "after the last block (COG phase)",
            vec![Kill::Done(n)],
            false,
        ),
    ];
    let (mut killed_mid_run, mut max_resumed) = (0, 0);
    for (name, kills, flag) in trials {
        let dir = tempfile::tempdir().expect("tempdir");
        let out = dir.path().join("ao.tif");
        let mut last: Option<Killed> = None;
        let mut finished = false;
        let mut damaged = false;
        for (j, &when) in kills.iter().enumerate() {
            let what = format!("{name}: kill {} at {when:?}", j + 1);
            let k = spawn_and_kill(&dem, &out, &args, when);
            if k.finished || out.exists() {
                // Exited, or killed after the final rename (OUT only ever appears complete).
                finished = true;
                break;
            }
            damaged = check_killed_state(&what, &out, &k, block, &clean.raster).is_some();
            if let Kill::Done(want) = when {
                let have = k.done.as_ref().map_or(0, |d| d.len());
                assert!(have >= want, "{what}: journal has {have} done blocks");
            }
            last = Some(k);
        }
        if finished {
            eprintln!(
                "{name}: the run finished before the kill (partial files left: {:?})",
                partial_files(&out)
            );
            assert_same(name, &Raster::read(&out), &clean.raster);
            // A kill after the rename may leave the journal; the same command must still work.
            let (_, stderr) = render_ok(&format!("{name}: re-run"), &dem, &out, &args);
            eprintln!("{name}: re-run: {stderr}");
            assert_same(name, &Raster::read(&out), &clean.raster);
            continue;
        }
        killed_mid_run += 1;
        let k = last.expect("killed at least once");
        let journaled = k.done.as_ref().map_or(0, |d| d.len());
        let mut rerun = args.clone();
        if flag {
            if k.done.is_none() {
                // Nothing to resume yet: --resume must refuse, and leave no output.
                let mut a = args.clone();
                a.push("--resume");
                let o = run_ao(&dem, &out, &a);
                assert_one_line_failure(
                    &format!("{name}: --resume without a journal"),
                    &o,
                    &["resume"],
                );
                assert!(!out.exists());
            } else {
                rerun.push("--resume");
            }
        }
        let (s, stderr) = render_ok(&format!("{name}: resume {rerun:?}"), &dem, &out, &rerun);
        eprintln!("{name}: journal had {journaled} done blocks; {stderr}");
        if damaged {
            // Damaged blocks fail verification and are computed again; the others resume.
            assert!(
                s.resumed < journaled
                    && (stderr.contains("failed verification") || stderr.contains("starting over")),
                "{name}: damaged journaled blocks must be re-verified and recomputed: {stderr}"
            );
        } else {
            assert_eq!(
                s.resumed, journaled,
                "{name}: the journal listed {journaled} done blocks, the resumed run skipped {}: {stderr}",
                s.resumed
            );
        }
        assert_eq!(s.blocks, n);
        max_resumed = max_resumed.max(s.resumed);
        assert_same(
            &format!("{name}: resumed output"),
            &Raster::read(&out),
            &clean.raster,
        );
    }
    assert!(
        killed_mid_run >= 3,
        "only {killed_mid_run} trials were killed before finishing"
    );
    assert!(
        max_resumed > 0,
        "no trial resumed any block: the kills never came after a commit"
    );
}

/// A kill in the finish, with blocks written since the last commit (a commit every 0.1 s,
/// not after every block): the finish starts without a last commit, so the journal lists
/// fewer blocks than the file holds (never more), and the re-run resumes what it lists and
/// computes the rest, to the clean render's bytes. Through the staging file's finish
/// (unaligned blocks, odd size), the workers' base tiles with the writer's overview feed
/// (aligned blocks, odd size) from the staging file (`TERRAIN_AO_WORKER_TILES=staged`) and
/// from the tile store (no staging file), and the workers' tiles (aligned blocks of an
/// even-sized DEM). (That the journal follows the fsync is not observable by a kill, which
/// keeps the page cache: only a power cut is.)
#[test]
fn killed_in_the_finish_resumes_with_the_journal_behind_the_file() {
    let (fixture, _, _) = kill_fixture();
    let slovenia = dem_path("slovenia_lidar_1m_nan.tif");
    let aligned = vec![
        "--output-type",
        "f32",
        "--block",
        "256",
        "--blocksize",
        "256",
        "--radius",
        "40",
    ];
    // Whether the resume's overview feed is to make every overview tile (one base tile per
    // block here, so the finish then makes one per block resumed or all nodata), and the
    // environment of the renders.
    type Case<'a> = (
        &'a str,
        &'a Path,
        Vec<&'a str>,
        usize,
        bool,
        &'a [(&'static str, &'static str)],
    );
    let cases: [Case; 4] = [
        (
            "staging file's finish",
            &fixture,
            vec!["--output-type", "f32", "--block", "128", "--radius", "40"],
            128,
            false,
            &[],
        ),
        // An odd size in aligned blocks: the resume's overview feed counts the blocks done.
        (
            "workers' base tiles and the staging file's overview feed",
            &fixture,
            aligned.clone(),
            256,
            true,
            &[("TERRAIN_AO_WORKER_TILES", "staged")],
        ),
        (
            "workers' base tiles and the tile store's overview feed",
            &fixture,
            aligned.clone(),
            256,
            true,
            &[],
        ),
        ("workers' tiles", &slovenia, aligned, 256, false, &[]),
    ];
    for (what, dem, args, block, feed, env) in cases {
        with_render_env(env, || finish_kill_case(what, dem, args, block, feed));
    }
}

fn finish_kill_case(what: &str, dem: &Path, mut args: Vec<&str>, block: usize, feed: bool) {
    {
        args.extend(["--checkpoint-secs", "0.1"]);
        let clean = reference(dem, &args);
        let n = n_blocks(&clean.raster, block);
        // The finish is short, and a commit may fall just after the last block: a few tries
        // to kill inside a finish that has blocks not yet journaled.
        let mut killed = None;
        for attempt in 0..8 {
            let dir = tempfile::tempdir().expect("tempdir");
            let out = dir.path().join("ao.tif");
            let k = spawn_and_kill(dem, &out, &args, Kill::Finishing);
            if k.finished || out.exists() {
                eprintln!("{what}: attempt {attempt} finished before the kill");
                continue;
            }
            let journaled = k.done.as_ref().map_or(0, |d| d.len());
            if journaled == n {
                eprintln!("{what}: attempt {attempt}: a commit came after the last block");
                continue;
            }
            killed = Some((dir, out, k));
            break;
        }
        let (_dir, out, k) = killed.unwrap_or_else(|| {
            panic!("{what}: never killed in a finish with blocks not yet journaled")
        });
        let damaged = check_killed_state(what, &out, &k, block, &clean.raster).is_some();
        let journaled = k.done.as_ref().map_or(0, |d| d.len());
        eprintln!("{what}: killed in the finish, {journaled} of {n} blocks journaled");
        if feed {
            // Aligned blocks: staged in the tile store alone unless the switch says not.
            let staged = RENDER_ENV.with(|e| e.borrow().iter().any(|(_, v)| *v == "staged"));
            assert_eq!(
                staging_of(&out).exists(),
                staged,
                "{what}: whether there is a staging file"
            );
        }
        assert!(
            journaled > 0,
            "{what}: no commit before the finish: nothing to resume"
        );
        let o = ao_command(dem, &out, &args)
            .env("TERRAIN_AO_TIMINGS", "1")
            .output()
            .expect("run terrain-ao");
        let stderr = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(o.status.success(), "{what}: re-run failed: {stderr}");
        let s = summary(&stderr).unwrap_or_else(|| panic!("{what}: no summary in {stderr}"));
        if damaged {
            assert!(
                s.resumed < journaled,
                "{what}: damaged blocks resumed: {stderr}"
            );
        } else {
            assert_eq!(s.resumed, journaled, "{what}: {stderr}");
        }
        assert_eq!(s.blocks, n, "{what}: {stderr}");
        if feed {
            // The same bytes would come from a finish that made every tile itself: the
            // count tells that the feed took the resumed blocks into account, and that their
            // base tiles (one per block) came from the tile store, not from the finish.
            let made = finish_made(&stderr)
                .unwrap_or_else(|| panic!("{what}: no count of the tiles made in {stderr}"));
            assert_eq!(made, s.empty, "{what}: tiles the finish made");
            let kept = store_kept(&stderr);
            assert!(
                kept.is_some_and(|k| k >= s.resumed),
                "{what}: {} resumed blocks, tiles kept {kept:?}: {stderr}",
                s.resumed
            );
        }
        assert_same(what, &Raster::read(&out), &clean.raster);
        assert!(
            std::fs::read(&out).expect("resumed output") == clean.bytes,
            "{what}: the resumed COG differs from the clean one (overviews, layout)"
        );
    }
}

/// The count of `the finish made N tiles` in a TIMINGS run's stderr.
fn finish_made(stderr: &str) -> Option<usize> {
    stderr
        .lines()
        .find_map(|l| l.split("the finish made ").nth(1)?.split(' ').next())
        .and_then(|n| n.parse::<usize>().ok())
}

/// The count of `resuming: N tile(s) of the tile store kept` in a resumed run's stderr.
fn store_kept(stderr: &str) -> Option<usize> {
    stderr.lines().find_map(|l| {
        let (n, rest) = l.split("resuming: ").nth(1)?.split_once(' ')?;
        rest.starts_with("tile(s) of the tile store kept")
            .then(|| n.parse().ok())?
    })
}

/// Killed half-way with the workers' tiles (blocks of whole tiles, so staged in the tile
/// store alone), at several block and tile sizes, even-sized windows (the workers make every
/// tile) and odd ones (the workers make the base tiles, the writer's overview feed the
/// overview tiles from them): no staging file, the journal never lists a tile the store does
/// not hold (checked after each kill), the resume keeps every listed tile (none fails
/// verification), its finish makes no tile (every block has data: all came from the store,
/// the workers or the feed), and the COG is the clean render's, byte for byte.
#[test]
fn killed_with_the_workers_tiles_resumes_from_the_tile_store_at_every_block_size() {
    if !have_shared("N44E005.hgt") {
        return;
    }
    let dem = dem_path("N44E005.hgt");
    for (block, tile, size) in [
        ("256", "256", "1200"),
        ("512", "256", "1200"),
        ("512", "512", "1200"),
        ("1024", "512", "1200"),
        ("512", "256", "1199"),
        ("1024", "512", "1201"),
    ] {
        let args = vec![
            "--output-type",
            "f32",
            "--window",
            "0",
            "0",
            size,
            size,
            "--radius",
            "30",
            "--block",
            block,
            "--blocksize",
            tile,
            "--checkpoint-secs",
            "0",
        ];
        let what = format!("{size}², blocks of {block}, tiles of {tile}");
        let clean = reference(&dem, &args);
        let b: usize = block.parse().unwrap();
        let n = size.parse::<usize>().unwrap().div_ceil(b).pow(2);
        let mut killed = None;
        for attempt in 0..8 {
            let dir = tempfile::tempdir().expect("tempdir");
            let out = dir.path().join("ao.tif");
            let k = spawn_and_kill(&dem, &out, &args, Kill::Done(n / 2));
            if k.finished || out.exists() || k.done.as_ref().is_some_and(|d| d.len() == n) {
                eprintln!("{what}: attempt {attempt} got to the end before the kill");
                continue;
            }
            killed = Some((dir, out, k));
            break;
        }
        let (_dir, out, k) = killed.unwrap_or_else(|| panic!("{what}: never killed half-way"));
        assert!(!staging_of(&out).exists(), "{what}: a staging file");
        let listed = journal_tiles_broken(&out)
            .unwrap_or_else(|m| panic!("{what}: journal ahead of the tile store: {m}"));
        assert!(listed > 0, "{what}: the journal lists no tile");
        let journaled = k.done.as_ref().map_or(0, |d| d.len());
        let o = ao_command(&dem, &out, &args)
            .env("TERRAIN_AO_TIMINGS", "1")
            .output()
            .expect("run terrain-ao");
        let stderr = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(o.status.success(), "{what}: resume failed: {stderr}");
        let s = summary(&stderr).unwrap_or_else(|| panic!("{what}: no summary in {stderr}"));
        assert_eq!(s.resumed, journaled, "{what}: {stderr}");
        assert_eq!(store_kept(&stderr), Some(listed), "{what}: {stderr}");
        assert!(
            !stderr.contains("failed verification"),
            "{what}: a listed tile failed verification: {stderr}"
        );
        assert_eq!(s.empty, 0, "{what}: the window has data everywhere");
        assert_eq!(finish_made(&stderr), Some(0), "{what}: {stderr}");
        assert!(
            std::fs::read(&out).expect("resumed output") == clean.bytes,
            "{what}: the resumed COG differs from the clean one"
        );
        let left = partial_files(&out);
        assert!(left.is_empty(), "{what}: partial files left: {left:?}");
    }
}

/// A render staged in its tile store alone, where an overview tile spans an all-nodata
/// block (whose tiles the finish makes) and blocks with data (whose base tiles only the
/// store has): the finish reads those from the store, and the COG is byte for byte the one
/// the staging file's finish makes (`TERRAIN_AO_WORKER_TILES=0`). Also killed half-way and
/// resumed, to the same bytes.
#[test]
fn a_tile_store_finish_next_to_all_nodata_blocks_is_the_staging_files() {
    if !have_shared("N44E005.hgt") {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    // Nodata columns before the 1201 x 1201 DEM: an even 2048 x 1024 raster, and an odd one
    // (whose overview tiles the writer's feed makes from the store's base tiles, reading
    // those of the all-nodata blocks as nodata).
    let cases = [
        // Blocks of one tile: block 0 is all nodata, block 1 has data, and the level-1
        // tile over both spans them.
        (623, (2048usize, 1024usize), "512", "512"),
        // Blocks of one 1024 tile: the same one level up.
        (1100, (2048, 1024), "1024", "1024"),
        (623, (2047, 1023), "512", "512"),
        (1100, (2047, 1023), "1024", "512"),
    ];
    for (pad, (w, h), block, tile) in cases {
        let dem = dir.path().join(format!("pad{pad}-{w}.tif"));
        let o = Command::new("gdal_translate")
            .args(["-q", "-srcwin", &format!("-{pad}"), "0"])
            .args([w.to_string(), h.to_string()])
            .args(["-a_nodata", "-9999"])
            .arg(dem_path("N44E005.hgt"))
            .arg(&dem)
            .output()
            .expect("run gdal_translate");
        assert!(o.status.success(), "gdal_translate: {o:?}");
        let args = vec![
            "--radius",
            "5",
            "--rays",
            "8",
            "--block",
            block,
            "--blocksize",
            tile,
            "--checkpoint-secs",
            "0",
        ];
        let what = format!("pad {pad}, {w} x {h}, blocks of {block}, tiles of {tile}");
        let staged = dir.path().join(format!("staged{pad}-{w}.tif"));
        let o = ao_command(&dem, &staged, &args)
            .env("TERRAIN_AO_WORKER_TILES", "0")
            .output()
            .expect("run terrain-ao");
        assert!(o.status.success(), "{what}: staging render: {o:?}");
        let out = dir.path().join(format!("tiles{pad}-{w}.tif"));
        let (s, stderr) = render_ok(&what, &dem, &out, &args);
        assert!(s.empty > 0, "{what}: no all-nodata block: {stderr}");
        let want = std::fs::read(&staged).expect("staging render's COG");
        assert!(
            std::fs::read(&out).expect("COG") == want,
            "{what}: the tile store's COG differs from the staging file's"
        );
        // Killed half-way (a tile store, no staging file), resumed: the same bytes.
        std::fs::remove_file(&out).unwrap();
        let b: usize = block.parse().unwrap();
        let n = w.div_ceil(b) * h.div_ceil(b);
        let k = spawn_and_kill(&dem, &out, &args, Kill::Done(n / 2));
        if !k.finished && !out.exists() {
            assert!(!staging_of(&out).exists(), "{what}: a staging file");
            let (_, stderr) = render_ok(&format!("{what}: resume"), &dem, &out, &args);
            assert!(!stderr.contains("not whole"), "{what}: {stderr}");
        }
        assert!(
            std::fs::read(&out).expect("COG") == want,
            "{what}: the resumed COG differs from the staging file's"
        );
    }
}

/// A render that would be staged in its tile store alone but for `--memory` (blocks of
/// 2048 on an odd-sized DEM: the plan leaves the writer no room for the feed's strip or an
/// encoder) says so in a note, and is the same bytes; with a larger budget it is staged in
/// the store and prints no such note.
#[test]
fn a_render_short_of_memory_for_the_tile_store_says_so() {
    let dir = tempfile::tempdir().expect("tempdir");
    let dem = dir.path().join("pad.tif");
    let o = Command::new("gdal_translate")
        .args([
            "-q",
            "-srcwin",
            "-300",
            "0",
            "2301",
            "1901",
            "-a_nodata",
            "-9999",
        ])
        .arg(dem_path("N44E005.hgt"))
        .arg(&dem)
        .output()
        .expect("run gdal_translate");
    assert!(o.status.success(), "gdal_translate: {o:?}");
    let note = "staged in a GeoTIFF, not in the tile store alone: --memory leaves the writer";
    let mut bytes = Vec::new();
    for (memory, short) in [("1024", true), ("4096", false)] {
        let out = dir.path().join(format!("m{memory}.tif"));
        let args = ["--block", "2048", "--radius", "20", "--memory", memory];
        let o = ao_command(&dem, &out, &args)
            .env("TERRAIN_AO_TIMINGS", "1")
            .output()
            .expect("run terrain-ao");
        let stderr = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(o.status.success(), "--memory {memory}: {stderr}");
        assert_eq!(stderr.contains(note), short, "--memory {memory}: {stderr}");
        let staged = match short {
            true => "staged in the staging GeoTIFF",
            false => "staged in the tile store",
        };
        assert!(stderr.contains(staged), "--memory {memory}: {stderr}");
        bytes.push(std::fs::read(&out).expect("COG"));
    }
    assert!(bytes[0] == bytes[1], "the two budgets gave different files");
}

/// The file a killed finish left (`OUT.partial.cog.tif`, up to the COG's size) goes when
/// the next render of the output opens it (before its journal exists), not at its finish.
#[test]
fn a_killed_finishs_file_goes_when_the_next_render_starts() {
    let (dem, args, _) = kill_fixture();
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("ao.tif");
    let fin = suffixed(&out, ".partial.cog.tif");
    std::fs::write(&fin, vec![0u8; 1 << 20]).expect("a stale finishing file");
    let (left, finished) = look_then_kill(
        &dem,
        &out,
        &args,
        || journal_of(&out).exists(),
        || fin.exists(),
    );
    assert!(
        !finished,
        "the render finished before the check: the fixture is too quick"
    );
    assert!(
        !left,
        "the stale finishing file outlived the render's start"
    );
}

/// Starting over (another render of the same output) removes the tile store that a killed
/// render staged in it left, also when the new render uses none (blocks that are not whole
/// tiles): its disk space is not held until the finish.
#[test]
fn starting_over_removes_an_earlier_renders_tile_store() {
    let (dem, args, _) = kill_fixture();
    let mut tiles = with_arg(&args, "--block", "256");
    tiles.extend(["--blocksize", "256"]);
    let unaligned = with_arg(&args, "--block", "300");
    for attempt in 0..5 {
        let dir = tempfile::tempdir().expect("tempdir");
        let out = dir.path().join("ao.tif");
        let store = suffixed(&out, ".partial.tiles");
        let k = spawn_and_kill(&dem, &out, &tiles, Kill::Done(2));
        if k.finished || out.exists() {
            eprintln!("attempt {attempt}: the first render finished before the kill");
            continue;
        }
        assert!(store.exists(), "the first render left no tile store");
        // The earlier journal lists blocks already: wait for the new render's staging
        // file instead, made once it has decided to start over.
        let (store_left, finished) = look_then_kill(
            &dem,
            &out,
            &unaligned,
            || staging_of(&out).exists(),
            || store.exists(),
        );
        if finished {
            eprintln!("attempt {attempt}: the second render finished before the kill");
            continue;
        }
        assert!(
            !store_left,
            "the first render's tile store outlived the start over"
        );
        return;
    }
    panic!("never killed both renders half-way");
}

/// A journaled block that is all nodata (a skip: nothing written) whose cells in the staging
/// file are damaged fails verification on resume, is computed again, and is skipped again:
/// its window must go back to nodata, or the damage would reach the COG.
#[test]
fn a_damaged_all_nodata_block_goes_back_to_nodata_on_resume() {
    let dem = dem_path("ventoux_srtm_utm31_90m.tif");
    let block = 64;
    let args = with_arg(
        &committing_args(&["--radius", "8", "--rays", "12"]),
        "--block",
        "64",
    );
    let clean = reference(&dem, &args);
    let (w, h) = (clean.raster.width, clean.raster.height);
    let n = n_blocks(&clean.raster, block);
    let all_nodata = |i: usize| {
        let (c, r, bw, bh) = block_window(i, block, w, h);
        (r..r + bh).all(|y| (c..c + bw).all(|x| clean.raster.data[y * w + x].is_nan()))
    };
    assert!((0..n).any(all_nodata), "fixture: no all-nodata block");
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("ao.tif");
    // Killed once the journal lists an all-nodata block (a few tries: the render is quick).
    let mut target = None;
    for attempt in 0..8 {
        let _ = std::fs::remove_file(journal_of(&out));
        let _ = std::fs::remove_file(staging_of(&out));
        let k = spawn_and_kill(&dem, &out, &args, Kill::Done(n / 2));
        if k.finished || out.exists() {
            let _ = std::fs::remove_file(&out);
            eprintln!("attempt {attempt} finished before the kill");
            continue;
        }
        target = k
            .done
            .as_ref()
            .and_then(|d| d.iter().copied().find(|&i| all_nodata(i)));
        if target.is_some() {
            break;
        }
    }
    let target = target.expect("never killed with an all-nodata block journaled");
    // Valid-looking cells where the clean render has none.
    let (c, r, bw, bh) = block_window(target, block, w, h);
    {
        let ds = Dataset::open_ex(
            staging_of(&out),
            gdal::DatasetOptions {
                open_flags: gdal::GdalOpenFlags::GDAL_OF_RASTER
                    | gdal::GdalOpenFlags::GDAL_OF_UPDATE,
                ..Default::default()
            },
        )
        .expect("open the staging file for update");
        let mut band = ds.rasterband(1).expect("band 1");
        let mut buf = gdal::raster::Buffer::new((bw, bh), vec![0.5f32; bw * bh]);
        band.write((c as isize, r as isize), (bw, bh), &mut buf)
            .expect("write into the staging file");
    }
    let (s, stderr) = render_ok("resume over a damaged all-nodata block", &dem, &out, &args);
    assert!(
        stderr.contains("failed verification"),
        "the damaged block was not re-verified: {stderr}"
    );
    assert_eq!(s.blocks, n, "{stderr}");
    assert_same(
        "resumed over a damaged all-nodata block",
        &Raster::read(&out),
        &clean.raster,
    );
}

// ---- 2. --resume refusals -----------------------------------------------------------------

/// `--resume` refuses, in one line that says so and without touching the partial output, when
/// the parameters or the input changed or when there is nothing to resume; without `--resume`
/// a changed render starts over and gives its own clean result.
#[test]
fn resume_refuses_changed_render_and_missing_journal() {
    let (dem, args, block) = kill_fixture();
    let clean = reference(&dem, &args);
    let n = n_blocks(&clean.raster, block);
    let dir = tempfile::tempdir().expect("tempdir");
    // A private copy of the DEM (same file name: SRTM HGT names carry the georeferencing),
    // so that its modification time can change.
    std::fs::create_dir(dir.path().join("in")).unwrap();
    let input = dir.path().join("in").join(dem.file_name().unwrap());
    std::fs::copy(&dem, &input).expect("copy DEM");
    let out = dir.path().join("ao.tif");

    let k = spawn_and_kill(&input, &out, &args, Kill::Done((n / 4).max(1)));
    assert!(!k.finished, "the render finished before the kill");
    let _ = check_killed_state("kill at n/4", &out, &k, block, &clean.raster);
    let journal_before = std::fs::read(journal_of(&out)).expect("journal");
    let staging_before = std::fs::read(staging_of(&out)).expect("staging");
    let untouched = |what: &str| {
        assert!(!out.exists(), "{what}: {} was created", out.display());
        assert_eq!(
            std::fs::read(journal_of(&out)).ok().as_ref(),
            Some(&journal_before),
            "{what}: the journal changed"
        );
        assert!(
            std::fs::read(staging_of(&out)).ok().as_ref() == Some(&staging_before),
            "{what}: the staging file changed"
        );
    };

    // Changed parameter + --resume: refuse.
    let mut changed = with_arg(&args, "--radius", "20");
    changed.push("--resume");
    let o = run_ao(&input, &out, &changed);
    let line = assert_one_line_failure("--resume with another --radius", &o, &["resume"]);
    assert!(
        line.contains("radius"),
        "the refusal does not say what changed: {line}"
    );
    untouched("--resume with another --radius");

    // Changed output type + --resume: refuse.
    let mut changed_type = with_arg(&args, "--output-type", "u8");
    changed_type.push("--resume");
    let o = run_ao(&input, &out, &changed_type);
    assert_one_line_failure("--resume with another --output-type", &o, &["resume"]);
    untouched("--resume with another --output-type");

    // Changed input (modification time) + --resume: refuse.
    let touched = Command::new("touch")
        .args(["-m", "-d", "2001-02-03 04:05:06"])
        .arg(&input)
        .status()
        .expect("run touch");
    assert!(touched.success());
    let mut same_args = args.clone();
    same_args.push("--resume");
    let o = run_ao(&input, &out, &same_args);
    assert_one_line_failure("--resume after the input changed", &o, &["resume"]);
    untouched("--resume after the input changed");

    // Without --resume, another render starts over and is right.
    let r20 = with_arg(&args, "--radius", "20");
    let clean20 = reference(&dem, &r20);
    let (s, stderr) = render_ok("another --radius without --resume", &input, &out, &r20);
    assert_eq!(s.resumed, 0, "a changed render resumed blocks: {stderr}");
    assert_same(
        "another --radius without --resume",
        &Raster::read(&out),
        &clean20.raster,
    );

    // Nothing to resume (the last render finished): refuse, keep the finished output.
    let finished = std::fs::read(&out).unwrap();
    let o = run_ao(&input, &out, &same_args);
    assert_one_line_failure("--resume after a finished render", &o, &["resume"]);
    assert_eq!(
        std::fs::read(&out).unwrap(),
        finished,
        "the finished output changed"
    );
    assert!(partial_files(&out).is_empty());

    // Nothing to resume in an empty directory: refuse, create nothing.
    let empty = tempfile::tempdir().expect("tempdir");
    let out2 = empty.path().join("ao.tif");
    let o = run_ao(&dem, &out2, &same_args);
    assert_one_line_failure("--resume in an empty directory", &o, &["resume"]);
    let left: Vec<_> = std::fs::read_dir(empty.path()).unwrap().collect();
    assert!(
        left.is_empty(),
        "--resume with nothing to resume created {left:?}"
    );
}

// ---- 3. unreadable block in the middle of the input ------------------------------------------

/// Overwrites the compressed data of every internal tile of the GeoTIFF `path` with garbage
/// (header and directory intact, so it still opens).
fn corrupt_tile_data(path: &Path) {
    let ranges: Vec<(u64, u64)> = {
        let ds = Dataset::open(path).expect("open tile");
        let band = ds.rasterband(1).expect("band");
        let (bw, bh) = band.block_size();
        let (w, h) = ds.raster_size();
        let item = |key: String| -> u64 {
            band.metadata_item(&key, "TIFF")
                .unwrap_or_else(|| panic!("no {key} in {}", path.display()))
                .parse()
                .unwrap()
        };
        (0..h.div_ceil(bh))
            .flat_map(|by| (0..w.div_ceil(bw)).map(move |bx| (bx, by)))
            .map(|(bx, by)| {
                (
                    item(format!("BLOCK_OFFSET_{bx}_{by}")),
                    item(format!("BLOCK_SIZE_{bx}_{by}")),
                )
            })
            .collect()
    };
    let mut bytes = std::fs::read(path).unwrap();
    for (off, size) in ranges {
        for (i, b) in bytes[off as usize..(off + size) as usize]
            .iter_mut()
            .enumerate()
        {
            *b = (i as u8).wrapping_mul(37) ^ 0xA5;
        }
    }
    std::fs::write(path, bytes).unwrap();
}

fn tool(program: &str, args: &[&str]) -> Output {
    Command::new(program)
        .args(args)
        .env("GDAL_PAM_ENABLED", "NO")
        .output()
        .unwrap_or_else(|e| panic!("run {program}: {e}"))
}

/// A mosaic (VRT over 3 x 3 compressed tiles) whose middle tile is unreadable: the render
/// fails with one line naming the file or window and leaves no final output; once the tile is
/// restored, the same command succeeds and equals the clean render of the intact mosaic.
#[test]
fn unreadable_tile_in_the_middle_of_a_vrt() {
    let src = dem_path("bigtujunga_30m.tif");
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let (w, h) = Dataset::open(&src).unwrap().raster_size();
    let (tw, th) = (w.div_ceil(3), h.div_ceil(3));
    let mut tiles = Vec::new();
    for j in 0..3 {
        for i in 0..3 {
            let (c, r) = (i * tw, j * th);
            let name = format!("tile_{i}_{j}.tif");
            let (cw, rh) = (tw.min(w - c).to_string(), th.min(h - r).to_string());
            let (cs, rs) = (c.to_string(), r.to_string());
            let dst = d.join(&name);
            let o = tool(
                "gdal_translate",
                &[
                    "-q",
                    "-srcwin",
                    &cs,
                    &rs,
                    &cw,
                    &rh,
                    "-co",
                    "TILED=YES",
                    "-co",
                    "BLOCKXSIZE=128",
                    "-co",
                    "BLOCKYSIZE=128",
                    "-co",
                    "COMPRESS=DEFLATE",
                    src.to_str().unwrap(),
                    dst.to_str().unwrap(),
                ],
            );
            assert!(
                o.status.success(),
                "gdal_translate: {}",
                String::from_utf8_lossy(&o.stderr)
            );
            tiles.push(dst);
        }
    }
    let vrt = d.join("mosaic.vrt");
    let mut a: Vec<&str> = vec!["-q", vrt.to_str().unwrap()];
    a.extend(tiles.iter().map(|t| t.to_str().unwrap()));
    let o = tool("gdalbuildvrt", &a);
    assert!(
        o.status.success(),
        "gdalbuildvrt: {}",
        String::from_utf8_lossy(&o.stderr)
    );

    let args = committing_args(&["--radius", "10"]);
    // The clean render of the intact mosaic (same bytes as the original DEM, too).
    let clean = reference(&vrt, &args);
    assert_same(
        "intact mosaic vs original DEM",
        &clean.raster,
        &reference(&src, &args).raster,
    );

    let middle = d.join("tile_1_1.tif");
    let good = std::fs::read(&middle).unwrap();
    corrupt_tile_data(&middle);
    let info = tool("gdalinfo", &[middle.to_str().unwrap()]);
    assert!(
        info.status.success() && !String::from_utf8_lossy(&info.stderr).contains("ERROR"),
        "the corrupted tile must still open: {}",
        String::from_utf8_lossy(&info.stderr)
    );
    let sum = tool("gdalinfo", &["-checksum", vrt.to_str().unwrap()]);
    let sum_err = String::from_utf8_lossy(&sum.stderr);
    assert!(
        sum_err.contains("ERROR"),
        "reading the corrupted mosaic must fail (gdalinfo -checksum): {sum_err}"
    );

    let out_dir = tempfile::tempdir().expect("tempdir");
    let out = out_dir.path().join("ao.tif");
    let o = run_ao(&vrt, &out, &args);
    let line = assert_one_line_failure(
        "unreadable tile",
        &o,
        &["tile_1_1.tif", "mosaic.vrt", "window"],
    );
    eprintln!("unreadable tile: {line}");
    // Collect the breaches of the contract, then go on to show what a re-run does.
    let mut problems = Vec::new();
    if out.exists() {
        let got = Raster::read(&out);
        problems.push(format!(
            "the failed run left {} under the final name ({}); partial files left: {:?}",
            out.display(),
            differences(&got, &clean.raster).unwrap_or_else(|| "equal to the clean render".into()),
            partial_files(&out)
        ));
    } else if let Some(msg) = journal_promise_broken(&out, 128, &clean.raster) {
        problems.push(format!(
            "journal ahead of the file after the read error: {msg}"
        ));
    }
    let journaled = journal_done(&out).map_or(0, |d| d.len());

    std::fs::write(&middle, &good).unwrap();
    let (s, stderr) = render_ok("re-run after restoring the tile", &vrt, &out, &args);
    eprintln!("after restoring (journal had {journaled} done blocks): {stderr}");
    // Restoring the tile rewrote it (new modification and status-change times): the journal
    // is of a render that read another file, so the re-run starts over (issue #14).
    if s.resumed != 0 || (journaled > 0 && !stderr.contains("starting over")) {
        problems.push(format!(
            "the journal listed {journaled} done blocks of a render whose input tile changed \
             since, and the re-run resumed {} of them",
            s.resumed
        ));
    }
    if let Some(msg) = differences(&Raster::read(&out), &clean.raster) {
        problems.push(format!("re-run after restoring the tile: {msg}"));
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

// ---- 4. read-only and full output directories -----------------------------------------------

/// A tmpfs mounted for the length of a test, unmounted on drop.
struct Mount {
    dir: PathBuf,
}

impl Mount {
    /// Mounts a tmpfs with `options` on `dir`, or `None` (with a skip message) when this
    /// process may not mount.
    fn tmpfs(dir: &Path, options: &str) -> Option<Mount> {
        let o = Command::new("mount")
            .args(["-t", "tmpfs", "-o", options, "tmpfs"])
            .arg(dir)
            .output();
        match o {
            Ok(o) if o.status.success() => Some(Mount {
                dir: dir.to_path_buf(),
            }),
            Ok(o) => {
                eprintln!(
                    "skipping: cannot mount a tmpfs (not root or not permitted): {}",
                    String::from_utf8_lossy(&o.stderr).trim()
                );
                None
            }
            Err(e) => {
                eprintln!("skipping: cannot run mount: {e}");
                None
            }
        }
    }

    /// Changes the mount options, keeping the files.
    fn remount(&self, options: &str) {
        let o = Command::new("mount")
            .args(["-o", &format!("remount,{options}")])
            .arg(&self.dir)
            .output()
            .expect("run mount");
        assert!(
            o.status.success(),
            "remount {options}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
}

impl Drop for Mount {
    fn drop(&mut self) {
        let ok = Command::new("umount")
            .arg(&self.dir)
            .status()
            .is_ok_and(|s| s.success());
        if !ok {
            let _ = Command::new("umount").arg("-l").arg(&self.dir).status();
        }
    }
}

#[test]
fn read_only_output_directory_fails_cleanly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let Some(_mount) = Mount::tmpfs(dir.path(), "ro,size=1m") else {
        return;
    };
    let out = dir.path().join("ao.tif");
    let o = run_ao(
        &dem_path("bigtujunga_30m.tif"),
        &out,
        &["--output-type", "f32"],
    );
    let line = assert_one_line_failure(
        "read-only output directory",
        &o,
        &["read-only", "read only"],
    );
    eprintln!("read-only: {line}");
    assert!(!out.exists());
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

/// A full disk: one clear line, no final output, and a journal whose checksums catch any block
/// the failed write damaged.
/// Once there is room (the same tmpfs remounted bigger, keeping the partial files), the same
/// command must finish with the clean result; a fresh directory with room works too.
#[test]
fn full_disk_fails_cleanly_and_a_rerun_with_room_succeeds() {
    let dem = dem_path("bigtujunga_30m.tif");
    let args = committing_args(&["--radius", "10"]);
    let dir = tempfile::tempdir().expect("tempdir");
    // 300 KiB fills up after a few blocks. "Room" is generous: with a commit after every
    // 128-cell block, the staging file grows far beyond the final output (each commit appends
    // a new copy of every partially filled 512 x 512 tile).
    let room = "size=256m";
    let Some(mount) = Mount::tmpfs(dir.path(), "size=300k") else {
        return;
    };
    let clean = reference(&dem, &args);
    let out = dir.path().join("ao.tif");
    let o = run_ao(&dem, &out, &args);
    let line = assert_one_line_failure("full disk", &o, &["ao.tif", "write", "space"]);
    eprintln!("full disk: {line}");
    assert!(!out.exists(), "a failed run left {}", out.display());
    let mut problems = Vec::new();
    let lower = line.to_lowercase();
    if !(lower.contains("no space") || lower.contains("disk full") || lower.contains("space left"))
    {
        problems.push(format!("the message does not say the disk is full: {line}"));
    }
    // A write that fails on a full disk can damage tiles that earlier, committed blocks
    // share with later ones (GDAL rewrites a partially filled 512 x 512 tile at the end of
    // the file). The journal's promise then holds only through its checksums: the resume
    // below must notice such blocks, say so, and compute them again.
    let damaged = journal_promise_broken(&out, 128, &clean.raster);
    eprintln!("after the full disk: {damaged:?}");
    let journaled = journal_done(&out).map_or(0, |d| d.len());

    // Room again, partial files kept: the same command must finish correctly.
    mount.remount(room);
    let o = run_ao(&dem, &out, &args);
    let stderr = String::from_utf8_lossy(&o.stderr).trim().to_string();
    if !o.status.success() {
        problems.push(format!(
            "after remounting with room (journal had {journaled} done blocks), the same command fails: {stderr}"
        ));
    } else if let Some(msg) = differences(&Raster::read(&out), &clean.raster) {
        problems.push(format!("after remounting with room: {msg}"));
    } else if damaged.is_some() && !stderr.contains("failed verification") {
        problems.push(format!(
            "the journal listed damaged blocks, but the resume did not report re-verifying them: {stderr}"
        ));
    }

    // A fresh directory with room.
    let big_dir = tempfile::tempdir().expect("tempdir");
    if let Some(_big) = Mount::tmpfs(big_dir.path(), room) {
        let out = big_dir.path().join("ao.tif");
        render_ok("fresh directory with room", &dem, &out, &args);
        assert_same(
            "fresh directory with room",
            &Raster::read(&out),
            &clean.raster,
        );
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

/// The disk fills up while aligned blocks are written to an uncompressed staging file: the
/// tile writes GDAL defers to the flush after each block fail there, and the failure must
/// stop the render before that block is journaled (GDAL 3.6's flush reports nothing itself).
/// The journal is never ahead of the file: the re-run with room finds no recorded block
/// that fails verification.
#[test]
fn full_disk_while_aligned_blocks_are_written_journals_no_damaged_block() {
    let dem = dem_path("bigtujunga_30m.tif");
    let args = [
        "--output-type",
        "f32",
        "--staging",
        "none",
        "--radius",
        "5",
        "--block",
        "512",
    ];
    let dir = tempfile::tempdir().expect("tempdir");
    // 2.5 MiB: the staging file's first two 1 MiB tiles fit, the third does not.
    let Some(mount) = Mount::tmpfs(dir.path(), "size=2560k") else {
        return;
    };
    let clean = reference(&dem, &args);
    let out = dir.path().join("ao.tif");
    let o = run_ao(&dem, &out, &args);
    let line = assert_one_line_failure("full disk", &o, &["ao.tif"]);
    assert!(line.contains("No space left on device"), "{line}");
    assert!(!out.exists());
    mount.remount("size=64m");
    let (_, stderr) = render_ok("after the full disk", &dem, &out, &args);
    assert!(
        !stderr.contains("failed verification"),
        "the journal recorded a block the full disk damaged: {stderr}"
    );
    assert_same("after the full disk", &Raster::read(&out), &clean.raster);
}

/// The disk fills up while the workers store the tiles of a render staged in its tile store
/// alone (aligned blocks: no staging GeoTIFF; an even size, where the workers make every
/// tile, and an odd one, where the writer's overview feed makes the overview tiles): one
/// line naming the output and the cause, no final output, and no block journaled whose
/// tiles the disk lost: the re-run with room finds no recorded block or tile that fails
/// verification and gives the clean render's bytes.
#[test]
fn full_disk_while_tiles_are_stored_journals_no_lost_block() {
    let dem = dem_path("slovenia_lidar_1m_nan.tif");
    let even = vec![
        "--output-type",
        "f32",
        "--radius",
        "5",
        "--block",
        "256",
        "--blocksize",
        "256",
        "--checkpoint-secs",
        "0",
    ];
    let mut odd = even.clone();
    odd.extend(["--window", "0", "0", "999", "999"]);
    for (what, args) in [("even size", even), ("odd size", odd)] {
        let dir = tempfile::tempdir().expect("tempdir");
        // Room for the tiles of a few of the 16 blocks.
        let Some(mount) = Mount::tmpfs(dir.path(), "size=1500k") else {
            return;
        };
        let clean = reference(&dem, &args);
        let out = dir.path().join("ao.tif");
        let o = run_ao(&dem, &out, &args);
        let line = assert_one_line_failure(&format!("{what}: full disk"), &o, &["ao.tif"]);
        assert!(line.contains("No space left on device"), "{what}: {line}");
        assert!(!out.exists());
        assert!(
            !staging_of(&out).exists(),
            "{what}: a render staged in its tile store wrote a staging file"
        );
        let journaled = journal_done(&out).map_or(0, |d| d.len());
        assert!(
            journaled > 0,
            "{what}: full disk: no block journaled before it filled"
        );
        if let Err(m) = journal_tiles_broken(&out) {
            panic!("{what}: full disk: journal ahead of the tile store: {m}");
        }
        mount.remount("size=64m");
        let (s, stderr) = render_ok(&format!("{what}: after the full disk"), &dem, &out, &args);
        assert_eq!(s.resumed, journaled, "{what}: {stderr}");
        assert!(
            !stderr.contains("failed verification") && !stderr.contains("not whole"),
            "{what}: the journal recorded a block or tile the full disk lost: {stderr}"
        );
        assert!(
            std::fs::read(&out).expect("output") == clean.bytes,
            "{what}: after the full disk: the COG differs from the clean one"
        );
    }
}

/// The disk fills up in the COG phase, after the whole staging file was written: one line
/// that names the cause and OUT, no final output and no finishing file, the staging file and
/// its journal kept; with room again the same command finishes from them. `--compress none`
/// gives a COG of known size, refused before the copy starts; a compressed COG's size is only
/// known once written, so that copy starts and its failure is mapped to the cause. The
/// staging GeoTIFF is kept beside the workers' tiles (`TERRAIN_AO_WORKER_TILES=staged`),
/// except in the last case: a render staged in its tile store alone keeps the store and its
/// journal instead.
#[test]
fn full_disk_in_the_cog_phase_names_the_cause_and_keeps_the_staging_file() {
    // bigtujunga (1197 x 643) as f32: an uncompressed staging file of 6 tiles (6 MiB); the
    // uncompressed COG adds two overview levels (9 MiB in all), the deflate one about 3 MB.
    // The third case leaves room for the staging file and the tiles the render encoded as
    // its blocks came (about the deflate COG's size), not for the COG: a streamed finish
    // fails, and must first make the staging file durable and journal the blocks since the
    // last commit (the re-run resumes every block).
    let uncompressed = [
        "--output-type",
        "f32",
        "--compress",
        "none",
        "--radius",
        "5",
    ];
    let deflate = ["--output-type", "f32", "--staging", "none", "--radius", "5"];
    let staged: &[(&'static str, &'static str)] = &[("TERRAIN_AO_WORKER_TILES", "staged")];
    type Case<'a> = (
        &'a str,
        &'a str,
        [&'a str; 6],
        &'a [(&'static str, &'static str)],
    );
    let cases: [Case; 4] = [
        ("uncompressed COG", "size=12m", uncompressed, staged),
        ("deflate COG", "size=7m", deflate, staged),
        ("deflate COG, streamed", "size=10m", deflate, staged),
        // The uncompressed tiles (9 MiB) fit, the COG beside them does not.
        (
            "uncompressed COG, staged in the tile store",
            "size=12m",
            uncompressed,
            &[],
        ),
    ];
    let mut problems = Vec::new();
    for (what, size, args, env) in cases {
        with_render_env(env, || {
            full_disk_in_the_cog_phase_case(what, size, &args, env.is_empty(), &mut problems)
        });
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

fn full_disk_in_the_cog_phase_case(
    what: &str,
    size: &str,
    args: &[&str],
    tiles_only: bool,
    problems: &mut Vec<String>,
) {
    let dem = dem_path("bigtujunga_30m.tif");
    {
        let dir = tempfile::tempdir().expect("tempdir");
        let Some(mount) = Mount::tmpfs(dir.path(), size) else {
            return;
        };
        let clean = reference(&dem, args);
        let out = dir.path().join("ao.tif");
        let o = run_ao(&dem, &out, args);
        let line = assert_one_line_failure(what, &o, &["ao.tif"]);
        eprintln!("{what}: {line}");
        let want = format!(
            "terrain-ao: error: rendering {} -> {}: No space left on device while writing {}",
            dem.display(),
            out.display(),
            out.display()
        );
        if !line.starts_with(&want) {
            problems.push(format!("{what}: expected `{want}...`, got `{line}`"));
        }
        assert!(!out.exists(), "{what}: a failed run left {}", out.display());
        let left = partial_files(&out);
        let kept = match tiles_only {
            true => suffixed(&out, ".partial.tiles"),
            false => staging_of(&out),
        };
        assert_eq!(
            left,
            vec![journal_of(&out), kept],
            "{what}: only the staging file (or tile store) and its journal should be left"
        );
        // Room again: the same command finishes from the kept files.
        mount.remount("size=64m");
        let (s, stderr) = render_ok(what, &dem, &out, args);
        if s.resumed != s.blocks {
            problems.push(format!(
                "{what}: the re-run did not resume every block: {stderr}"
            ));
        }
        assert_same(what, &Raster::read(&out), &clean.raster);
    }
}
