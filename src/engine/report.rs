//! What a render did ([`RenderReport`]) and the clocks it is measured with: thread and pool
//! CPU time from /proc, and the wall time covered by overlapping spans.

use std::time::{Duration, Instant};

/// What a render did.
#[derive(Debug, Clone, Default)]
pub struct RenderReport {
    /// Output width in cells.
    pub width: usize,
    /// Output height in cells.
    pub height: usize,
    /// Blocks in the plan.
    pub blocks: usize,
    /// Blocks computed by this run.
    pub computed: usize,
    /// Blocks skipped because their core is all nodata.
    pub empty: usize,
    /// Blocks found done in the journal.
    pub resumed: usize,
    /// Wall time during which the kernel ran on at least one block (compute stage). Sharing
    /// the cores with reader and writer stretches it: see `kernel_cpu` for the kernel's work.
    pub kernel_time: Duration,
    /// CPU time the kernel used: the worker pool's CPU time over the compute stage minus the
    /// time its tasks spent encoding tiles and handing them to the writer (Linux; includes
    /// the pool's own scheduling and any spinning while idle, which is small).
    pub kernel_cpu: Option<Duration>,
    /// CPU time the pool's tasks spent encoding tiles (the workers' COG tiles included, with
    /// the overview cells they reduce) and handing them to the writer.
    pub encode_cpu: Option<Duration>,
    /// Worker threads in the pool.
    pub threads: usize,
    /// Time spent turning the staging file into the COG.
    pub finish_time: Duration,
    /// Total wall time.
    pub total_time: Duration,
    /// A shard's tile pack ([`crate::assemble::pack_path`]), once written or found valid.
    pub pack: Option<crate::assemble::PackReport>,
    /// Ray samples evaluated (cells x rays x samples per ray).
    pub samples: u64,
    /// CPU time of the reader thread (reading and decoding the input, padding blocks), where
    /// the platform reports it (Linux).
    pub reader_cpu: Option<Duration>,
    /// CPU time of the writer thread in the AO phase (staging writes, commits, journal; not
    /// the COG), where reported.
    pub writer_cpu: Option<Duration>,
    /// Which writer made the COG: terrain-ao's own, or GDAL's COG driver when the own one's
    /// rows would not fit in the memory budget (`None`: no COG was made, e.g. a shard).
    pub cog_writer: Option<crate::io::cog::FinishedBy>,
    /// Tiles the finish made itself (of blocks not computed in this run, or that the
    /// workers and the writer's overview feed did not make), when the rest came from the
    /// workers' store (`cog_writer` [`crate::io::cog::FinishedBy::WorkerTiles`]); else
    /// `None`.
    pub finish_made_tiles: Option<usize>,
    /// The most bytes of recycled block buffers (elevations, A values, encoded tiles) out at
    /// once during the blocks.
    pub recycled_peak_bytes: usize,
    /// What the memory plan allows the blocks in flight ([`crate::engine::MemoryPlan`]'s
    /// `block_bytes`).
    pub block_budget_bytes: usize,
}

/// CPU time (user + system) of the calling thread so far: from `/proc/thread-self/schedstat`
/// (nanoseconds) where the kernel has it, else from `/proc/thread-self/stat` (clock ticks of
/// 1/100 s, Linux's USER_HZ); `None` where neither is available.
pub(crate) fn thread_cpu() -> Option<Duration> {
    if let Some(ns) = std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<u64>().ok())
    {
        return Some(Duration::from_nanos(ns));
    }
    let stat = std::fs::read_to_string("/proc/thread-self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are the 12th and 13th.
    let rest = stat.rsplit_once(')')?.1;
    let mut fields = rest.split_whitespace().skip(11);
    let utime: u64 = fields.next()?.parse().ok()?;
    let stime: u64 = fields.next()?.parse().ok()?;
    Some(Duration::from_millis((utime + stime) * 10))
}

/// CPU time of every thread of `pool` so far (summed), if reported for all of them.
pub(crate) fn pool_cpu(pool: &rayon::ThreadPool) -> Option<Duration> {
    pool.broadcast(|_| thread_cpu()).into_iter().sum()
}

/// Wall time covered by at least one of the (possibly overlapping) intervals.
pub(crate) fn busy_time(spans: &mut [(Instant, Instant)]) -> Duration {
    spans.sort_by_key(|s| s.0);
    let mut total = Duration::ZERO;
    let mut current: Option<(Instant, Instant)> = None;
    for &(a, b) in spans.iter() {
        match current {
            Some((ca, cb)) if a <= cb => current = Some((ca, cb.max(b))),
            Some((ca, cb)) => {
                total += cb - ca;
                current = Some((a, b));
            }
            None => current = Some((a, b)),
        }
    }
    if let Some((ca, cb)) = current {
        total += cb - ca;
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[cfg(target_os = "linux")]
    fn thread_cpu_counts_this_threads_work_only() {
        let before = thread_cpu().expect("Linux reports thread CPU time");
        // A thread that only sleeps gains (almost) no CPU time...
        let idle = std::thread::spawn(|| {
            let a = thread_cpu().unwrap();
            std::thread::sleep(Duration::from_millis(200));
            thread_cpu().unwrap() - a
        })
        .join()
        .unwrap();
        assert!(
            idle < Duration::from_millis(50),
            "sleeping thread used {idle:?}"
        );
        // ...while spinning shows here. The spin waits for the CPU time rather than a fixed
        // wall time: on a loaded machine 300 ms of wall time can hold far less than 100 ms of
        // this thread's CPU. The wall-time cap only stops a broken clock from hanging the test.
        let t = Instant::now();
        let mut x = 0u64;
        while thread_cpu().unwrap() - before < Duration::from_millis(100)
            && t.elapsed() < Duration::from_secs(30)
        {
            for _ in 0..10_000 {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
            }
        }
        std::hint::black_box(x);
        let spent = thread_cpu().unwrap() - before;
        assert!(
            spent >= Duration::from_millis(100),
            "spinning used only {spent:?}"
        );
    }

    #[test]
    fn busy_time_merges_overlapping_spans() {
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let mut spans = vec![(at(50), at(70)), (at(0), at(30)), (at(20), at(40))];
        assert_eq!(busy_time(&mut spans), Duration::from_millis(60));
        assert_eq!(busy_time(&mut []), Duration::ZERO);
    }
}
