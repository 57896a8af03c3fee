//! Repetition detection and per-repetition peaks.
