//! Observations and tokens (in progress).
