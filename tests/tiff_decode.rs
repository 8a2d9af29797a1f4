//! `terrain_ao::io::tiff::decode` against GDAL as the oracle: GDAL writes a tiled GeoTIFF
//! (`gdal_translate -co TILED=YES -co BLOCKXSIZE=.. -co COMPRESS=.. -co PREDICTOR=..`) of a real
//! DEM (ventoux_srtm_utm31_90m.tif, 922 x 1262, a nodata collar) as f32 and of values derived
//! from it as u8, u16 and u8 RGBA; every tile's stored bytes, located by the `BLOCK_OFFSET_c_r`
//! and `BLOCK_SIZE_c_r` items of the band's "TIFF" metadata domain, are decoded with
//! `decode_tile` and compared with GDAL's read of the tile's window (its valid part for the
//! edge tiles). This proves that the decoder reads what GDAL writes, not only what we write.

mod common;

use std::path::Path;

use gdal::raster::{Buffer, GdalType};
use gdal::{Dataset, DriverManager, Metadata};
use terrain_ao::io::tiff::decode::{decode_tile, TileSamples};
use terrain_ao::io::tiff::encode::TileEncoding;
use terrain_ao::io::tiff::{Compression, Predictor, SampleType};

const DEM: &str = "ventoux_srtm_utm31_90m.tif";

/// The DEM in metres as f32 with NaN for nodata, and its size; `None` when it is absent
/// (outside CI).
fn dem() -> Option<(Vec<f32>, usize, usize)> {
    let path = common::shared_dem(DEM)?;
    let ds = Dataset::open(&path).expect("open DEM");
    let (w, h) = ds.raster_size();
    let band = ds.rasterband(1).expect("band 1");
    let nodata = band.no_data_value().expect("the DEM has a nodata value");
    let z: Vec<f32> = common::read_whole::<f32>(&band)
        .into_iter()
        .map(|v| if f64::from(v) == nodata { f32::NAN } else { v })
        .collect();
    assert!(z.iter().any(|v| v.is_nan()), "the DEM has a nodata collar");
    Some((z, w, h))
}

/// The samples of one GDAL-written source: one `Vec` per band.
enum Source {
    U8(Vec<Vec<u8>>),
    U16(Vec<Vec<u16>>),
    F32(Vec<f32>),
}

impl Source {
    fn sample_type(&self) -> SampleType {
        match self {
            Source::U8(_) => SampleType::U8,
            Source::U16(_) => SampleType::U16,
            Source::F32(_) => SampleType::F32,
        }
    }

    fn bands(&self) -> usize {
        match self {
            Source::U8(b) => b.len(),
            Source::U16(b) => b.len(),
            Source::F32(_) => 1,
        }
    }
}

/// Elevation scaled to `1..=full` (nodata 0), the way an 8/16-bit product is quantized.
fn scaled(z: &[f32], full: f64) -> impl Iterator<Item = f64> + '_ {
    let (lo, hi) = z
        .iter()
        .filter(|v| !v.is_nan())
        .fold((f64::MAX, f64::MIN), |(lo, hi), &v| {
            (lo.min(f64::from(v)), hi.max(f64::from(v)))
        });
    z.iter().map(move |&v| {
        if v.is_nan() {
            0.0
        } else {
            (1.0 + (full - 1.0) * (f64::from(v) - lo) / (hi - lo)).round()
        }
    })
}

/// The f32 DEM with values that must survive bit for bit written over a few cells.
fn with_specials(mut z: Vec<f32>) -> Vec<f32> {
    let specials = [
        -0.0,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::from_bits(1),
        f32::MIN_POSITIVE / 3.0,
        f32::MAX,
    ];
    let n = z.len();
    for (k, &s) in specials.iter().enumerate() {
        z[(k * 7919 + 300 * 922 + 400) % n] = s;
    }
    z
}

/// The four sources: f32 (the DEM), u8, u16 and u8 RGBA (a colour ramp, alpha 0 on nodata).
fn sources(z: &[f32]) -> Vec<Source> {
    let u8s: Vec<u8> = scaled(z, 255.0).map(|v| v as u8).collect();
    let u16s: Vec<u16> = scaled(z, 65535.0).map(|v| v as u16).collect();
    let rgba: Vec<Vec<u8>> = vec![
        u8s.clone(),
        u8s.iter().map(|&g| 255 - g / 2).collect(),
        u8s.iter().map(|&g| g / 3).collect(),
        u8s.iter().map(|&g| if g == 0 { 0 } else { 255 }).collect(),
    ];
    vec![
        Source::F32(with_specials(z.to_vec())),
        Source::U8(vec![u8s]),
        Source::U16(vec![u16s]),
        Source::U8(rgba),
    ]
}

/// Writes `bands` as an uncompressed, striped GeoTIFF through GDAL (the input of
/// `gdal_translate`).
fn write_plain<T: GdalType + Copy>(path: &Path, w: usize, h: usize, bands: &[&[T]]) {
    let driver = DriverManager::get_driver_by_name("GTiff").expect("GTiff");
    let ds = driver
        .create_with_band_type::<T, _>(path, w, h, bands.len())
        .expect("create source");
    for (i, data) in bands.iter().enumerate() {
        let mut band = ds.rasterband(i + 1).expect("band");
        let mut buf = Buffer::new((w, h), data.to_vec());
        band.write((0, 0), (w, h), &mut buf).expect("write source");
    }
}

/// GDAL's read of the window `(x, y, cw, ch)` of band `b` of `ds`.
fn read_window<T: GdalType + Copy>(
    ds: &Dataset,
    b: usize,
    (x, y, cw, ch): (usize, usize, usize, usize),
) -> Vec<T> {
    ds.rasterband(b)
        .expect("band")
        .read_as::<T>((x as isize, y as isize), (cw, ch), (cw, ch), None)
        .expect("read window")
        .into_shape_and_vec()
        .1
}

/// Asserts that the valid `cw x ch` part of the decoded pixel-interleaved `tile` equals GDAL's
/// reads of the window (one per band); f32 compared bit for bit.
fn assert_same_window(
    what: &str,
    decoded: &TileSamples,
    gdal: &Dataset,
    tile: usize,
    window: (usize, usize, usize, usize),
    bands: usize,
) {
    let (_, _, cw, ch) = window;
    for b in 0..bands {
        let at = |r: usize, c: usize| (r * tile + c) * bands + b;
        let mismatch = match decoded {
            TileSamples::U8(d) => {
                let g = read_window::<u8>(gdal, b + 1, window);
                (0..ch * cw).find(|&i| d[at(i / cw, i % cw)] != g[i])
            }
            TileSamples::U16(d) => {
                let g = read_window::<u16>(gdal, b + 1, window);
                (0..ch * cw).find(|&i| d[at(i / cw, i % cw)] != g[i])
            }
            TileSamples::F32(d) => {
                let g = read_window::<f32>(gdal, b + 1, window);
                (0..ch * cw).find(|&i| d[at(i / cw, i % cw)].to_bits() != g[i].to_bits())
            }
            _ => panic!("{what}: an unexpected sample type"),
        };
        if let Some(i) = mismatch {
            panic!(
                "{what}: band {} differs from GDAL's read at row {}, column {} of window {window:?}",
                b + 1,
                i / cw,
                i % cw
            );
        }
    }
}

/// Lets GDAL write `src` tiled with `codec`, `predictor` and `tile`, then decodes every tile
/// of it and compares it with GDAL's read. Returns the number of tiles checked.
fn check(
    dir: &Path,
    src: &Source,
    (w, h): (usize, usize),
    codec: Compression,
    predictor: Predictor,
    tile: usize,
) -> usize {
    let st = src.sample_type();
    let bands = src.bands();
    let name = format!("{st}x{bands}_{codec}_p{}_{tile}", predictor.tiff_code());
    let plain = dir.join(format!("{name}_plain.tif"));
    match src {
        Source::U8(b) => write_plain(&plain, w, h, &b.iter().map(|v| &v[..]).collect::<Vec<_>>()),
        Source::U16(b) => write_plain(&plain, w, h, &b.iter().map(|v| &v[..]).collect::<Vec<_>>()),
        Source::F32(z) => write_plain(&plain, w, h, &[&z[..]]),
    }
    let out = dir.join(format!("{name}.tif"));
    let opts = [
        "TILED=YES".to_string(),
        format!("BLOCKXSIZE={tile}"),
        format!("BLOCKYSIZE={tile}"),
        format!("COMPRESS={}", codec.gdal_name()),
        format!("PREDICTOR={}", predictor.tiff_code()),
        "INTERLEAVE=PIXEL".to_string(),
    ];
    let mut args = vec!["-q"];
    for o in &opts {
        args.extend(["-co", o.as_str()]);
    }
    common::gdal_convert("gdal_translate", &args, &plain, &out);

    let ds = Dataset::open(&out).expect("open GDAL's tiled file");
    let band = ds.rasterband(1).expect("band 1");
    assert_eq!(band.block_size(), (tile, tile), "{name}: GDAL's block size");
    let structure = |key: &str| ds.metadata_item(key, "IMAGE_STRUCTURE");
    let compression = structure("COMPRESSION");
    match codec {
        Compression::None => assert_eq!(compression, None, "{name}"),
        _ => assert_eq!(compression.as_deref(), Some(codec.gdal_name()), "{name}"),
    }
    let written = structure("PREDICTOR").unwrap_or_else(|| "1".to_string());
    assert_eq!(
        written,
        predictor.tiff_code().to_string(),
        "{name}: the predictor GDAL wrote"
    );
    if bands > 1 {
        assert_eq!(structure("INTERLEAVE").as_deref(), Some("PIXEL"), "{name}");
    }
    let file = std::fs::read(&out).expect("read GDAL's file");
    let encoding = TileEncoding {
        codec,
        level: None,
        predictor,
    };
    let item = |key: String| -> usize {
        band.metadata_item(&key, "TIFF")
            .unwrap_or_else(|| panic!("{name}: no {key}"))
            .parse()
            .unwrap_or_else(|e| panic!("{name}: {key}: {e}"))
    };
    let mut tiles = 0;
    for r in 0..h.div_ceil(tile) {
        for c in 0..w.div_ceil(tile) {
            let offset = item(format!("BLOCK_OFFSET_{c}_{r}"));
            let size = item(format!("BLOCK_SIZE_{c}_{r}"));
            assert!(size > 0, "{name}: tile ({c}, {r}) is sparse");
            let bytes = &file[offset..offset + size];
            let what = format!("{name} tile ({c}, {r})");
            let decoded = decode_tile(bytes, st, tile, bands, &encoding)
                .unwrap_or_else(|e| panic!("{what}: {e}"));
            assert_eq!(decoded.len(), tile * tile * bands, "{what}");
            let (x, y) = (c * tile, r * tile);
            let window = (x, y, tile.min(w - x), tile.min(h - y));
            assert_same_window(&what, &decoded, &ds, tile, window, bands);
            tiles += 1;
        }
    }
    tiles
}

/// Every codec with GDAL's predictor for `st` and without one (NONE: without only).
fn encodings(st: SampleType) -> Vec<(Compression, Predictor)> {
    let mut v = vec![(Compression::None, Predictor::None)];
    for codec in [Compression::Deflate, Compression::Zstd, Compression::Lzw] {
        v.push((codec, Predictor::None));
        v.push((codec, st.gdal_predictor()));
    }
    v
}

/// The whole matrix for the source of index `which` in [`sources`].
fn matrix(which: usize) {
    let Some((z, w, h)) = dem() else {
        return;
    };
    let src = &sources(&z)[which];
    let dir = tempfile::tempdir().expect("tempdir");
    let mut tiles = 0;
    let mut files = 0;
    for (codec, predictor) in encodings(src.sample_type()) {
        for tile in [256, 512] {
            // The DEM is not a multiple of either size: every file has partial edge tiles.
            assert!(w % tile != 0 && h % tile != 0);
            tiles += check(dir.path(), src, (w, h), codec, predictor, tile);
            files += 1;
        }
    }
    // 7 encodings x 2 tile sizes; 4 x 5 tiles of 256, 2 x 3 of 512.
    assert_eq!(files, 14);
    assert_eq!(tiles, 7 * (20 + 6));
}

#[test]
fn decodes_gdal_f32_tiles_of_a_real_dem() {
    matrix(0);
}

#[test]
fn decodes_gdal_u8_tiles() {
    matrix(1);
}

#[test]
fn decodes_gdal_u16_tiles() {
    matrix(2);
}

#[test]
fn decodes_gdal_u8_rgba_tiles() {
    matrix(3);
}
