//! `telearm-agent angles`: offline joint angles from a four-sensor recording.
//!
//! Reads `t,segment,gx,gy,gz,ax,ay,az,mx,my,mz` (BRIEF.md; `.csv.gz` accepted), runs one
//! [`OrientationFilter`] per segment over that segment's rows, then the chain the live
//! agent runs after its filters ([`telearm_motion::segment::AnglePipeline`]: segment
//! calibration from the pose and the forward raise, the joint-heading constraint fed with
//! the filters' heading corrections, joint angles) in its offline form ([`OfflineAngles`]).
//! Writes
//! `t,shoulder_flexion,...,wrist_deviation` in degrees, one row per t at which all four
//! segments have a sample.
//!
//! Rows of the calibration part: the whole file is available, so they are computed with
//! the final calibration applied retroactively (the rows are held until the calibration
//! completes, then written; they carry no joint-heading correction, which starts with the
//! calibration as it does live); every complete t gets a row. The live pipeline outputs
//! angles only from the sample that completes the calibration.
//!
//! A recording whose first row has empty magnetometer cells runs 6D: the filters share no
//! heading, and the forward raise aligns the forearm's and hand's with the upper arm's
//! (`SegmentCalibrationConfig::shared_heading`; docs/joint-angles.md, 6D).

use std::io::{BufWriter, Write};
use std::path::Path;

use anyhow::Context;
use nalgebra::UnitQuaternion;
use telearm_motion::ekf::{FilterSettings, OrientationFilter, SharedRejection};
use telearm_motion::heading::HeadingSettings;
use telearm_motion::joints::{Joint, Side};
use telearm_motion::segment::{OfflineAngles, Segment, SegmentCalibrationConfig};

use crate::csv_input::{CsvReader, check_time_order};
use crate::fuse::read_imu_sample;

#[derive(clap::Args)]
pub struct AnglesArgs {
    /// Input recording CSV: t,segment,gx,gy,gz,ax,ay,az,mx,my,mz (leave mx,my,mz empty
    /// for a recording without magnetometer: 6D)
    #[arg(long)]
    pub input: std::path::PathBuf,
    /// Output joint-angle CSV (degrees)
    #[arg(long)]
    pub output: std::path::PathBuf,
    /// Which arm carries the sensors: right or left
    #[arg(long, default_value = "right", value_parser = parse_side)]
    pub side: Side,
}

fn parse_side(s: &str) -> Result<Side, String> {
    s.parse::<Side>().map_err(|e| e.to_string())
}

/// Input columns in the order the code reads them: the IMU sample first (the layout
/// [`read_imu_sample`] expects), then the segment.
const COLUMNS: [&str; 11] = [
    "t", "gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz", "segment",
];
const SEGMENT_COL: usize = 10;

pub fn run(args: &AnglesArgs) -> anyhow::Result<()> {
    angles_file(
        &args.input,
        &args.output,
        args.side,
        FilterSettings::default(),
        SegmentCalibrationConfig::default(),
    )
}

/// The whole `angles` command on files. On any error the partial output is removed, so
/// a file that exists is a complete result.
pub fn angles_file(
    input: &Path,
    output: &Path,
    side: Side,
    settings: FilterSettings,
    calibration: SegmentCalibrationConfig,
) -> anyhow::Result<()> {
    let mut csv = CsvReader::open(input, &COLUMNS)?;
    let out_file = std::fs::File::create(output)
        .with_context(|| format!("{}: cannot create the output file", output.display()))?;
    let result = write_angles(
        &mut csv,
        input,
        out_file,
        output,
        side,
        settings,
        calibration,
    );
    if result.is_err() {
        // Best effort: the error being reported matters more than a failed clean-up.
        let _ = std::fs::remove_file(output);
    }
    result
}

/// One time step being assembled from the rows that share its t.
struct Step {
    t_s: f64,
    /// Line of the last row read for this t (for error messages).
    line: usize,
    sensors: [Option<UnitQuaternion<f64>>; 4],
}

/// Writes the rows [`OfflineAngles`] releases.
struct AngleSink<W: Write> {
    out: W,
    output: std::path::PathBuf,
    chain: OfflineAngles,
}

impl<W: Write> AngleSink<W> {
    fn write_ready(&mut self) -> anyhow::Result<()> {
        for (t_s, pose) in self.chain.take_ready() {
            let write = |out: &mut W| -> std::io::Result<()> {
                write!(out, "{t_s}")?;
                for a in pose.angles.to_array() {
                    write!(out, ",{a:.3}")?;
                }
                writeln!(out)
            };
            write(&mut self.out)
                .with_context(|| format!("{}: write failed (disk full?)", self.output.display()))?;
        }
        Ok(())
    }

    fn step(&mut self, input: &Path, step: &Step) -> anyhow::Result<()> {
        let [Some(a), Some(b), Some(c), Some(d)] = step.sensors else {
            // Not all four segments at this t: no output row (BRIEF.md).
            return Ok(());
        };
        if let Err(e) = self.chain.push(step.t_s, &[a, b, c, d]) {
            anyhow::bail!(
                "{}:{}: calibration failed at t = {:.2} s: {e}",
                input.display(),
                step.line,
                step.t_s
            );
        }
        self.write_ready()
    }
}

/// Each filter's heading corrections so far, for the joint constraint
/// ([`OfflineAngles::set_filter_corrections`]).
fn corrections_rad(filters: &[OrientationFilter; 4]) -> [f64; 4] {
    std::array::from_fn(|k| filters[k].heading_corrections_rad())
}

fn write_angles<W: Write>(
    csv: &mut CsvReader,
    input: &Path,
    out: W,
    output: &Path,
    side: Side,
    settings: FilterSettings,
    calibration: SegmentCalibrationConfig,
) -> anyhow::Result<()> {
    let mut sink = AngleSink {
        out: BufWriter::with_capacity(1 << 16, out),
        output: output.to_path_buf(),
        chain: OfflineAngles::new(side, calibration.clone(), HeadingSettings::default()),
    };
    let mut header = String::from("t");
    for joint in Joint::ALL {
        header.push(',');
        header.push_str(joint.name());
    }
    writeln!(sink.out, "{header}")
        .with_context(|| format!("{}: write failed (disk full?)", output.display()))?;

    let mut filters: [OrientationFilter; 4] =
        Segment::ALL.map(|segment| OrientationFilter::new(settings.for_segment(segment)));
    let mut current: Option<Step> = None;
    let mut previous_t = None;
    let mut rows: u64 = 0;
    while let Some(rec) = csv.next_record()? {
        let sample = read_imu_sample(&rec, 0)?;
        check_time_order(&rec, 0, previous_t, sample.t_s)?;
        previous_t = Some(sample.t_s);
        let name = rec.text(SEGMENT_COL)?;
        let segment = Segment::from_name(name).ok_or_else(|| {
            rec.cell_error(
                SEGMENT_COL,
                format!("unknown segment '{name}': use thorax, upper_arm, forearm or hand"),
            )
        })?;
        let line = rec.line();
        if current.as_ref().is_some_and(|s| s.t_s != sample.t_s)
            && let Some(done) = current.take()
        {
            // The filters are at `done`'s samples: this row is not filtered yet.
            sink.chain.set_filter_corrections(corrections_rad(&filters));
            sink.step(input, &done)?;
            // The body-level magnetometer rule, for this step's readings, as live.
            SharedRejection::default().apply(&mut filters);
        }
        let step = current.get_or_insert(Step {
            t_s: sample.t_s,
            line,
            sensors: [None; 4],
        });
        let slot = &mut step.sensors[segment.index()];
        if slot.is_some() {
            return Err(rec
                .cell_error(
                    SEGMENT_COL,
                    format!(
                        "a second '{name}' row at t = {}: each segment has one row per t",
                        sample.t_s
                    ),
                )
                .into());
        }
        if rows == 0 && sample.mag.is_none() {
            // A recording without magnetometer columns runs 6D: the sensors share no
            // heading, and the forward raise aligns them (shared_heading). Nothing has
            // been pushed yet, so the chain starts again with that setting.
            sink.chain = OfflineAngles::new(
                side,
                SegmentCalibrationConfig {
                    shared_heading: false,
                    ..calibration.clone()
                },
                HeadingSettings::default(),
            );
        }
        *slot = Some(filters[segment.index()].update(&sample));
        step.line = line;
        rows += 1;
    }
    if rows == 0 {
        anyhow::bail!("{}:2: no data rows after the header", input.display());
    }
    if let Some(done) = current.take() {
        sink.chain.set_filter_corrections(corrections_rad(&filters));
        sink.step(input, &done)?;
    }
    if let Err(e) = sink.chain.finish() {
        anyhow::bail!("{}: calibration failed: {e}", input.display());
    }
    sink.write_ready()?;
    sink.out
        .flush()
        .with_context(|| format!("{}: write failed (disk full?)", output.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Quaternion, Rotation3, Vector3};
    use telearm_motion::joints::{ArmPose, JointAngles, forward_kinematics};

    fn ramp(t: f64, t0: f64, t1: f64) -> f64 {
        let u = ((t - t0) / (t1 - t0)).clamp(0.0, 1.0);
        0.5 - 0.5 * (std::f64::consts::PI * u).cos()
    }

    /// The recording's motion: 3 s pose, forward raise to 90 and back (3..7 s), then an
    /// elbow flexion to 100 and back (9..12 s). All rotations are about the body's Z axis,
    /// so the thorax stays still and every sensor's angular velocity is Z_B times the
    /// rate of its segment's angle.
    fn truth(t: f64) -> JointAngles {
        JointAngles {
            shoulder_flexion_deg: 90.0 * (ramp(t, 3.0, 5.0) - ramp(t, 5.0, 7.0)),
            elbow_flexion_deg: 100.0 * (ramp(t, 9.0, 10.5) - ramp(t, 10.5, 12.0)),
            ..JointAngles::default()
        }
    }

    fn body_frame(facing_rad: f64) -> UnitQuaternion<f64> {
        let x = Vector3::new(facing_rad.cos(), facing_rad.sin(), 0.0);
        let m = Matrix3::from_columns(&[x, Vector3::z(), x.cross(&Vector3::z())]);
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
    }

    /// An `angles` input CSV of [`truth`] at 100 Hz for 14 s: ideal accelerometer (gravity
    /// only; the arm's own acceleration, < 1 m/s^2 here, is left out), magnetometer
    /// (48 uT, 60 deg dip), gyroscope with a constant bias; sensors at arbitrary mounts.
    fn synthetic_csv(side: Side) -> String {
        let mounts = [
            UnitQuaternion::new_normalize(Quaternion::new(0.3, -0.5, 0.7, 0.2)),
            UnitQuaternion::new_normalize(Quaternion::new(-0.6, 0.1, 0.4, 0.9)),
            UnitQuaternion::new_normalize(Quaternion::new(0.2, 0.8, -0.3, 0.4)),
            UnitQuaternion::new_normalize(Quaternion::new(0.9, 0.2, 0.1, -0.5)),
        ];
        let body = body_frame(2.2);
        let field = Vector3::new(0.0, 24.0, -41.6);
        let bias = Vector3::new(0.01, -0.015, 0.008);
        let sensors_at = |t: f64| -> [UnitQuaternion<f64>; 4] {
            let seg = forward_kinematics(&ArmPose::from_angles(truth(t)), &body, side);
            let s = [seg.thorax, seg.upper_arm, seg.forearm, seg.hand];
            std::array::from_fn(|k| s[k] * mounts[k].inverse())
        };
        let mut csv = String::from("t,segment,gx,gy,gz,ax,ay,az,mx,my,mz\n");
        for k in 0..1400 {
            let t = k as f64 / 100.0;
            let (now, next) = (sensors_at(t), sensors_at(t + 1e-4));
            for (i, name) in ["thorax", "upper_arm", "forearm", "hand"]
                .iter()
                .enumerate()
            {
                // Body-frame rate from the orientation 0.1 ms later: 2 log(q^-1 q') / dt.
                let gyro = (now[i].inverse() * next[i]).scaled_axis() / 1e-4 + bias;
                let accel = now[i].inverse_transform_vector(&Vector3::new(0.0, 0.0, 9.81));
                let mag = now[i].inverse_transform_vector(&field);
                csv.push_str(&format!(
                    "{t},{name},{},{},{},{},{},{},{},{},{}\n",
                    gyro.x, gyro.y, gyro.z, accel.x, accel.y, accel.z, mag.x, mag.y, mag.z
                ));
            }
        }
        csv
    }

    fn run_on(text: &str, side: Side) -> anyhow::Result<String> {
        let dir = tempfile::tempdir()?;
        let input = dir.path().join("rec.csv");
        let output = dir.path().join("angles.csv");
        std::fs::write(&input, text)?;
        let result = angles_file(
            &input,
            &output,
            side,
            FilterSettings::default(),
            SegmentCalibrationConfig::default(),
        );
        if result.is_err() {
            assert!(!output.exists(), "partial output left behind");
        }
        result?;
        Ok(std::fs::read_to_string(output)?)
    }

    fn parse(out: &str) -> Vec<Vec<f64>> {
        out.lines()
            .skip(1)
            .map(|l| l.split(',').map(|c| c.parse().unwrap()).collect())
            .collect()
    }

    #[test]
    fn synthetic_recording_gives_the_true_angles_for_both_arms() {
        for side in [Side::Right, Side::Left] {
            let out = run_on(&synthetic_csv(side), side).unwrap();
            assert_eq!(
                out.lines().next(),
                Some(
                    "t,shoulder_flexion,shoulder_abduction,shoulder_rotation,elbow_flexion,forearm_pronation,wrist_flexion,wrist_deviation"
                )
            );
            let rows = parse(&out);
            assert_eq!(rows.len(), 1400, "one row per t, calibration part included");
            let mut worst = [0.0f64; 7];
            let mut sum_sq = [0.0f64; 7];
            for row in &rows {
                let want = truth(row[0]).to_array();
                for j in 0..7 {
                    let e = row[1 + j] - want[j];
                    worst[j] = worst[j].max(e.abs());
                    sum_sq[j] += e * e;
                }
            }
            let rmse = sum_sq.map(|s| (s / rows.len() as f64).sqrt());
            println!("{side}: RMSE {rmse:.2?} max {worst:.2?}");
            // Ideal sensors apart from the gyro bias: what is left is the filter's own
            // dynamic error (measured: RMSE <= 1.2 deg, max 3-4 deg during the motions).
            // A wrong segment order, side or mounting would be off by tens of degrees.
            assert!(rmse.iter().all(|e| *e < 2.0), "{side}: RMSE {rmse:?}");
            assert!(
                worst.iter().all(|w| *w < 6.0),
                "{side}: max errors {worst:?}"
            );
            // The peaks are there.
            let peak_elbow = rows.iter().map(|r| r[4]).fold(f64::MIN, f64::max);
            assert!((peak_elbow - 100.0).abs() < 2.0, "{peak_elbow}");
        }
    }

    /// Without magnetometer columns the filters run 6D, each from its own heading (the
    /// mountings here differ by tens of degrees about the vertical): the forward raise
    /// aligns them. Without the alignment the calibration refuses the raise ("the forearm
    /// did not move with the upper arm"). What is left is the gyroscopes' drift about the
    /// vertical (a 0.5-0.9 dps bias here, learned only in the 2 s pose): measured RMSE
    /// shoulder rotation 2.75 and pronation 3.48 deg against 1.49 and 1.31 with the
    /// magnetometer, every other angle within 0.4.
    #[test]
    fn recording_without_magnetometer_is_aligned_by_the_raise() {
        for side in [Side::Right, Side::Left] {
            let csv: String = synthetic_csv(side)
                .lines()
                .enumerate()
                .map(|(i, l)| {
                    if i == 0 {
                        format!("{l}\n")
                    } else {
                        let cells: Vec<&str> = l.split(',').collect();
                        format!("{},,,\n", cells[..8].join(","))
                    }
                })
                .collect();
            let rows = parse(&run_on(&csv, side).unwrap());
            assert_eq!(rows.len(), 1400);
            let mut sum_sq = [0.0f64; 7];
            for row in &rows {
                let want = truth(row[0]).to_array();
                for j in 0..7 {
                    sum_sq[j] += (row[1 + j] - want[j]).powi(2);
                }
            }
            let rmse = sum_sq.map(|s| (s / rows.len() as f64).sqrt());
            println!("{side} 6D: RMSE {rmse:.2?}");
            assert!(rmse.iter().all(|e| *e < 5.0), "{side} 6D: RMSE {rmse:?}");
        }
    }

    /// The command runs the joint-heading constraint: a simulated session (random
    /// mounting and facing, trunk sway; the MPU-9250's gyroscope errors, bias estimated
    /// online) with a steel table bending the field at the forearm and hand for a minute,
    /// through the command on files. Measured from the table's full strength to the end
    /// (33-120 s): pronation 5.01 and elbow flexion 0.52 deg RMSE; without the constraint
    /// (what `angles` gave before it ran it) 18.94 and 4.99. Shoulder rotation is 4.55
    /// either way: the uncalibrated gyroscopes' bias (docs/joint-angles.md, "What
    /// `telearm-agent angles` sees").
    #[test]
    fn a_steady_table_at_forearm_and_hand_is_held_by_the_joints() {
        use telearm_sim::{ErrorModel, Exercise, MagDisturbance, RecordConfig, record};
        let mut cfg = RecordConfig::new(Exercise::ElbowFlexion, telearm_sim::Side::Right, 11);
        cfg.more_exercises = vec![Exercise::ForearmPronation, Exercise::ShoulderFlexion];
        cfg.duration_s = Some(120.0);
        cfg.environment.disturbances = vec![MagDisturbance::steel_table(
            cfg.environment.earth_field_ut(),
            30.0,
            60.0,
        )];
        cfg.errors = ErrorModel::gyro_errors_only();
        let rec = record(&cfg);
        let mut csv = Vec::new();
        rec.write_csv(&mut csv).unwrap();
        let rows = parse(&run_on(std::str::from_utf8(&csv).unwrap(), Side::Right).unwrap());
        assert_eq!(rows.len(), rec.t_s.len());
        let (mut sum_sq, mut n) = ([0.0f64; 7], 0);
        for (row, truth) in rows.iter().zip(&rec.truth) {
            if !(33.0..=120.0).contains(&row[0]) {
                continue;
            }
            for j in 0..7 {
                let e = (row[1 + j] - truth.angles.deg[j] + 180.0).rem_euclid(360.0) - 180.0;
                sum_sq[j] += e * e;
            }
            n += 1;
        }
        let rmse = sum_sq.map(|s| (s / n as f64).sqrt());
        println!("table: RMSE {rmse:.2?}");
        let (elbow, pronation) = (Joint::ElbowFlexion.index(), Joint::ForearmPronation.index());
        assert!(
            rmse[elbow] < 2.0 && rmse[pronation] < 8.0,
            "elbow {:.2}, pronation {:.2}",
            rmse[elbow],
            rmse[pronation]
        );
    }

    #[test]
    fn a_t_without_all_four_segments_gives_no_row() {
        let csv = synthetic_csv(Side::Right);
        // Drop the hand row at t = 12.5 s.
        let text: String = csv
            .lines()
            .filter(|l| !l.starts_with("12.5,hand,"))
            .map(|l| format!("{l}\n"))
            .collect();
        let out = run_on(&text, Side::Right).unwrap();
        let rows = parse(&out);
        assert_eq!(rows.len(), 1399);
        assert!(rows.iter().all(|r| r[0] != 12.5));
    }

    #[test]
    fn bad_inputs_name_file_line_and_column() {
        let good = "t,segment,gx,gy,gz,ax,ay,az,mx,my,mz\n0,thorax,0,0,0,0,0,9.8,,,\n";
        let cases = [
            ("t,segment,gx,gy,gz,ax,ay,az,mx,my\n", "rec.csv:1", "'mz'"),
            (
                "t,segment,gx,gy,gz,ax,ay,az,mx,my,mz\n0,thorax,0,zz,0,0,0,9.8,,,\n",
                "rec.csv:2",
                "'gy'",
            ),
            (
                "t,segment,gx,gy,gz,ax,ay,az,mx,my,mz\n0.1,thorax,0,0,0,0,0,9.8,,,\n0.05,hand,0,0,0,0,0,9.8,,,\n",
                "rec.csv:3",
                "'t'",
            ),
            (
                "t,segment,gx,gy,gz,ax,ay,az,mx,my,mz\n0,pelvis,0,0,0,0,0,9.8,,,\n",
                "rec.csv:2",
                "'segment'",
            ),
            (
                "t,segment,gx,gy,gz,ax,ay,az,mx,my,mz\n0,hand,0,0,0,0,0,9.8,,,\n0,hand,0,0,0,0,0,9.8,,,\n",
                "rec.csv:3",
                "'segment'",
            ),
            (
                "t,segment,gx,gy,gz,ax,ay,az,mx,my,mz\n",
                "rec.csv:2",
                "no data rows",
            ),
            // Too short for the calibration.
            (good, "rec.csv", "calibration failed"),
        ];
        for (text, place, what) in cases {
            let msg = format!("{:#}", run_on(text, Side::Right).unwrap_err());
            assert!(msg.contains(place) && msg.contains(what), "{msg}");
            assert_eq!(msg.lines().count(), 1, "{msg}");
        }
    }

    /// A recording without the forward raise: the error names the file, the line where
    /// the calibration gave up and the reason.
    #[test]
    fn missing_raise_is_reported_with_its_line() {
        let csv: String = synthetic_csv(Side::Right)
            .lines()
            .enumerate()
            .filter(|(i, _)| *i == 0 || *i <= 4 * 250)
            .map(|(_, l)| format!("{l}\n"))
            .collect();
        // Only the first 2.5 s (the pose): the data end inside the calibration.
        let msg = format!("{:#}", run_on(&csv, Side::Right).unwrap_err());
        assert!(msg.contains("rec.csv: calibration failed"), "{msg}");

        // The pose held for 14 s: no raise within the window.
        let mut still = String::from("t,segment,gx,gy,gz,ax,ay,az,mx,my,mz\n");
        for k in 0..1400 {
            for name in ["thorax", "upper_arm", "forearm", "hand"] {
                still.push_str(&format!(
                    "{},{name},0,0,0,0,0,9.81,0,24,-41.6\n",
                    k as f64 / 100.0
                ));
            }
        }
        let msg = format!("{:#}", run_on(&still, Side::Left).unwrap_err());
        assert!(
            msg.contains("rec.csv:") && msg.contains("no forward raise"),
            "{msg}"
        );
    }

    #[test]
    fn side_parses() {
        assert_eq!(parse_side("left"), Ok(Side::Left));
        assert!(parse_side("both").unwrap_err().contains("right"));
    }
}
