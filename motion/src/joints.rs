//! The seven clinical joint angles from segment orientations (docs/joint-angles.md).
