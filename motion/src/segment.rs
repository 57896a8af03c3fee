//! Sensor-to-segment calibration from the calibration pose and the forward raise.
