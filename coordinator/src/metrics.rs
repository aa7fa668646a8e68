//! `/metrics` (Prometheus text format) and `/healthz` on a plain HTTP port of the
//! coordinator: jobs queued / leased / done / failed, evaluations per second, connected
//! workers, iteration, best objective.

use std::fmt::Write;
use std::net::SocketAddr;
use std::sync::Arc;

use axum::Router;
use axum::extract::State;
use axum::routing::get;
use tokio::net::TcpListener;

use crate::error::{CoordinatorError, Result};
use crate::hub::Hub;

/// A label value in the text format: backslash, double quote and line feed escaped (a run
/// name may hold any of them, and one unescaped would break every scrape).
fn label_value(v: &str) -> String {
    let mut out = String::with_capacity(v.len());
    for c in v.chars() {
        match c {
            '\\' => out.push_str("\\\\"),
            '"' => out.push_str("\\\""),
            '\n' => out.push_str("\\n"),
            c => out.push(c),
        }
    }
    out
}

/// The metrics text for a hub.
pub fn render(hub: &Hub) -> String {
    let p = hub.progress.lock().unwrap().clone();
    let (c, workers, slots) = {
        let s = hub.scheduler.lock().unwrap();
        (s.counts(), s.active_workers(), s.active_slots())
    };
    let run = label_value(&hub.run_name);
    let mut out = String::new();
    let mut gauge = |name: &str, help: &str, kind: &str, lines: &[(String, f64)]| {
        let _ = writeln!(out, "# HELP {name} {help}");
        let _ = writeln!(out, "# TYPE {name} {kind}");
        for (labels, v) in lines {
            let _ = writeln!(out, "{name}{{run=\"{run}\"{labels}}} {v}");
        }
    };
    gauge(
        "dexopt_jobs",
        "Jobs by state.",
        "gauge",
        &[
            (",state=\"queued\"".into(), c.queued as f64),
            (",state=\"leased\"".into(), c.leased as f64),
        ],
    );
    gauge(
        "dexopt_jobs_done_total",
        "Jobs completed.",
        "counter",
        &[(String::new(), c.done as f64)],
    );
    gauge(
        "dexopt_jobs_failed_total",
        "Jobs given up after repeated failures.",
        "counter",
        &[(String::new(), c.failed as f64)],
    );
    gauge(
        "dexopt_jobs_requeued_total",
        "Leases that expired and were re-queued.",
        "counter",
        &[(String::new(), c.requeued as f64)],
    );
    gauge(
        "dexopt_jobs_adopted_total",
        "Queued jobs a heartbeat showed already running (after a coordinator restart).",
        "counter",
        &[(String::new(), c.adopted as f64)],
    );
    gauge(
        "dexopt_evaluations_per_second",
        "Evaluations stored per second since start.",
        "gauge",
        &[(String::new(), p.evaluations_per_s)],
    );
    gauge(
        "dexopt_workers_connected",
        "Workers seen within the lease timeout.",
        "gauge",
        &[(String::new(), workers as f64)],
    );
    gauge(
        "dexopt_worker_slots",
        "Job slots of the connected workers.",
        "gauge",
        &[(String::new(), slots as f64)],
    );
    gauge(
        "dexopt_iteration",
        "Last decided iteration.",
        "gauge",
        &[(String::new(), p.iteration as f64)],
    );
    // Labelled by objective: a voxel run's best is a fraction, not steradians, and one
    // series must not mix the two.
    gauge(
        "dexopt_best_objective",
        "Best objective so far (objective=\"rvdsa\": RVDSA in sr; \"voxel\": voxel coverage).",
        "gauge",
        &[(
            format!(",objective=\"{}\"", hub.settings.objective),
            p.best_objective,
        )],
    );
    gauge(
        "dexopt_run_finished",
        "1 once the run is over.",
        "gauge",
        &[(String::new(), f64::from(u8::from(hub.is_finished())))],
    );
    out
}

async fn metrics(State(hub): State<Arc<Hub>>) -> ([(&'static str, &'static str); 1], String) {
    (
        [("content-type", "text/plain; version=0.0.4")],
        render(&hub),
    )
}

/// Serves `/metrics` and `/healthz` on `addr` until the task is dropped.
pub async fn serve_metrics(
    hub: Arc<Hub>,
    addr: SocketAddr,
) -> Result<(SocketAddr, tokio::task::JoinHandle<()>)> {
    let listener = TcpListener::bind(addr)
        .await
        .map_err(|e| CoordinatorError::Transport(format!("cannot listen on {addr}: {e}")))?;
    let bound = listener
        .local_addr()
        .map_err(|e| CoordinatorError::Transport(e.to_string()))?;
    let app = Router::new()
        .route("/metrics", get(metrics))
        .route("/healthz", get(|| async { "ok\n" }))
        .with_state(hub);
    let join = tokio::spawn(async move {
        let _ = axum::serve(listener, app).await;
    });
    Ok((bound, join))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn label_values_are_escaped() {
        assert_eq!(label_value("plain-run_1"), "plain-run_1");
        assert_eq!(label_value("a\"b\\c\nd"), "a\\\"b\\\\c\\nd");
    }
}
