//! The loader: options, and the producer thread that keeps batches in flight on the loader's
//! pool (the decoding of one batch is `decode`'s).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use crossbeam_channel::{Sender, bounded};

use super::buffer_pool::BufferPool;
use super::cache::Runtime;
use super::dataset::{Dataset, SourceSpec};
use super::epoch_iter::EpochIter;
use super::pairs::PairIndex;
use super::sampler::{self, Draw, Space};
use crate::augment::{AugmentConfig, Normalize};
use crate::error::{CoreError, Result};
use crate::parallel::ProcessPool;

#[derive(Debug, Clone)]
pub struct LoaderOptions {
    pub batch_size: usize,
    pub seed: u64,
    pub rank: usize,
    pub world_size: usize,
    pub shuffle: bool,
    pub drop_last: bool,
    /// Worker threads of the loader's own rayon pool.
    pub threads: usize,
    /// Batches decoded ahead of the consumer (the bounded channel's capacity).
    pub prefetch: usize,
    pub normalize: Option<Normalize>,
    pub augment: AugmentConfig,
    /// Each source's share of an epoch (normalised); `None` = by row count × source weight.
    pub shares: Option<Vec<f64>>,
    /// Output (height, width); `None` = the stored size (which must then be the same for all rows).
    pub output_size: Option<(usize, usize)>,
    /// Byte budget for decoded columns of compressed shards.
    pub cache_bytes: usize,
    /// Also deliver each sample's confidence map ([`Batch::confidence`]); every pseudo-label
    /// generation must then have a confidence column.
    pub confidence: bool,
    /// Stereo pairs: a sample is a frame with both an `l` and an `r` row in the same source
    /// (`image` the left view, [`Batch::image_right`] the right), sampled as rows are otherwise.
    /// Only the photometric block (one draw for both views) and the flip (a flip-swap) run.
    pub pairs: bool,
    /// 0: a uniform shuffle. W > 0 (with `shuffle`): the quasi-random order, record batches
    /// permuted and the rows of every W consecutive ones shuffled together, each rank taking a
    /// contiguous run of it (see `sampler::quasi_order` for what it does to a batch's samples).
    pub quasi_window: usize,
}

impl Default for LoaderOptions {
    fn default() -> Self {
        Self {
            batch_size: 4,
            seed: 0,
            rank: 0,
            world_size: 1,
            shuffle: true,
            drop_last: true,
            threads: 2,
            prefetch: 2,
            normalize: Some(Normalize::IMAGENET),
            augment: AugmentConfig::none(),
            shares: None,
            output_size: None,
            cache_bytes: 256 << 20,
            confidence: false,
            pairs: false,
            quasi_window: 0,
        }
    }
}

/// A decoded batch: images (n, 3, H, W) and depth (n, 1, H, W) metres, row-major.
#[derive(Debug)]
pub struct Batch {
    pub number: usize,
    pub len: usize,
    pub height: usize,
    pub width: usize,
    pub image: Vec<f32>,
    pub depth: Vec<f32>,
    /// With [`LoaderOptions::confidence`], (n, 1, H, W) weights in [0, 1]: a pseudo-label's
    /// confidence (0 where it has no depth), 1 on every pixel of a GT row, 0 on a row without
    /// depth. The same geometry as `depth`, pixel for pixel.
    pub confidence: Option<Vec<f32>>,
    /// With [`LoaderOptions::pairs`], the right views (n, 3, H, W) and their depth (n, 1, H, W)
    /// under the same draw; `image`/`depth` are then the left views.
    pub image_right: Option<Vec<f32>>,
    pub depth_right: Option<Vec<f32>>,
    /// Keys of the samples (of the left rows, in pair mode).
    pub keys: Vec<String>,
    /// Global sample ids: rows, or in pair mode pairs.
    pub rows: Vec<i64>,
    pub seed_index: Vec<i64>,
    pub source: Vec<i32>,
    /// What CutMix did to each sample: `[donor, top, left, height, width]`, the donor its index
    /// in this batch, or [`super::NO_BOX`] (`[-1, 0, 0, 0, 0]`) when it received no box
    /// (always, with `cutmix_p = 0`).
    pub cutmix: Vec<[i32; 5]>,
}

pub(super) struct Shared {
    pub(super) ds: Dataset,
    pub(super) opts: LoaderOptions,
    pub(super) out: (usize, usize),
    /// The pair index in pair mode.
    pub(super) pairs: Option<PairIndex>,
    /// What the sampler draws from: rows, or pairs.
    space: Space,
    /// Samples each source contributes per epoch.
    counts: Vec<u64>,
    pub(super) buffers: Arc<BufferPool>,
}

pub struct Loader {
    shared: Arc<Shared>,
    /// The decode threads: one rayon pool per process (a forked child builds its own).
    pool: ProcessPool,
    runtime: Mutex<Option<Arc<Runtime>>>,
}

fn panic_text(p: &Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<String>()
        .cloned()
        .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_else(|| "unknown panic".into())
}

impl Loader {
    pub fn new(specs: &[SourceSpec], opts: LoaderOptions) -> Result<Self> {
        let inv = |m: String| Err(CoreError::Invalid(m));
        if opts.batch_size == 0 {
            return inv("batch_size must be >= 1".into());
        }
        if opts.world_size == 0 || opts.rank >= opts.world_size {
            return inv(format!(
                "rank {} must be in [0, world_size = {})",
                opts.rank, opts.world_size
            ));
        }
        if opts.threads == 0 {
            return inv("threads must be >= 1".into());
        }
        opts.augment.validate()?;
        if opts.pairs {
            opts.augment.validate_pairs()?;
            if opts.confidence {
                return inv("confidence maps are not delivered with stereo pairs (pairs = true)".into());
            }
        }
        if let Some(n) = opts.normalize
            && (n.std.iter().any(|s| !(s.is_finite() && *s > 0.0)) || n.mean.iter().any(|m| !m.is_finite()))
        {
            return inv(format!(
                "normalisation std must be positive and mean finite, got {n:?}"
            ));
        }
        let ds = Dataset::open(specs)?;
        if opts.confidence {
            ds.check_confidence()?;
        }
        let out = match opts.output_size {
            Some((h, w)) if h > 0 && w > 0 => (h, w),
            Some((h, w)) => return inv(format!("output_size {h}x{w} must be positive")),
            None => {
                if ds.num_rows() == 0 {
                    (1, 1)
                } else {
                    let first = ds.size(0);
                    if let Some(r) = (0..ds.num_rows()).find(|&r| ds.size(r) != first) {
                        let s = ds.source_of(r);
                        // Sizes come from the index: a corrupt one is reported as such.
                        return Err(super::dataset::explain(
                            specs,
                            CoreError::Invalid(format!(
                                "rows have different stored sizes ({}x{} for {:?}, {}x{} for {:?} in {}); pass output_size",
                                first.0,
                                first.1,
                                ds.key(0),
                                ds.size(r).0,
                                ds.size(r).1,
                                ds.key(r),
                                ds.source_path(s).display()
                            )),
                        ));
                    }
                    first
                }
            }
        };
        let pairs = opts.pairs.then(|| PairIndex::build(&ds));
        let space = match &pairs {
            Some(p) => {
                p.check(&ds)?;
                Space::pairs(&ds, p)
            }
            None => Space::rows(&ds),
        };
        let counts = sampler::epoch_counts(&ds, &space, &opts)?;
        let pool = ProcessPool::new("mde-loader", opts.threads);
        Ok(Self {
            pool,
            shared: Arc::new(Shared {
                ds,
                // Image, depth (confidence, right views) buffers of every batch that can be in flight at once.
                buffers: Arc::new(BufferPool::new(
                    (2 + opts.confidence as usize + 2 * opts.pairs as usize)
                        * (opts.prefetch + opts.threads + 4),
                )),
                opts,
                out,
                pairs,
                space,
                counts,
            }),
            runtime: Mutex::new(None),
        })
    }

    pub fn dataset(&self) -> &Dataset {
        &self.shared.ds
    }

    /// Where finished batches' buffers go back for reuse (see [`Self::recycle`]).
    pub fn buffer_pool(&self) -> &Arc<BufferPool> {
        &self.shared.buffers
    }

    /// Hand a consumed batch's buffers back, so that later batches skip allocating them.
    pub fn recycle(&self, b: Batch) {
        self.shared.buffers.give(b.image);
        self.shared.buffers.give(b.depth);
        for v in [b.confidence, b.image_right, b.depth_right].into_iter().flatten() {
            self.shared.buffers.give(v);
        }
    }
    pub fn options(&self) -> &LoaderOptions {
        &self.shared.opts
    }
    /// Output (height, width).
    pub fn output_size(&self) -> (usize, usize) {
        self.shared.out
    }
    /// Stereo pairs indexed (`None` without [`LoaderOptions::pairs`]).
    pub fn num_pairs(&self) -> Option<u64> {
        self.shared.pairs.as_ref().map(|p| p.len() as u64)
    }
    /// Rows left out of pair mode for want of a partner (0 without pairs).
    pub fn unpaired(&self) -> u64 {
        self.shared.pairs.as_ref().map_or(0, |p| p.unpaired.iter().sum())
    }
    /// Global sample ids: rows, or pairs in pair mode.
    pub fn num_ids(&self) -> u64 {
        self.shared.space.total
    }
    /// The stored rows of sample `id`: (row, None), or in pair mode (left row, Some(right row)).
    pub fn sample_rows(&self, id: u64) -> (u64, Option<u64>) {
        self.shared.rows_of(id)
    }
    /// Samples per epoch over all ranks, before the rank truncation.
    pub fn epoch_len(&self) -> u64 {
        self.shared.counts.iter().sum()
    }
    pub fn source_counts(&self) -> &[u64] {
        &self.shared.counts
    }
    /// Samples per epoch for this rank.
    pub fn num_samples(&self) -> usize {
        (self.epoch_len() / self.shared.opts.world_size as u64) as usize
    }
    /// Batches per epoch for this rank.
    pub fn num_batches(&self) -> usize {
        let (n, b) = (self.num_samples(), self.shared.opts.batch_size);
        if self.shared.opts.drop_last {
            n / b
        } else {
            n.div_ceil(b)
        }
    }

    /// The epoch's order over all ranks (a pure function of seed and epoch).
    pub fn global_order(&self, epoch: u64) -> Vec<Draw> {
        let sh = &self.shared;
        // A sample's record batch: its (left) row's file and batch.
        let block_of = |id: u64| sh.ds.block_of(sh.rows_of(id).0);
        sampler::global_order(&sh.space, &sh.counts, &sh.opts, epoch, &block_of)
    }

    /// This rank's draws for an epoch: `order[rank::world_size]`, truncated to `num_samples`
    /// (a contiguous run of the order in the quasi-random order).
    pub fn epoch_draws(&self, epoch: u64) -> Vec<Draw> {
        sampler::rank_draws(&self.global_order(epoch), &self.shared.opts, self.num_samples())
    }

    fn runtime(&self) -> Result<Arc<Runtime>> {
        let pid = std::process::id();
        let mut g = self.runtime.lock().unwrap();
        if let Some(rt) = g.as_ref()
            && rt.pid == pid
        {
            return Ok(rt.clone());
        }
        if let Some(old) = g.take() {
            // Inherited through fork: its threads do not exist here. Never drop or join it.
            std::mem::forget(old);
        }
        let o = &self.shared.opts;
        let rt = Arc::new(Runtime::new(pid, self.pool.get()?, o.cache_bytes));
        *g = Some(rt.clone());
        Ok(rt)
    }

    /// Decode one batch synchronously (on the loader's pool).
    pub fn load_batch(&self, epoch: u64, number: usize, draws: &[Draw]) -> Result<Batch> {
        let rt = self.runtime()?;
        rt.pool
            .install(|| self.shared.make_batch(&rt, epoch, number, draws))
    }

    /// Start streaming an epoch from batch `start_batch` on a producer thread.
    pub fn iter(&self, epoch: u64, start_batch: usize) -> Result<EpochIter> {
        let rt = self.runtime()?;
        let nb = self.num_batches();
        let draws = self.epoch_draws(epoch);
        let start = start_batch.min(nb);
        let (tx, rx) = bounded(self.shared.opts.prefetch);
        let stop = Arc::new(AtomicBool::new(false));
        let (sh, st) = (self.shared.clone(), stop.clone());
        let draws = Arc::new(draws);
        let handle = std::thread::Builder::new()
            .name("mde-loader-producer".into())
            .spawn(move || {
                let txp = tx.clone();
                let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    sh.produce(&rt, epoch, &draws, start, nb, &tx, &st)
                }));
                if let Err(p) = r {
                    let _ = txp.send(Err(CoreError::Internal(format!(
                        "loader thread panicked: {}",
                        panic_text(&p)
                    ))));
                }
            })
            .map_err(|e| CoreError::Invalid(format!("cannot start the loader thread: {e}")))?;
        Ok(EpochIter::new(rx, handle, stop, nb - start))
    }
}

impl Shared {
    /// Keep `threads + 1` batches in flight on the pool and hand them on in order.
    #[allow(clippy::too_many_arguments)]
    fn produce(
        self: &Arc<Self>,
        rt: &Arc<Runtime>,
        epoch: u64,
        draws: &Arc<Vec<Draw>>,
        start: usize,
        nb: usize,
        tx: &Sender<Result<Batch>>,
        stop: &AtomicBool,
    ) {
        let bs = self.opts.batch_size;
        let window = self.opts.threads + 1;
        let (rtx, rrx) = bounded::<(usize, Result<Batch>)>(window);
        let mut pending: std::collections::BTreeMap<usize, Result<Batch>> = Default::default();
        let (mut submit, mut send, mut inflight) = (start, start, 0usize);
        let mut failed = false;
        while send < nb && !failed {
            while inflight < window && submit < nb && !stop.load(Ordering::Relaxed) {
                let (sh, rt2, dr, rtx) = (self.clone(), rt.clone(), draws.clone(), rtx.clone());
                let i = submit;
                rt.pool.spawn(move || {
                    let d = &dr[i * bs..((i + 1) * bs).min(dr.len())];
                    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        sh.make_batch(&rt2, epoch, i, d)
                    }))
                    .unwrap_or_else(|p| {
                        Err(CoreError::Internal(format!(
                            "loader worker panicked: {}",
                            panic_text(&p)
                        )))
                    });
                    let _ = rtx.send((i, r));
                });
                submit += 1;
                inflight += 1;
            }
            if inflight == 0 {
                break; // stopped
            }
            let Ok((i, r)) = rrx.recv() else { break };
            inflight -= 1;
            pending.insert(i, r);
            while let Some(r) = pending.remove(&send) {
                send += 1;
                let err = r.is_err();
                if tx.send(r).is_err() || err {
                    failed = true;
                    break;
                }
            }
            if stop.load(Ordering::Relaxed) {
                failed = true;
            }
        }
        // Let the batches still on the pool finish before the epoch is declared over.
        while inflight > 0 && rrx.recv().is_ok() {
            inflight -= 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::loader::test_support::{opts, write_cell_split, write_split};
    use crate::shard::Compression;

    #[test]
    fn reads_every_codec_and_row() {
        let dir = crate::scratch::ScratchDir::new();
        // The last: uncompressed, each image and depth cell a zstd frame (the per-cell layout).
        for (ci, c) in [
            Compression::None,
            Compression::Lz4,
            Compression::Zstd,
            Compression::None,
        ]
        .into_iter()
        .enumerate()
        {
            let d = dir.path().join(format!("s{ci}"));
            if ci == 3 {
                write_cell_split(&d, 23, 10, 4);
            } else {
                write_split(&d, 23, 10, 4, c, true);
            }
            let l = Loader::new(
                &[SourceSpec {
                    path: d.clone(),
                    depth_from: None,
                    weight: 1.0,
                }],
                LoaderOptions {
                    drop_last: false,
                    shuffle: false,
                    ..opts()
                },
            )
            .unwrap();
            assert_eq!(l.num_batches(), 8);
            let mut it = l.iter(0, 0).unwrap();
            let mut seen = 0;
            while let Some(b) = it.next_blocking() {
                let b = b.unwrap();
                for (k, &row) in b.rows.iter().enumerate() {
                    let i = row as usize;
                    assert_eq!(b.keys[k], format!("d {i:010} l"));
                    let img = &b.image[k * 3 * 48..(k + 1) * 3 * 48];
                    assert!(img.iter().all(|v| *v == (i % 256) as f32 / 255.0));
                    let dep = &b.depth[k * 48..(k + 1) * 48];
                    let want = if i % 5 == 4 { 0.0 } else { (i + 1) as f32 / 256.0 };
                    assert!(dep.iter().all(|v| *v == want), "{c:?} row {i}");
                    seen += 1;
                }
            }
            assert_eq!(seen, 23);
        }
    }
}
