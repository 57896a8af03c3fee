//! telearm's patient-side agent as a library: the board link, calibration, orientation
//! filters, joint angles, the live session engine and the upload queue. The
//! `telearm-agent` binary (main.rs) only parses its command line and calls in here; the
//! patient's app ([`app`], docs/patient-app-api.md) drives the same engine.

pub mod angles;
pub mod app;
pub mod board;
pub mod calibrate;
pub mod config;
pub mod csv_input;
pub mod engine;
pub mod fuse;
pub mod guide;
pub mod messages;
pub mod pair;
pub mod pipeline;
pub mod plan;
pub mod ports;
pub mod resume;
pub mod run;
pub mod sensor_calibration;
pub mod serial;
pub mod simulate;
pub mod spool;
pub mod tls;
pub mod upload;
