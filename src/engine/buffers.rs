//! Reusable block-sized buffers for the streaming engine.
//!
//! A render allocates a few buffers of a block's size per block: the padded elevations
//! (reader), the A values (compute), the encoded samples and mask (compute, freed by the
//! writer). glibc's malloc hands allocations of this size back to the system when they are
//! freed (munmap or a heap trim) and maps fresh zeroed pages for the next, so each block paid
//! for thousands of page faults (about 500 per 1024 x 1024 block on the memory bench, 814 k
//! in a 1,600-block render). A [`Recycler`] keeps freed buffers for the next block instead.
//!
//! Memory: a buffer is only allocated when the recycler is empty, so the buffers of one
//! recycler never outnumber the most that were in use at once, which the memory plan already
//! bounds; a recycler also keeps at most `cap` idle ones. The writer frees the idle ones when
//! the last block is in, before the COG phase, which needs the memory for GDAL.
//!
//! A [`Meter`] shared by the recyclers of a render counts the bytes of the buffers taken and
//! not yet given back, and their high-water mark, so that a test can hold a real render to
//! its memory plan.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

/// Bytes of recycled buffers outstanding (taken, not given back) and the most at once.
#[derive(Debug, Default)]
pub struct Meter {
    outstanding: AtomicUsize,
    peak: AtomicUsize,
}

impl Meter {
    fn taken(&self, bytes: usize) {
        let now = self
            .outstanding
            .fetch_add(bytes, Ordering::Relaxed)
            .saturating_add(bytes);
        self.peak.fetch_max(now, Ordering::Relaxed);
    }

    fn given(&self, bytes: usize) {
        // Saturating: a buffer that grew while out comes back larger than it left.
        let _ = self
            .outstanding
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |o| {
                Some(o.saturating_sub(bytes))
            });
    }

    /// Bytes taken and not given back now.
    pub fn outstanding(&self) -> usize {
        self.outstanding.load(Ordering::Relaxed)
    }

    /// The most bytes outstanding at once so far.
    pub fn peak(&self) -> usize {
        self.peak.load(Ordering::Relaxed)
    }
}

/// A free list of `Vec<T>` buffers, shared by the stages of a render.
#[derive(Debug)]
pub struct Recycler<T> {
    free: Mutex<Vec<Vec<T>>>,
    cap: usize,
    meter: Arc<Meter>,
}

impl<T: Copy> Recycler<T> {
    /// A recycler keeping at most `cap` idle buffers, with a meter of its own.
    pub fn new(cap: usize) -> Self {
        Self::metered(cap, Arc::default())
    }

    /// A recycler keeping at most `cap` idle buffers, counting them on `meter` (which other
    /// recyclers may share).
    pub fn metered(cap: usize, meter: Arc<Meter>) -> Self {
        Self {
            free: Mutex::new(Vec::new()),
            cap,
            meter,
        }
    }

    /// The meter this recycler counts on.
    pub fn meter(&self) -> &Meter {
        &self.meter
    }

    /// A buffer of `len` values. Its contents are unspecified (values of an earlier use,
    /// `fill` where it grew): callers overwrite every element.
    pub fn take(&self, len: usize, fill: T) -> Vec<T> {
        let reused = self.lock().pop();
        let v = match reused {
            Some(mut v) => {
                v.resize(len, fill);
                v
            }
            None => vec![fill; len],
        };
        self.meter.taken(bytes_of(&v));
        v
    }

    /// Returns a buffer for reuse (dropped if `cap` are already idle).
    pub fn give(&self, v: Vec<T>) {
        self.meter.given(bytes_of(&v));
        let mut free = self.lock();
        if free.len() < self.cap && v.capacity() > 0 {
            free.push(v);
        }
    }

    /// Frees every idle buffer.
    pub fn clear(&self) {
        self.lock().clear();
    }

    /// Idle buffers held.
    pub fn idle(&self) -> usize {
        self.lock().len()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<Vec<T>>> {
        // A panic elsewhere cannot leave the list inconsistent (push and pop only).
        self.free.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// The memory a buffer holds.
fn bytes_of<T>(v: &Vec<T>) -> usize {
    v.capacity().saturating_mul(std::mem::size_of::<T>())
}

/// The recyclers of one render, by role.
#[derive(Debug)]
pub struct RenderBuffers {
    /// Padded elevation buffers (reader -> compute).
    pub dem: Recycler<f32>,
    /// A values of a block core (compute; f32 outputs hand them to the writer).
    pub values: Recycler<f32>,
    /// Encoded 8-bit samples and masks (compute -> writer).
    pub bytes: Recycler<u8>,
}

impl RenderBuffers {
    /// Recyclers keeping at most `blocks` idle buffers per role (two per block for bytes:
    /// samples and mask).
    pub fn new(blocks: usize) -> Self {
        let meter = Arc::new(Meter::default());
        Self {
            dem: Recycler::metered(blocks, meter.clone()),
            values: Recycler::metered(blocks, meter.clone()),
            bytes: Recycler::metered(2 * blocks, meter),
        }
    }

    /// The meter all three recyclers count on.
    pub fn meter(&self) -> &Meter {
        self.dem.meter()
    }

    /// Frees every idle buffer (when the blocks are done, before the COG phase) and asks the
    /// allocator to hand free memory back to the system ([`release_free_memory`]).
    pub fn clear(&self) {
        self.dem.clear();
        self.values.clear();
        self.bytes.clear();
        release_free_memory();
    }
}

/// Returns the allocator's free memory to the system where that is possible (glibc's
/// `malloc_trim`), a no-op elsewhere. glibc keeps freed memory in each thread's arena (up to
/// twice the largest recent allocation per arena before trimming), so after the AO phase a
/// pool of many threads held tens of MiB that the COG phase then added to: `--memory 256
/// --threads 16` on the memory bench's DEM peaked at 284 MiB, 263 MiB with this (2 threads:
/// 244-246 MiB). Only free memory is released; allocator settings are left alone.
pub fn release_free_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        extern "C" {
            fn malloc_trim(pad: usize) -> std::ffi::c_int;
        }
        // SAFETY: malloc_trim only releases free heap memory; it takes no pointers, is
        // thread-safe (it locks each arena), and its result (whether memory was released) is
        // not needed.
        unsafe {
            malloc_trim(0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_given_buffer_is_taken_again_without_a_new_allocation() {
        let r = Recycler::<f32>::new(2);
        let v = r.take(1000, 0.0);
        assert_eq!(v.len(), 1000);
        let ptr = v.as_ptr();
        r.give(v);
        assert_eq!(r.idle(), 1);
        let w = r.take(1000, 0.0);
        assert_eq!(w.as_ptr(), ptr, "the same allocation comes back");
        assert_eq!(r.idle(), 0);
        // Shorter and longer requests get the asked length; the grown part is filled.
        r.give(w);
        let s = r.take(10, 1.0);
        assert_eq!(s.len(), 10);
        r.give(s);
        let l = r.take(2000, 3.0);
        assert_eq!(l.len(), 2000);
        assert!(l[10..].iter().all(|&x| x == 3.0));
    }

    #[test]
    fn the_meter_counts_bytes_out_and_their_peak_across_recyclers() {
        let b = RenderBuffers::new(4);
        let dem = b.dem.take(100, 0.0);
        let bytes = b.bytes.take(50, 0);
        assert_eq!(
            b.meter().outstanding(),
            dem.capacity() * 4 + bytes.capacity()
        );
        b.dem.give(dem);
        let out = b.meter().outstanding();
        assert_eq!(out, bytes.capacity());
        b.bytes.give(bytes);
        assert_eq!(b.meter().outstanding(), 0);
        assert!(b.meter().peak() >= 450, "{}", b.meter().peak());
    }

    #[test]
    fn at_most_cap_buffers_stay_idle() {
        let r = Recycler::<u8>::new(2);
        for _ in 0..5 {
            r.give(vec![0u8; 16]);
        }
        assert_eq!(r.idle(), 2);
        // Empty vectors hold no memory worth keeping.
        let r = Recycler::<u8>::new(2);
        r.give(Vec::new());
        assert_eq!(r.idle(), 0);
    }
}
