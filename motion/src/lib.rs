//! telearm motion math: pure functions and small state machines, no I/O.
//!
//! Units: SI inside (rad/s, m/s^2, s); angles in degrees only at the outside boundary
//! (joint-angle outputs). Quaternions are Hamilton, scalar first, mapping sensor-frame
//! vectors to the reference frame (ENU, z up); see docs/joint-angles.md.

pub mod calibration;
pub mod ekf;
pub mod heading;
pub mod joints;
pub mod metrics;
pub mod repetitions;
pub mod segment;
#[cfg(test)]
mod test_rng;
pub mod trust;
