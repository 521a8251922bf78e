//! The per-process runtime: the loader's thread pool, open files and decoded columns of
//! compressed batches. Built lazily for the current process id, so a forked child builds its
//! own instead of touching the parent's (see [`super::Loader`]).

use std::collections::HashMap;
use std::fs::File;
use std::path::Path;
use std::sync::{Arc, Mutex};

use super::ipc_rows::VarCol;
use crate::error::{CoreError, Result};

type FileMap = (HashMap<usize, (Arc<File>, u64)>, u64);

/// Open shard files, at most `cap` of them (least recently used closes first).
pub(super) struct FileCache {
    cap: usize,
    /// id → (open file, last use), and the use counter.
    inner: Mutex<FileMap>,
}

impl FileCache {
    fn new(cap: usize) -> Self {
        Self {
            cap,
            inner: Mutex::new((HashMap::new(), 0)),
        }
    }

    pub(super) fn get(&self, id: usize, path: &Path) -> Result<Arc<File>> {
        {
            let mut g = self.inner.lock().unwrap();
            let (map, tick) = &mut *g;
            *tick += 1;
            let t = *tick;
            if let Some((f, last)) = map.get_mut(&id) {
                *last = t;
                return Ok(f.clone());
            }
        }
        let f = Arc::new(File::open(path).map_err(|e| CoreError::io(path, e))?);
        let mut g = self.inner.lock().unwrap();
        let (map, tick) = &mut *g;
        if map.len() >= self.cap
            && let Some(old) = map.iter().min_by_key(|(_, (_, t))| *t).map(|(k, _)| *k)
        {
            map.remove(&old);
        }
        map.insert(id, (f.clone(), *tick));
        Ok(f)
    }
}

/// (file, batch, column).
pub(super) type ColKey = (usize, usize, usize);

/// Decoded columns of compressed batches, bounded in bytes (least recently used goes first).
pub(super) struct ColCache {
    budget: usize,
    inner: Mutex<ColCacheInner>,
}

#[derive(Default)]
struct ColCacheInner {
    map: HashMap<ColKey, (Arc<VarCol>, u64)>,
    tick: u64,
    bytes: usize,
    evicted: bool,
}

impl ColCache {
    fn new(budget: usize) -> Self {
        Self {
            budget,
            inner: Mutex::new(ColCacheInner::default()),
        }
    }

    pub(super) fn get(&self, k: &ColKey) -> Option<Arc<VarCol>> {
        let mut g = self.inner.lock().unwrap();
        g.tick += 1;
        let t = g.tick;
        g.map.get_mut(k).map(|(v, last)| {
            *last = t;
            v.clone()
        })
    }

    /// Whether an insertion has had to evict: the columns read do not all fit the budget.
    /// (Sticky: after an eviction the bytes held drop below the budget again, which says
    /// nothing about whether the data fits.)
    pub(super) fn full(&self) -> bool {
        self.inner.lock().unwrap().evicted
    }

    /// Keeps the newest entry even when it alone exceeds the budget (it is about to be read).
    pub(super) fn insert(&self, k: ColKey, v: Arc<VarCol>) {
        let mut g = self.inner.lock().unwrap();
        g.tick += 1;
        let t = g.tick;
        let n = v.bytes();
        if let Some((old, _)) = g.map.insert(k, (v, t)) {
            g.bytes -= old.bytes();
        }
        g.bytes += n;
        while g.bytes > self.budget && g.map.len() > 1 {
            let Some(old) = g
                .map
                .iter()
                .filter(|(kk, _)| **kk != k)
                .min_by_key(|(_, (_, t))| *t)
                .map(|(kk, _)| *kk)
            else {
                break;
            };
            if let Some((v, _)) = g.map.remove(&old) {
                g.bytes -= v.bytes();
                g.evicted = true;
            }
        }
    }
}

pub(super) struct Runtime {
    pub pid: u32,
    pub pool: Arc<rayon::ThreadPool>,
    pub files: FileCache,
    pub cols: ColCache,
}

impl Runtime {
    /// A fresh runtime for process `pid`, decoding on `pool` (that process's own).
    pub(super) fn new(pid: u32, pool: Arc<rayon::ThreadPool>, cache_bytes: usize) -> Self {
        Self {
            pid,
            pool,
            files: FileCache::new(64),
            cols: ColCache::new(cache_bytes),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn col(bytes: usize) -> Arc<VarCol> {
        Arc::new(VarCol::test_filled(bytes))
    }

    #[test]
    fn full_once_an_insertion_has_evicted_and_stays_so() {
        let c = ColCache::new(100);
        c.insert((0, 0, 0), col(60));
        assert!(!c.full(), "60 of 100 bytes: nothing evicted");
        c.insert((0, 1, 0), col(60));
        assert!(c.full(), "120 > 100: the first column went");
        assert!(c.get(&(0, 0, 0)).is_none() && c.get(&(0, 1, 0)).is_some());
        // 60 bytes held now, under the budget, and still full: the data did not fit.
        assert!(c.full());
    }
}
