//! telearm motion math.
