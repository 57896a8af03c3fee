//! Agent <-> server messages.
