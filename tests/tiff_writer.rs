//! The COG writer of `terrain_ao::io::tiff` against GDAL, on the AO of a real DEM with a
//! nodata collar (ventoux_srtm_utm31_90m.tif, SRTM resampled to UTM 31N: 6 % nodata around
//! the rotated footprint): GDAL's COG validator (`--full-check=yes`), `gdalinfo`, GDAL's
//! reading of every cell, file sizes against GDAL's own COG, and the overviews against
//! `gdaladdo -r average` and the COG driver's.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use gdal::raster::{GdalType, RasterCreationOptions};
use gdal::{Dataset, DriverManager, Metadata};
use terrain_ao::io::tiff::cog::{
    write_cog, BigTiff, CogConfig, CogSummary, GeoTags, Georeferencing,
};
use terrain_ao::io::tiff::encode::{encode_tile, TileEncoding};
use terrain_ao::io::tiff::from_staging::{write_cog_from_staging, StagingCogOptions};
use terrain_ao::io::tiff::overview::{level_sizes, Pyramid, PyramidConfig, Sample};
use terrain_ao::io::tiff::{Compression, Resampling, SampleType};

const DEM: &str = "ventoux_srtm_utm31_90m.tif";
const CODECS: [Compression; 4] = [
    Compression::None,
    Compression::Deflate,
    Compression::Zstd,
    Compression::Lzw,
];

/// The AO (f32, NaN nodata) of the DEM, rendered once by the CLI, with its georeferencing.
struct Base {
    width: usize,
    height: usize,
    a: Vec<f32>,
    wkt: String,
    gt: [f64; 6],
    dir: PathBuf,
}

fn base() -> Option<&'static Base> {
    static BASE: OnceLock<Option<Base>> = OnceLock::new();
    BASE.get_or_init(|| {
        if !common::have_shared(DEM) {
            common::skip("the shared DEM is missing");
            return None;
        }
        // Under the target directory, kept after the run for inspection (each run rewrites it).
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("tiff_writer");
        std::fs::create_dir_all(&dir).expect("test directory");
        let out = dir.join("ao_f32.tif");
        common::render(&common::dem_path(DEM), &out, &["--output-type", "f32"]);
        let ds = Dataset::open(&out).expect("open AO");
        let (width, height) = ds.raster_size();
        let a = common::read_band_f32(&out);
        assert!(a.iter().any(|v| v.is_nan()), "the AO has a nodata collar");
        Some(Base {
            width,
            height,
            a,
            wkt: ds.spatial_ref().expect("CRS").to_wkt().expect("WKT"),
            gt: ds.geo_transform().expect("geotransform"),
            dir,
        })
    })
    .as_ref()
}

/// A scaled to `0..=full` and rounded, with 0 for nodata (NaN) and at least 1 elsewhere.
fn quantized(a: &[f32], full: f32) -> impl Iterator<Item = f32> + '_ {
    a.iter().map(move |&v| {
        if v.is_nan() {
            0.0
        } else {
            (full * v).round().max(1.0)
        }
    })
}

fn to_u8(a: &[f32]) -> Vec<u8> {
    quantized(a, 255.0).map(|v| v as u8).collect()
}

fn to_u16(a: &[f32]) -> Vec<u16> {
    quantized(a, 65535.0).map(|v| v as u16).collect()
}

/// A colour ramp of A with alpha 255 on valid cells, 0 (and black) on nodata.
fn to_rgba(a: &[f32]) -> Vec<u8> {
    a.iter()
        .flat_map(|&v| {
            if v.is_nan() {
                [0, 0, 0, 0]
            } else {
                let g = (255.0 * v).round() as u8;
                [g, 255 - g / 2, g / 3, 255]
            }
        })
        .collect()
}

/// Every tile of every level, encoded, from the pyramid fed with `data` row by row.
fn encode_all<T: Sample>(
    data: &[T],
    width: usize,
    height: usize,
    bands: usize,
    tile: usize,
    encoding: TileEncoding,
    nodata: Option<f64>,
) -> HashMap<(usize, usize, usize), Vec<u8>> {
    let mut p = Pyramid::<T>::new(PyramidConfig {
        width,
        height,
        tile,
        bands,
        nodata,
        resampling: Resampling::Average,
        overviews: true,
        emit_base: true,
    })
    .expect("pyramid");
    let mut tiles = HashMap::new();
    for row in data.chunks_exact(width * bands) {
        p.push_row(row, &mut |t| {
            let bytes = encode_tile(T::as_samples(&t.samples), tile, bands, &encoding)?;
            tiles.insert((t.level, t.col, t.row), bytes);
            Ok::<(), terrain_ao::Error>(())
        })
        .expect("push row");
    }
    assert!(p.is_complete());
    tiles
}

/// The full levels (base excluded) that the pyramid builds from `data`.
fn overview_levels<T: Sample>(
    data: &[T],
    width: usize,
    height: usize,
    tile: usize,
    nodata: Option<f64>,
) -> Vec<(usize, usize, Vec<T>)> {
    let sizes = level_sizes(width, height, tile, true);
    let mut p = Pyramid::<T>::new(PyramidConfig {
        width,
        height,
        tile,
        nodata,
        ..Default::default()
    })
    .expect("pyramid");
    let mut levels: Vec<Vec<T>> = sizes
        .iter()
        .map(|&(w, h)| vec![T::from_mean(0.0); w * h])
        .collect();
    for row in data.chunks_exact(width) {
        p.push_row(row, &mut |t| {
            let (w, h) = sizes[t.level];
            for y in 0..tile.min(h - t.row * tile) {
                for x in 0..tile.min(w - t.col * tile) {
                    levels[t.level][(t.row * tile + y) * w + t.col * tile + x] =
                        t.samples[y * tile + x];
                }
            }
            Ok::<(), terrain_ao::Error>(())
        })
        .expect("push row");
    }
    sizes
        .into_iter()
        .zip(levels)
        .skip(1)
        .map(|((w, h), v)| (w, h, v))
        .collect()
}

struct Written {
    path: PathBuf,
    summary: CogSummary,
}

#[allow(clippy::too_many_arguments)]
fn write<T: Sample>(
    b: &Base,
    data: &[T],
    st: SampleType,
    bands: usize,
    tile: usize,
    encoding: TileEncoding,
    nodata: Option<f64>,
    bigtiff: BigTiff,
    name: &str,
) -> Written {
    let tiles = encode_all(data, b.width, b.height, bands, tile, encoding, nodata);
    let geo = GeoTags::from_gdal(
        &Georeferencing {
            srs: Some(b.wkt.clone()),
            geotransform: Some(b.gt),
            nodata,
            metadata: vec![
                ("TERRAIN_AO_PRODUCT".into(), "ao".into()),
                ("TERRAIN_AO_PARAMS".into(), "radius=30 rays=20".into()),
            ],
        },
        st,
        bands,
    )
    .expect("geotags");
    let cfg = CogConfig {
        width: b.width,
        height: b.height,
        tile,
        sample_type: st,
        bands,
        encoding,
        overviews: true,
        bigtiff,
        geo,
    };
    let path = b.dir.join(name);
    let mut f = std::io::BufWriter::new(std::fs::File::create(&path).expect("create"));
    let summary = write_cog(&mut f, &path, &cfg, &mut |l: usize, c: usize, r: usize| {
        Ok(tiles
            .get(&(l, c, r))
            .cloned()
            .expect("every tile was encoded"))
    })
    .expect("write COG");
    drop(f);
    assert_eq!(summary.bytes, std::fs::metadata(&path).expect("stat").len());
    Written { path, summary }
}

/// gdalinfo and GDAL's API see the layout, CRS, geotransform, nodata, overviews and
/// metadata; every cell of every band reads back equal to `data`.
fn check_file<T: Sample + GdalType + std::fmt::Debug>(
    b: &Base,
    w: &Written,
    data: &[T],
    bands: usize,
    nodata: Option<f64>,
) {
    common::assert_full_cog(&w.path);
    let info = common::gdalinfo(&w.path, &[]);
    for want in [
        "LAYOUT=COG",
        "TERRAIN_AO_PRODUCT=ao",
        "TERRAIN_AO_PARAMS=radius=30 rays=20",
        "ID[\"EPSG\",32631]",
    ] {
        assert!(
            info.contains(want),
            "{}: no {want} in\n{info}",
            w.path.display()
        );
    }
    let ds = Dataset::open(&w.path).expect("open");
    assert_eq!(ds.raster_size(), (b.width, b.height));
    assert_eq!(ds.raster_count(), bands);
    assert_eq!(ds.geo_transform().expect("geotransform"), b.gt);
    assert_eq!(ds.spatial_ref().expect("CRS").auth_code().ok(), Some(32631));
    assert_eq!(
        ds.metadata_item("TERRAIN_AO_PRODUCT", "").as_deref(),
        Some("ao")
    );
    let sizes = level_sizes(b.width, b.height, 512, true);
    for band_no in 1..=bands {
        let band = ds.rasterband(band_no).expect("band");
        match (nodata, band.no_data_value()) {
            (None, None) => {}
            (Some(a), Some(g)) => assert!(a == g || (a.is_nan() && g.is_nan()), "{a} {g}"),
            (a, g) => panic!("nodata {a:?} written, GDAL reads {g:?}"),
        }
        assert!(band.overview_count().expect("overviews") >= 1);
        if w.path.to_string_lossy().contains("t512") {
            assert_eq!(
                band.overview_count().expect("overviews") as usize,
                sizes.len() - 1
            );
            for (i, &(ow, oh)) in sizes[1..].iter().enumerate() {
                let o = band.overview(i).expect("overview");
                assert_eq!(o.size(), (ow, oh));
            }
        }
        let got = band
            .read_as::<T>((0, 0), ds.raster_size(), ds.raster_size(), None)
            .expect("read")
            .into_shape_and_vec()
            .1;
        let want = data.iter().skip(band_no - 1).step_by(bands);
        let mut n = 0usize;
        for (i, (g, d)) in got.iter().zip(want).enumerate() {
            assert!(
                g.is_nodata(*d),
                "{} band {band_no} cell {i}: GDAL reads {g:?}, written {d:?}",
                w.path.display()
            );
            n += 1;
        }
        assert_eq!(n, b.width * b.height);
    }
    if bands == 4 {
        assert!(info.contains("ColorInterp=Alpha"), "{info}");
    }
}

fn encoding(codec: Compression, st: SampleType) -> TileEncoding {
    TileEncoding::gdal(codec, st)
}

/// `data` written with every codec in [`CODECS`] (one band unless RGBA), tiles of `tile`, as
/// `{name}_{codec}_t{tile}.tif`, each file checked by [`check_file`]; returns what was written.
fn every_codec<T: Sample + GdalType + std::fmt::Debug>(
    b: &Base,
    data: &[T],
    bands: usize,
    tile: usize,
    nodata: Option<f64>,
    name: &str,
) -> Vec<Written> {
    CODECS
        .into_iter()
        .map(|codec| {
            let file = format!("{name}_{codec}_t{tile}.tif");
            let enc = encoding(codec, T::TYPE);
            let w = write(
                b,
                data,
                T::TYPE,
                bands,
                tile,
                enc,
                nodata,
                BigTiff::Auto,
                &file,
            );
            check_file(b, &w, data, bands, nodata);
            w
        })
        .collect()
}

#[test]
fn u8_every_codec_is_a_valid_cog_read_back_exactly() {
    let Some(b) = base() else { return };
    for w in every_codec(b, &to_u8(&b.a), 1, 512, Some(0.0), "u8") {
        assert!(!w.summary.bigtiff, "{}", w.path.display());
    }
}

#[test]
fn u16_every_codec_is_a_valid_cog_read_back_exactly() {
    let Some(b) = base() else { return };
    every_codec(b, &to_u16(&b.a), 1, 256, Some(0.0), "u16");
}

#[test]
fn f32_every_codec_is_a_valid_cog_read_back_exactly() {
    let Some(b) = base() else { return };
    every_codec(b, &b.a, 1, 512, Some(f64::NAN), "f32");
}

#[test]
fn rgba_every_codec_is_a_valid_cog_read_back_exactly() {
    let Some(b) = base() else { return };
    every_codec(b, &to_rgba(&b.a), 4, 1024, None, "rgba");
}

#[test]
fn forced_bigtiff_is_valid_and_reads_back() {
    let Some(b) = base() else { return };
    let w = write(
        b,
        &b.a,
        SampleType::F32,
        1,
        512,
        encoding(Compression::Deflate, SampleType::F32),
        Some(f64::NAN),
        BigTiff::Yes,
        "f32_big_t512.tif",
    );
    assert!(w.summary.bigtiff);
    let head = std::fs::read(&w.path).expect("read");
    assert_eq!(&head[..4], &[0x49, 0x49, 43, 0], "BigTIFF signature");
    check_file(b, &w, &b.a, 1, Some(f64::NAN));
    let data = to_rgba(&b.a);
    let w = write(
        b,
        &data,
        SampleType::U8,
        4,
        512,
        encoding(Compression::Zstd, SampleType::U8),
        None,
        BigTiff::Yes,
        "rgba_big_t512.tif",
    );
    assert!(w.summary.bigtiff);
    check_file(b, &w, &data, 4, None);
}

#[test]
fn a_sparse_tile_reads_as_nodata() {
    let Some(b) = base() else { return };
    let data = to_u8(&b.a);
    let enc = encoding(Compression::Deflate, SampleType::U8);
    let tiles = encode_all(&data, b.width, b.height, 1, 256, enc, Some(0.0));
    let geo = GeoTags::from_gdal(
        &Georeferencing {
            srs: Some(b.wkt.clone()),
            geotransform: Some(b.gt),
            nodata: Some(0.0),
            metadata: Vec::new(),
        },
        SampleType::U8,
        1,
    )
    .expect("geotags");
    let cfg = CogConfig {
        width: b.width,
        height: b.height,
        tile: 256,
        encoding: enc,
        geo,
        ..Default::default()
    };
    let path = b.dir.join("u8_sparse.tif");
    let mut f = std::io::BufWriter::new(std::fs::File::create(&path).expect("create"));
    // Base tile (1, 2) is left out.
    let summary = write_cog(&mut f, &path, &cfg, &mut |l: usize, c: usize, r: usize| {
        Ok(if (l, c, r) == (0, 1, 2) {
            Vec::new()
        } else {
            tiles[&(l, c, r)].clone()
        })
    })
    .expect("write");
    drop(f);
    assert_eq!(summary.tiles, tiles.len() - 1);
    common::assert_full_cog(&path);
    let got = common::read_band_f32(&path);
    for (i, (g, d)) in got.iter().zip(&data).enumerate() {
        let (x, y) = (i % b.width, i / b.width);
        let want = if (256..512).contains(&x) && (512..768).contains(&y) {
            0.0
        } else {
            f32::from(*d)
        };
        assert_eq!(*g, want, "cell {x},{y}");
    }
}

/// Writes `data` as a plain tiled GeoTIFF through GDAL (the oracle's input).
fn gdal_base<T: GdalType + Copy>(
    b: &Base,
    data: &[T],
    w: usize,
    h: usize,
    nodata: Option<f64>,
    path: &Path,
) {
    let driver = DriverManager::get_driver_by_name("GTiff").expect("GTiff");
    let opts = RasterCreationOptions::from_iter(["TILED=YES"]);
    let mut ds = driver
        .create_with_band_type_with_options::<T, _>(path, w, h, 1, &opts)
        .expect("create base");
    ds.set_geo_transform(&b.gt).expect("gt");
    ds.set_spatial_ref(&gdal::spatial_ref::SpatialRef::from_wkt(&b.wkt).expect("srs"))
        .expect("srs");
    let mut band = ds.rasterband(1).expect("band");
    band.set_no_data_value(nodata).expect("nodata");
    let mut buf = gdal::raster::Buffer::new((w, h), data.to_vec());
    band.write((0, 0), (w, h), &mut buf).expect("write base");
}

fn crop<T: Copy>(data: &[T], width: usize, w: usize, h: usize) -> Vec<T> {
    (0..h)
        .flat_map(|r| data[r * width..r * width + w].to_vec())
        .collect()
}

fn read_overview<T: GdalType + Copy>(path: &Path, i: usize) -> (usize, usize, Vec<T>) {
    let ds = Dataset::open(path).expect("open");
    let band = ds.rasterband(1).expect("band");
    let o = band.overview(i).expect("overview");
    let (w, h) = o.size();
    (w, h, common::read_whole(&o))
}

/// Ours against GDAL's: sizes equal, nodata exactly where GDAL has it, values within `tol`;
/// returns the largest difference.
fn compare_levels<T: Sample + GdalType + std::fmt::Debug>(
    ours: &[(usize, usize, Vec<T>)],
    gdal_file: &Path,
    nodata: T,
    tol: f64,
) -> f64 {
    let mut worst = 0f64;
    for (i, (w, h, v)) in ours.iter().enumerate() {
        let (gw, gh, g) = read_overview::<T>(gdal_file, i);
        assert_eq!((gw, gh), (*w, *h), "overview {i} size");
        for (k, (a, b)) in v.iter().zip(&g).enumerate() {
            assert_eq!(
                a.is_nodata(nodata),
                b.is_nodata(nodata),
                "overview {i} cell {k}: ours {a:?}, GDAL {b:?}"
            );
            if !a.is_nodata(nodata) {
                let d = (a.to_f64() - b.to_f64()).abs();
                worst = worst.max(d);
                assert!(d <= tol, "overview {i} cell {k}: ours {a:?}, GDAL {b:?}");
            }
        }
    }
    worst
}

#[test]
fn average_overviews_match_gdaladdo_and_the_cog_driver() {
    let Some(b) = base() else { return };
    // gdaladdo sizes levels by rounding up, the COG driver (and we) by rounding down: on a
    // crop whose sizes halve evenly down to one tile the two agree, so gdaladdo is the oracle
    // there; on the whole odd-sized image the COG driver's overviews are.
    let (cw, ch) = (896, 1024);
    let u8s = to_u8(&b.a);
    let cu8 = crop(&u8s, b.width, cw, ch);
    let cf32 = crop(&b.a, b.width, cw, ch);
    assert!(cu8.contains(&0), "the crop has a nodata collar");
    let addo = |path: &Path| {
        let args = ["-q", "-r", "average", path.to_str().unwrap(), "2", "4"];
        common::gdal_tool("gdaladdo", &args);
    };
    for (name, tol) in [("u8", 1.0), ("f32", 1e-6)] {
        let path = b.dir.join(format!("addo_{name}.tif"));
        let worst = if name == "u8" {
            levels_vs_gdal(b, &cu8, (cw, ch, 256), 0u8, tol, &path, &path, addo)
        } else {
            levels_vs_gdal(b, &cf32, (cw, ch, 256), f32::NAN, tol, &path, &path, addo)
        };
        eprintln!("{name} {cw}x{ch} vs gdaladdo -r average: largest difference {worst}");
    }
    let whole = (b.width, b.height, 512);
    for (name, tol) in [("u8", 1.0), ("f32", 1e-6)] {
        let src = b.dir.join(format!("cogsrc_{name}.tif"));
        let cog = b.dir.join(format!("cogdrv_{name}.tif"));
        let driver = |src: &Path| cog_driver(src, &cog, "NONE", None, 512);
        let worst = if name == "u8" {
            levels_vs_gdal(b, &u8s, whole, 0u8, tol, &src, &cog, driver)
        } else {
            levels_vs_gdal(b, &b.a, whole, f32::NAN, tol, &src, &cog, driver)
        };
        eprintln!(
            "{name} {}x{} vs the COG driver's AVERAGE: largest difference {worst}",
            b.width, b.height
        );
    }
}

/// Our overviews of `data` (`(width, height, tile)`, nodata `nodata`) against GDAL's: the
/// same base written by GDAL to `src`, `overviews` run on it, the levels read from
/// `gdal_file` ([`compare_levels`] within `tol`); returns the largest difference.
#[allow(clippy::too_many_arguments)]
fn levels_vs_gdal<T: Sample + GdalType + std::fmt::Debug>(
    b: &Base,
    data: &[T],
    (w, h, tile): (usize, usize, usize),
    nodata: T,
    tol: f64,
    src: &Path,
    gdal_file: &Path,
    overviews: impl FnOnce(&Path),
) -> f64 {
    let nd = Some(nodata.to_f64());
    gdal_base(b, data, w, h, nd, src);
    overviews(src);
    compare_levels(
        &overview_levels(data, w, h, tile, nd),
        gdal_file,
        nodata,
        tol,
    )
}

fn cog_driver(src: &Path, out: &Path, compress: &str, level: Option<u32>, tile: usize) {
    let mut args = vec![
        "-q".to_string(),
        "-of".into(),
        "COG".into(),
        "-co".into(),
        format!("COMPRESS={compress}"),
        "-co".into(),
        format!("BLOCKSIZE={tile}"),
        "-co".into(),
        "RESAMPLING=AVERAGE".into(),
        "-co".into(),
        "OVERVIEWS=AUTO".into(),
    ];
    if compress != "NONE" {
        args.extend(["-co".into(), "PREDICTOR=YES".into()]);
    }
    if let Some(l) = level {
        args.extend(["-co".into(), format!("LEVEL={l}")]);
    }
    args.push(src.to_string_lossy().into_owned());
    args.push(out.to_string_lossy().into_owned());
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    common::gdal_tool("gdal_translate", &refs);
}

#[test]
fn file_sizes_are_within_5_percent_of_gdal_cog() {
    let Some(b) = base() else { return };
    let u8s = to_u8(&b.a);
    let src_u8 = b.dir.join("size_src_u8.tif");
    let src_f32 = b.dir.join("size_src_f32.tif");
    gdal_base(b, &u8s, b.width, b.height, Some(0.0), &src_u8);
    gdal_base(b, &b.a, b.width, b.height, Some(f64::NAN), &src_f32);
    for (codec, gdal_name, levels) in [
        (
            Compression::Deflate,
            "DEFLATE",
            vec![None, Some(1), Some(9)],
        ),
        (Compression::Zstd, "ZSTD", vec![None, Some(1), Some(15)]),
        (Compression::Lzw, "LZW", vec![None]),
    ] {
        for level in levels {
            for st in [SampleType::U8, SampleType::F32] {
                let enc = TileEncoding {
                    level,
                    ..TileEncoding::gdal(codec, st)
                };
                let tag = format!(
                    "{st}_{codec}_{}",
                    level.map_or("default".into(), |l| l.to_string())
                );
                let ours = match st {
                    SampleType::U8 => write(
                        b,
                        &u8s,
                        st,
                        1,
                        512,
                        enc,
                        Some(0.0),
                        BigTiff::Auto,
                        &format!("size_{tag}.tif"),
                    ),
                    _ => write(
                        b,
                        &b.a,
                        st,
                        1,
                        512,
                        enc,
                        Some(f64::NAN),
                        BigTiff::Auto,
                        &format!("size_{tag}.tif"),
                    ),
                };
                let theirs = b.dir.join(format!("size_gdal_{tag}.tif"));
                let src = if st == SampleType::U8 {
                    &src_u8
                } else {
                    &src_f32
                };
                cog_driver(src, &theirs, gdal_name, level, 512);
                let g = std::fs::metadata(&theirs).expect("stat").len() as f64;
                let o = ours.summary.bytes as f64;
                eprintln!(
                    "size {tag}: ours {o} bytes, GDAL's COG {g} bytes, ratio {:.4}",
                    o / g
                );
                assert!((o / g - 1.0).abs() <= 0.05, "{tag}: ours {o} vs GDAL {g}");
            }
        }
    }
}

fn read_levels<T: GdalType + Copy>(path: &Path) -> Vec<(usize, usize, Vec<T>)> {
    let ds = Dataset::open(path).expect("open");
    let n = ds
        .rasterband(1)
        .expect("band")
        .overview_count()
        .expect("overviews") as usize;
    (0..n).map(|i| read_overview::<T>(path, i)).collect()
}

/// Runs `write_cog_from_staging` on `staging` into `out`, checking the progress it reports.
fn from_staging(staging: &Path, out: &Path, options: &StagingCogOptions) -> CogSummary {
    let ds = Dataset::open(staging).expect("open staging");
    let mut f = std::io::BufWriter::new(std::fs::File::create(out).expect("create"));
    let mut last = 0.0;
    let summary = write_cog_from_staging(&ds, &mut f, out, options, &mut |p| {
        assert!(p >= last && p <= 1.0, "progress {p} after {last}");
        last = p;
    })
    .expect("COG from staging");
    drop(f);
    assert_eq!(last, 1.0, "progress ends at 1");
    summary
}

#[test]
fn from_staging_matches_the_gdal_cog_driver() {
    let Some(b) = base() else { return };
    let u8s = to_u8(&b.a);
    let options = StagingCogOptions {
        metadata: vec![
            ("TERRAIN_AO_PRODUCT".into(), "ao".into()),
            ("TERRAIN_AO_PARAMS".into(), "radius=30 rays=20".into()),
        ],
        ..Default::default()
    };
    for name in ["u8", "f32"] {
        let staging = b.dir.join(format!("staging_{name}.tif"));
        let ours = b.dir.join(format!("fromstaging_{name}_t512.tif"));
        let theirs = b.dir.join(format!("fromstaging_gdal_{name}.tif"));
        if name == "u8" {
            gdal_base(b, &u8s, b.width, b.height, Some(0.0), &staging);
        } else {
            gdal_base(b, &b.a, b.width, b.height, Some(f64::NAN), &staging);
        }
        let summary = from_staging(&staging, &ours, &options);
        cog_driver(&staging, &theirs, "DEFLATE", None, 512);
        let written = Written {
            path: ours.clone(),
            summary,
        };
        let worst = if name == "u8" {
            check_file(b, &written, &u8s, 1, Some(0.0));
            assert_eq!(common::read_band_f32(&ours), common::read_band_f32(&theirs));
            compare_levels(&read_levels::<u8>(&ours), &theirs, 0u8, 1.0)
        } else {
            check_file(b, &written, &b.a, 1, Some(f64::NAN));
            compare_levels(&read_levels::<f32>(&ours), &theirs, f32::NAN, 1e-6)
        };
        let (o, g) = (
            written.summary.bytes,
            std::fs::metadata(&theirs).expect("stat").len(),
        );
        eprintln!("from staging {name}: overviews within {worst} of GDAL's COG driver; {o} bytes vs GDAL's {g}");
    }
}

#[test]
fn rgba_from_staging_matches_the_gdal_cog_driver() {
    let Some(b) = base() else { return };
    let data = to_rgba(&b.a);
    let staging = b.dir.join("staging_rgba.tif");
    let driver = DriverManager::get_driver_by_name("GTiff").expect("GTiff");
    let opts = RasterCreationOptions::from_iter(["TILED=YES", "PHOTOMETRIC=RGB", "ALPHA=YES"]);
    let mut ds = driver
        .create_with_band_type_with_options::<u8, _>(&staging, b.width, b.height, 4, &opts)
        .expect("create staging");
    ds.set_geo_transform(&b.gt).expect("gt");
    ds.set_spatial_ref(&gdal::spatial_ref::SpatialRef::from_wkt(&b.wkt).expect("srs"))
        .expect("srs");
    for k in 0..4 {
        let plane: Vec<u8> = data.iter().skip(k).step_by(4).copied().collect();
        let mut buf = gdal::raster::Buffer::new((b.width, b.height), plane);
        ds.rasterband(k + 1)
            .expect("band")
            .write((0, 0), (b.width, b.height), &mut buf)
            .expect("write");
    }
    drop(ds);
    let ours = b.dir.join("fromstaging_rgba_t512.tif");
    let theirs = b.dir.join("fromstaging_gdal_rgba.tif");
    let options = StagingCogOptions {
        metadata: vec![
            ("TERRAIN_AO_PRODUCT".into(), "ao".into()),
            ("TERRAIN_AO_PARAMS".into(), "radius=30 rays=20".into()),
        ],
        ..Default::default()
    };
    let summary = from_staging(&staging, &ours, &options);
    check_file(
        b,
        &Written {
            path: ours.clone(),
            summary,
        },
        &data,
        4,
        None,
    );
    cog_driver(&staging, &theirs, "DEFLATE", None, 512);
    let (o, g) = (
        Dataset::open(&ours).expect("open"),
        Dataset::open(&theirs).expect("open"),
    );
    let mut worst = 0i32;
    for k in 1..=4 {
        let (ob, gb) = (
            o.rasterband(k).expect("band"),
            g.rasterband(k).expect("band"),
        );
        let n = ob.overview_count().expect("overviews");
        assert_eq!(n, gb.overview_count().expect("overviews"));
        for i in 0..n as usize {
            let (oo, go) = (ob.overview(i).expect("ovr"), gb.overview(i).expect("ovr"));
            assert_eq!(oo.size(), go.size());
            let (a, c) = (common::read_whole::<u8>(&oo), common::read_whole::<u8>(&go));
            for (j, (x, y)) in a.iter().zip(&c).enumerate() {
                let d = (i32::from(*x) - i32::from(*y)).abs();
                worst = worst.max(d);
                assert!(d <= 1, "band {k} overview {i} cell {j}: ours {x}, GDAL {y}");
            }
        }
    }
    eprintln!("RGBA from staging: overviews within {worst} of GDAL's COG driver");
}

/// Not a test: the time of `write_cog_from_staging` against `gdal_translate -of COG` on the
/// same staging file (the AO tiled 5 x 4 times, 4610 x 5048 u8 and f32). Run with
/// `cargo test --release --test tiff_writer bench_ -- --ignored --nocapture`.
#[test]
#[ignore]
fn bench_from_staging_against_the_cog_driver() {
    let Some(b) = base() else { return };
    let (rx, ry) = (5, 4);
    let (w, h) = (b.width * rx, b.height * ry);
    let big_f32: Vec<f32> = (0..h)
        .flat_map(|r| {
            let src = &b.a[(r % b.height) * b.width..(r % b.height + 1) * b.width];
            (0..rx).flat_map(move |_| src.iter().copied())
        })
        .collect();
    let big_u8 = to_u8(&big_f32);
    let big = Base {
        width: w,
        height: h,
        a: Vec::new(),
        wkt: b.wkt.clone(),
        gt: b.gt,
        dir: b.dir.clone(),
    };
    for name in ["u8", "f32"] {
        let staging = b.dir.join(format!("bench_staging_{name}.tif"));
        if name == "u8" {
            gdal_base(&big, &big_u8, w, h, Some(0.0), &staging);
        } else {
            gdal_base(&big, &big_f32, w, h, Some(f64::NAN), &staging);
        }
        for threads in ["1", "ALL_CPUS"] {
            let theirs = b.dir.join(format!("bench_gdal_{name}.tif"));
            let t = std::time::Instant::now();
            let o = Command::new("gdal_translate")
                .args([
                    "-q",
                    "-of",
                    "COG",
                    "-co",
                    "COMPRESS=DEFLATE",
                    "-co",
                    "PREDICTOR=YES",
                    "-co",
                    "BLOCKSIZE=512",
                ])
                .args([
                    "-co",
                    "RESAMPLING=AVERAGE",
                    "-co",
                    "OVERVIEWS=AUTO",
                    "-co",
                    &format!("NUM_THREADS={threads}"),
                ])
                .arg(&staging)
                .arg(&theirs)
                .env("GDAL_PAM_ENABLED", "NO")
                .output()
                .expect("gdal_translate");
            assert!(o.status.success());
            eprintln!(
                "{name} {w}x{h}: gdal_translate -of COG (NUM_THREADS={threads}) {:.2} s",
                t.elapsed().as_secs_f64()
            );
        }
        let ours = b.dir.join(format!("bench_ours_{name}.tif"));
        let t = std::time::Instant::now();
        from_staging(&staging, &ours, &StagingCogOptions::default());
        eprintln!(
            "{name} {w}x{h}: write_cog_from_staging ({} rayon threads) {:.2} s",
            rayon::current_num_threads(),
            t.elapsed().as_secs_f64()
        );
    }
}
