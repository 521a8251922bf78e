//! The parameters applied to one sample, and their draw from the sample's generator.

use rand_pcg::Pcg64;

use super::randaugment::{self, RandAugmentOp};
use super::{AugmentConfig, CropDepth};
pub use crate::resize::CropBox;
use crate::rng::{range, unit};

/// The parameters actually applied to one sample (identity values for switched-off operations).
#[derive(Debug, Clone, PartialEq)]
pub struct AugmentParams {
    pub flip: bool,
    /// Whether the photometric block was applied; when false the values below are 1.
    pub color: bool,
    pub gamma: f64,
    pub brightness: f64,
    pub gain: [f64; 3],
    pub saturation: f64,
    /// The crop box, when a crop-rescale was drawn.
    pub crop: Option<CropBox>,
    /// The drawn side scale of the crop (1 when no crop).
    pub crop_scale: f64,
    /// Rotation in degrees (0 when no rotation).
    pub angle: f64,
    /// Factor applied to the depth values (1 unless a crop was drawn with
    /// `crop_depth = "scale"`; then the crop's side scale, see [`CropDepth::Scale`]).
    pub depth_scale: f64,
    /// The RandAugment operations, in the order they are applied (empty when off).
    pub randaugment: Vec<RandAugmentOp>,
}

impl AugmentParams {
    pub fn identity() -> Self {
        Self {
            flip: false,
            color: false,
            gamma: 1.0,
            brightness: 1.0,
            gain: [1.0; 3],
            saturation: 1.0,
            crop: None,
            crop_scale: 1.0,
            angle: 0.0,
            depth_scale: 1.0,
            randaugment: Vec::new(),
        }
    }

    /// Draw the parameters for a frame of `height`×`width` stored pixels. Always consumes the
    /// same number of draws in the same order (documented in docs/loader.md); the RandAugment
    /// draws (two per operation) come after all the others, so switching RandAugment on
    /// changes no other parameter.
    pub fn draw(cfg: &AugmentConfig, rng: &mut Pcg64, height: usize, width: usize) -> Self {
        let u_flip = unit(rng);
        let u_color = unit(rng);
        let gamma = range(rng, cfg.gamma);
        let brightness = range(rng, cfg.brightness);
        let gain = [range(rng, cfg.gain), range(rng, cfg.gain), range(rng, cfg.gain)];
        let saturation = range(rng, cfg.saturation);
        let u_crop = unit(rng);
        let scale = range(rng, cfg.crop_scale);
        let u_top = unit(rng);
        let u_left = unit(rng);
        let u_rot = unit(rng);
        let angle = range(rng, [-cfg.rotate_deg, cfg.rotate_deg]);

        let mut p = Self::identity();
        p.flip = u_flip < cfg.hflip_p;
        if u_color < cfg.color_p {
            p.color = true;
            p.gamma = gamma;
            p.brightness = brightness;
            p.gain = gain;
            p.saturation = saturation;
        }
        if u_crop < cfg.crop_p && height > 0 && width > 0 {
            let ch = ((scale * height as f64).round() as usize).clamp(1, height);
            let cw = ((scale * width as f64).round() as usize).clamp(1, width);
            let top = ((u_top * (height - ch + 1) as f64) as usize).min(height - ch);
            let left = ((u_left * (width - cw + 1) as f64) as usize).min(width - cw);
            p.crop = Some(CropBox {
                top,
                left,
                height: ch,
                width: cw,
            });
            p.crop_scale = scale;
            if cfg.crop_depth == CropDepth::Scale {
                // The box's own side ratios (rounded to whole pixels), not the drawn scale.
                p.depth_scale = ((ch * cw) as f64 / (height * width) as f64).sqrt();
            }
        }
        if u_rot < cfg.rotate_p {
            p.angle = angle;
        }
        p.randaugment = randaugment::draw(rng, cfg.randaugment_n, cfg.randaugment_m);
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::sample_rng;

    #[test]
    fn determinism_and_ranges() {
        let cfg = AugmentConfig::student();
        let a = AugmentParams::draw(&cfg, &mut sample_rng(1, 2, 3), 64, 128);
        let b = AugmentParams::draw(&cfg, &mut sample_rng(1, 2, 3), 64, 128);
        assert_eq!(a, b);
        let mut flips = 0;
        let mut crops = 0;
        for i in 0..2000 {
            let p = AugmentParams::draw(&cfg, &mut sample_rng(7, 0, i), 64, 128);
            flips += p.flip as usize;
            if p.color {
                assert!((0.9..=1.1).contains(&p.gamma));
                assert!((0.8..=1.2).contains(&p.brightness));
                assert!(p.gain.iter().all(|g| (0.8..=1.2).contains(g)));
                assert!((0.8..=1.2).contains(&p.saturation));
            } else {
                assert_eq!(
                    (p.gamma, p.brightness, p.gain, p.saturation),
                    (1.0, 1.0, [1.0; 3], 1.0)
                );
            }
            if let Some(c) = p.crop {
                crops += 1;
                assert!(c.top + c.height <= 64 && c.left + c.width <= 128);
                assert!(c.height >= 51 && c.width >= 102);
            }
            assert!(p.angle.abs() <= 2.5);
        }
        assert!((850..1150).contains(&flips), "{flips}");
        assert!((850..1150).contains(&crops), "{crops}");
        // Different epoch → different draws.
        let c = AugmentParams::draw(&cfg, &mut sample_rng(1, 3, 3), 64, 128);
        assert_ne!(a, c);
    }

    #[test]
    fn new_options_leave_the_other_draws_alone() {
        // Depth scaling and RandAugment change nothing else that is drawn.
        let base = AugmentConfig::student();
        let strong = AugmentConfig::student_strong();
        let mut scaled = 0;
        for i in 0..500 {
            let a = AugmentParams::draw(&base, &mut sample_rng(4, 1, i), 48, 160);
            let b = AugmentParams::draw(&strong, &mut sample_rng(4, 1, i), 48, 160);
            assert_eq!(a.depth_scale, 1.0);
            assert!(a.randaugment.is_empty());
            assert_eq!(b.randaugment.len(), 2);
            let stripped = AugmentParams {
                depth_scale: 1.0,
                randaugment: Vec::new(),
                ..b.clone()
            };
            assert_eq!(a, stripped);
            match b.crop {
                Some(c) => {
                    scaled += 1;
                    let want = ((c.height * c.width) as f64 / (48.0 * 160.0)).sqrt();
                    assert_eq!(b.depth_scale, want);
                    assert!((b.depth_scale - b.crop_scale).abs() < 0.02);
                }
                None => assert_eq!(b.depth_scale, 1.0),
            }
        }
        assert!(scaled > 150, "{scaled}");
    }
}
