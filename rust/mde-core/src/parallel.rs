//! Parallelism (placeholder moved from pseudo.rs; becomes rayon in the next step).

use crate::error::Result;

/// `f(state, i)` for `i` in `0..n`, in order, on up to `available_parallelism` scoped threads,
/// each with its own `init()` state. The threads live for this call only, not in a global pool,
/// so a process that forks (DataLoader workers, multiprocessing) never inherits dead workers.
pub fn map<S, T: Send>(
    n: usize,
    init: impl Fn() -> S + Sync,
    f: impl Fn(&mut S, usize) -> Result<T> + Sync,
) -> Result<Vec<T>> {
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get()).min(n);
    if threads <= 1 {
        let mut st = init();
        return (0..n).map(|i| f(&mut st, i)).collect();
    }
    let chunk = n.div_ceil(threads);
    std::thread::scope(|sc| {
        let (init, f) = (&init, &f);
        let workers: Vec<_> = (0..threads)
            .map(|t| {
                sc.spawn(move || {
                    let mut st = init();
                    (t * chunk..((t + 1) * chunk).min(n))
                        .map(|i| f(&mut st, i))
                        .collect::<Result<Vec<T>>>()
                })
            })
            .collect();
        let mut out = Vec::with_capacity(n);
        for w in workers {
            out.extend(w.join().expect("a pseudo-label codec thread panicked")?);
        }
        Ok(out)
    })
}
