//! Tests of the staging file: the tile checksum, resuming over a truncated tile, and when
//! the staging file is compressed.

use super::*;
use crate::grid::GeoTransform;

fn lane_hash(parts: &[&[u8]]) -> u64 {
    let mut h = LaneHash::new();
    for p in parts {
        h.part(p);
    }
    h.finish()
}

#[test]
fn the_checksum_sees_every_byte_order_length_and_part_boundary() {
    let base: Vec<u8> = (0..1000u32).map(|i| (i * 7 % 251) as u8).collect();
    let h0 = lane_hash(&[&base]);
    // Any one byte, in full groups of 32 and in the padded tail.
    for i in [0, 1, 7, 8, 31, 32, 500, 991, 999] {
        let mut b = base.clone();
        b[i] ^= 1;
        assert_ne!(lane_hash(&[&b]), h0, "byte {i}");
    }
    // Two words swapped, in the same lane (i and i + 32) and across lanes.
    for (i, j) in [(0, 32), (0, 8), (64, 96)] {
        let mut b = base.clone();
        for k in 0..8 {
            b.swap(i + k, j + k);
        }
        assert_ne!(lane_hash(&[&b]), h0, "words at {i} and {j}");
    }
    // Trailing zeros are not the same as the zero padding, nor is a moved boundary.
    let mut longer = base.clone();
    longer.push(0);
    assert_ne!(lane_hash(&[&longer]), h0);
    assert_ne!(lane_hash(&[&base[..500], &base[500..]]), h0);
    assert_ne!(
        lane_hash(&[&base[..500], &base[500..]]),
        lane_hash(&[&base[..501], &base[501..]])
    );
    // Deterministic, and pinned: a change of the hash must come with a new journal format
    // (journal::MAGIC), since journals of the old one would no longer verify.
    assert_eq!(lane_hash(&[&base]), h0);
    assert_eq!(lane_hash(&[b"terrain-ao", b""]), PINNED);
}
const PINNED: u64 = 0x9cbb_c979_239e_1b66;

fn spec(width: usize, compression: Compression) -> OutputSpec {
    OutputSpec {
        path: PathBuf::from("out.tif"),
        width,
        height: width,
        geotransform: GeoTransform([0.0, 1.0, 0.0, 0.0, 0.0, -1.0]),
        projection_wkt: String::new(),
        output_type: OutputType::U8,
        cog: crate::io::sink::CogOptions {
            compression,
            ..Default::default()
        },
        staging: StagingCodec::Auto,
        provenance: Default::default(),
    }
}

#[test]
fn a_truncated_tile_is_cleared_on_resume_and_can_be_written_again() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.partial.tif");
    let spec = spec(1024, Compression::Deflate);
    let full = |w: Window, v: f32| Tile::encode(w, vec![v; w.cells()], OutputType::U8);
    let mut st = Staging::create(&spec, &path).unwrap();
    st.write(full(Window::new(0, 0, 512, 512), 0.25)).unwrap();
    st.commit().unwrap(); // tile (0, 0) first in the file
    st.write(full(Window::new(512, 0, 512, 512), 0.5)).unwrap();
    st.commit().unwrap();
    // Cut the file inside tile (1, 0), as a write stopped by a full disk can.
    let offset: u64 = {
        let ds = st.ds.as_ref().unwrap();
        let band = ds.rasterband(1).unwrap();
        band.metadata_item("BLOCK_OFFSET_1_0", "TIFF")
            .and_then(|v| v.parse().ok())
            .expect("tile (1, 0) is written")
    };
    drop(st);
    let file = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
    file.set_len(offset + 100).unwrap();
    drop(file);
    let mut st = Staging::reopen(&spec, &path).unwrap();
    let damaged = Window::new(512, 0, 512, 512);
    assert!(
        st.read_back(damaged).is_err(),
        "the cut tile should not read back"
    );
    // Without clearing, a block that covers part of the tile cannot be written.
    let part = Window::new(512, 0, 128, 128);
    assert_eq!(
        st.clear_unreadable(&[Window::new(0, 0, 512, 512), damaged])
            .unwrap(),
        1
    );
    st.write(full(part, 0.75)).unwrap();
    st.commit().unwrap();
    let back = st.read_back(damaged).unwrap();
    let TileData::U8(v) = back.data else {
        panic!("u8 tile")
    };
    for r in 0..512 {
        for c in 0..512 {
            let inside = r < 128 && c < 128;
            let want = if inside { 191 } else { 0 };
            assert_eq!(v[r * 512 + c], want, "at {c}, {r}");
        }
    }
    // The intact tile kept its values.
    let TileData::U8(v) = st.read_back(Window::new(0, 0, 512, 512)).unwrap().data else {
        panic!("u8 tile")
    };
    assert!(v.iter().all(|&x| x == 64));
}

#[test]
fn staging_is_compressed_only_when_space_is_short() {
    let dir = std::env::temp_dir();
    let at = dir.join("x.partial.tif");
    // Uncompressed outputs never get a compressed staging file.
    assert!(!staging_compressed(
        &spec(10_000_000, Compression::None),
        &at
    ));
    // A small raster fits a quarter of any working disk: uncompressed.
    assert!(!staging_compressed(&spec(100, Compression::Deflate), &at));
    // 10^7 x 10^7 cells (200 TB uncompressed) does not: compressed.
    assert!(staging_compressed(
        &spec(10_000_000, Compression::Deflate),
        &at
    ));
    // Free space unknown (no such directory): compressed.
    assert!(staging_compressed(
        &spec(100, Compression::Zstd),
        Path::new("/nonexistent-dir-terrain-ao/x.tif")
    ));
    // Explicit choices win.
    let mut s = spec(100, Compression::Deflate);
    s.staging = StagingCodec::Zstd;
    assert!(staging_compressed(&s, &at));
    let mut s = spec(10_000_000, Compression::Deflate);
    s.staging = StagingCodec::None;
    assert!(!staging_compressed(&s, &at));
}
