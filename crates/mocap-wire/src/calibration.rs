//! The per-sensor calibration file of raw-mode (v3) units, and what a [`RawImu`]'s counts mean in SI
//! units once calibrated. The bridge reads the file (`sou-bridge --calibration FILE.json`, reloaded by
//! the control command `calibration reload`); `mocap-process magcal` writes it and `mocap-process
//! fuse` applies it to a recorded session, so all three share this one parser and this one
//! conversion.
//!
//! ```json
//! {"format": 1, "sensors": {"N3_0": {"mag_hard_iron_ut": [12.0, -3.5, 40.1],
//!                                    "mag_soft_iron": [[1.02, 0.01, 0.0], [0.01, 0.97, 0.0], [0.0, 0.0, 1.01]],
//!                                    "gyro_bias_dps": [0.4, -0.2, 0.1]}}}
//! ```
//!
//! Every field of a sensor is optional; a sensor without an entry is used uncalibrated. Vectors are in
//! the MPU-9250's own axes (the magnetometer already rotated into them, as the v3 frame carries it).
//! Unknown fields are refused, so a misspelt key is an error and not a silently ignored calibration.
//! The layout is documented in docs/wire.md §6.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::frame::ranges;
use crate::sample::RawImu;

/// The only `format` this parser reads.
pub const CALIBRATION_FORMAT: u32 = 1;

/// Standard gravity, m/s² per g: the accelerometer's counts are in g.
pub const G: f64 = 9.80665;

/// One sensor's calibration, keyed by its node id (`N3_0`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorCalibration {
    /// Gyro bias start value, °/s (VQF then estimates it on its own).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gyro_bias_dps: Option<[f64; 3]>,
    /// Its uncertainty, °/s (default: VQF's own start value).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gyro_bias_sigma_dps: Option<f64>,
    /// Accelerometer: `a = scale ∘ (a_raw − offset)`, in g.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub acc_offset_g: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub acc_scale: Option<[f64; 3]>,
    /// Magnetometer: `m = soft_iron · (m_raw − hard_iron)`, µT, MPU axes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mag_hard_iron_ut: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mag_soft_iron: Option<[[f64; 3]; 3]>,
}

/// The calibration file: `{"format": 1, "sensors": {"N3_0": {…}, …}}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    pub format: u32,
    #[serde(default)]
    pub sensors: BTreeMap<String, SensorCalibration>,
}

impl Default for Calibration {
    fn default() -> Self {
        Calibration { format: CALIBRATION_FORMAT, sensors: BTreeMap::new() }
    }
}

/// Why a calibration file was refused. The caller adds the file's name.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    /// Not JSON of this layout (serde's message names the line, column and field).
    #[error("{0}")]
    Json(String),
    #[error("format {0} (this reader knows format {CALIBRATION_FORMAT})")]
    Format(u32),
    #[error("sensors: {0}")]
    Node(String),
    /// A field with a value outside what a real sensor can need.
    #[error("sensors.{node}.{field} {why}")]
    Value { node: String, field: &'static str, why: &'static str },
}

impl Calibration {
    /// Parses and checks a calibration file's text.
    pub fn parse(text: &str) -> Result<Calibration, CalibrationError> {
        let c: Calibration = serde_json::from_str(text).map_err(|e| CalibrationError::Json(e.to_string()))?;
        c.validate()?;
        Ok(c)
    }

    /// The checks [`parse`](Self::parse) makes: the format, node ids, and every value finite and
    /// within a plausible range (the soft-iron matrix invertible).
    pub fn validate(&self) -> Result<(), CalibrationError> {
        if self.format != CALIBRATION_FORMAT {
            return Err(CalibrationError::Format(self.format));
        }
        for (node, s) in &self.sensors {
            crate::keys::check_chunk("node", node).map_err(CalibrationError::Node)?;
            let bad = |field, why| Err(CalibrationError::Value { node: node.clone(), field, why });
            let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
            if s.gyro_bias_dps.is_some_and(|v| !finite(&v) || v.iter().any(|x| x.abs() > 250.0)) {
                return bad("gyro_bias_dps", "must be finite and within ±250 °/s");
            }
            if s.gyro_bias_sigma_dps.is_some_and(|x| !x.is_finite() || x <= 0.0) {
                return bad("gyro_bias_sigma_dps", "must be a positive number");
            }
            if s.acc_offset_g.is_some_and(|v| !finite(&v) || v.iter().any(|x| x.abs() > 2.0)) {
                return bad("acc_offset_g", "must be finite and within ±2 g");
            }
            if s.acc_scale.is_some_and(|v| !finite(&v) || v.iter().any(|x| !(0.5..=2.0).contains(x))) {
                return bad("acc_scale", "must be within 0.5–2");
            }
            if s.mag_hard_iron_ut.is_some_and(|v| !finite(&v) || v.iter().any(|x| x.abs() > 5000.0)) {
                return bad("mag_hard_iron_ut", "must be finite and within ±5000 µT");
            }
            if let Some(m) = s.mag_soft_iron {
                let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
                    + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
                if !m.iter().flatten().all(|x| x.is_finite()) || det.abs() < 1e-6 {
                    return bad("mag_soft_iron", "must be a finite, invertible 3×3 matrix");
                }
            }
        }
        Ok(())
    }

    /// The file's text: pretty JSON, one trailing newline, sensors in id order.
    pub fn to_json(&self) -> String {
        let mut s = serde_json::to_string_pretty(self).expect("a calibration always serialises");
        s.push('\n');
        s
    }
}

/// One sensor's sample in SI units: gyro rad/s, accelerometer m/s², magnetometer µT, MPU axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuSi {
    pub gyr: [f64; 3],
    pub acc: [f64; 3],
    pub mag: [f64; 3],
}

/// The magnetometer's counts in µT, uncalibrated (what `magcal` fits).
pub fn mag_ut(imu: &RawImu) -> [f64; 3] {
    imu.mag.map(|c| c as f64 * ranges::MAG_UT_PER_COUNT)
}

/// A sensor's counts in SI units for the frame's `ranges` byte, calibrated with `cal` if given.
pub fn to_si(imu: &RawImu, ranges: u8, cal: Option<&SensorCalibration>) -> ImuSi {
    let dps = ranges::gyro_dps_per_count(ranges);
    let gpc = ranges::accel_g_per_count(ranges);
    let gyr = imu.gyr.map(|c| (c as f64 * dps).to_radians());
    let mut acc_g = imu.acc.map(|c| c as f64 * gpc);
    let mut mag = mag_ut(imu);
    if let Some(c) = cal {
        if let Some(o) = c.acc_offset_g {
            for i in 0..3 {
                acc_g[i] -= o[i];
            }
        }
        if let Some(s) = c.acc_scale {
            for i in 0..3 {
                acc_g[i] *= s[i];
            }
        }
        if let Some(h) = c.mag_hard_iron_ut {
            for i in 0..3 {
                mag[i] -= h[i];
            }
        }
        if let Some(m) = c.mag_soft_iron {
            let v = mag;
            for (i, row) in m.iter().enumerate() {
                mag[i] = row[0] * v[0] + row[1] * v[1] + row[2] * v[2];
            }
        }
    }
    ImuSi { gyr, acc: acc_g.map(|a| a * G), mag }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_become_si_units_and_the_calibration_applies_in_order() {
        let c = Calibration::parse(
            r#"{"format": 1, "sensors": {"N3_0": {"acc_offset_g": [0.1, 0, 0], "acc_scale": [1, 1, 1.5],
            "mag_hard_iron_ut": [10, 0, 0], "mag_soft_iron": [[2,0,0],[0,1,0],[0,0,1]], "gyro_bias_dps": [1, 0, 0]}}}"#,
        )
        .unwrap();
        let imu = RawImu::from_counts([2048, 0, 2048, 164, 0, 0, 100, 0, 0]);
        let si = to_si(&imu, ranges::FULL, c.sensors.get("N3_0"));
        assert!((si.acc[0] - 0.9 * G).abs() < 1e-9 && (si.acc[2] - 1.5 * G).abs() < 1e-9, "{si:?}");
        assert!((si.mag[0] - 2.0 * (15.0 - 10.0)).abs() < 1e-9, "{si:?}");
        assert!((si.gyr[0] - 10f64.to_radians()).abs() < 1e-9, "{si:?}");
        // ±250 dps / ±2 g: 131 LSB per °/s, 16384 LSB per g.
        let si = to_si(&RawImu::from_counts([16384, 0, 0, 131, 0, 0, 0, 0, 0]), 0x00, None);
        assert!((si.acc[0] - G).abs() < 1e-12 && (si.gyr[0] - 1f64.to_radians()).abs() < 1e-12, "{si:?}");
    }

    #[test]
    fn files_round_trip_and_bad_ones_name_the_field() {
        let mut c = Calibration::default();
        c.sensors.insert(
            "N3_1".into(),
            SensorCalibration {
                mag_hard_iron_ut: Some([1.5, -2.0, 3.25]),
                mag_soft_iron: Some([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 1.0]]),
                ..Default::default()
            },
        );
        let text = c.to_json();
        assert!(!text.contains("gyro_bias_dps"), "absent fields are left out: {text}");
        assert_eq!(Calibration::parse(&text).unwrap(), c);
        for (bad, why) in [
            (r#"{"format": 2}"#, "format 2"),
            (r#"{"format": 1, "sensors": {"N3_0": {"acc_scale": [1, 1, 9]}}}"#, "sensors.N3_0.acc_scale"),
            (r#"{"format": 1, "sensors": {"N3_0": {"mag_soft_iron": [[0,0,0],[0,1,0],[0,0,1]]}}}"#, "mag_soft_iron"),
            (r#"{"format": 1, "sensors": {"N3_0": {"gain": 2}}}"#, "unknown field `gain`"),
            (r#"{"format": 1, "sensors": {"N 3": {}}}"#, "node"),
            (r#"{"format": 1, "sensors": {"N3_0": {"gyro_bias_dps": [1, 2]}}}"#, "line 1"),
            ("not json", "expected"),
        ] {
            let e = Calibration::parse(bad).unwrap_err().to_string();
            assert!(e.contains(why), "{bad}: {e}");
        }
    }
}
