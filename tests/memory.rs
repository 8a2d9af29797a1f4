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
