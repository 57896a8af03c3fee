//! telearm's exercise rules: one definition for the agent, the server and (ported once,
//! checked on shared fixtures) the web app.
//!
//! - [`catalogue`]: the exercises (names and instructions in English and Spanish, the
//!   joint angles each measures and in which direction, starting position, default goal);
//! - [`repetitions`]: the repetition detector on one joint-angle stream;
//! - [`sets`]: a set's repetitions, range of motion and end-range goal, and attributing
//!   sets of sessions recorded without set marks;
//! - [`quality`]: per-repetition kinematics, smoothness (SPARC, LDLJ, movement units)
//!   and trunk compensation from the thorax orientation;
//! - [`progress`]: first / latest / best / change and a robust trend per exercise;
//! - [`clinical`]: pain (0-10) and QuickDASH scores.
//!
//! Depends only on `telearm-body` (no linear algebra): pure functions on angle streams.

pub mod catalogue;
pub mod clinical;
pub mod progress;
pub mod quality;
pub mod repetitions;
pub mod sets;

pub use catalogue::{CATALOGUE, Direction, Exercise, ExerciseId, Language, Measure};
