//! The decoding of one batch: every sample read, augmented and normalised into its slots of
//! the batch's buffers, in parallel on the loader's pool; in pair mode both views of a pair
//! under one draw; then CutMix between the batch's pseudo-labelled samples (`cutmix`).

use rayon::prelude::*;

use super::cache::Runtime;
use super::cutmix;
use super::pipeline::{Batch, Shared};
use super::read::{RowDepth, SCRATCH};
use super::sampler::Draw;
use crate::augment::{
    AugmentParams, augment_depth_confidence_with, augment_depth_metres_with, augment_image_with,
};
use crate::error::{CoreError, Result};
use crate::rng::sample_rng;

impl Shared {
    /// The stored rows of sample `id`: the row itself, or a pair's (left, right) rows.
    pub(super) fn rows_of(&self, id: u64) -> (u64, Option<u64>) {
        match &self.pairs {
            None => (id, None),
            Some(p) => {
                let [l, r] = p.rows[id as usize];
                (l, Some(r))
            }
        }
    }

    pub(super) fn make_batch(
        &self,
        rt: &Runtime,
        epoch: u64,
        number: usize,
        draws: &[Draw],
    ) -> Result<Batch> {
        let (oh, ow) = self.out;
        let plane = oh * ow;
        let n = draws.len();
        let mut image = self.buffers.take(n * 3 * plane);
        let mut depth = self.buffers.take(n * plane);
        let mut confidence = self.opts.confidence.then(|| self.buffers.take(n * plane));
        let mut right = self
            .pairs
            .is_some()
            .then(|| (self.buffers.take(n * 3 * plane), self.buffers.take(n * plane)));
        match (confidence.as_mut(), right.as_mut()) {
            // Confidence is refused with pairs at construction, so a pair batch has none.
            (_, Some((image_r, depth_r))) => image
                .par_chunks_mut(3 * plane)
                .zip(depth.par_chunks_mut(plane))
                .zip(image_r.par_chunks_mut(3 * plane))
                .zip(depth_r.par_chunks_mut(plane))
                .zip(draws.par_iter())
                .try_for_each(|((((il, dl), ir), dr), d)| {
                    self.load_pair(rt, epoch, *d, (il, dl), (ir, dr))
                })?,
            (None, None) => image
                .par_chunks_mut(3 * plane)
                .zip(depth.par_chunks_mut(plane))
                .zip(draws.par_iter())
                .try_for_each(|((img, dep), d)| self.load_sample(rt, epoch, *d, img, dep, None))?,
            (Some(conf), None) => image
                .par_chunks_mut(3 * plane)
                .zip(depth.par_chunks_mut(plane))
                .zip(conf.par_chunks_mut(plane))
                .zip(draws.par_iter())
                .try_for_each(|(((img, dep), c), d)| self.load_sample(rt, epoch, *d, img, dep, Some(c)))?,
        }
        let cutmix = self.cutmix_plan(epoch, draws);
        if cutmix.iter().any(|b| b[0] >= 0) {
            let size = (oh, ow);
            cutmix::apply(&cutmix, &mut image, 3, size);
            cutmix::apply(&cutmix, &mut depth, 1, size);
            if let Some(c) = confidence.as_mut() {
                cutmix::apply(&cutmix, c, 1, size);
            }
            if let Some((ir, dr)) = right.as_mut() {
                cutmix::apply(&cutmix, ir, 3, size);
                cutmix::apply(&cutmix, dr, 1, size);
            }
        }
        Ok(Batch {
            number,
            len: n,
            height: oh,
            width: ow,
            image,
            depth,
            confidence,
            image_right: right.as_mut().map(|r| std::mem::take(&mut r.0)),
            depth_right: right.map(|r| r.1),
            keys: draws
                .iter()
                .map(|d| self.ds.key(self.rows_of(d.row).0).to_string())
                .collect(),
            rows: draws.iter().map(|d| d.row as i64).collect(),
            seed_index: draws.iter().map(|d| d.seed_index as i64).collect(),
            source: draws
                .iter()
                .map(|d| self.ds.source_of(self.rows_of(d.row).0) as i32)
                .collect(),
            cutmix,
        })
    }

    /// The batch's CutMix boxes ([`cutmix::plan`]): its pseudo-labelled samples are those of a
    /// source with a `depth_from` generation.
    fn cutmix_plan(&self, epoch: u64, draws: &[Draw]) -> Vec<[i32; 5]> {
        if self.opts.augment.cutmix_p <= 0.0 {
            return vec![cutmix::NO_BOX; draws.len()];
        }
        let seeds: Vec<u64> = draws.iter().map(|d| d.seed_index).collect();
        let pseudo: Vec<bool> = draws
            .iter()
            .map(|d| {
                let s = self.ds.source_of(self.rows_of(d.row).0);
                self.ds.source_depth_from(s).is_some()
            })
            .collect();
        cutmix::plan(
            &self.opts.augment,
            self.opts.seed,
            epoch,
            &seeds,
            &pseudo,
            self.out,
        )
    }

    /// The draw of sample `d`, whose stored (left) row is `row`: a function of (seed, epoch,
    /// seed_index) and the row's stored size only.
    fn params(&self, epoch: u64, d: Draw, row: u64) -> AugmentParams {
        let (h, w) = self.ds.size(row);
        AugmentParams::draw(
            &self.opts.augment,
            &mut sample_rng(self.opts.seed, epoch, d.seed_index),
            h,
            w,
        )
    }

    /// A stereo pair under one draw: the same photometric parameters on both views and, when
    /// the flip is drawn, the flip-swap (left ← flip(right), right ← flip(left)): a plain
    /// mirror of both views would put the right camera on the left, the swap keeps a valid
    /// pair of the mirrored scene (Monodepth's training flip).
    fn load_pair(
        &self,
        rt: &Runtime,
        epoch: u64,
        d: Draw,
        left: (&mut [f32], &mut [f32]),
        right: (&mut [f32], &mut [f32]),
    ) -> Result<()> {
        let (l, r) = self.rows_of(d.row);
        let r = r.expect("pair mode");
        let p = self.params(epoch, d, l);
        let (from_l, from_r) = if p.flip { (r, l) } else { (l, r) };
        self.load_view(rt, from_l, &p, left.0, left.1, None)?;
        self.load_view(rt, from_r, &p, right.0, right.1, None)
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
        let p = self.params(epoch, d, d.row);
        self.load_view(rt, d.row, &p, img, dep, conf)
    }

    /// Stored row `row` through the augmentation `p` into its slots.
    fn load_view(
        &self,
        rt: &Runtime,
        row: u64,
        p: &AugmentParams,
        img: &mut [f32],
        dep: &mut [f32],
        conf: Option<&mut [f32]>,
    ) -> Result<()> {
        let (h, w) = self.ds.size(row);
        let (oh, ow) = self.out;
        let ctx = |e: CoreError| match e {
            CoreError::Invalid(m) => CoreError::Invalid(format!("{}: {m}", self.ds.key(row))),
            other => other,
        };
        // No rayon call happens while the scratch is borrowed, so a worker never re-enters here.
        SCRATCH.with_borrow_mut(|s| {
            let row_depth = self.ds.read_row(rt, row, s, conf.is_some())?;
            augment_image_with(
                &s.image,
                h,
                w,
                oh,
                ow,
                p,
                self.opts.normalize.as_ref(),
                img,
                &mut s.geo,
            )
            .map_err(ctx)?;
            match (row_depth, conf) {
                (RowDepth::Packed, Some(c)) => {
                    augment_depth_confidence_with(&s.packed, h, w, oh, ow, p, dep, c, &mut s.pgeo)
                        .map_err(ctx)?;
                }
                (RowDepth::Packed, None) => unreachable!("packed depth is read only with confidence"),
                (RowDepth::Depth, c) => {
                    augment_depth_metres_with(&s.depth, h, w, oh, ow, p, dep, &mut s.dgeo).map_err(ctx)?;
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
