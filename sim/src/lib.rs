//! Simulated telearm board: an arm with four (or more) MPU-9250 sensors, register-level
//! models of the TCA9548A / MPU-9250 / AK8963 behind an in-memory I2C bus, IMU error
//! models, offline recordings with ground truth, and a pseudo-terminal board running the
//! firmware core. See `docs/simulator.md`.
//!
//! Quick use (an `angles` recording and its truth):
//! ```
//! use telearm_sim::{record, Exercise, RecordConfig, Side};
//! let mut cfg = RecordConfig::new(Exercise::ShoulderFlexion, Side::Right, 1);
//! cfg.repetitions = Some(1);
//! let rec = record(&cfg);
//! assert!(rec.to_csv().starts_with("t,segment,gx,gy,gz,ax,ay,az,mx,my,mz\n"));
//! assert_eq!(rec.exercise.repetitions, 1);
//! ```

// Parallel fixed-size arrays (axes, joints, sensors) read clearer with an index.
#![allow(clippy::needless_range_loop)]

pub mod arm;
pub mod board;
pub mod bus;
pub mod chips;
pub mod exercise;
pub mod imu;
pub mod kinematics;
pub mod record;
pub mod rng;
pub mod signals;

pub use arm::{Arm, Geometry, IdealImu, Mount, Pose};
pub use board::{BoardConfig, BoardError, BoardSummary, Pace, RunningBoard, SimBoard};
pub use bus::{Fault, SimBus, SimClock};
pub use exercise::{Exercise, ExerciseTruth, PlannedBlock, Trajectory, TrunkLean};
pub use imu::{Environment, ErrorModel, MagDisturbance, SensorErrors};
pub use kinematics::{Joint, JointAngles, Segment, Side};
pub use record::{Reading, RecordConfig, Recording, SingleRecording, Truth, record};
