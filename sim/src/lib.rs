//! Simulated telearm board.
