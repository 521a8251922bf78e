//! A shard checked against what its manifest promises before anything reads it: its size
//! (always; free), its sha256 (once per file per process, unless `MDE_VERIFY=0`) and, by the
//! readers themselves after parsing, its row count. A mismatch is a [`CoreError::Verify`]
//! naming the file, so corruption (bit rot, a truncated copy, a shard swapped in from another
//! split) never reaches a batch.
//!
//! The sha256 pass reads the whole file once; readers call [`check`] lazily, right before the
//! first read of a file's rows (the loader on its worker threads), never per row. Which files
//! passed is remembered process-wide by identity (device, inode, size, mtime, ctime) and the
//! expected digest, so a second loader, `read_pseudo` or evaluation in the same process does
//! not hash again, while a file replaced or rewritten in between (any write changes ctime) is
//! hashed anew. Concurrent first uses of one file hash it once: the others wait for the result.

use std::collections::HashMap;
use std::fs::File;
use std::io::Read;
use std::os::unix::fs::MetadataExt;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Condvar, Mutex};
use std::time::Duration;

use sha2::{Digest, Sha256};

use crate::error::{CoreError, Result};
use crate::shard::manifest::{Manifest, ShardEntry};
use crate::shard::naming::MANIFEST;

/// The environment variable that turns the sha256 pass off (`0`, `false`, `off`, `no`): the
/// escape hatch for data known good on slow storage. Sizes and row counts are still checked.
pub const VERIFY_ENV: &str = "MDE_VERIFY";

/// Whether readers hash shards against their manifest's sha256 (the default), from
/// [`VERIFY_ENV`].
pub fn sha256_enabled() -> bool {
    match std::env::var(VERIFY_ENV) {
        Ok(v) => !matches!(
            v.trim().to_ascii_lowercase().as_str(),
            "0" | "false" | "off" | "no"
        ),
        Err(_) => true,
    }
}

/// What a manifest entry promises about its file.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Expected {
    pub bytes: Option<u64>,
    /// Lower-case hex.
    pub sha256: Option<String>,
    pub rows: Option<u64>,
}

impl From<&ShardEntry> for Expected {
    fn from(e: &ShardEntry) -> Self {
        Self {
            bytes: e.bytes,
            sha256: e.sha256.as_ref().map(|s| s.trim().to_ascii_lowercase()),
            rows: e.rows,
        }
    }
}

impl Expected {
    /// A reader's row count against the promise.
    pub fn check_rows(&self, path: &Path, rows: u64) -> Result<()> {
        match self.rows {
            Some(r) if r != rows => Err(CoreError::verify(
                path,
                format!("{rows} rows but the manifest says {r} rows"),
            )),
            _ => Ok(()),
        }
    }
}

/// The entry of the manifest beside `path` (in its directory) that lists it, if there is such
/// a manifest and it lists the file: how a reader handed one shard file finds its promises. A
/// manifest that exists but cannot be parsed is an error; one of an unfinished directory is
/// fine (its listed shards are finished ones).
pub fn listed(path: &Path) -> Result<Option<Expected>> {
    let (Some(dir), Some(name)) = (path.parent(), path.file_name()) else {
        return Ok(None);
    };
    let dir = if dir.as_os_str().is_empty() {
        Path::new(".")
    } else {
        dir
    };
    let mpath = dir.join(MANIFEST);
    if !mpath.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&mpath).map_err(|e| CoreError::io(&mpath, e))?;
    let m = Manifest::parse(&text, &mpath)?;
    Ok(m.shards
        .iter()
        .find(|e| std::ffi::OsStr::new(&e.file) == name)
        .map(Expected::from))
}

/// The size of `path` against `e` (nothing to do without a recorded size).
pub fn check_size(path: &Path, e: &Expected) -> Result<()> {
    let Some(b) = e.bytes else { return Ok(()) };
    let actual = std::fs::metadata(path)
        .map_err(|err| CoreError::io(path, err))?
        .len();
    if actual != b {
        return Err(CoreError::verify(
            path,
            format!("{actual} bytes but the manifest says {b} (truncated or replaced?)"),
        ));
    }
    Ok(())
}

/// [`check_size`], then (unless [`sha256_enabled`] says no) the sha256 of the whole file, once
/// per file identity and process. Row counts are the caller's ([`Expected::check_rows`]).
pub fn check(path: &Path, e: &Expected) -> Result<()> {
    check_size(path, e)?;
    match &e.sha256 {
        Some(want) if sha256_enabled() => check_sha256(path, want),
        _ => Ok(()),
    }
}

/// [`check`] against the manifest beside the file, if one lists it ([`listed`]); returns the
/// promises for the caller's row check.
pub fn check_listed(path: &Path) -> Result<Option<Expected>> {
    let e = listed(path)?;
    if let Some(e) = &e {
        check(path, e)?;
    }
    Ok(e)
}

/// Verification passes (full-file hashes) run by this process: a second reader of a verified
/// file adds none.
pub fn hashes_computed() -> u64 {
    HASHES.load(Ordering::Relaxed)
}

static HASHES: AtomicU64 = AtomicU64::new(0);
#[cfg(test)]
static HASHED: Mutex<Vec<std::path::PathBuf>> = Mutex::new(Vec::new());

/// A file's identity: (device, inode, size, mtime ns, ctime ns), and the digest it must have.
type Key = (u64, u64, u64, i128, i128, String);

enum State {
    /// Being hashed by a thread of process `pid` (after a fork, a state of the parent's that
    /// no thread here will finish: taken over).
    Running(u32),
    /// Done: `Err` holds the message (without the path).
    Done(std::result::Result<(), String>),
}

static REGISTRY: Mutex<Option<HashMap<Key, State>>> = Mutex::new(None);
static DONE: Condvar = Condvar::new();

fn identity(path: &Path, want: &str) -> Result<Key> {
    let m = std::fs::metadata(path).map_err(|e| CoreError::io(path, e))?;
    let ns = |s: i64, n: i64| s as i128 * 1_000_000_000 + n as i128;
    Ok((
        m.dev(),
        m.ino(),
        m.len(),
        ns(m.mtime(), m.mtime_nsec()),
        ns(m.ctime(), m.ctime_nsec()),
        want.to_string(),
    ))
}

/// Removes a `Running` entry when its hashing thread unwinds, so that waiters take over.
struct Claim(Option<Key>);

impl Drop for Claim {
    fn drop(&mut self) {
        if let Some(k) = self.0.take() {
            let mut g = REGISTRY.lock().unwrap_or_else(|p| p.into_inner());
            if let Some(map) = g.as_mut() {
                map.remove(&k);
            }
            DONE.notify_all();
        }
    }
}

/// The sha256 of `path` against `want` (lower-case hex), once per file identity and process
/// (whatever [`sha256_enabled`] says: callers decide).
pub fn check_sha256(path: &Path, want: &str) -> Result<()> {
    let key = identity(path, want)?;
    let pid = std::process::id();
    {
        let mut g = REGISTRY.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            let map = g.get_or_insert_with(HashMap::new);
            match map.get(&key) {
                Some(State::Done(r)) => return r.clone().map_err(|m| CoreError::verify(path, m)),
                // Another thread of this process hashes it: wait (re-checking now and then,
                // so that nothing can wait forever on a state no thread will finish).
                Some(State::Running(p)) if *p == pid => {
                    g = DONE
                        .wait_timeout(g, Duration::from_millis(100))
                        .unwrap_or_else(|p| p.into_inner())
                        .0;
                }
                _ => {
                    map.insert(key.clone(), State::Running(pid));
                    break;
                }
            }
        }
    }
    let mut claim = Claim(Some(key));
    HASHES.fetch_add(1, Ordering::Relaxed);
    #[cfg(test)]
    HASHED.lock().unwrap().push(path.to_path_buf());
    let r = hash_file(path).map(|got| {
        if got == want {
            Ok(())
        } else {
            Err(format!(
                "sha256 {got} differs from the manifest's {want} (corrupt, or replaced by another file)"
            ))
        }
    });
    let key = claim.0.take().expect("claimed above");
    let mut g = REGISTRY.lock().unwrap_or_else(|p| p.into_inner());
    let map = g.get_or_insert_with(HashMap::new);
    match r {
        Ok(done) => {
            map.insert(key, State::Done(done.clone()));
            DONE.notify_all();
            done.map_err(|m| CoreError::verify(path, m))
        }
        // An I/O error is not remembered: the next use tries again.
        Err(e) => {
            map.remove(&key);
            DONE.notify_all();
            Err(e)
        }
    }
}

/// The sha256 of a whole file, lower-case hex.
pub fn hash_file(path: &Path) -> Result<String> {
    let mut f = File::open(path).map_err(|e| CoreError::io(path, e))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        match f.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => h.update(&buf[..n]),
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(CoreError::io(path, e)),
        }
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hash_matches_a_known_digest() {
        let dir = crate::scratch::ScratchDir::new();
        let p = dir.path().join("x");
        std::fs::write(&p, b"abc").unwrap();
        assert_eq!(
            hash_file(&p).unwrap(),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    #[test]
    fn checks_size_digest_once_and_names_the_file() {
        let dir = crate::scratch::ScratchDir::new();
        let p = dir.path().join("part-00000.arrow");
        std::fs::write(&p, vec![7u8; 3 << 20]).unwrap();
        let good = Expected {
            bytes: Some(3 << 20),
            sha256: Some(hash_file(&p).unwrap()),
            rows: Some(2),
        };
        let times = || HASHED.lock().unwrap().iter().filter(|q| **q == p).count();
        // Several threads at once: one hashes, the others wait for its result.
        std::thread::scope(|s| {
            for _ in 0..4 {
                s.spawn(|| check(&p, &good).unwrap());
            }
        });
        check(&p, &good).unwrap();
        assert_eq!(times(), 1);
        let e = good.check_rows(&p, 3).unwrap_err();
        assert!(matches!(e, CoreError::Verify { .. }) && e.to_string().contains("the manifest says 2"));

        let wrong_size = Expected {
            bytes: Some(5),
            ..good.clone()
        };
        let e = check(&p, &wrong_size).unwrap_err().to_string();
        assert!(
            e.contains("part-00000.arrow") && e.contains("manifest says 5"),
            "{e}"
        );

        let wrong_sha = Expected {
            sha256: Some("0".repeat(64)),
            ..good.clone()
        };
        for _ in 0..2 {
            let e = check(&p, &wrong_sha).unwrap_err();
            assert!(matches!(e, CoreError::Verify { .. }));
            assert!(e.to_string().contains("part-00000.arrow") && e.to_string().contains("sha256"));
        }

        // Rewritten in place (same size): hashed again and refused.
        let mut b = std::fs::read(&p).unwrap();
        b[12345] ^= 1;
        std::thread::sleep(Duration::from_millis(10));
        std::fs::write(&p, &b).unwrap();
        let e = check(&p, &good).unwrap_err().to_string();
        assert!(e.contains("differs from the manifest"), "{e}");
        assert_eq!(times(), 3);
    }

    #[test]
    fn listed_reads_the_manifest_beside_the_file() {
        let dir = crate::scratch::ScratchDir::new();
        let p = dir.path().join("a.arrow");
        std::fs::write(&p, b"abc").unwrap();
        assert_eq!(listed(&p).unwrap(), None);
        let sha = hash_file(&p).unwrap();
        std::fs::write(
            dir.path().join(MANIFEST),
            format!(r#"{{"shards": [{{"file": "a.arrow", "rows": 1, "bytes": 3, "sha256": "{sha}"}}]}}"#),
        )
        .unwrap();
        assert_eq!(check_listed(&p).unwrap().unwrap().rows, Some(1));
        assert_eq!(listed(&dir.path().join("b.arrow")).unwrap(), None);
        std::fs::write(dir.path().join(MANIFEST), "{not json").unwrap();
        assert!(listed(&p).is_err());
    }
}
