//! Which augmentations run and with which ranges: the configuration, its named presets, and
//! its JSON form (the one the Python side and the config hash use).

use serde::{Deserialize, Serialize};

use crate::error::{CoreError, Result};

/// Which augmentations run and with which ranges. Ranges are `[lo, hi]`, drawn uniformly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AugmentConfig {
    /// Probability of a horizontal flip.
    pub hflip_p: f64,
    /// Probability that the photometric block (gamma, brightness, gain, saturation) is applied.
    pub color_p: f64,
    pub gamma: [f64; 2],
    pub brightness: [f64; 2],
    /// Per-channel colour gain, one independent draw per channel.
    pub gain: [f64; 2],
    /// Saturation factor (1 = unchanged, 0 = grey).
    pub saturation: [f64; 2],
    /// Probability of a random crop-rescale.
    pub crop_p: f64,
    /// Side scale of the crop box relative to the frame, `0 < lo ≤ hi ≤ 1`.
    pub crop_scale: [f64; 2],
    /// Probability of a rotation.
    pub rotate_p: f64,
    /// Largest rotation in degrees; the angle is uniform in `[-rotate_deg, rotate_deg]`.
    pub rotate_deg: f64,
    /// What a crop-rescale does to the depth target (see [`CropDepth`]).
    #[serde(default)]
    pub crop_depth: CropDepth,
    /// RandAugment: photometric operations drawn per sample (0 = off).
    #[serde(default)]
    pub randaugment_n: u32,
    /// RandAugment magnitude on the 0–30 scale ([`super::randaugment`]).
    #[serde(default)]
    pub randaugment_m: f64,
    /// CutMix between the pseudo-labelled samples of a batch: the probability that one receives
    /// a box of another's image and label (0 = off; applied by the loader per batch, after
    /// every sample's own augmentation, see docs/loader.md).
    #[serde(default)]
    pub cutmix_p: f64,
    /// Area of a CutMix box as a fraction of the image, `0 < lo ≤ hi ≤ 1`, drawn uniformly.
    #[serde(default = "default_cutmix_area")]
    pub cutmix_area: [f64; 2],
}

/// The CutMix box area range of every preset (and of JSON that predates the key).
pub const DEFAULT_CUTMIX_AREA: [f64; 2] = [0.02, 0.4];

fn default_cutmix_area() -> [f64; 2] {
    DEFAULT_CUTMIX_AREA
}

/// The depth target under a crop-rescale. A crop box of side scale `s` stretched to the output
/// size magnifies the scene by `1/s` (the apparent focal length grows by `1/s`), so an object
/// of depth `Z` looks as large as one at `s·Z` did before.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CropDepth {
    /// Depth values are moved unchanged: the target disagrees with the image geometry by the
    /// factor `s` (the behaviour before this option existed, kept by the older presets).
    #[default]
    Keep,
    /// Depth values are multiplied by the crop's side scale (the geometric mean of the box's
    /// height and width ratios), so depth × apparent size is what it was before the crop.
    Scale,
}

impl AugmentConfig {
    /// No augmentation at all (evaluation, pseudo-labelling, the plain teacher).
    pub fn none() -> Self {
        Self {
            hflip_p: 0.0,
            color_p: 0.0,
            gamma: [1.0, 1.0],
            brightness: [1.0, 1.0],
            gain: [1.0, 1.0],
            saturation: [1.0, 1.0],
            crop_p: 0.0,
            crop_scale: [1.0, 1.0],
            rotate_p: 0.0,
            rotate_deg: 0.0,
            crop_depth: CropDepth::Keep,
            randaugment_n: 0,
            randaugment_m: 0.0,
            cutmix_p: 0.0,
            cutmix_area: DEFAULT_CUTMIX_AREA,
        }
    }

    /// SPEC §1.6 default (BTS KITTI): h-flip p 0.5; with p 0.5 gamma, brightness and per-channel
    /// gain each U(0.9, 1.1), clip [0, 1]; rotation U(−1°, 1°) on every sample.
    pub fn default_preset() -> Self {
        Self {
            hflip_p: 0.5,
            color_p: 0.5,
            gamma: [0.9, 1.1],
            brightness: [0.9, 1.1],
            gain: [0.9, 1.1],
            rotate_p: 1.0,
            rotate_deg: 1.0,
            ..Self::none()
        }
    }

    /// Stronger input noise for noisy students [decision]: the default plus crop-rescale with
    /// scale U(0.8, 1) on half the samples, brightness, gain and saturation U(0.8, 1.2), and
    /// rotation U(−2.5°, 2.5°).
    pub fn student() -> Self {
        Self {
            brightness: [0.8, 1.2],
            gain: [0.8, 1.2],
            saturation: [0.8, 1.2],
            crop_p: 0.5,
            crop_scale: [0.8, 1.0],
            rotate_deg: 2.5,
            ..Self::default_preset()
        }
    }

    /// The strongest input noise [decision]: `student` (saturation, crop-and-stretch,
    /// rotation) with the depth target scaled under the crop, so metric depth stays consistent
    /// with the stretched image, plus photometric RandAugment N = 2, M = 27 (Noisy Student's B7
    /// values; M on the 0–30 scale of [`super::randaugment`]).
    pub fn student_strong() -> Self {
        Self {
            crop_depth: CropDepth::Scale,
            randaugment_n: 2,
            randaugment_m: 27.0,
            ..Self::student()
        }
    }

    /// Monodepth's stereo-pair augmentation (Godard et al. 2017, its training code): flip p 0.5
    /// (a flip-swap in the loader's pair mode), and with p 0.5 gamma U(0.8, 1.2), brightness
    /// U(0.5, 2.0) and per-channel gain U(0.8, 1.2), clip [0, 1]; no saturation, crop or
    /// rotation (either would break the pair's epipolar geometry unless shared). The colour
    /// block's order (x^gamma · brightness · gain, then clip) is Monodepth's.
    pub fn monodepth() -> Self {
        Self {
            hflip_p: 0.5,
            color_p: 0.5,
            gamma: [0.8, 1.2],
            brightness: [0.5, 2.0],
            gain: [0.8, 1.2],
            ..Self::none()
        }
    }

    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "none" => Some(Self::none()),
            "default" => Some(Self::default_preset()),
            "student" => Some(Self::student()),
            "student-strong" => Some(Self::student_strong()),
            "monodepth" => Some(Self::monodepth()),
            _ => None,
        }
    }

    pub const PRESETS: [&'static str; 5] = ["none", "default", "student", "student-strong", "monodepth"];

    /// What the loader's pair mode allows: the photometric block (one draw for both views) and
    /// the flip (a flip-swap), not a crop or a rotation, which would have to move both views
    /// identically to keep the rows epipolar (kept out rather than half supported).
    pub fn validate_pairs(&self) -> Result<()> {
        for (n, p) in [("crop_p", self.crop_p), ("rotate_p", self.rotate_p)] {
            if p > 0.0 {
                return Err(CoreError::Invalid(format!(
                    "augmentation config: {n} = {p}, but stereo pairs (pairs = true) allow only the \
                     photometric block and the horizontal flip (a flip-swap); set {n} = 0 or use the \
                     \"monodepth\" preset"
                )));
            }
        }
        Ok(())
    }

    /// Parse a JSON object. An optional `"preset"` key names the base configuration (default
    /// `"none"`); the other keys override it. Unknown keys are errors.
    pub fn from_json(s: &str) -> Result<Self> {
        let bad = |m: String| CoreError::Invalid(format!("augmentation config: {m}"));
        let mut v: serde_json::Value = serde_json::from_str(s).map_err(|e| bad(e.to_string()))?;
        let obj = v.as_object_mut().ok_or_else(|| bad("must be an object".into()))?;
        let base = match obj.remove("preset") {
            None => Self::none(),
            Some(serde_json::Value::String(p)) => Self::preset(&p).ok_or_else(|| {
                bad(format!(
                    "unknown preset {p:?} (expected one of {:?})",
                    Self::PRESETS
                ))
            })?,
            Some(other) => return Err(bad(format!("preset must be a string, got {other}"))),
        };
        let base = serde_json::to_value(&base).expect("config serialises");
        let mut merged = base.clone();
        let m = merged.as_object_mut().expect("config is an object");
        for (k, val) in obj.iter() {
            if !m.contains_key(k) {
                return Err(bad(format!(
                    "unknown key {k:?} (expected one of {:?})",
                    m.keys().collect::<Vec<_>>()
                )));
            }
            // Each value on its own first, so that a type error names its key.
            let mut one = base.clone();
            one.as_object_mut()
                .expect("config is an object")
                .insert(k.clone(), val.clone());
            serde_json::from_value::<Self>(one).map_err(|e| bad(format!("{k}: {e}")))?;
            m.insert(k.clone(), val.clone());
        }
        let cfg: Self = serde_json::from_value(merged).map_err(|e| bad(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The most RandAugment operations per sample.
    pub const MAX_RANDAUGMENT_N: u32 = 16;

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("config serialises")
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(CoreError::Invalid(format!("augmentation config: {m}")));
        for (n, p) in [
            ("hflip_p", self.hflip_p),
            ("color_p", self.color_p),
            ("crop_p", self.crop_p),
            ("rotate_p", self.rotate_p),
            ("cutmix_p", self.cutmix_p),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return bad(format!("{n} = {p} must be in [0, 1]"));
            }
        }
        for (n, [lo, hi], min) in [
            ("gamma", self.gamma, f64::MIN_POSITIVE),
            ("brightness", self.brightness, 0.0),
            ("gain", self.gain, 0.0),
            ("saturation", self.saturation, 0.0),
        ] {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi && lo >= min) {
                return bad(format!(
                    "{n} = [{lo}, {hi}] must be finite, ordered and non-negative (gamma positive)"
                ));
            }
        }
        let [lo, hi] = self.crop_scale;
        if !(lo > 0.0 && lo <= hi && hi <= 1.0) {
            return bad(format!(
                "crop_scale = [{lo}, {hi}] must satisfy 0 < lo <= hi <= 1"
            ));
        }
        let [lo, hi] = self.cutmix_area;
        if !(lo > 0.0 && lo <= hi && hi <= 1.0) {
            return bad(format!(
                "cutmix_area = [{lo}, {hi}] must satisfy 0 < lo <= hi <= 1"
            ));
        }
        if !(0.0..=45.0).contains(&self.rotate_deg) {
            return bad(format!("rotate_deg = {} must be in [0, 45]", self.rotate_deg));
        }
        if self.randaugment_n > Self::MAX_RANDAUGMENT_N {
            return bad(format!(
                "randaugment_n = {} must be in [0, {}]",
                self.randaugment_n,
                Self::MAX_RANDAUGMENT_N
            ));
        }
        if !(0.0..=30.0).contains(&self.randaugment_m) {
            return bad(format!(
                "randaugment_m = {} must be in [0, 30]",
                self.randaugment_m
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_presets_and_overrides() {
        let c = AugmentConfig::from_json(r#"{"preset": "default", "rotate_deg": 0.0}"#).unwrap();
        assert_eq!(c.hflip_p, 0.5);
        assert_eq!(c.rotate_deg, 0.0);
        assert!(AugmentConfig::from_json(r#"{"hflip": 0.5}"#).is_err());
        assert!(AugmentConfig::from_json(r#"{"hflip_p": 1.5}"#).is_err());
        assert!(AugmentConfig::from_json(r#"{"preset": "wild"}"#).is_err());
        let s = AugmentConfig::student();
        assert_eq!(AugmentConfig::from_json(&s.to_json()).unwrap(), s);
        let s = AugmentConfig::student_strong();
        assert_eq!(AugmentConfig::from_json(&s.to_json()).unwrap(), s);
        for name in AugmentConfig::PRESETS {
            AugmentConfig::preset(name).unwrap().validate().unwrap();
        }
    }

    #[test]
    fn monodepth_preset_and_pair_mode() {
        let m = AugmentConfig::preset("monodepth").unwrap();
        assert_eq!((m.hflip_p, m.color_p), (0.5, 0.5));
        assert_eq!(
            (m.gamma, m.brightness, m.gain),
            ([0.8, 1.2], [0.5, 2.0], [0.8, 1.2])
        );
        assert_eq!(
            (m.saturation, m.crop_p, m.rotate_p, m.randaugment_n),
            ([1.0, 1.0], 0.0, 0.0, 0)
        );
        m.validate_pairs().unwrap();
        AugmentConfig::none().validate_pairs().unwrap();
        for (c, key) in [
            (AugmentConfig::student(), "crop_p"),
            (AugmentConfig::default_preset(), "rotate_p"),
        ] {
            let e = c.validate_pairs().unwrap_err().to_string();
            assert!(e.contains(key) && e.contains("stereo pairs"), "{e}");
        }
    }

    #[test]
    fn new_keys_default_off_and_validate() {
        // The keys added with the stronger noise are off in the older presets and parse from
        // JSON that predates them.
        for c in [
            AugmentConfig::none(),
            AugmentConfig::default_preset(),
            AugmentConfig::student(),
        ] {
            assert_eq!(
                (c.crop_depth, c.randaugment_n, c.randaugment_m),
                (CropDepth::Keep, 0, 0.0)
            );
        }
        let c = AugmentConfig::from_json(
            r#"{"preset": "student", "crop_depth": "scale", "randaugment_n": 2, "randaugment_m": 9}"#,
        )
        .unwrap();
        assert_eq!(
            (c.crop_depth, c.randaugment_n, c.randaugment_m),
            (CropDepth::Scale, 2, 9.0)
        );
        let e = AugmentConfig::from_json(r#"{"crop_depth": "stretch"}"#).unwrap_err();
        assert!(e.to_string().contains("crop_depth: unknown variant"), "{e}");
        let e = AugmentConfig::from_json(r#"{"randaugment_n": 1.5}"#).unwrap_err();
        assert!(e.to_string().contains("randaugment_n: "), "{e}");
        assert!(AugmentConfig::from_json(r#"{"randaugment_m": 31}"#).is_err());
        assert!(AugmentConfig::from_json(r#"{"randaugment_n": 17}"#).is_err());
        assert!(AugmentConfig::from_json(r#"{"randaugment_n": -1}"#).is_err());
        let old: AugmentConfig = serde_json::from_str(
            r#"{"hflip_p":0.5,"color_p":0.5,"gamma":[0.9,1.1],"brightness":[0.9,1.1],"gain":[0.9,1.1],
                "saturation":[1.0,1.0],"crop_p":0.0,"crop_scale":[1.0,1.0],"rotate_p":1.0,"rotate_deg":1.0}"#,
        )
        .unwrap();
        assert_eq!(old, AugmentConfig::default_preset());
    }

    #[test]
    fn cutmix_keys_default_off_and_validate() {
        // Off in every preset, with the documented area range, and absent from older JSON.
        for name in AugmentConfig::PRESETS {
            let c = AugmentConfig::preset(name).unwrap();
            assert_eq!((c.cutmix_p, c.cutmix_area), (0.0, [0.02, 0.4]), "{name}");
        }
        let old: AugmentConfig = serde_json::from_str(
            r#"{"hflip_p":0.5,"color_p":0.5,"gamma":[0.9,1.1],"brightness":[0.8,1.2],"gain":[0.8,1.2],
                "saturation":[0.8,1.2],"crop_p":0.5,"crop_scale":[0.8,1.0],"rotate_p":1.0,"rotate_deg":2.5}"#,
        )
        .unwrap();
        assert_eq!(old, AugmentConfig::student());
        let c =
            AugmentConfig::from_json(r#"{"preset": "student", "cutmix_p": 0.5, "cutmix_area": [0.1, 0.3]}"#)
                .unwrap();
        assert_eq!((c.cutmix_p, c.cutmix_area), (0.5, [0.1, 0.3]));
        assert_eq!(AugmentConfig::from_json(&c.to_json()).unwrap(), c);
        // CutMix moves no geometry of a view, so pair mode allows it.
        AugmentConfig {
            cutmix_p: 1.0,
            ..AugmentConfig::monodepth()
        }
        .validate_pairs()
        .unwrap();
        for (bad, key) in [
            (r#"{"cutmix_p": 1.5}"#, "cutmix_p"),
            (r#"{"cutmix_p": -0.1}"#, "cutmix_p"),
            (r#"{"cutmix_area": [0.0, 0.4]}"#, "cutmix_area"),
            (r#"{"cutmix_area": [0.5, 0.4]}"#, "cutmix_area"),
            (r#"{"cutmix_area": [0.1, 1.5]}"#, "cutmix_area"),
            (r#"{"cutmix_area": 0.3}"#, "cutmix_area: "),
            (r#"{"cutmix_p": true}"#, "cutmix_p: "),
        ] {
            let e = AugmentConfig::from_json(bad).unwrap_err().to_string();
            assert!(e.contains(key), "{bad}: {e}");
        }
        AugmentConfig::from_json(r#"{"cutmix_area": [1.0, 1.0]}"#).unwrap();
    }
}
