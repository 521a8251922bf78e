//! One writer thread for every kind of shard: encoding and compressing what the caller hands
//! over overlaps the caller preparing the next rows (decoding frames, running a model).
//!
//! The caller's [`Sink`] (a [`ShardWriter`] with its row type) moves to the thread; chunks
//! reach it through a bounded channel, so memory stays bounded. The first write error stops the
//! thread and surfaces at the next [`write`](BackgroundWriter::write) or at
//! [`finish`](BackgroundWriter::finish); a writer dropped or aborted unfinished leaves nothing
//! behind (the sink's own `Drop` removes its temporary file).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;

use crossbeam_channel::{Sender, bounded};

use crate::error::{CoreError, Result};
use crate::shard::schema::Sample;
use crate::shard::writer::ShardWriter;

/// What a [`BackgroundWriter`] appends to.
pub trait Sink: Send + 'static {
    /// One hand-over.
    type Chunk: Send + 'static;
    /// Rows a chunk holds.
    fn rows(chunk: &Self::Chunk) -> usize;
    /// The final path (for errors).
    fn path(&self) -> &Path;
    fn append(&mut self, chunk: Self::Chunk) -> Result<()>;
    /// Footer, fsync, rename. Returns the row count.
    fn finish(self) -> Result<usize>;
}

/// A [`Sink`] on its own thread. See the module documentation.
pub struct BackgroundWriter<S: Sink> {
    path: PathBuf,
    tx: Option<Sender<S::Chunk>>,
    worker: Option<JoinHandle<Result<S>>>,
    /// Set by abort: the thread drops what is still queued instead of writing it.
    stop: Arc<AtomicBool>,
    rows: usize,
    failed: bool,
}

impl<S: Sink> BackgroundWriter<S> {
    /// Start the thread (`thread` names it); at most `queue` chunks wait in the channel.
    pub fn spawn(mut sink: S, thread: &str, queue: usize) -> Result<Self> {
        let path = sink.path().to_path_buf();
        let (tx, rx) = bounded::<S::Chunk>(queue);
        let stop = Arc::new(AtomicBool::new(false));
        let st = stop.clone();
        let worker = std::thread::Builder::new()
            .name(thread.into())
            .spawn(move || {
                for chunk in rx {
                    if st.load(Ordering::Relaxed) {
                        break;
                    }
                    sink.append(chunk)?;
                }
                Ok(sink)
            })
            .map_err(|e| {
                CoreError::Internal(format!("{}: cannot start the writer thread: {e}", path.display()))
            })?;
        Ok(Self {
            path,
            tx: Some(tx),
            worker: Some(worker),
            stop,
            rows: 0,
            failed: false,
        })
    }

    /// Rows handed over so far (written or about to be).
    pub fn rows(&self) -> usize {
        self.rows
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn write(&mut self, chunk: S::Chunk) -> Result<()> {
        let n = S::rows(&chunk);
        let sent = self.tx.as_ref().is_some_and(|tx| tx.send(chunk).is_ok());
        if !sent {
            // The thread stopped early: its error is the one to report.
            return Err(self.join().err().unwrap_or_else(|| self.stopped()));
        }
        self.rows += n;
        Ok(())
    }

    fn stopped(&self) -> CoreError {
        if self.failed {
            CoreError::shard(&self.path, "an earlier write failed; nothing was written")
        } else {
            CoreError::Invalid(format!("{}: writer already finished", self.path.display()))
        }
    }

    fn join(&mut self) -> Result<S> {
        self.tx.take();
        let Some(h) = self.worker.take() else {
            return Err(self.stopped());
        };
        let r = h.join().unwrap_or_else(|_| {
            Err(CoreError::Internal(format!(
                "{}: the writer thread panicked",
                self.path.display()
            )))
        });
        self.failed = r.is_err();
        r
    }

    /// Wait for every chunk, then footer, fsync and rename. Returns the row count.
    pub fn finish(mut self) -> Result<usize> {
        self.join()?.finish()
    }

    /// Discard everything: queued chunks are dropped, the temporary file removed.
    pub fn abort(mut self) {
        self.discard();
    }

    fn discard(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        let _ = self.join();
    }
}

impl<S: Sink> Drop for BackgroundWriter<S> {
    fn drop(&mut self) {
        if self.worker.is_some() {
            self.discard();
        }
    }
}

/// Prepared rows, stored in record batches of `rows_per_batch` (the last may be shorter)
/// whatever grouping they are handed over in, so the file layout does not depend on how the
/// caller chunks its work.
pub struct SampleBatcher {
    writer: ShardWriter,
    pending: Vec<Sample>,
    per: usize,
}

impl SampleBatcher {
    pub fn new(writer: ShardWriter, rows_per_batch: usize) -> Self {
        let per = rows_per_batch.max(1);
        Self {
            writer,
            pending: Vec::with_capacity(per),
            per,
        }
    }
}

impl Sink for SampleBatcher {
    type Chunk = Vec<Sample>;
    fn rows(chunk: &Vec<Sample>) -> usize {
        chunk.len()
    }
    fn path(&self) -> &Path {
        self.writer.path()
    }
    fn append(&mut self, rows: Vec<Sample>) -> Result<()> {
        for r in rows {
            self.pending.push(r);
            if self.pending.len() == self.per {
                self.writer.write_samples(&self.pending)?;
                self.pending.clear();
            }
        }
        Ok(())
    }
    fn finish(mut self) -> Result<usize> {
        self.writer.write_samples(&self.pending)?;
        self.writer.finish()
    }
}
