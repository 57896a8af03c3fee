//! Sensor calibration: gyroscope bias, accelerometer six-orientation fit, magnetometer ellipsoid fit.
