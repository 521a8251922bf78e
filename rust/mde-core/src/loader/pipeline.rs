//! The loader: options, the producer thread that keeps batches in flight on the loader's pool,
//! and the decoding of one batch (read, augment, normalise every sample into its slot).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use crossbeam_channel::{Sender, bounded};
use rayon::prelude::*;

use super::buffer_pool::BufferPool;
use super::cache::Runtime;
use super::dataset::{Dataset, SourceSpec};
use super::epoch_iter::EpochIter;
use super::read::{RowDepth, SCRATCH};
use super::sampler::{self, Draw};
use crate::augment::{
    AugmentConfig, AugmentParams, Normalize, augment_depth_confidence_with, augment_depth_metres_with,
    augment_image_with,
};
use crate::error::{CoreError, Result};
use crate::parallel::ProcessPool;
use crate::rng::sample_rng;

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
    pub keys: Vec<String>,
    pub rows: Vec<i64>,
    pub seed_index: Vec<i64>,
    pub source: Vec<i32>,
}

struct Shared {
    ds: Dataset,
    opts: LoaderOptions,
    out: (usize, usize),
    /// Samples each source contributes per epoch.
    counts: Vec<u64>,
    buffers: Arc<BufferPool>,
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
        let counts = sampler::epoch_counts(&ds, &opts)?;
        let pool = ProcessPool::new("mde-loader", opts.threads);
        Ok(Self {
            pool,
            shared: Arc::new(Shared {
                ds,
                // Image, depth (and confidence) buffers of every batch that can be in flight at once.
                buffers: Arc::new(BufferPool::new(
                    (2 + opts.confidence as usize) * (opts.prefetch + opts.threads + 4),
                )),
                opts,
                out,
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
        if let Some(c) = b.confidence {
            self.shared.buffers.give(c);
        }
    }
    pub fn options(&self) -> &LoaderOptions {
        &self.shared.opts
    }
    /// Output (height, width).
    pub fn output_size(&self) -> (usize, usize) {
        self.shared.out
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
        sampler::global_order(&sh.ds, &sh.counts, &sh.opts, epoch)
    }

    /// This rank's draws for an epoch: `order[rank::world_size]`, truncated to `num_samples`.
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

    fn make_batch(&self, rt: &Runtime, epoch: u64, number: usize, draws: &[Draw]) -> Result<Batch> {
        let (oh, ow) = self.out;
        let plane = oh * ow;
        let n = draws.len();
        let mut image = self.buffers.take(n * 3 * plane);
        let mut depth = self.buffers.take(n * plane);
        let mut confidence = self.opts.confidence.then(|| self.buffers.take(n * plane));
        match confidence.as_mut() {
            None => image
                .par_chunks_mut(3 * plane)
                .zip(depth.par_chunks_mut(plane))
                .zip(draws.par_iter())
                .try_for_each(|((img, dep), d)| self.load_sample(rt, epoch, *d, img, dep, None))?,
            Some(conf) => image
                .par_chunks_mut(3 * plane)
                .zip(depth.par_chunks_mut(plane))
                .zip(conf.par_chunks_mut(plane))
                .zip(draws.par_iter())
                .try_for_each(|(((img, dep), c), d)| self.load_sample(rt, epoch, *d, img, dep, Some(c)))?,
        }
        Ok(Batch {
            number,
            len: n,
            height: oh,
            width: ow,
            image,
            depth,
            confidence,
            keys: draws.iter().map(|d| self.ds.key(d.row).to_string()).collect(),
            rows: draws.iter().map(|d| d.row as i64).collect(),
            seed_index: draws.iter().map(|d| d.seed_index as i64).collect(),
            source: draws.iter().map(|d| self.ds.source_of(d.row) as i32).collect(),
        })
    }

    fn load_sample(
        &self,
        rt: &Runtime,
        epoch: u64,
        d: Draw,
        img: &mut [f32],
        dep: &mut [f32],
        conf: Option<&mut [f32]>,
    ) -> Result<()> {
        let (h, w) = self.ds.size(d.row);
        let (oh, ow) = self.out;
        let p = AugmentParams::draw(
            &self.opts.augment,
            &mut sample_rng(self.opts.seed, epoch, d.seed_index),
            h,
            w,
        );
        let ctx = |e: CoreError| match e {
            CoreError::Invalid(m) => CoreError::Invalid(format!("{}: {m}", self.ds.key(d.row))),
            other => other,
        };
        // No rayon call happens while the scratch is borrowed, so a worker never re-enters here.
        SCRATCH.with_borrow_mut(|s| {
            let row_depth = self.ds.read_row(rt, d.row, s, conf.is_some())?;
            augment_image_with(
                &s.image,
                h,
                w,
                oh,
                ow,
                &p,
                self.opts.normalize.as_ref(),
                img,
                &mut s.geo,
            )
            .map_err(ctx)?;
            match (row_depth, conf) {
                (RowDepth::Packed, Some(c)) => {
                    augment_depth_confidence_with(&s.packed, h, w, oh, ow, &p, dep, c, &mut s.pgeo)
                        .map_err(ctx)?;
                }
                (RowDepth::Packed, None) => unreachable!("packed depth is read only with confidence"),
                (RowDepth::Depth, c) => {
                    augment_depth_metres_with(&s.depth, h, w, oh, ow, &p, dep, &mut s.dgeo).map_err(ctx)?;
                    if let Some(c) = c {
                        c.fill(1.0); // GT is trusted on every pixel
                    }
                }
                (RowDepth::None, c) => {
                    dep.fill(0.0); // no ground truth: all invalid (the buffer may be a reused one)
                    if let Some(c) = c {
                        c.fill(0.0);
                    }
                }
            }
            Ok(())
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::loader::test_support::{opts, write_split};
    use crate::shard::Compression;

    #[test]
    fn reads_every_codec_and_row() {
        let dir = tempfile::tempdir().unwrap();
        for (ci, c) in [Compression::None, Compression::Lz4, Compression::Zstd]
            .into_iter()
            .enumerate()
        {
            let d = dir.path().join(format!("s{ci}"));
            write_split(&d, 23, 10, 4, c, true);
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
