//! Orientation error metrics of the BROAD benchmark (total, heading, inclination).
