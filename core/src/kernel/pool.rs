//! The kernel's worker threads: started once and kept, so an epoch costs a wake-up, not a spawn.
//!
//! A fit runs 300 epochs of about a millisecond each, and every epoch is one parallel pass over
//! the pattern set. Spawning a scoped thread per pass costs a stack mapping, a clone and a
//! scheduler wake-up each time; here the helpers live as long as the kernel. Between passes a
//! helper spins for a short while (the next epoch usually follows within microseconds, after
//! the RProp step), then parks on a condition variable so an idle trainer costs nothing.
//!
//! [`Pool::run`] hands every thread the same job with its index: the caller runs index 0 itself
//! and returns only after every helper has finished, which is what makes lending the job's
//! borrowed data to the helpers sound.

use std::cell::UnsafeCell;
use std::marker::PhantomData;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long a helper spins for the next job before it parks.
const SPIN: Duration = Duration::from_micros(20);

/// A job with its lifetime erased; only dereferenced while [`Pool::run`] waits for it.
type Job = *const (dyn Fn(usize) + Sync);

/// The state the caller and the helpers share.
struct Shared {
    /// Bumped once per job (and once at shutdown); a helper runs a job when it changes.
    generation: AtomicU64,
    /// The current job, written by the caller before `generation` is bumped.
    job: UnsafeCell<Option<Job>>,
    /// Helpers that have not finished the current job.
    pending: AtomicUsize,
    /// Whether a helper's share of the current job panicked.
    panicked: AtomicBool,
    /// Set once, when the pool is dropped.
    shutdown: AtomicBool,
    /// Helpers parked on `wake` (or about to be).
    sleepers: AtomicUsize,
    lock: Mutex<()>,
    wake: Condvar,
}

// SAFETY: `job` is written only by the caller of `Pool::run` (which holds `&mut Pool`) before
// the release store to `generation`, and read by helpers only after an acquire load of
// `generation` saw that store; it is not written again until every helper has decremented
// `pending`. The job itself is `Sync`.
unsafe impl Sync for Shared {}
// SAFETY: the raw job pointer is only a borrow of a `Sync` closure (see above).
unsafe impl Send for Shared {}

/// A fixed set of worker threads for the kernel's parallel passes.
pub struct Pool {
    threads: usize,
    shared: Arc<Shared>,
    /// The helpers (threads − 1 of them), started on the first parallel job.
    helpers: Vec<JoinHandle<()>>,
}

impl Pool {
    /// A pool of `threads` threads in all (the caller counts as one); no thread starts yet.
    pub fn new(threads: usize) -> Self {
        Self {
            threads: threads.max(1),
            shared: Arc::new(Shared {
                generation: AtomicU64::new(0),
                job: UnsafeCell::new(None),
                pending: AtomicUsize::new(0),
                panicked: AtomicBool::new(false),
                shutdown: AtomicBool::new(false),
                sleepers: AtomicUsize::new(0),
                lock: Mutex::new(()),
                wake: Condvar::new(),
            }),
            helpers: Vec::new(),
        }
    }

    /// The number of threads a job runs on.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Runs `job(t)` for every `t` in `0..threads`, index 0 on the calling thread, and returns
    /// when all have finished. A panic in any share is re-raised here, after all have finished.
    pub fn run(&mut self, job: &(dyn Fn(usize) + Sync)) {
        if self.threads == 1 {
            job(0);
            return;
        }
        self.start();
        let shared = &*self.shared;
        // SAFETY: only the lifetime is erased. The pointer is dereferenced by helpers between
        // the `generation` bump below and their `pending` decrement, and `Finish` (dropped
        // before this function returns, also when `job(0)` unwinds) waits for every decrement.
        let erased: Job = unsafe {
            std::mem::transmute::<&(dyn Fn(usize) + Sync + '_), &'static (dyn Fn(usize) + Sync)>(
                job,
            )
        };
        // SAFETY: no helper reads `job` now: all finished the previous job (pending was 0).
        unsafe { *shared.job.get() = Some(erased) };
        shared.pending.store(self.threads - 1, Ordering::Relaxed);
        shared.generation.fetch_add(1, Ordering::SeqCst);
        if shared.sleepers.load(Ordering::SeqCst) > 0 {
            let _held = shared.lock.lock().unwrap_or_else(|e| e.into_inner());
            shared.wake.notify_all();
        }
        let finish = Finish(shared);
        job(0);
        drop(finish);
        if shared.panicked.swap(false, Ordering::Relaxed) {
            panic!("a kernel worker thread panicked");
        }
    }

    /// Starts the helpers, once.
    fn start(&mut self) {
        if !self.helpers.is_empty() {
            return;
        }
        let seen = self.shared.generation.load(Ordering::SeqCst);
        self.helpers = (1..self.threads)
            .map(|index| {
                let shared = Arc::clone(&self.shared);
                std::thread::Builder::new()
                    .name(format!("qbatch-kernel-{index}"))
                    .spawn(move || helper(&shared, index, seen))
                    .expect("spawning a kernel worker thread")
            })
            .collect();
    }
}

/// Waits, when dropped, until every helper has finished the current job.
struct Finish<'a>(&'a Shared);

impl Drop for Finish<'_> {
    fn drop(&mut self) {
        let began = Instant::now();
        while self.0.pending.load(Ordering::Acquire) != 0 {
            if began.elapsed() < SPIN {
                std::hint::spin_loop();
            } else {
                std::thread::yield_now();
            }
        }
    }
}

/// A helper's life: wait for a new generation, run its share, report, repeat.
fn helper(shared: &Shared, index: usize, mut seen: u64) {
    loop {
        seen = next_generation(shared, seen);
        if shared.shutdown.load(Ordering::Acquire) {
            return;
        }
        // SAFETY: the acquire load in `next_generation` saw the caller's release of this job,
        // and the caller keeps it alive until `pending` reaches 0 (see `Pool::run`).
        let job = unsafe { (*shared.job.get()).expect("a job with the generation") };
        // SAFETY: as above: the borrow is live until this helper decrements `pending`.
        let outcome = catch_unwind(AssertUnwindSafe(|| unsafe { (*job)(index) }));
        if outcome.is_err() {
            shared.panicked.store(true, Ordering::Relaxed);
        }
        shared.pending.fetch_sub(1, Ordering::Release);
    }
}

/// Spins, then parks, until the generation differs from `seen`; returns the new one.
fn next_generation(shared: &Shared, seen: u64) -> u64 {
    let began = Instant::now();
    let mut spins = 0u32;
    loop {
        let now = shared.generation.load(Ordering::Acquire);
        if now != seen {
            return now;
        }
        spins = spins.wrapping_add(1);
        if !spins.is_multiple_of(64) || began.elapsed() < SPIN {
            std::hint::spin_loop();
            continue;
        }
        let mut held = shared.lock.lock().unwrap_or_else(|e| e.into_inner());
        shared.sleepers.fetch_add(1, Ordering::SeqCst);
        loop {
            let now = shared.generation.load(Ordering::SeqCst);
            if now != seen {
                shared.sleepers.fetch_sub(1, Ordering::SeqCst);
                return now;
            }
            held = shared.wake.wait(held).unwrap_or_else(|e| e.into_inner());
        }
    }
}

impl Drop for Pool {
    fn drop(&mut self) {
        if self.helpers.is_empty() {
            return;
        }
        self.shared.shutdown.store(true, Ordering::Release);
        self.shared.generation.fetch_add(1, Ordering::SeqCst);
        {
            let _held = self.shared.lock.lock().unwrap_or_else(|e| e.into_inner());
            self.shared.wake.notify_all();
        }
        for helper in self.helpers.drain(..) {
            let _ = helper.join();
        }
    }
}

impl Clone for Pool {
    /// A new pool of the same size (threads are not shared between kernels).
    fn clone(&self) -> Self {
        Pool::new(self.threads)
    }
}

impl std::fmt::Debug for Pool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pool")
            .field("threads", &self.threads)
            .field("started", &!self.helpers.is_empty())
            .finish()
    }
}

/// A slice whose elements (or disjoint sub-ranges) are handed out to the pool's threads, one
/// owner each, from a shared reference.
pub struct Disjoint<'a, T> {
    ptr: *mut T,
    len: usize,
    _borrow: PhantomData<&'a mut [T]>,
}

// SAFETY: a `Disjoint` only hands out `&mut` to parts its callers promise not to overlap
// across threads (see `item` and `range`); sending those parts needs `T: Send`.
unsafe impl<T: Send> Sync for Disjoint<'_, T> {}

impl<'a, T> Disjoint<'a, T> {
    /// Lends `slice` out in parts.
    pub fn new(slice: &'a mut [T]) -> Self {
        Self {
            ptr: slice.as_mut_ptr(),
            len: slice.len(),
            _borrow: PhantomData,
        }
    }

    /// Element `i`.
    ///
    /// # Safety
    /// No other reference to element `i` (from `item` or `range`) may be live at the same time.
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn item(&self, i: usize) -> &mut T {
        assert!(i < self.len, "index {i} out of {}", self.len);
        // SAFETY: in bounds (checked); exclusive by the caller's promise.
        unsafe { &mut *self.ptr.add(i) }
    }

    /// Elements `start .. end`.
    ///
    /// # Safety
    /// No other reference to any of these elements may be live at the same time.
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn range(&self, start: usize, end: usize) -> &mut [T] {
        assert!(
            start <= end && end <= self.len,
            "range {start}..{end} of {}",
            self.len
        );
        // SAFETY: in bounds (checked); exclusive by the caller's promise.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(start), end - start) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;

    #[test]
    fn parked_helpers_wake_for_the_next_job() {
        let mut pool = Pool::new(2);
        let hits = AtomicUsize::new(0);
        pool.run(&|_| {
            hits.fetch_add(1, Ordering::Relaxed);
        });
        std::thread::sleep(SPIN * 5);
        pool.run(&|_| {
            hits.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(hits.load(Ordering::Relaxed), 4);
    }

    #[test]
    fn disjoint_ranges_are_written_by_their_threads() {
        let mut pool = Pool::new(2);
        let mut out = vec![0usize; 10];
        {
            let parts = Disjoint::new(&mut out);
            pool.run(&|t| {
                // SAFETY: thread t alone writes elements 5t .. 5t + 5.
                for v in unsafe { parts.range(5 * t, 5 * t + 5) } {
                    *v = t + 1;
                }
            });
        }
        assert_eq!(out, [1, 1, 1, 1, 1, 2, 2, 2, 2, 2]);
    }
}
