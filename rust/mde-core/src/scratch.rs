//! Scratch directories for the core's tests and examples, removed when dropped.
//!
//! Not the tempfile crate: its rustix dependency turns on bitflags' `std` feature, so a
//! `cargo test` after the extension's build compiled bitflags, png, flatbuffers and arrow-ipc a
//! second time (minutes of a fresh CI run) for the same code.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

static NEXT: AtomicU64 = AtomicU64::new(0);

/// A fresh, empty directory under the system's temporary directory.
pub struct ScratchDir {
    path: PathBuf,
}

impl ScratchDir {
    /// # Panics
    /// When no directory can be created (it is for tests: a panic is their failure).
    pub fn new() -> Self {
        let base = std::env::temp_dir();
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos());
        loop {
            let n = NEXT.fetch_add(1, Ordering::Relaxed);
            let path = base.join(format!("mde-core-{}-{nanos}-{n}", std::process::id()));
            // create_dir, not create_dir_all: an existing name (another process's) is refused
            // and the next number tried, so two tests never share a directory.
            match std::fs::create_dir(&path) {
                Ok(()) => return Self { path },
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
                Err(e) => panic!("cannot create a scratch directory in {}: {e}", base.display()),
            }
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Default for ScratchDir {
    fn default() -> Self {
        Self::new()
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.path);
    }
}

#[cfg(test)]
mod tests {
    use super::ScratchDir;

    #[test]
    fn distinct_and_removed() {
        let a = ScratchDir::new();
        let b = ScratchDir::new();
        assert_ne!(a.path(), b.path());
        std::fs::write(a.path().join("f"), b"x").unwrap();
        let p = a.path().to_path_buf();
        drop(a);
        assert!(!p.exists());
        assert!(b.path().is_dir());
    }
}
