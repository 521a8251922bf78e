//! Per-stage cost of the loader's augmentation on a 256×512 frame (smooth image, 20 % dense
//! depth), with fixed parameters: the warp (crop-rescale + rotation), the colour pass (with
//! saturation and normalisation), and depth with and without a crop.
//!
//!     cargo run --release -p mde-core --example augment_timing
use std::time::Instant;

use mde_core::augment::{AugmentParams, CropBox, Normalize, augment_depth_metres_with, augment_image_with};

fn best(f: &mut dyn FnMut()) -> f64 {
    (0..7)
        .map(|_| {
            let t = Instant::now();
            for _ in 0..20 {
                f();
            }
            t.elapsed().as_secs_f64() / 20.0
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let (h, w) = (256usize, 512usize);
    let img: Vec<u8> = (0..h * w * 3)
        .map(|i| ((i / 3 % w) ^ (i / 3 / w) ^ (i % 3 * 77)) as u8)
        .collect();
    let depth: Vec<u16> = (0..h * w)
        .map(|i| {
            if (i * 2654435761) % 5 == 0 {
                2000 + (i % 3000) as u16
            } else {
                0
            }
        })
        .collect();
    let crop = CropBox {
        top: 20,
        left: 40,
        height: 230,
        width: 460,
    };
    let mut p = AugmentParams::identity();
    let (mut out, mut dout) = (vec![0f32; 3 * h * w], vec![0f32; h * w]);
    let (mut geo, mut dgeo) = (Vec::new(), Vec::new());
    let n = Normalize::IMAGENET;
    let mut t = |label: &str, p: &AugmentParams, image: bool| {
        let dt = if image {
            best(&mut || augment_image_with(&img, h, w, h, w, p, Some(&n), &mut out, &mut geo).unwrap())
        } else {
            best(&mut || augment_depth_metres_with(&depth, h, w, h, w, p, &mut dout, &mut dgeo).unwrap())
        };
        println!("{label:<46} {:.3} ms", 1e3 * dt);
    };
    t("image: colour + normalise only", &p, true);
    p.color = true;
    p.saturation = 1.1;
    t("image: colour + saturation + normalise", &p, true);
    p.angle = 1.7;
    t("image: rotate + colour + saturation", &p, true);
    p.crop = Some(crop);
    t("image: crop + rotate + colour + saturation", &p, true);
    p.crop = None;
    t("depth: rotate", &p, false);
    p.crop = Some(crop);
    t("depth: crop + rotate", &p, false);
}
