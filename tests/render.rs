//! `terrain-ao render`: recipes through the block engine. The README's pictures are the
//! example recipes rendered again here (`TERRAIN_AO_BLESS=1` regenerates them), tiled renders
//! equal one-block renders, and bad recipes fail with the line and the key.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::dem_path;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_terrain-ao"))
}

fn ok(o: Output) -> Output {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    o
}

/// All bands of an 8-bit raster, band after band.
fn read_bands(path: &Path) -> (Vec<u8>, usize, usize, usize) {
    let ds = gdal::Dataset::open(path).unwrap();
    let (w, h) = ds.raster_size();
    let mut all = Vec::new();
    for b in 1..=ds.raster_count() {
        let band = ds.rasterband(b).unwrap();
        all.extend(
            band.read_as::<u8>((0, 0), (w, h), (w, h), None)
                .unwrap()
                .data(),
        );
    }
    (all, w, h, ds.raster_count())
}

#[test]
fn readme_pictures_come_from_the_example_recipes() {
    let dir = tempfile::tempdir().unwrap();
    let bless = std::env::var_os("TERRAIN_AO_BLESS").is_some();
    for name in ["plain-ao", "figure5", "flat-valleys"] {
        let recipe = root().join("examples").join(format!("{name}.toml"));
        let png = dir.path().join(format!("{name}.png"));
        ok(bin()
            .arg("render")
            .arg(&recipe)
            .arg(dem_path("bigtujunga_30m.tif"))
            .arg(dir.path().join(format!("{name}.tif")))
            .arg("--preview")
            .arg(&png)
            .args(["--preview-size", "800", "--quiet"])
            .output()
            .unwrap());
        let golden = root().join("docs").join(format!("{name}.png"));
        if bless {
            std::fs::copy(&png, &golden).unwrap();
            continue;
        }
        let (a, w, h, n) = read_bands(&png);
        let (b, gw, gh, gn) = read_bands(&golden);
        assert_eq!((w, h, n), (gw, gh, gn), "{name}: picture size changed");
        let worst = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (*x as i32 - *y as i32).abs())
            .max();
        assert!(
            worst.unwrap_or(0) <= 1,
            "{name}: the README picture drifted from the recipe by {worst:?} grey levels (TERRAIN_AO_BLESS=1 regenerates)"
        );
    }
}

#[test]
fn tiled_render_equals_one_block() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["figure5", "flat-valleys"] {
        let recipe = root().join("examples").join(format!("{name}.toml"));
        let mut outs = Vec::new();
        for block in ["64", "200", "65536"] {
            let out = dir.path().join(format!("{name}-{block}.tif"));
            ok(bin()
                .arg("render")
                .arg(&recipe)
                .arg(dem_path("bigtujunga_30m.tif"))
                .arg(&out)
                .args(["--block", block, "--quiet"])
                .output()
                .unwrap());
            outs.push(read_bands(&out).0);
        }
        assert!(
            outs[0] == outs[2] && outs[1] == outs[2],
            "{name}: tiled differs"
        );
    }
}

#[test]
fn rgb_recipes_and_raster_masks() {
    let dir = tempfile::tempdir().unwrap();
    let dem = dem_path("bigtujunga_30m.tif");
    // A co-registered mask raster: the DEM itself, as elevation.
    let recipe = dir.path().join("rgb.toml");
    std::fs::write(
        &recipe,
        format!(
            "[output]\nmode = \"rgb\"\nlight = [250, 245, 230]\nshadow = [30, 40, 70]\n\n\
             [[layer]]\nkind = \"hillshade\"\n\n[[layer]]\nkind = \"ao\"\nradius = 10\nblend = \"multiply\"\n\
             [layer.mask]\nsource = \"raster\"\npath = \"{}\"\nfrom = 300\nto = 2300\nblur = 2\n",
            dem.display()
        ),
    )
    .unwrap();
    let (a, b) = (dir.path().join("a.tif"), dir.path().join("b.tif"));
    for (out, block) in [(&a, "100"), (&b, "65536")] {
        ok(bin()
            .arg("render")
            .arg(&recipe)
            .arg(&dem)
            .arg(out)
            .args(["--block", block, "--quiet"])
            .output()
            .unwrap());
    }
    let (va, _, _, bands) = read_bands(&a);
    // Red, green, blue and alpha.
    assert_eq!(bands, 4);
    assert_eq!(
        va,
        read_bands(&b).0,
        "tiled RGB render with a blurred raster mask differs"
    );
    // Every pixel lies between the shadow and light colours.
    let n = va.len() / 4;
    // No nodata in this DEM: opaque everywhere.
    assert!(va[3 * n..].iter().all(|&a| a == 255));
    for (ch, (lo, hi)) in [(30u8, 250u8), (40, 245), (70, 230)].iter().enumerate() {
        assert!(va[ch * n..(ch + 1) * n].iter().all(|v| v >= lo && v <= hi));
    }
    // A mask raster on another grid is refused, naming the file.
    let other = dir.path().join("other.tif");
    ok(Command::new("gdal_translate")
        .args(["-q", "-srcwin", "0", "0", "100", "100"])
        .arg(&dem)
        .arg(&other)
        .output()
        .unwrap());
    std::fs::write(
        &recipe,
        format!(
            "[[layer]]\nkind = \"ao\"\n[layer.mask]\nsource = \"raster\"\npath = \"{}\"\n",
            other.display()
        ),
    )
    .unwrap();
    let o = bin()
        .arg("render")
        .arg(&recipe)
        .arg(&dem)
        .arg(dir.path().join("c.tif"))
        .output()
        .unwrap();
    let msg = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && msg.contains("other.tif") && msg.contains("grid"),
        "{msg}"
    );
}

#[test]
fn bad_recipes_name_the_line_and_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let dem = dem_path("bigtujunga_30m.tif");
    for (text, key, line) in [
        (
            "[[layer]]\nkind = \"ao\"\nopactiy = 0.5\n",
            "opactiy",
            "line 3",
        ),
        (
            "[[layer]]\nkind = \"ao\"\nopacity = 1.5\n",
            "opacity",
            "line 3",
        ),
        (
            "[[layer]]\nkind = \"ao\"\ncurve = [[0, 0], [0.5, 0.8], [0.7, 0.3], [1, 1]]\n",
            "curve",
            "line 3",
        ),
    ] {
        let recipe = dir.path().join("bad.toml");
        std::fs::write(&recipe, text).unwrap();
        let out = dir.path().join("o.tif");
        let o = bin()
            .arg("render")
            .arg(&recipe)
            .arg(&dem)
            .arg(&out)
            .output()
            .unwrap();
        let msg = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{text}");
        assert_eq!(msg.trim().lines().count(), 1, "{msg}");
        assert!(msg.contains(key) && msg.contains(line), "{text}: {msg}");
        assert!(!out.exists());
    }
}
