//! The streaming pipeline the agent runs after the orientation filters: four sensor
//! orientations in, the segment calibration's state machine, then joint angles out, with
//! the heading constraint (crate::heading) between the two; and the offline form of the
//! same chain for a whole recording (`telearm-agent angles`).

use super::*;

/// What the streaming pipeline produced for one time step.
#[derive(Debug, Clone, PartialEq)]
pub enum PipelineOutput {
    /// Still calibrating (no angles yet).
    Calibrating(CalibrationProgress),
    /// The calibration just failed; call [`AnglePipeline::restart_calibration`] to retry.
    CalibrationFailed(CalibrationError),
    /// Joint angles of this time step.
    Angles(ArmPose),
}

/// The live chain after the orientation filters: four sensor orientations per time step
/// in, calibration state machine, then joint angles out. The offline `angles` command
/// runs it through [`OfflineAngles`].
#[derive(Debug, Clone)]
pub struct AnglePipeline {
    side: Side,
    calibrator: SegmentCalibrator,
    mounting: Option<SegmentMounting>,
    /// The forearm's and hand's heading from the elbow and wrist constraints.
    heading: JointHeading,
    /// The segments of the last step with angles (heading-corrected).
    last_segments: Option<SegmentOrientations>,
}

impl AnglePipeline {
    pub fn new(side: Side, config: SegmentCalibrationConfig) -> Self {
        Self::with_heading(side, config, HeadingSettings::default())
    }

    /// With explicit heading-constraint settings ([`HeadingSettings`]; `enabled: false`
    /// for the segments as the filters give them).
    pub fn with_heading(
        side: Side,
        config: SegmentCalibrationConfig,
        heading: HeadingSettings,
    ) -> Self {
        AnglePipeline {
            side,
            calibrator: SegmentCalibrator::new(config),
            mounting: None,
            heading: JointHeading::new(heading, side),
            last_segments: None,
        }
    }

    /// The segment orientations of the last step with angles (the forearm's and hand's
    /// heading corrected by the joint constraints): what the angles were computed from.
    pub fn last_segments(&self) -> Option<&SegmentOrientations> {
        self.last_segments.as_ref()
    }

    /// The orientation filters' heading corrections so far (rad, segment order:
    /// [`crate::ekf::OrientationFilter::heading_corrections_rad`]), given before each
    /// [`AnglePipeline::push`] so that the joint-constraint offsets follow what the filters
    /// did ([`JointHeading::set_filter_corrections`]).
    pub fn set_filter_corrections(&mut self, corrections: [f64; 4]) {
        self.heading.set_filter_corrections(corrections);
    }

    /// Forget the joint-constraint offsets (the orientation filters restarted: in 9D each
    /// finds the magnetic heading again, so their relative headings are the field's again
    /// and the filters' correction sums start from 0).
    pub fn reset_heading(&mut self) {
        self.heading.reset();
    }

    /// Hold the joint-constraint offsets while a sensor of the arm is out (`false`) or
    /// learn them (`true`): [`JointHeading::set_learning`].
    pub fn set_heading_learning(&mut self, learning: bool) {
        self.heading.set_learning(learning);
    }

    /// The joint-constraint heading offsets (forearm, hand), deg.
    pub fn heading_offsets_deg(&self) -> (f64, f64) {
        self.heading.offsets_deg()
    }

    /// Their 1-sigma uncertainties (forearm, hand), deg: [`JointHeading::offset_sigmas_deg`].
    pub fn heading_offset_sigmas_deg(&self) -> (f64, f64) {
        self.heading.offset_sigmas_deg()
    }

    fn angles(
        &mut self,
        t_s: f64,
        mounting: &SegmentMounting,
        sensors: &[UnitQuaternion<f64>; 4],
    ) -> PipelineOutput {
        let segments = self.heading.correct(t_s, &mounting.segments(sensors));
        self.last_segments = Some(segments);
        PipelineOutput::Angles(arm_pose(&segments, self.side))
    }

    pub fn side(&self) -> Side {
        self.side
    }

    pub fn mounting(&self) -> Option<&SegmentMounting> {
        self.mounting.as_ref()
    }

    /// Forget the calibration and start a new one with the next sample.
    pub fn restart_calibration(&mut self) {
        self.calibrator = SegmentCalibrator::new(self.calibrator.config().clone());
        self.mounting = None;
        self.heading.reset();
        self.last_segments = None;
    }

    /// One time step (`t_s` increasing, sensor orientations `q_W,S` in [`Segment::ALL`]
    /// order). Angles start with the sample that completes the calibration.
    pub fn push(&mut self, t_s: f64, sensors: &[UnitQuaternion<f64>; 4]) -> PipelineOutput {
        if let Some(mounting) = self.mounting {
            return self.angles(t_s, &mounting, sensors);
        }
        match self.calibrator.push(t_s, sensors) {
            CalibrationProgress::Done(mounting) => {
                self.mounting = Some(mounting);
                self.angles(t_s, &mounting, sensors)
            }
            CalibrationProgress::Failed(e) => PipelineOutput::CalibrationFailed(e),
            progress => PipelineOutput::Calibrating(progress),
        }
    }
}

/// The offline form of [`AnglePipeline`] (`telearm-agent angles`): the same calibration,
/// joint-heading constraint and angles, except that the rows of the calibration part are
/// not lost. They are held until the calibration completes, then given the final
/// calibration retroactively (the whole file is available); the constraint starts, as it
/// does live, with the sample that completes the calibration, so those rows carry no
/// heading correction (its offsets start at 0 there).
#[derive(Debug, Clone)]
pub struct OfflineAngles {
    pipeline: AnglePipeline,
    /// Steps of the calibration part, until the calibration is known.
    held: Vec<(f64, [UnitQuaternion<f64>; 4])>,
    /// Rows computed and not yet taken by [`OfflineAngles::take_ready`].
    ready: Vec<(f64, ArmPose)>,
}

impl OfflineAngles {
    pub fn new(side: Side, config: SegmentCalibrationConfig, heading: HeadingSettings) -> Self {
        OfflineAngles {
            pipeline: AnglePipeline::with_heading(side, config, heading),
            held: Vec::new(),
            ready: Vec::new(),
        }
    }

    /// The filters' heading corrections so far, before each [`OfflineAngles::push`]:
    /// [`AnglePipeline::set_filter_corrections`].
    pub fn set_filter_corrections(&mut self, corrections: [f64; 4]) {
        self.pipeline.set_filter_corrections(corrections);
    }

    /// The live chain inside (its calibration state and joint-heading offsets).
    pub fn pipeline(&self) -> &AnglePipeline {
        &self.pipeline
    }

    /// The calibration is known (rows come out with every push from now on).
    pub fn calibrated(&self) -> bool {
        self.pipeline.mounting().is_some()
    }

    /// One time step with all four sensors. A failed calibration is final: the recording
    /// does not follow the protocol.
    pub fn push(
        &mut self,
        t_s: f64,
        sensors: &[UnitQuaternion<f64>; 4],
    ) -> Result<(), CalibrationError> {
        let was_calibrated = self.calibrated();
        match self.pipeline.push(t_s, sensors) {
            PipelineOutput::Angles(pose) => {
                if !was_calibrated {
                    self.release_held();
                }
                self.ready.push((t_s, pose));
                Ok(())
            }
            PipelineOutput::CalibrationFailed(e) => Err(e),
            PipelineOutput::Calibrating(_) => {
                self.held.push((t_s, *sensors));
                Ok(())
            }
        }
    }

    /// The end of the recording: a calibration still open is completed from what it
    /// has ([`SegmentCalibrator::finish_at_end`]) and the held rows are released.
    pub fn finish(&mut self) -> Result<(), CalibrationError> {
        if !self.calibrated() {
            let mounting = self.pipeline.calibrator.finish_at_end()?;
            self.pipeline.mounting = Some(mounting);
            self.release_held();
        }
        Ok(())
    }

    /// The rows computed so far, in time order, each once.
    pub fn take_ready(&mut self) -> std::vec::Drain<'_, (f64, ArmPose)> {
        self.ready.drain(..)
    }

    fn release_held(&mut self) {
        let Some(mounting) = self.pipeline.mounting else {
            return;
        };
        let side = self.pipeline.side;
        self.ready.extend(
            self.held
                .drain(..)
                .map(|(t, q)| (t, arm_pose(&mounting.segments(&q), side))),
        );
    }
}

/// Offline, segment calibration and angles only (no orientation filters, no joint-heading
/// constraint: for orientations that are already true, e.g. a simulator's): calibrate on
/// the start of a whole recording, then compute the posture of
/// every time step with that calibration, the calibration part included (retroactively:
/// the whole file is available, so every row gets angles). `sensors[k]` are the sensor
/// orientations `q_W,S` at `t_s[k]` in [`Segment::ALL`] order.
pub fn offline_arm_poses(
    t_s: &[f64],
    sensors: &[[UnitQuaternion<f64>; 4]],
    side: Side,
    config: SegmentCalibrationConfig,
) -> Result<(SegmentMounting, Vec<ArmPose>), CalibrationError> {
    let mut calibrator = SegmentCalibrator::new(config);
    let mut mounting = None;
    for (t, q) in t_s.iter().zip(sensors) {
        match calibrator.push(*t, q) {
            CalibrationProgress::Done(m) => {
                mounting = Some(m);
                break;
            }
            CalibrationProgress::Failed(e) => return Err(e),
            _ => {}
        }
    }
    let mounting = match mounting {
        Some(m) => m,
        None => calibrator.finish_at_end()?,
    };
    let poses = sensors
        .iter()
        .map(|q| arm_pose(&mounting.segments(q), side))
        .collect();
    Ok((mounting, poses))
}
