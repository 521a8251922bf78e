//! A shard writer on its own thread.

use crate::error::{CoreError, Result};
use crate::shard::schema::Sample;
use crate::shard::writer::ShardWriter;

/// A [`ShardWriter`] on its own thread: encoding and compressing one record batch overlaps
/// preparing the next. Rows arrive in any grouping and leave as record batches of
/// `rows_per_batch` (the last may be shorter), so the file layout does not depend on how the
/// caller chunks its work. At most one hand-over waits in the channel, so memory stays bounded.
/// A write error surfaces at the next `write` or at `finish`; dropping it unfinished removes
/// the temporary file.
pub struct BackgroundWriter {
    tx: Option<crossbeam_channel::Sender<Vec<Sample>>>,
    worker: Option<std::thread::JoinHandle<Result<ShardWriter>>>,
    rows: usize,
}

impl BackgroundWriter {
    pub fn new(mut w: ShardWriter, rows_per_batch: usize) -> Self {
        let per = rows_per_batch.max(1);
        let (tx, rx) = crossbeam_channel::bounded::<Vec<Sample>>(1);
        let worker = std::thread::Builder::new()
            .name("mde-shard-writer".into())
            .spawn(move || {
                let mut pending: Vec<Sample> = Vec::with_capacity(per);
                for rows in rx {
                    for r in rows {
                        pending.push(r);
                        if pending.len() == per {
                            w.write_samples(&pending)?;
                            pending.clear();
                        }
                    }
                }
                w.write_samples(&pending)?;
                Ok(w)
            })
            .expect("spawning the shard writer thread");
        Self {
            tx: Some(tx),
            worker: Some(worker),
            rows: 0,
        }
    }

    /// Rows handed over so far (written or about to be).
    pub fn rows(&self) -> usize {
        self.rows
    }

    pub fn write(&mut self, rows: Vec<Sample>) -> Result<()> {
        let n = rows.len();
        let sent = self.tx.as_ref().map(|tx| tx.send(rows).is_ok()).unwrap_or(false);
        if !sent {
            // The thread stopped early: its error is the one to report.
            return Err(self
                .join()
                .err()
                .unwrap_or_else(|| CoreError::Invalid("shard writer stopped".into())));
        }
        self.rows += n;
        Ok(())
    }

    fn join(&mut self) -> Result<ShardWriter> {
        self.tx.take();
        match self.worker.take() {
            Some(h) => h
                .join()
                .unwrap_or_else(|_| Err(CoreError::Invalid("shard writer thread panicked".into()))),
            None => Err(CoreError::Invalid("shard writer already finished".into())),
        }
    }

    /// Wait for every batch, then footer, fsync and rename as [`ShardWriter::finish`].
    pub fn finish(mut self) -> Result<usize> {
        self.join()?.finish()
    }
}

impl Drop for BackgroundWriter {
    fn drop(&mut self) {
        // Unfinished: let the thread drain, then its ShardWriter's Drop removes the temp file.
        let _ = self.join();
    }
}
