//! The COG a fresh render builds as its blocks arrive (`io::cog_stream`), and the one made
//! from the base tiles its workers encoded (`io::block_tiles`), are, byte for byte, the COG
//! its finish makes from the staging file (what a resumed render gets), whatever the
//! block size (aligned with the COG's tiles or not), tile size, codec, overviews, output type
//! and nodata; and a render whose stream does not fit in its memory share still finishes, from
//! the staging file, with the same bytes.

mod common;

use std::path::Path;

use terrain_ao::engine::{render_ao, NoProgress, RenderJob};
use terrain_ao::io::cog::FinishedBy;
use terrain_ao::io::sink::{CogOptions, Compression, OutputType, Overviews, Resampling};

/// How a render's COG is made.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Mode {
    /// Built as the blocks come (`stream_cog`).
    Stream,
    /// Tiles encoded by the workers, the rest from them and the staging file (the default).
    Workers,
    /// Every tile from the staging file.
    Staging,
}

/// Renders `input` into `out` with the job `edit` makes of the defaults (radius 6 AO, 2
/// threads), the COG made as `mode` says; returns who wrote the COG.
fn render(input: &Path, out: &Path, mode: Mode, edit: &dyn Fn(&mut RenderJob)) -> FinishedBy {
    render_report(input, out, mode, edit)
        .cog_writer
        .expect("a COG was written")
}

/// The same, returning the whole report.
fn render_report(
    input: &Path,
    out: &Path,
    mode: Mode,
    edit: &dyn Fn(&mut RenderJob),
) -> terrain_ao::engine::RenderReport {
    let mut job = RenderJob::new(input, out);
    job.threads = Some(2);
    if let terrain_ao::products::Product::Ao { params, .. } = &mut job.product {
        params.radius_cells = 6.0;
    }
    edit(&mut job);
    job.stream_cog = mode == Mode::Stream;
    job.encode_on_workers = mode == Mode::Workers;
    render_ao(&job, &NoProgress).expect("render")
}

#[test]
fn the_streamed_cog_is_the_cog_of_the_staging_file_byte_for_byte() {
    let dir = tempfile::tempdir().expect("tempdir");
    // bigtujunga: 1197 x 643, edges cut every tile size; the Slovenian lidar crop has a nodata
    // hole (NaN) and a collar.
    let bigtujunga = common::dem_path("bigtujunga_30m.tif");
    let holes = common::dem_path("slovenia_lidar_1m_nan.tif");
    let rgb = OutputType::Rgb {
        light: [250, 245, 235],
        shadow: [20, 30, 60],
    };
    type Case = (&'static str, usize, OutputType, CogOptions);
    let cog = |compression, block_size, overviews, resampling| CogOptions {
        compression,
        level: None,
        block_size,
        overviews,
        resampling,
    };
    let cases: Vec<(&Path, Case)> = vec![
        (
            &bigtujunga,
            (
                "f32, aligned blocks",
                1024,
                OutputType::F32,
                CogOptions::default(),
            ),
        ),
        (
            &bigtujunga,
            (
                "u8, unaligned blocks",
                300,
                OutputType::U8,
                CogOptions::default(),
            ),
        ),
        (
            &bigtujunga,
            (
                "u16, small blocks, 256 tiles, zstd",
                128,
                OutputType::U16,
                cog(Compression::Zstd, 256, Overviews::Auto, Resampling::Average),
            ),
        ),
        (
            &bigtujunga,
            (
                "rgb, 1024 tiles, lzw, nearest",
                700,
                rgb,
                cog(Compression::Lzw, 1024, Overviews::Auto, Resampling::Nearest),
            ),
        ),
        (
            &holes,
            (
                "f32 with nodata, unaligned, no overviews",
                200,
                OutputType::F32,
                cog(
                    Compression::Deflate,
                    512,
                    Overviews::None,
                    Resampling::Average,
                ),
            ),
        ),
        (
            &holes,
            (
                "u8 with nodata, aligned",
                512,
                OutputType::U8,
                CogOptions::default(),
            ),
        ),
        // Even-sized, blocks of two tiles: the workers make the level-1 tiles too.
        (
            &holes,
            (
                "u16 with nodata, aligned, 256 tiles",
                512,
                OutputType::U16,
                cog(
                    Compression::Deflate,
                    256,
                    Overviews::Auto,
                    Resampling::Average,
                ),
            ),
        ),
        (
            &holes,
            (
                "f32 with nodata, aligned, 256 tiles, lzw, nearest",
                512,
                OutputType::F32,
                cog(Compression::Lzw, 256, Overviews::Auto, Resampling::Nearest),
            ),
        ),
        (
            &holes,
            (
                "rgb with nodata, aligned, 256 tiles, zstd",
                512,
                rgb,
                cog(Compression::Zstd, 256, Overviews::Auto, Resampling::Average),
            ),
        ),
        (
            &bigtujunga,
            (
                "rgb, aligned, zstd",
                512,
                rgb,
                cog(Compression::Zstd, 512, Overviews::Auto, Resampling::Average),
            ),
        ),
        (
            &bigtujunga,
            (
                "u16, aligned, nearest",
                1024,
                OutputType::U16,
                cog(
                    Compression::Deflate,
                    512,
                    Overviews::Auto,
                    Resampling::Nearest,
                ),
            ),
        ),
        (
            &holes,
            (
                "rgb with nodata, uncompressed",
                333,
                rgb,
                cog(Compression::None, 256, Overviews::Auto, Resampling::Average),
            ),
        ),
    ];
    for (input, (what, block, output_type, cog)) in cases {
        let edit = |job: &mut RenderJob| {
            job.block_size = block;
            job.output_type = output_type;
            job.cog = cog;
        };
        let streamed = dir.path().join("streamed.tif");
        let staged = dir.path().join("staged.tif");
        let workers = dir.path().join("workers.tif");
        for p in [&streamed, &staged, &workers] {
            let _ = std::fs::remove_file(p);
        }
        assert_eq!(
            render(input, &streamed, Mode::Stream, &edit),
            FinishedBy::Streamed,
            "{what}: the fresh render should stream its COG"
        );
        assert_eq!(
            render(input, &staged, Mode::Staging, &edit),
            FinishedBy::TerrainAo,
            "{what}: without the stream the finish reads the staging file"
        );
        // The workers encode the tiles only when every base tile lies in one block; at odd
        // sizes (bigtujunga's) only the base tiles, the writer making the overview tiles
        // from the staging file's strips as the blocks complete them.
        let aligned = block % cog.block_size == 0;
        let report = render_report(input, &workers, Mode::Workers, &edit);
        assert_eq!(
            report.cog_writer,
            Some(if aligned {
                FinishedBy::WorkerTiles
            } else {
                FinishedBy::TerrainAo
            }),
            "{what}: the workers' tiles"
        );
        // Every tile came from the workers and the overview feed: the finish only copies
        // (no block of these is all nodata).
        assert_eq!(
            report.finish_made_tiles,
            aligned.then_some(0),
            "{what}: tiles the finish made"
        );
        let (a, b, c) = (
            std::fs::read(&streamed).unwrap(),
            std::fs::read(&staged).unwrap(),
            std::fs::read(&workers).unwrap(),
        );
        assert!(a.len() > 1000, "{what}: a COG of {} bytes", a.len());
        assert!(
            a == b,
            "{what}: the streamed COG differs from the staging file's"
        );
        assert!(
            c == b,
            "{what}: the COG from the workers' tiles differs from the staging file's"
        );
        common::assert_full_cog(&streamed);
    }
}

#[test]
fn a_stream_that_does_not_fit_its_share_leaves_the_finish_to_the_staging_file() {
    // 1024-cell blocks of bigtujunga at the smallest budget that holds them (--memory 166):
    // the blocks in flight take what GDAL's cache and the overhead leave, so the stream (the
    // pyramid's bands of the full width and the tiles being encoded) has no room and the
    // finish reads the staging file.
    let dir = tempfile::tempdir().expect("tempdir");
    let input = common::dem_path("bigtujunga_30m.tif");
    let small = dir.path().join("small.tif");
    let roomy = dir.path().join("roomy.tif");
    let by = render(&input, &small, Mode::Stream, &|job| {
        job.output_type = OutputType::F32;
        job.memory_mib = 166;
    });
    assert_eq!(by, FinishedBy::TerrainAo, "no room for the stream");
    let by = render(&input, &roomy, Mode::Stream, &|job| {
        job.output_type = OutputType::F32
    });
    assert_eq!(by, FinishedBy::Streamed);
    assert!(std::fs::read(&small).unwrap() == std::fs::read(&roomy).unwrap());
}

#[test]
fn an_assembly_is_the_single_render_byte_for_byte() {
    // The assembly builds its COG as it copies the parts' blocks in plan order: the same
    // rows reach the same builder as in one process, so the files are equal, metadata and
    // all (the shards' manifest carries the render's parameters).
    let dir = tempfile::tempdir().expect("tempdir");
    let dem = common::dem_path("slovenia_lidar_1m_nan.tif");
    for (what, args) in [
        (
            "u8, unaligned blocks",
            vec!["--radius", "6", "--block", "300"],
        ),
        (
            "u16, 256 tiles, zstd",
            vec![
                "--radius",
                "6",
                "--block",
                "256",
                "--output-type",
                "u16",
                "--blocksize",
                "256",
                "--compress",
                "zstd",
            ],
        ),
    ] {
        let whole = dir.path().join("whole.tif");
        let parts = dir.path().join("parts");
        let assembled = dir.path().join("assembled.tif");
        let _ = std::fs::remove_file(&whole);
        let _ = std::fs::remove_file(&assembled);
        let _ = std::fs::remove_dir_all(&parts);
        common::render(&dem, &whole, &args);
        for i in 0..3 {
            let shard = format!("{i}/3");
            let mut a = args.clone();
            a.extend(["--shard", &shard, "--quiet"]);
            let o = common::run_ao(&dem, &parts, &a);
            assert!(o.status.success(), "{what}: shard {shard}: {o:?}");
        }
        let o = std::process::Command::new(common::bin())
            .arg("assemble")
            .arg(&parts)
            .arg(&assembled)
            .env("GDAL_PAM_ENABLED", "NO")
            .output()
            .expect("run assemble");
        assert!(o.status.success(), "{what}: assemble: {o:?}");
        assert!(
            std::fs::read(&whole).unwrap() == std::fs::read(&assembled).unwrap(),
            "{what}: the assembled COG differs from the single render's"
        );
    }
}
