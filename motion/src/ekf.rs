//! Orientation filter (multiplicative EKF) for one IMU.
