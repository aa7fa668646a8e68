//! The dexopt coordinator: adaptive simulated annealing over designs, job leasing to stateless
//! workers over gRPC, storage of every evaluation (SQLite or Postgres), resume after a crash,
//! and the `dexopt` binary's library side.
//!
//! * [`settings`], [`asa`]: run settings and the optimiser (pure, deterministic).
//! * [`storage`]: the storage trait and its SQLite and Postgres implementations.
//! * [`scheduler`], [`hub`], [`service`], [`server`]: job leasing and the gRPC service.
//! * [`driver`]: the optimiser loop with speculative parallel evaluation and resume.
//! * [`run`], [`local`]: opening a run; coordinator and local workers in one process.
//! * [`export`], [`report`]: a run's data as JSON and CSV; plots of evaluations and runs.

pub mod asa;
pub mod bench;
pub mod driver;
pub mod error;
pub mod export;
pub mod hub;
pub mod local;
pub mod metrics;
pub mod report;
pub mod run;
pub mod scheduler;
pub mod server;
pub mod service;
pub mod settings;
pub mod storage;

pub use error::{CoordinatorError, Result};
