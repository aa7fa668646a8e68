//! Row decoding shared by both SQL implementations.

use sqlx::{ColumnIndex, Decode, Row, Type};

use super::{EvaluationRecord, IterationRecord, RunRecord};
use crate::error::{CoordinatorError, Result};

pub fn run<R: Row>(r: &R) -> Result<RunRecord>
where
    for<'r> i64: Decode<'r, R::Database> + Type<R::Database>,
    for<'r> Option<i64>: Decode<'r, R::Database> + Type<R::Database>,
    for<'r> String: Decode<'r, R::Database> + Type<R::Database>,
    for<'r> Option<String>: Decode<'r, R::Database> + Type<R::Database>,
    for<'a> &'a str: ColumnIndex<R>,
{
    let name: String = r.try_get("name")?;
    // Written only from a validated `Timing`; anything else was not written by dexopt.
    let max = crate::run::MAX_HEARTBEAT_MS;
    let serving_heartbeat_ms = match r.try_get::<Option<i64>, _>("serving_heartbeat_ms")? {
        None => None,
        Some(ms) if ms >= 1 && ms as u64 <= max => Some(ms as u64),
        Some(ms) => {
            return Err(CoordinatorError::Corrupt(format!(
                "run '{name}': serving_heartbeat_ms {ms} is not in 1 ..= {max}"
            )));
        }
    };
    Ok(RunRecord {
        id: r.try_get("id")?,
        name,
        settings: r.try_get("settings")?,
        status: r.try_get("status")?,
        error: r.try_get("error")?,
        created_ms: r.try_get("created_ms")?,
        serving_heartbeat_ms,
    })
}

pub fn evaluation<R: Row>(r: &R) -> Result<EvaluationRecord>
where
    for<'r> i64: Decode<'r, R::Database> + Type<R::Database>,
    for<'r> f64: Decode<'r, R::Database> + Type<R::Database>,
    for<'r> bool: Decode<'r, R::Database> + Type<R::Database>,
    for<'r> String: Decode<'r, R::Database> + Type<R::Database>,
    for<'a> &'a str: ColumnIndex<R>,
{
    let u = |c: &str| -> Result<u64> { Ok(r.try_get::<i64, _>(c)? as u64) };
    Ok(EvaluationRecord {
        run_id: r.try_get("run_id")?,
        iteration: u("iteration")?,
        candidate: u("candidate")?,
        anatomy_hash: r.try_get("anatomy_hash")?,
        budget: u("budget")?,
        seed: u("seed")?,
        design: [r.try_get("d1")?, r.try_get("d2")?, r.try_get("d3")?],
        rvdsa_sr: r.try_get("rvdsa_sr")?,
        voxel_coverage: r.try_get("voxel_coverage")?,
        left_rvdsa_sr: r.try_get("left_rvdsa_sr")?,
        right_rvdsa_sr: r.try_get("right_rvdsa_sr")?,
        left_voxel: r.try_get("left_voxel")?,
        right_voxel: r.try_get("right_voxel")?,
        speculative: r.try_get("speculative")?,
        worker: r.try_get("worker")?,
        elapsed_s: r.try_get("elapsed_s")?,
        result: r.try_get("result")?,
        created_ms: r.try_get("created_ms")?,
    })
}

pub fn iteration<R: Row>(r: &R) -> Result<IterationRecord>
where
    for<'r> i64: Decode<'r, R::Database> + Type<R::Database>,
    for<'r> f64: Decode<'r, R::Database> + Type<R::Database>,
    for<'r> bool: Decode<'r, R::Database> + Type<R::Database>,
    for<'r> String: Decode<'r, R::Database> + Type<R::Database>,
    for<'a> &'a str: ColumnIndex<R>,
{
    let f = |c: &str| -> Result<f64> { Ok(r.try_get::<f64, _>(c)?) };
    Ok(IterationRecord {
        run_id: r.try_get("run_id")?,
        iteration: r.try_get::<i64, _>("iteration")? as u64,
        candidate: [f("c1")?, f("c2")?, f("c3")?],
        objective: f("objective")?,
        accepted: r.try_get("accepted")?,
        current: [f("x1")?, f("x2")?, f("x3")?],
        current_objective: f("current_objective")?,
        best: [f("b1")?, f("b2")?, f("b3")?],
        best_objective: f("best_objective")?,
        budget: r.try_get::<i64, _>("budget")? as u64,
        temperature: f("temperature")?,
        acceptance_temperature: f("acceptance_temperature")?,
        state: r.try_get("state")?,
        created_ms: r.try_get("created_ms")?,
    })
}

/// `?` placeholders to Postgres `$n`.
pub fn dollar(sql: &str) -> String {
    let mut out = String::with_capacity(sql.len() + 16);
    let mut n = 0;
    for ch in sql.chars() {
        if ch == '?' {
            n += 1;
            out.push('$');
            out.push_str(&n.to_string());
        } else {
            out.push(ch);
        }
    }
    out
}

pub const INSERT_EVALUATION: &str = "INSERT INTO evaluations (run_id, iteration, candidate, design_key, anatomy_hash, budget, seed, d1, d2, d3, rvdsa_sr, voxel_coverage, left_rvdsa_sr, right_rvdsa_sr, left_voxel, right_voxel, speculative, worker, elapsed_s, result, created_ms) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT (run_id, iteration, design_key, anatomy_hash) DO NOTHING";
pub const SELECT_EVALUATION: &str = "SELECT * FROM evaluations WHERE run_id = ? AND iteration = ? AND design_key = ? AND anatomy_hash = ?";
/// Every column but `result`, which comes back empty: a row's result is ~15 KB of JSON, and a
/// resume of a 4,000-iteration run would read hundreds of megabytes of it to use none.
pub const SELECT_EVALUATIONS: &str = "SELECT run_id, iteration, candidate, anatomy_hash, budget, seed, d1, d2, d3, rvdsa_sr, voxel_coverage, left_rvdsa_sr, right_rvdsa_sr, left_voxel, right_voxel, speculative, worker, elapsed_s, '' AS result, created_ms FROM evaluations WHERE run_id = ? ORDER BY iteration, candidate, anatomy_hash, id";
pub const SELECT_EVALUATIONS_WITH_RESULTS: &str =
    "SELECT * FROM evaluations WHERE run_id = ? ORDER BY iteration, candidate, anatomy_hash, id";
pub const INSERT_ITERATION: &str = "INSERT INTO iterations (run_id, iteration, c1, c2, c3, objective, accepted, x1, x2, x3, current_objective, b1, b2, b3, best_objective, budget, temperature, acceptance_temperature, state, created_ms) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT (run_id, iteration) DO NOTHING";
pub const MARK_SPECULATIVE: &str =
    "UPDATE evaluations SET speculative = ? WHERE run_id = ? AND iteration = ? AND design_key <> ?";
pub const SELECT_ITERATION: &str = "SELECT * FROM iterations WHERE run_id = ? AND iteration = ?";
pub const SELECT_ITERATIONS: &str = "SELECT * FROM iterations WHERE run_id = ? ORDER BY iteration";
pub const SELECT_RUN: &str = "SELECT id, name, settings, status, error, created_ms, serving_heartbeat_ms FROM runs WHERE name = ?";
pub const LIST_RUNS: &str = "SELECT id, name, settings, status, error, created_ms, serving_heartbeat_ms FROM runs ORDER BY id";
pub const SET_SERVING_HEARTBEAT: &str =
    "UPDATE runs SET serving_heartbeat_ms = ?, updated_ms = ? WHERE id = ?";
pub const INSERT_RUN: &str = "INSERT INTO runs (name, settings, status, error, created_ms, updated_ms) VALUES (?, ?, 'running', NULL, ?, ?) ON CONFLICT (name) DO NOTHING";
pub const SET_RUN_SETTINGS: &str = "UPDATE runs SET settings = ?, updated_ms = ? WHERE id = ?";
pub const SET_RUN_STATUS: &str =
    "UPDATE runs SET status = ?, error = ?, updated_ms = ? WHERE id = ?";
pub const INSERT_ANATOMY: &str = "INSERT INTO anatomies (hash, name, blob, created_ms) VALUES (?, ?, ?, ?) ON CONFLICT (hash) DO NOTHING";
pub const SELECT_ANATOMY: &str = "SELECT blob FROM anatomies WHERE hash = ?";

/// Postgres only: a session advisory lock on one key (`lock.rs`).
pub const TRY_ADVISORY_LOCK: &str = "SELECT pg_try_advisory_lock($1)";
