//! What a board's sensor calibration makes of a session: the filter mode (9D with a
//! calibration, 6D without) and the `calibration_quality` sent with each session.

use telearm_motion::ekf::FilterSettings;
use telearm_motion::joints::Side;

use crate::board::Reading;
use crate::messages::Msg;
use crate::pipeline::{LivePipeline, SensorCorrection, Uncorrected};
use crate::sensor_calibration::{BoardCalibration, Calibrated, STALE_AFTER_DAYS};
use telearm_wire::{CALIBRATION_FAIR_BELOW, CALIBRATION_POOR_BELOW};

/// A session's `calibration_quality` (0..1) from the board's sensor calibration; the
/// server flags a session "fair" below [`CALIBRATION_FAIR_BELOW`] (0.8) and "poor" below
/// [`CALIBRATION_POOR_BELOW`] (0.5) (docs/server.md, ROM).
/// With a calibration of at most [`STALE_AFTER_DAYS`]: the accuracy measured on the
/// simulator (docs/joint-angles.md, within 1-2.5 deg).
pub const CALIBRATION_QUALITY_FRESH: f32 = 1.0;
/// An older calibration: offsets and the magnetometer fit drift with time and temperature.
pub const CALIBRATION_QUALITY_STALE: f32 = 0.7;
/// No calibration: the filters run 6D, each sensor with its own heading (the segment
/// calibration's raise aligns the forearm's and hand's with the upper arm's). Even with
/// ideal sensors the gyroscopes' drift leaves shoulder rotation off by 4-15 deg RMSE and
/// pronation by 3-9 in motion (pipeline.rs, re-plug test), and the gyroscope offsets
/// are learned on the way.
pub const CALIBRATION_QUALITY_NONE: f32 = 0.4;
// The server's flags (the protocol's thresholds): fresh "good", stale "fair", none "poor".
const _: () = assert!(
    CALIBRATION_QUALITY_FRESH as f64 >= CALIBRATION_FAIR_BELOW
        && CALIBRATION_QUALITY_STALE as f64 >= CALIBRATION_POOR_BELOW
        && (CALIBRATION_QUALITY_STALE as f64) < CALIBRATION_FAIR_BELOW
        && (CALIBRATION_QUALITY_NONE as f64) < CALIBRATION_POOR_BELOW
);

/// Stored sensor calibration when there is one, else nothing.
pub enum Correction {
    Calibrated(Calibrated),
    None(Uncorrected),
}

impl SensorCorrection for Correction {
    fn correct(&self, k: usize, r: &Reading) -> telearm_motion::ekf::ImuSample {
        match self {
            Correction::Calibrated(c) => c.correct(k, r),
            Correction::None(u) => u.correct(k, r),
        }
    }
}

/// The pipeline for one board, what its sessions' angles are worth, and what to tell the
/// patient about the calibration (missing or old), if anything.
pub struct BoardSetup {
    pub pipeline: LivePipeline<Correction>,
    pub quality: f32,
    pub notice: Option<Msg>,
}

/// The board's calibration decides the filter mode: with a magnetometer calibration the
/// filters use the magnetometer (9D, common heading); without one the raw field is
/// dominated by hard iron (up to +-75 uT against the Earth's ~50 uT) and would mislead
/// the heading, so the filters run 6D: the sensors share no heading; the segment
/// calibration's raise aligns the forearm's and hand's with the upper arm's, but the
/// thorax's and the gyroscopes' drift are left, and in motion several angles are off
/// (docs/joint-angles.md, 6D).
pub fn pipeline_for_board(
    dir: &std::path::Path,
    device_id: u64,
    side: Side,
) -> anyhow::Result<BoardSetup> {
    let calibration = BoardCalibration::load(dir, device_id)?;
    let (correction, use_magnetometer, quality, notice) = match calibration {
        Some(cal) => {
            let (quality, notice) = if cal.age_days() > STALE_AFTER_DAYS {
                (
                    CALIBRATION_QUALITY_STALE,
                    Some(Msg::CalibrationOld {
                        days: cal.age_days(),
                    }),
                )
            } else {
                (CALIBRATION_QUALITY_FRESH, None)
            };
            (
                Correction::Calibrated(Calibrated(cal)),
                true,
                quality,
                notice,
            )
        }
        None => (
            Correction::None(Uncorrected),
            false,
            CALIBRATION_QUALITY_NONE,
            Some(Msg::CalibrationMissing {
                device: format!("{device_id:016x}"),
            }),
        ),
    };
    // Calibrated readings have their gyro bias removed: the filter starts from the
    // calibration's bias uncertainty (FilterSettings::calibrated, docs/joint-angles.md
    // accuracy section); uncalibrated ones from the part's.
    let base = if use_magnetometer {
        FilterSettings::calibrated()
    } else {
        FilterSettings::default()
    };
    let settings = FilterSettings {
        use_magnetometer,
        ..base
    };
    Ok(BoardSetup {
        pipeline: LivePipeline::new(side, settings, correction),
        quality,
        notice,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The calibration quality a session is sent with follows the board's calibration
    /// file: none, fresh, older than STALE_AFTER_DAYS (a file written as `calibrate`
    /// writes it); and the filters run 9D only with a calibration.
    #[test]
    fn calibration_quality_follows_the_boards_calibration() {
        let dir = tempfile::tempdir().unwrap();
        let device: u64 = 0x5349_4D00_0000_0007;
        let b = pipeline_for_board(dir.path(), device, Side::Right).unwrap();
        assert_eq!(
            (b.quality, b.pipeline.uses_magnetometer()),
            (CALIBRATION_QUALITY_NONE, false)
        );
        assert!(matches!(b.notice, Some(Msg::CalibrationMissing { .. })));

        let now_s = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_secs();
        let mut cal = BoardCalibration {
            device_id: format!("{device:016x}"),
            created_unix_s: now_s - 86_400,
            sensors: crate::calibrate::calibrate_simulated(7).unwrap(),
        };
        cal.save(dir.path(), device).unwrap();
        let b = pipeline_for_board(dir.path(), device, Side::Right).unwrap();
        assert_eq!(
            (b.quality, b.pipeline.uses_magnetometer(), b.notice),
            (CALIBRATION_QUALITY_FRESH, true, None)
        );

        cal.created_unix_s = now_s - 91 * 86_400;
        cal.save(dir.path(), device).unwrap();
        let b = pipeline_for_board(dir.path(), device, Side::Right).unwrap();
        assert_eq!(b.quality, CALIBRATION_QUALITY_STALE);
        assert!(matches!(b.notice, Some(Msg::CalibrationOld { days }) if days > 90.0));
    }
}
