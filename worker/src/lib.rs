//! The evaluator (issue 3).
