//! The coordinator (issue 4).
