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

    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "none" => Some(Self::none()),
            "default" => Some(Self::default_preset()),
            "student" => Some(Self::student()),
            _ => None,
        }
    }

    pub const PRESETS: [&'static str; 3] = ["none", "default", "student"];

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
        let mut merged = serde_json::to_value(&base).expect("config serialises");
        let m = merged.as_object_mut().expect("config is an object");
        for (k, val) in obj.iter() {
            if !m.contains_key(k) {
                return Err(bad(format!(
                    "unknown key {k:?} (expected one of {:?})",
                    m.keys().collect::<Vec<_>>()
                )));
            }
            m.insert(k.clone(), val.clone());
        }
        let cfg: Self = serde_json::from_value(merged).map_err(|e| bad(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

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
        if !(0.0..=45.0).contains(&self.rotate_deg) {
            return bad(format!("rotate_deg = {} must be in [0, 45]", self.rotate_deg));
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
    }
}
