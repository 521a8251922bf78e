//! The crate's one way to run work in parallel: rayon pools that belong to one process.
//!
//! A rayon pool's threads do not survive `fork` (DataLoader workers, `multiprocessing`): a
//! child that used a pool inherited from its parent would wait forever on threads that are not
//! there. So no pool here is global: a [`ProcessPool`] remembers the process id it built its
//! pool in and builds a fresh one the first time it is used in another process, never touching
//! (dropping, joining) the parent's. [`map`] runs on such a pool, sized to the machine.

use std::sync::{Arc, Mutex};

use rayon::prelude::*;

use crate::error::{CoreError, Result};

/// A rayon pool of a fixed size for the current process (rebuilt after `fork`).
pub struct ProcessPool {
    name: &'static str,
    /// Worker threads; 0 = one per available core.
    threads: usize,
    current: Mutex<Option<(u32, Arc<rayon::ThreadPool>)>>,
}

impl ProcessPool {
    /// Threads are named `{name}-{i}`. Nothing starts until the first [`get`](Self::get).
    pub const fn new(name: &'static str, threads: usize) -> Self {
        Self {
            name,
            threads,
            current: Mutex::new(None),
        }
    }

    /// Worker threads this pool runs (resolving 0 to the available cores).
    pub fn threads(&self) -> usize {
        match self.threads {
            0 => std::thread::available_parallelism().map_or(1, |t| t.get()),
            n => n,
        }
    }

    /// This process's pool, built on first use here.
    pub fn get(&self) -> Result<Arc<rayon::ThreadPool>> {
        let pid = std::process::id();
        // The lock is only ever held for a comparison and a swap (never while threads start),
        // so a fork cannot leave it held by a thread the child does not have.
        if let Some((p, pool)) = self.lock().as_ref()
            && *p == pid
        {
            return Ok(pool.clone());
        }
        let name = self.name;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(self.threads())
            .thread_name(move |i| format!("{name}-{i}"))
            .build()
            .map_err(|e| {
                CoreError::Internal(format!("cannot start {} {name} threads: {e}", self.threads()))
            })?;
        let pool = Arc::new(pool);
        let mut g = self.lock();
        match g.as_ref() {
            // Another thread of this process got there first: use its pool.
            Some((p, other)) if *p == pid => Ok(other.clone()),
            _ => {
                if let Some(inherited) = g.replace((pid, pool.clone())) {
                    // The parent's pool: its threads do not exist here. Never drop or join it.
                    std::mem::forget(inherited);
                }
                Ok(pool)
            }
        }
    }

    /// Run `f` on this process's pool (rayon calls inside it use the pool).
    pub fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> Result<R> {
        Ok(self.get()?.install(f))
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Option<(u32, Arc<rayon::ThreadPool>)>> {
        self.current.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// The pool [`map`] runs on: one thread per core, shared by the codecs of the whole process.
static MAP_POOL: ProcessPool = ProcessPool::new("mde-codec", 0);

/// `f(state, i)` for `i` in `0..n`, results in order, in parallel; each worker task gets its own
/// `init()` state (scratch buffers, a compressor) to reuse over the indices it handles. An error
/// is the one of the smallest failing `i`, as a sequential loop would report.
pub fn map<S, T: Send>(
    n: usize,
    init: impl Fn() -> S + Sync,
    f: impl Fn(&mut S, usize) -> Result<T> + Sync,
) -> Result<Vec<T>> {
    if n <= 1 {
        let mut st = init();
        return (0..n).map(|i| f(&mut st, i)).collect();
    }
    let results: Vec<Result<T>> =
        MAP_POOL.install(|| (0..n).into_par_iter().map_init(&init, |st, i| f(st, i)).collect())?;
    results.into_iter().collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn map_is_ordered_and_reports_the_first_error() {
        let out = map(
            1000,
            || 0usize,
            |calls, i| {
                *calls += 1;
                Ok(i * 2)
            },
        )
        .unwrap();
        assert_eq!(out, (0..1000).map(|i| i * 2).collect::<Vec<_>>());
        assert!(map(0, || (), |_, i| Ok(i)).unwrap().is_empty());
        let e = map(
            500,
            || (),
            |_, i| {
                if i % 100 == 37 {
                    Err(CoreError::Invalid(format!("bad {i}")))
                } else {
                    Ok(i)
                }
            },
        )
        .unwrap_err();
        assert_eq!(e.to_string(), "bad 37");
    }

    #[test]
    fn a_pool_is_built_once_per_process() {
        let p = ProcessPool::new("mde-test", 2);
        let (a, b) = (p.get().unwrap(), p.get().unwrap());
        assert!(Arc::ptr_eq(&a, &b));
        assert_eq!(a.current_num_threads(), 2);
        assert_eq!(p.install(rayon::current_num_threads).unwrap(), 2);
        // As after a fork: a pool recorded under another pid is replaced, not reused.
        *p.lock() = Some((u32::MAX, a.clone()));
        let c = p.get().unwrap();
        assert!(!Arc::ptr_eq(&a, &c));
    }
}
