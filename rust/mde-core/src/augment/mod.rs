//! Per-sample augmentation (SPEC §1.6 input noise), deterministic given `(seed, epoch, index)`.
//!
//! The parameters of one sample are drawn from a PCG-64 generator seeded from
//! `(seed, epoch, index)` ([`crate::rng::sample_rng`]), always in the same order and always all of them, so
//! a parameter never depends on thread scheduling, world size or which other operations are
//! switched on. They are then applied in a fixed order:
//!
//! 1. **crop-rescale** (or a plain resize when the output size differs from the stored size):
//!    an integer box of side scale `s` of the frame, resized back to the output size, bilinear
//!    for the image (antialiased when it shrinks) and sparse-aware nearest for depth (bit-identical
//!    to [`crate::resize::resize_sparse`]); with `crop_depth = "scale"` the depth values are
//!    then multiplied by the crop's side scale ([`CropDepth`]), so that metric depth stays
//!    consistent with the stretched image;
//! 2. **rotation** by `angle` degrees about the output centre (counter-clockwise for a positive
//!    angle): bilinear for the image, nearest for depth; pixels whose source falls outside the
//!    frame become black / invalid (0) depth;
//! 3. **RandAugment** (optional, `randaugment_n` operations): photometric operations on the
//!    8-bit image ([`randaugment`]); then the **horizontal flip** of image and depth together;
//! 4. **photometric** (the "colour" block, all-or-nothing with probability `color_p`), on
//!    values in [0, 1]: `x ← clip(x^gamma · brightness · gain[c], 0, 1)` per channel (computed in
//!    f64 on the 256 possible inputs, then rounded to f32), then optionally
//!    `x ← clip(grey + saturation·(x − grey), 0, 1)` with `grey = 0.299 r + 0.587 g + 0.114 b` (f32);
//! 5. optional normalisation `(x − mean[c]) · (1 / std[c])` in f32 (the loader's, not the
//!    augmentation's; a multiply, not a division per value: within one ulp of the quotient).
//!
//! Geometric operations move image and depth identically and never blend depth values: every
//! output depth is a source depth or 0.
//!
//! CutMix (`cutmix_p`, `cutmix_area`) is configured here but is not a per-sample operation:
//! the loader applies it to a finished batch, between its pseudo-labelled samples
//! (`crate::loader`'s `cutmix` module), on a random stream of its own.
//!
//! Modules follow that flow: [`config`] (what runs), [`params`] (what one sample gets),
//! [`geometry`] and [`warp`] (steps 1–3; the sparse resize itself is [`crate::resize`]'s),
//! [`randaugment`] (step 3's photometric operations), [`photometric`] (steps 4–5),
//! [`pipeline`] (the entry points), and `simd_x86` (the x86 kernels of the warp and of depth's
//! rotation).

mod config;
mod geometry;
mod params;
mod photometric;
mod pipeline;
pub mod randaugment;
#[cfg(target_arch = "x86_64")]
mod simd_x86;
mod warp;

pub use config::{AugmentConfig, CropDepth, DEFAULT_CUTMIX_AREA};
pub use params::{AugmentParams, CropBox};
pub use photometric::{IMAGENET_MEAN, IMAGENET_STD, Normalize, color_lut, normalize_planar};
pub use pipeline::{
    ScaleDepth, augment_depth, augment_depth_confidence_with, augment_depth_map, augment_depth_map_with,
    augment_depth_metres_with, augment_image, augment_image_with, pack_depth_confidence,
};
pub use randaugment::{RandAugmentOp, RandOp};

#[cfg(test)]
mod testing {
    /// A smooth test image and a depth map with a third of its pixels valid, all distinct.
    pub(super) fn frame(h: usize, w: usize) -> (Vec<u8>, Vec<u16>) {
        let mut img = vec![0u8; h * w * 3];
        let mut d = vec![0u16; h * w];
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                img[i * 3] = (x * 255 / w) as u8;
                img[i * 3 + 1] = (y * 255 / h) as u8;
                img[i * 3 + 2] = ((x + y) % 256) as u8;
                if (x + 2 * y) % 3 == 0 {
                    d[i] = (1 + i) as u16;
                }
            }
        }
        (img, d)
    }
}
