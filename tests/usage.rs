//! The command line as a new user meets it: clap's usage errors printed whole (with the
//! missing arguments, possible values and "did you mean" tips, exit code 2), hyphen values for
//! the flags that take them, `--help` laid out in headed groups within 100 columns, GDAL's
//! `--config` and its warnings and debug messages, shell completions and man pages.

mod common;

use std::process::{Command, Output};

use common::{bin, dem_path};

fn run(args: &[&str]) -> Output {
    Command::new(bin())
        .args(args)
        .output()
        .expect("run terrain-ao")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A run refused before any work: exit code 1, stderr starting with `first_words`, no `out`.
fn refused_before_any_work(o: &Output, out: &std::path::Path, first_words: &str) {
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(o).starts_with(first_words), "{}", stderr(o));
    assert!(!out.exists());
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn bare_command_prints_usage_and_the_command_list() {
    let o = run(&[]);
    assert_eq!(o.status.code(), Some(2), "{o:?}");
    let text = stderr(&o) + &stdout(&o);
    assert!(text.contains("Usage: terrain-ao"), "{text}");
    for cmd in ["ao", "hillshade", "render", "assemble", "completions"] {
        assert!(
            text.lines()
                .any(|l| l.trim_start().starts_with(&format!("{cmd} "))),
            "command {cmd} not listed:\n{text}"
        );
    }
    assert!(!text.contains("error: Cartographic"), "{text}");
}

#[test]
fn usage_errors_print_whole_with_exit_code_2() {
    // Missing arguments: clap names each one.
    let o = run(&["ao"]);
    assert_eq!(o.status.code(), Some(2));
    let e = stderr(&o);
    assert!(
        e.starts_with("error: the following required arguments"),
        "{e}"
    );
    assert!(e.contains("<DEM>") && e.contains("<OUT>"), "{e}");
    assert!(e.contains("Usage: terrain-ao ao"), "{e}");

    // An invalid value lists the possible ones.
    let dem = dem_path("volcano.tif");
    let dem = dem.to_str().expect("UTF-8 path");
    let o = run(&["ao", dem, "/nonexistent/x.tif", "--output-type", "u7"]);
    assert_eq!(o.status.code(), Some(2));
    let e = stderr(&o);
    assert!(e.starts_with("error: invalid value 'u7'"), "{e}");
    assert!(e.contains("[possible values: u8, u16, f32]"), "{e}");

    // A misspelt flag gets clap's suggestion.
    let o = run(&["ao", dem, "/nonexistent/x.tif", "--compres", "zstd"]);
    assert_eq!(o.status.code(), Some(2));
    let e = stderr(&o);
    assert!(
        e.starts_with("error: unexpected argument '--compres'"),
        "{e}"
    );
    assert!(e.contains("'--compress'"), "{e}");
}

#[test]
fn flags_take_values_that_start_with_a_hyphen() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("x.tif");
    let out = out.to_str().expect("UTF-8 path");
    let dem = dem_path("volcano.tif");
    let dem = dem.to_str().expect("UTF-8 path");
    for (args, first_words) in [
        (
            &["--radius", "-inf"][..],
            "terrain-ao: error: invalid parameter --radius: -inf",
        ),
        (
            &["--shard", "-1/4"][..],
            "terrain-ao: error: invalid parameter --shard: \"-1/4\"",
        ),
        (
            &["--azimuth", "-nan"][..],
            "terrain-ao: error: invalid parameter --azimuth",
        ),
    ] {
        let mut all = vec!["ao", dem, out];
        all.extend_from_slice(args);
        let o = run(&all);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {o:?}");
        let e = stderr(&o);
        assert!(e.starts_with(first_words), "{args:?}: {e}");
        assert_eq!(e.lines().count(), 1, "{args:?}: {e}");
        assert!(std::fs::read_dir(dir.path()).unwrap().next().is_none());
    }
    // A negative azimuth is a valid angle.
    let o = run(&["ao", dem, out, "--azimuth", "-45", "--radius", "5", "-q"]);
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn help_groups_the_engine_flags_within_100_columns() {
    for cmd in ["ao", "hillshade", "render", "assemble"] {
        let o = run(&[cmd, "--help"]);
        assert!(o.status.success(), "{cmd} --help");
        let text = stdout(&o);
        for l in text.lines() {
            assert!(
                l.chars().count() <= 100,
                "{cmd} --help line over 100 columns: {l:?}"
            );
        }
        if cmd == "assemble" {
            continue;
        }
        let engine = text
            .split("\nEngine:\n")
            .nth(1)
            .unwrap_or_else(|| panic!("{cmd} --help has no Engine heading:\n{text}"));
        let engine = engine.split("\n\n").next().unwrap_or("");
        for flag in ["--block", "--memory", "--shard", "--staging", "--resume"] {
            assert!(engine.contains(flag), "{cmd}: {flag} not under Engine");
        }
        let options = text.split("\nEngine:\n").next().unwrap_or("");
        assert!(
            !options.contains("--memory"),
            "{cmd}: --memory listed before the Engine heading"
        );
    }
}

#[test]
fn config_sets_gdal_options_and_debug_messages_reach_stderr() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("x.tif");
    let dem = dem_path("volcano.tif");
    let args = |extra: &[&str]| {
        let mut a = vec![
            "ao",
            dem.to_str().unwrap(),
            out.to_str().unwrap(),
            "--radius",
            "5",
        ];
        a.extend_from_slice(extra);
        a.iter().map(|s| s.to_string()).collect::<Vec<_>>()
    };
    let quiet = Command::new(bin())
        .args(args(&[]))
        .env_remove("CPL_DEBUG")
        .output()
        .unwrap();
    assert!(quiet.status.success(), "{}", stderr(&quiet));
    assert!(!stderr(&quiet).contains("GDAL debug"), "{}", stderr(&quiet));
    std::fs::remove_file(&out).unwrap();
    let debug = Command::new(bin())
        .args(args(&["--config", "CPL_DEBUG", "ON"]))
        .env_remove("CPL_DEBUG")
        .output()
        .unwrap();
    assert!(debug.status.success(), "{}", stderr(&debug));
    assert!(
        stderr(&debug).contains("terrain-ao: GDAL debug: "),
        "{}",
        stderr(&debug)
    );
    // The environment variable works as with every GDAL tool.
    std::fs::remove_file(&out).unwrap();
    let env = Command::new(bin())
        .args(args(&[]))
        .env("CPL_DEBUG", "ON")
        .output()
        .unwrap();
    assert!(stderr(&env).contains("terrain-ao: GDAL debug: "));
    // A malformed option name is refused before any work.
    std::fs::remove_file(&out).unwrap();
    let bad = Command::new(bin())
        .args(args(&["--config", "A=B", "C"]))
        .output()
        .unwrap();
    refused_before_any_work(&bad, &out, "terrain-ao: error: invalid parameter --config");
}

#[test]
fn completions_and_man_pages_come_from_the_clap_definitions() {
    for shell in ["bash", "zsh", "fish"] {
        let o = run(&["completions", shell]);
        assert!(o.status.success(), "{shell}: {}", stderr(&o));
        let script = stdout(&o);
        for word in ["terrain-ao", "hillshade", "radius", "memory", "shard"] {
            assert!(script.contains(word), "{shell} completion lacks {word}");
        }
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let o = run(&["man", dir.path().to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let page = std::fs::read_to_string(dir.path().join("terrain-ao.1")).expect("terrain-ao.1");
    assert!(page.starts_with(".ie") || page.contains(".TH"), "{page}");
    let ao = std::fs::read_to_string(dir.path().join("terrain-ao-ao.1")).expect("ao page");
    assert!(ao.contains("radius"), "{ao}");
}

#[test]
fn open_options_reach_gdal_and_unknown_ones_are_its_warning() {
    let dir = tempfile::tempdir().expect("tempdir");
    let dem = dem_path("volcano.tif");
    let render = |name: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        let mut a = vec![
            "ao",
            dem.to_str().unwrap(),
            out.to_str().unwrap(),
            "--radius",
            "4",
            "-q",
        ];
        a.extend_from_slice(extra);
        (run(&a), out)
    };
    // GEOREF_SOURCES=NONE makes GTiff ignore the georeferencing: the output shows it.
    let (o, out) = render("none.tif", &["--oo", "GEOREF_SOURCES=NONE"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let gt = gdal::Dataset::open(&out)
        .expect("open output")
        .geo_transform()
        .expect("geotransform");
    assert_eq!(gt, [0.0, 1.0, 0.0, 0.0, 0.0, -1.0]);
    let (o, out) = render("plain.tif", &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let gt = gdal::Dataset::open(&out).unwrap().geo_transform().unwrap();
    assert_eq!(gt[1], 10.0);
    // An option the driver does not know is GDAL's warning, printed once; the render goes on.
    let (o, _) = render("foo.tif", &["--oo", "FOO=BAR"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let e = stderr(&o);
    assert_eq!(
        e.matches("terrain-ao: GDAL warning: driver GTiff does not support open option FOO")
            .count(),
        1,
        "{e}"
    );
    // Not NAME=VALUE: refused before any work.
    let (o, out) = render("bad.tif", &["--oo", "BAD"]);
    refused_before_any_work(
        &o,
        &out,
        "terrain-ao: error: invalid parameter --oo: \"BAD\"",
    );
}

#[test]
fn a_missing_test_dem_fails_under_ci_and_is_skipped_elsewhere() {
    let missing = std::path::Path::new("../shared/dem/no-such-dem.tif");
    assert!(!common::present_or_fail(missing, false));
    let strict = std::panic::catch_unwind(|| common::present_or_fail(missing, true));
    assert!(strict.is_err(), "a missing DEM must fail under CI");
    assert!(common::present_or_fail(&dem_path("volcano.tif"), true));
}

/// Each enum flag lists the library's names as its possible values and shows the library's
/// default: the command line has no copy of either.
#[test]
fn enum_flags_list_the_library_names_and_defaults() {
    use terrain_ao::io::sink::{Compression, OutputType, StagingCodec};
    use terrain_ao::kernel::shade::GradientAlg;
    use terrain_ao::kernel::{Falloff, Quality};

    let check = |command: &str, flag: &str, names: &[&str], default: String| {
        let o = run(&[command, "--help"]);
        assert_eq!(o.status.code(), Some(0), "{o:?}");
        // The help wraps within 100 columns: compare it as one line of words.
        let help = stdout(&o).split_whitespace().collect::<Vec<_>>().join(" ");
        let at = help
            .find(&format!("{flag} <"))
            .unwrap_or_else(|| panic!("{flag} not in `{command} --help`: {help}"));
        let text = &help[at..];
        let end = text.find(']').map_or(text.len(), |i| i + 1);
        let end = end + text[end..].find(']').map_or(0, |i| i + 1);
        let entry = &text[..end];
        assert!(
            entry.contains(&format!("[default: {default}]")),
            "{command} {flag}: {entry}"
        );
        assert!(
            entry.contains(&format!("[possible values: {}]", names.join(", "))),
            "{command} {flag}: {entry}"
        );
    };
    check(
        "ao",
        "--falloff",
        Falloff::NAMES,
        Falloff::default().to_string(),
    );
    check(
        "ao",
        "--quality",
        Quality::NAMES,
        Quality::default().to_string(),
    );
    for command in ["ao", "hillshade", "render"] {
        let d = OutputType::default().to_string();
        check(command, "--output-type", OutputType::NAMES, d);
        let d = Compression::default().to_string();
        check(command, "--compress", Compression::NAMES, d);
        let d = StagingCodec::default().to_string();
        check(command, "--staging", StagingCodec::NAMES, d);
    }
    let d = GradientAlg::default().to_string();
    check("hillshade", "--alg", GradientAlg::NAMES, d);
}
