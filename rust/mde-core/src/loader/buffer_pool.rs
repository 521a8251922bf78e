//! Recycled batch buffers.

use std::sync::Mutex;

/// Batch buffers the consumer has finished with, for the next batches. A batch is megabytes of
/// f32: a fresh one costs a zeroing pass (or, from the kernel, a page fault per 4 KiB), which
/// is a sizeable share of the loader's work. Reuse is safe because a batch writes every value
/// of its buffers. Bounded, so a consumer that keeps its batches only stops the recycling.
///
/// The lock is only ever tried, never waited for: a busy (or, after a fork, orphaned) lock
/// costs one fresh allocation or one dropped buffer, never a deadlock.
#[derive(Debug)]
pub struct BufferPool {
    free: Mutex<Vec<Vec<f32>>>,
    cap: usize,
}

impl BufferPool {
    pub fn new(cap: usize) -> Self {
        Self {
            free: Mutex::new(Vec::new()),
            cap,
        }
    }

    /// A buffer of `n` values: the smallest returned one that can hold them, its old values
    /// still in it, or else a new zeroed one.
    pub fn take(&self, n: usize) -> Vec<f32> {
        let reused = self.free.try_lock().ok().and_then(|mut free| {
            let best = (0..free.len())
                .filter(|&i| free[i].capacity() >= n)
                .min_by_key(|&i| free[i].capacity());
            best.map(|i| free.swap_remove(i))
        });
        match reused {
            Some(mut v) => {
                v.resize(n, 0.0); // within capacity: no allocation
                v
            }
            None => vec![0.0; n],
        }
    }

    /// Hand a buffer back (dropped instead when the pool is full).
    pub fn give(&self, v: Vec<f32>) {
        if let Ok(mut free) = self.free.try_lock()
            && v.capacity() > 0
            && free.len() < self.cap
        {
            free.push(v);
        }
    }

    /// Buffers waiting to be reused (0 while the pool is busy).
    pub fn len(&self) -> usize {
        self.free.try_lock().map_or(0, |f| f.len())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buffer_pool_reuses_the_smallest_fit_and_stays_bounded() {
        let pool = BufferPool::new(2);
        let (big, small) = (pool.take(100), pool.take(10));
        assert!(big.iter().chain(&small).all(|&v| v == 0.0) && pool.is_empty());
        let (pb, ps) = (big.as_ptr(), small.as_ptr());
        pool.give(big);
        pool.give(small);
        pool.give(vec![1.0; 5]); // over the cap: dropped
        assert_eq!(pool.len(), 2);
        let s = pool.take(8); // the 10-value buffer, not the 100-value one
        assert_eq!((s.as_ptr(), s.len()), (ps, 8));
        let b = pool.take(100);
        assert_eq!((b.as_ptr(), b.len()), (pb, 100));
        let fresh = pool.take(100); // empty again: a new one
        assert_ne!(fresh.as_ptr(), pb);
        // A held lock (as a fork can leave it) means a fresh buffer, never a wait.
        let _guard = pool.free.lock().unwrap();
        assert_eq!(pool.take(3), vec![0.0; 3]);
        pool.give(b);
    }
}
