//! The photometric block (SPEC §1.6 colour noise) and the loader's normalisation, on the
//! geometric result: steps 3–5 of the image pipeline.

use super::AugmentParams;

/// Per-channel normalisation applied after augmentation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Normalize {
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

/// ImageNet's per-channel mean and standard deviation of RGB in [0, 1]: the one definition
/// mde has. Python takes them from `mde._native` (`imagenet_mean`, `imagenet_std`) for the
/// predictor, the export's metadata and the numpy normalisation.
pub const IMAGENET_MEAN: [f64; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f64; 3] = [0.229, 0.224, 0.225];

impl Normalize {
    pub const IMAGENET: Self = Self {
        mean: [
            IMAGENET_MEAN[0] as f32,
            IMAGENET_MEAN[1] as f32,
            IMAGENET_MEAN[2] as f32,
        ],
        std: [
            IMAGENET_STD[0] as f32,
            IMAGENET_STD[1] as f32,
            IMAGENET_STD[2] as f32,
        ],
    };
}

/// The photometric lookup table of channel `c`: input byte → value in [0, 1].
pub fn color_lut(p: &AugmentParams, c: usize) -> [f32; 256] {
    let mut lut = [0f32; 256];
    for (v, o) in lut.iter_mut().enumerate() {
        let x = v as f64 / 255.0;
        *o = (x.powf(p.gamma) * p.brightness * p.gain[c]).clamp(0.0, 1.0) as f32;
    }
    lut
}

/// `(x − mean[c]) · (1 / std[c])` in place on a planar (3, plane) buffer.
pub fn normalize_planar(out: &mut [f32], plane: usize, n: &Normalize) {
    for (c, ch) in out.chunks_exact_mut(plane).enumerate().take(3) {
        for v in ch {
            *v = (*v - n.mean[c]) * (1.0 / n.std[c]);
        }
    }
}

/// Steps 3–5 for the image: the interleaved `oh`×`ow` geometric result `geo`, flipped if
/// `p.flip`, through the colour tables, saturation and the optional normalisation, into the
/// planar (3, oh, ow) `out`.
pub(super) fn flip_colour_into(
    geo: &[u8],
    oh: usize,
    ow: usize,
    p: &AugmentParams,
    norm: Option<&Normalize>,
    out: &mut [f32],
) {
    let plane = oh * ow;
    let saturate = p.saturation != 1.0;
    let mut luts = [color_lut(p, 0), color_lut(p, 1), color_lut(p, 2)];
    if let (Some(n), false) = (norm, saturate) {
        // Fold the normalisation into the tables: the same f32 operations, 256 times.
        for (c, lut) in luts.iter_mut().enumerate() {
            for v in lut.iter_mut() {
                *v = (*v - n.mean[c]) * (1.0 / n.std[c]);
            }
        }
    }
    let s = p.saturation as f32;
    let (m, sd) = norm.map_or(([0.0; 3], [1.0; 3]), |n| (n.mean, n.std));
    let inv = sd.map(|s| 1.0 / s);
    let normed = norm.is_some();
    let (r_out, rest) = out.split_at_mut(plane);
    let (g_out, b_out) = rest.split_at_mut(plane);
    // Per row: the colour tables (a gather, scalar) straight into the output planes, then,
    // when asked, saturation and normalisation over those planar rows (element-wise, so it
    // vectorises), with the same f32 operations in the same order as separate passes would use.
    let sat = |r: f32, g: f32, b: f32| {
        let grey = 0.299f32 * r + 0.587f32 * g + 0.114f32 * b;
        (
            (grey + s * (r - grey)).clamp(0.0, 1.0),
            (grey + s * (g - grey)).clamp(0.0, 1.0),
            (grey + s * (b - grey)).clamp(0.0, 1.0),
        )
    };
    for y in 0..oh {
        let srow = &geo[y * ow * 3..(y + 1) * ow * 3];
        let o = y * ow..(y + 1) * ow;
        let (rr, gg, bb) = (&mut r_out[o.clone()], &mut g_out[o.clone()], &mut b_out[o]);
        let dst = rr.iter_mut().zip(gg.iter_mut()).zip(bb.iter_mut());
        let lookup = |px: &[u8]| {
            (
                luts[0][px[0] as usize],
                luts[1][px[1] as usize],
                luts[2][px[2] as usize],
            )
        };
        if p.flip {
            for (((r, g), b), px) in dst.zip(srow.chunks_exact(3).rev()) {
                (*r, *g, *b) = lookup(px);
            }
        } else {
            for (((r, g), b), px) in dst.zip(srow.chunks_exact(3)) {
                (*r, *g, *b) = lookup(px);
            }
        }
        if !saturate {
            continue;
        }
        let dst = rr.iter_mut().zip(gg.iter_mut()).zip(bb.iter_mut());
        if normed {
            for ((r, g), b) in dst {
                let (x, y, z) = sat(*r, *g, *b);
                (*r, *g, *b) = ((x - m[0]) * inv[0], (y - m[1]) * inv[1], (z - m[2]) * inv[2]);
            }
        } else {
            for ((r, g), b) in dst {
                (*r, *g, *b) = sat(*r, *g, *b);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::augment_image;
    use super::super::testing::frame;
    use super::*;

    #[test]
    fn imagenet_f32_is_the_nearest_f32_of_each_decimal() {
        // The f64 constants cast to f32 equal the f32 literals the loader used before.
        assert_eq!(Normalize::IMAGENET.mean, [0.485f32, 0.456, 0.406]);
        assert_eq!(Normalize::IMAGENET.std, [0.229f32, 0.224, 0.225]);
    }

    #[test]
    fn photometric_identity_and_normalised_lut() {
        let (h, w) = (4, 5);
        let (img, _) = frame(h, w);
        let mut p = AugmentParams::identity();
        p.color = true;
        p.gamma = 1.05;
        p.brightness = 0.95;
        p.gain = [1.1, 0.9, 1.0];
        let mut a = vec![0f32; 3 * h * w];
        let mut b = vec![0f32; 3 * h * w];
        let n = Normalize::IMAGENET;
        augment_image(&img, h, w, h, w, &p, None, &mut a).unwrap();
        normalize_planar(&mut a, h * w, &n);
        augment_image(&img, h, w, h, w, &p, Some(&n), &mut b).unwrap();
        assert_eq!(
            a, b,
            "folding the normalisation into the table must not change a bit"
        );
    }
}
