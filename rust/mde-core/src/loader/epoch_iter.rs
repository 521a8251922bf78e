//! A running epoch, as the consumer sees it: batches in order, with a timeout so that the
//! caller can check for signals, and a clean stop when dropped.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam_channel::{Receiver, RecvTimeoutError};

use super::pipeline::Batch;
use crate::error::{CoreError, Result};

/// What `EpochIter::next_timeout` found.
// A batch's metadata (its buffers live on the heap) is moved once per batch, by value; boxing
// it would add an allocation per batch to save a few hundred bytes of stack.
#[allow(clippy::large_enum_variant)]
pub enum Next {
    Batch(Result<Batch>),
    /// Nothing yet; call again (lets the caller check for signals).
    Pending,
    /// The epoch is over.
    End,
}

/// A running epoch. Dropping it stops the producer (and waits for its current chunk).
pub struct EpochIter {
    rx: Option<Receiver<Result<Batch>>>,
    handle: Option<JoinHandle<()>>,
    stop: Arc<AtomicBool>,
    pid: u32,
    expected: usize,
    received: usize,
    failed: bool,
}

impl EpochIter {
    /// The consumer's end of an epoch of `expected` batches that `handle` sends on.
    pub(super) fn new(
        rx: Receiver<Result<Batch>>,
        handle: JoinHandle<()>,
        stop: Arc<AtomicBool>,
        expected: usize,
    ) -> Self {
        Self {
            rx: Some(rx),
            handle: Some(handle),
            stop,
            pid: std::process::id(),
            expected,
            received: 0,
            failed: false,
        }
    }

    /// True when this iterator was created in another process (we are a forked child).
    pub fn is_foreign(&self) -> bool {
        self.pid != std::process::id()
    }
    pub fn remaining(&self) -> usize {
        self.expected - self.received
    }

    pub fn next_timeout(&mut self, timeout: Duration) -> Next {
        if self.failed || self.received >= self.expected {
            return Next::End;
        }
        if self.is_foreign() {
            self.failed = true;
            return Next::Batch(Err(CoreError::Invalid(
                "this loader iterator was created in another process; after fork, create a new iterator in the child".into(),
            )));
        }
        let Some(rx) = self.rx.as_ref() else {
            return Next::End;
        };
        match rx.recv_timeout(timeout) {
            Ok(Ok(b)) => {
                self.received += 1;
                Next::Batch(Ok(b))
            }
            Ok(Err(e)) => {
                self.failed = true;
                Next::Batch(Err(e))
            }
            Err(RecvTimeoutError::Timeout) => Next::Pending,
            Err(RecvTimeoutError::Disconnected) => {
                self.failed = true;
                Next::Batch(Err(CoreError::Internal(format!(
                    "the loader thread stopped after {} of {} batches",
                    self.received, self.expected
                ))))
            }
        }
    }

    /// Blocking `next` (no signal checks).
    pub fn next_blocking(&mut self) -> Option<Result<Batch>> {
        loop {
            match self.next_timeout(Duration::from_secs(3600)) {
                Next::Batch(b) => return Some(b),
                Next::Pending => continue,
                Next::End => return None,
            }
        }
    }
}

impl Drop for EpochIter {
    fn drop(&mut self) {
        if self.is_foreign() {
            // A copy inherited through fork: the producer thread is not in this process, and
            // its channel may have been locked mid-operation. Leak, never join.
            std::mem::forget(self.rx.take());
            std::mem::forget(self.handle.take());
            return;
        }
        self.stop.store(true, Ordering::Relaxed);
        drop(self.rx.take()); // a blocked send now fails and the producer returns
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}
