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
    let what = "evaluation";
    let rec = EvaluationRecord {
        run_id: r.try_get("run_id")?,
        iteration: count(r, what, "iteration")?,
        candidate: count(r, what, "candidate")?,
        anatomy_hash: r.try_get("anatomy_hash")?,
        budget: count(r, what, "budget")?,
        // Any `u64` is a seed: stored as the `i64` of the same bits.
        seed: r.try_get::<i64, _>("seed")? as u64,
        design: [r.try_get("d1")?, r.try_get("d2")?, r.try_get("d3")?],
        rvdsa_sr: solid_angle(r, what, "rvdsa_sr")?,
        voxel_coverage: fraction(r, what, "voxel_coverage")?,
        left_rvdsa_sr: solid_angle(r, what, "left_rvdsa_sr")?,
        right_rvdsa_sr: solid_angle(r, what, "right_rvdsa_sr")?,
        left_voxel: fraction(r, what, "left_voxel")?,
        right_voxel: fraction(r, what, "right_voxel")?,
        speculative: r.try_get("speculative")?,
        worker: r.try_get("worker")?,
        elapsed_s: r.try_get("elapsed_s")?,
        result: r.try_get("result")?,
        created_ms: r.try_get("created_ms")?,
    };
    if rec.design.iter().any(|d| !d.is_finite()) || rec.budget == 0 {
        return Err(corrupt(
            what,
            format!("design {:?}, budget {}", rec.design, rec.budget),
        ));
    }
    Ok(rec)
}

// What dexopt writes is validated first (`SubmittedResult`, the optimiser's state), so a value
// outside these ranges was not written by it: reported as corrupt rather than fed to the
// optimiser (an infinite score would be accepted, a negative count wrap to 2^64 - 1).

fn corrupt(what: &str, detail: String) -> CoordinatorError {
    CoordinatorError::Corrupt(format!("{what} row: {detail}"))
}

/// A non-negative integer column.
fn count<R: Row>(r: &R, what: &str, c: &str) -> Result<u64>
where
    for<'r> i64: Decode<'r, R::Database> + Type<R::Database>,
    for<'a> &'a str: ColumnIndex<R>,
{
    let v: i64 = r.try_get(c)?;
    u64::try_from(v).map_err(|_| corrupt(what, format!("{c} {v} is negative")))
}

/// A finite real column within `lo ..= hi`.
fn real<R: Row>(r: &R, what: &str, c: &str, lo: f64, hi: f64) -> Result<f64>
where
    for<'r> f64: Decode<'r, R::Database> + Type<R::Database>,
    for<'a> &'a str: ColumnIndex<R>,
{
    let v: f64 = r.try_get(c)?;
    if v.is_finite() && (lo..=hi).contains(&v) {
        Ok(v)
    } else {
        Err(corrupt(what, format!("{c} {v} is not in [{lo}, {hi}]")))
    }
}

fn solid_angle<R: Row>(r: &R, what: &str, c: &str) -> Result<f64>
where
    for<'r> f64: Decode<'r, R::Database> + Type<R::Database>,
    for<'a> &'a str: ColumnIndex<R>,
{
    real(r, what, c, 0.0, dexopt_common::coverage::MAX_SCORE_SR)
}

fn fraction<R: Row>(r: &R, what: &str, c: &str) -> Result<f64>
where
    for<'r> f64: Decode<'r, R::Database> + Type<R::Database>,
    for<'a> &'a str: ColumnIndex<R>,
{
    real(r, what, c, 0.0, 1.0)
}

pub fn iteration<R: Row>(r: &R) -> Result<IterationRecord>
where
    for<'r> i64: Decode<'r, R::Database> + Type<R::Database>,
    for<'r> f64: Decode<'r, R::Database> + Type<R::Database>,
    for<'r> bool: Decode<'r, R::Database> + Type<R::Database>,
    for<'r> String: Decode<'r, R::Database> + Type<R::Database>,
    for<'a> &'a str: ColumnIndex<R>,
{
    let what = "iteration";
    let f = |c: &str| real(r, what, c, f64::MIN, f64::MAX);
    // An objective is a solid angle or a fraction; temperatures are not negative.
    let objective = |c: &str| solid_angle(r, what, c);
    let temperature = |c: &str| real(r, what, c, 0.0, f64::MAX);
    Ok(IterationRecord {
        run_id: r.try_get("run_id")?,
        iteration: count(r, what, "iteration")?,
        candidate: [f("c1")?, f("c2")?, f("c3")?],
        objective: objective("objective")?,
        accepted: r.try_get("accepted")?,
        current: [f("x1")?, f("x2")?, f("x3")?],
        current_objective: objective("current_objective")?,
        best: [f("b1")?, f("b2")?, f("b3")?],
        best_objective: objective("best_objective")?,
        budget: count(r, what, "budget")?,
        temperature: temperature("temperature")?,
        acceptance_temperature: temperature("acceptance_temperature")?,
        state: r.try_get("state")?,
        created_ms: r.try_get("created_ms")?,
    })
}

/// Postgres: the run lock's session ends within about 30 s of its peer going silent (10 s
/// idle, then 3 probes 5 s apart; 30 s for unacknowledged data).
pub const LOCK_KEEPALIVES: [&str; 4] = [
    "SET tcp_keepalives_idle = 10",
    "SET tcp_keepalives_interval = 5",
    "SET tcp_keepalives_count = 3",
    "SET tcp_user_timeout = 30000",
];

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

/// The row is marked speculative also when its iteration is already decided for another
/// design, in the same statement: a coordinator that lost its run's lock (and whose view of
/// the decisions is stale) cannot store a discarded candidate's result unmarked, and the
/// decision's own transaction marks whatever was stored before it. (`WHERE TRUE`: SQLite's
/// parser needs a `WHERE` before the upsert clause of an `INSERT ... SELECT`.)
pub const INSERT_EVALUATION: &str = "INSERT INTO evaluations (run_id, iteration, candidate, design_key, anatomy_hash, budget, seed, d1, d2, d3, rvdsa_sr, voxel_coverage, left_rvdsa_sr, right_rvdsa_sr, left_voxel, right_voxel, speculative, worker, elapsed_s, result, created_ms) SELECT ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, (? OR EXISTS (SELECT 1 FROM iterations i WHERE i.run_id = ? AND i.iteration = ? AND NOT (i.c1 = ? AND i.c2 = ? AND i.c3 = ?))), ?, ?, ?, ? WHERE TRUE ON CONFLICT (run_id, iteration, design_key, anatomy_hash) DO NOTHING";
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
