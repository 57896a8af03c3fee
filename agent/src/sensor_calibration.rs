//! Per-board, per-sensor calibration files and their use in the live pipeline.
//!
//! One human-readable JSON file per board, `calibration/{device_id:016x}.json` in the
//! agent's directory, written by `telearm-agent calibrate` and read by `run`. Values are
//! in the agent's SI units on the MPU-9250 axes (after the AK8963 axis and ASA
//! conversion), so they do not depend on the board's configured full scales.

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::{Deserialize, Serialize};
use telearm_motion::ekf::ImuSample;

use crate::board::Reading;
use crate::pipeline::SensorCorrection;

/// Older than this, `run` asks the patient to calibrate again (sensor offsets drift with
/// age and temperature; a magnet or a repaired cable changes the hard iron).
pub const STALE_AFTER_DAYS: f64 = 90.0;

/// One sensor's calibration (gyro bias, accelerometer six faces, magnetometer ellipsoid)
/// and how it is applied: telearm-motion's, so the simulator tests apply exactly this.
pub use telearm_motion::calibration::SensorCalibration;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoardCalibration {
    /// The board's identity from its hello, hex.
    pub device_id: String,
    /// When the calibration was made, Unix seconds.
    pub created_unix_s: u64,
    pub sensors: Vec<SensorCalibration>,
}

pub fn file_for(dir: &Path, device_id: u64) -> PathBuf {
    dir.join("calibration")
        .join(format!("{device_id:016x}.json"))
}

impl BoardCalibration {
    pub fn load(dir: &Path, device_id: u64) -> anyhow::Result<Option<BoardCalibration>> {
        let path = file_for(dir, device_id);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
        };
        let cal: BoardCalibration = serde_json::from_str(&text).with_context(|| {
            format!(
                "{} is damaged: run `telearm-agent calibrate` again",
                path.display()
            )
        })?;
        Ok(Some(cal))
    }

    pub fn save(&self, dir: &Path, device_id: u64) -> anyhow::Result<PathBuf> {
        let path = file_for(dir, device_id);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent)
                .with_context(|| format!("cannot create {}", parent.display()))?;
        }
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(self)?)
            .with_context(|| format!("cannot write {}", tmp.display()))?;
        std::fs::rename(&tmp, &path)?;
        Ok(path)
    }

    pub fn age_days(&self) -> f64 {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        now.saturating_sub(self.created_unix_s) as f64 / 86_400.0
    }

    pub fn sensor(&self, index: usize) -> Option<&SensorCalibration> {
        self.sensors
            .iter()
            .find(|s| usize::from(s.sensor_index) == index)
    }
}

/// Applies a board's calibration: gyro bias removed (the filter keeps tracking what is
/// left), accelerometer offsets/scales corrected, magnetometer hard/soft iron corrected
/// and scaled back to uT.
pub struct Calibrated(pub BoardCalibration);

impl SensorCorrection for Calibrated {
    fn correct(&self, sensor_index: usize, r: &Reading) -> ImuSample {
        let raw = ImuSample {
            t_s: r.t_s,
            gyro_rad_s: r.gyro_rad_s,
            accel_m_s2: r.accel_m_s2,
            mag: r.mag_ut,
        };
        match self.0.sensor(sensor_index) {
            Some(cal) => cal.apply(&raw),
            None => raw,
        }
    }
}
