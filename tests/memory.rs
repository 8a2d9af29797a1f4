//! The memory plan holds in a real render: the recycled block buffers out at once (elevations,
//! A values, encoded tiles) never exceed what the plan allows the blocks in flight.

mod common;

use terrain_ao::engine::{render_ao, NoProgress, RenderJob};
use terrain_ao::io::sink::OutputType;

#[test]
fn recycled_bytes_outstanding_stay_within_the_plans_blocks_in_flight() {
    let input = common::dem_path("bigtujunga_30m.tif");
    let dir = tempfile::tempdir().expect("tempdir");
    // 1197 x 643 cells in 128-cell blocks: 60 blocks, many more than the plan holds at once,
    // so every queue fills and buffers come back for reuse. The f32 output hands the A values
    // to the writer; u8 encodes them into recycled sample buffers.
    for (output_type, threads) in [
        (OutputType::U8, 2),
        (OutputType::F32, 1),
        (OutputType::U8, 4),
    ] {
        let out = dir.path().join(format!("{output_type:?}-{threads}.tif"));
        let mut job = RenderJob::new(&input, &out);
        job.block_size = 128;
        job.threads = Some(threads);
        job.output_type = output_type;
        job.memory_mib = 256;
        let report = render_ao(&job, &NoProgress).expect("render");
        let what = format!("{output_type:?}, {threads} thread(s)");
        eprintln!(
            "{what}: peak {} of {} bytes",
            report.recycled_peak_bytes, report.block_budget_bytes
        );
        assert_eq!(report.computed, 60, "{what}: blocks computed");
        // At least the buffers of one block were out at once (a meter that counts nothing
        // would pass the bound below).
        let one_block = 128 * 128 * (4 + 4);
        assert!(
            report.recycled_peak_bytes >= one_block,
            "{what}: peak {} bytes",
            report.recycled_peak_bytes
        );
        assert!(
            report.recycled_peak_bytes <= report.block_budget_bytes,
            "{what}: {} recycled bytes out at once, the plan allows {}",
            report.recycled_peak_bytes,
            report.block_budget_bytes
        );
    }
}

/// Resident KiB now and at the peak, from a render's `memory at ...` timing line.
fn resident(stderr: &str, when: &str) -> (u64, u64) {
    let line = stderr
        .lines()
        .find(|l| l.contains(&format!("memory at {when}: ")))
        .unwrap_or_else(|| panic!("no memory line for {when} in {stderr}"));
    let kib = |key: &str| -> u64 {
        line.split(key)
            .nth(1)
            .and_then(|r| r.split(' ').next())
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("no {key} in {line}"))
    };
    (kib("resident "), kib("peak "))
}

/// A codec whose state is large (ZSTD level 22 holds hundreds of MiB per encoding thread)
/// stays within `--memory`: every worker encoding its tiles at once would take several
/// times the budget, so the finish encodes on the threads that fit. The render runs in a
/// process of its own, so that its peak is its own.
#[test]
fn a_codec_of_large_state_stays_within_the_budget() {
    let Some(dem) = common::shared_dem("N44E005.hgt") else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("z22.tif");
    let memory_mib = 1100;
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_terrain-ao"))
        .arg("ao")
        .arg(&dem)
        .arg(&out)
        .args(["--compress", "zstd", "--level", "22", "--block", "512"])
        .args(["--radius", "5", "--rays", "8", "--threads", "2"])
        .args(["--memory", &memory_mib.to_string()])
        .env("TERRAIN_AO_TIMINGS", "1")
        .output()
        .expect("run terrain-ao");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    let (start, _) = resident(&stderr, "the start");
    let (_, peak) = resident(&stderr, "the end");
    eprintln!("resident {start} KiB at the start, peak {peak} KiB");
    assert!(
        peak - start <= memory_mib << 10,
        "peak {peak} KiB, {start} KiB at the start: more than --memory {memory_mib} MiB"
    );
    // The same cells as a DEFLATE render.
    let deflate = dir.path().join("deflate.tif");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_terrain-ao"))
        .arg("ao")
        .arg(&dem)
        .arg(&deflate)
        .args(["--block", "512", "--radius", "5", "--rays", "8", "--quiet"])
        .output()
        .expect("run terrain-ao");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let cells = |p: &std::path::Path| -> Vec<u32> {
        common::read_band_f32(p)
            .iter()
            .map(|v| v.to_bits())
            .collect()
    };
    assert!(
        cells(&out) == cells(&deflate),
        "ZSTD 22 and DEFLATE renders differ"
    );
}
