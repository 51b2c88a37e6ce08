//! The kernel's parallel passes on a rayon thread pool, in place of [`super::pool::Pool`] when
//! the crate is built with the `rayon-pool` feature. It exists to measure the two against each
//! other on the fit (BENCHMARKS.md, "The kernel's worker pool against rayon"); the default
//! build uses [`super::pool::Pool`]. Both pass the tests of `kernel::pool_contract`.

/// A rayon pool of `threads` threads running each job once per thread.
pub struct Pool {
    threads: usize,
    /// `None` for one thread: the job runs on the caller.
    pool: Option<rayon::ThreadPool>,
}

impl Pool {
    /// A pool of `threads` threads (its threads start now).
    pub fn new(threads: usize) -> Self {
        let threads = threads.max(1);
        let pool = (threads > 1).then(|| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .thread_name(|i| format!("qbatch-rayon-{i}"))
                .build()
                .expect("spawning the kernel's rayon threads")
        });
        Self { threads, pool }
    }

    /// The number of threads a job runs on.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Runs `job(t)` for every `t` in `0..threads`, each on its own pool thread, and returns
    /// when all have finished; a panic in any share is re-raised here.
    pub fn run(&mut self, job: &(dyn Fn(usize) + Sync)) {
        match &self.pool {
            None => job(0),
            Some(pool) => {
                pool.broadcast(|ctx| job(ctx.index()));
            }
        }
    }
}

impl Clone for Pool {
    /// A new pool of as many threads.
    fn clone(&self) -> Self {
        Self::new(self.threads)
    }
}

impl std::fmt::Debug for Pool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pool")
            .field("threads", &self.threads)
            .field("rayon", &true)
            .finish()
    }
}
