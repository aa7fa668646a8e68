//! TLS (rustls) between workers and the coordinator: a worker trusting the coordinator's CA
//! completes a run over https; a plain-text client is refused.

mod common;

use std::sync::Arc;

use dexopt_coordinator::driver::drive;
use dexopt_coordinator::run::{Timing, open_run, resolve_anatomies};
use dexopt_coordinator::server::{ServerOptions, serve};
use dexopt_coordinator::settings::{AsaSettings, BudgetSchedule, RunSettings};
use dexopt_proto::v1 as pb;
use dexopt_worker::job_loop::{WorkerConfig, client, run_worker};
use dexopt_worker::{Objective, PlannerSettings};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_over_tls() {
    let rcgen::CertifiedKey { cert, signing_key } =
        rcgen::generate_simple_self_signed(vec!["127.0.0.1".to_string(), "localhost".to_string()])
            .unwrap();
    let (cert_pem, key_pem) = (cert.pem(), signing_key.serialize_pem());
    let (store, _) = common::sqlite().await;
    let store = Arc::new(store);
    let (anatomies, blobs): (Vec<_>, Vec<_>) = resolve_anatomies(&["synthetic-3".to_string()])
        .unwrap()
        .into_iter()
        .unzip();
    let settings = RunSettings {
        anatomies,
        iterations: 2,
        seed: 3,
        budget: BudgetSchedule {
            initial: 500,
            step: 10,
        },
        planner: PlannerSettings {
            batch_size: 16,
            ..PlannerSettings::default()
        },
        objective: Objective::Rvdsa,
        asa: AsaSettings::default(),
        evaluator: dexopt_worker::EVALUATOR_REVISION,
        robot: Default::default(),
    };
    let (hub, events) = open_run(&*store, "tls", settings, blobs, Timing::default())
        .await
        .unwrap();
    let server = serve(
        hub.clone(),
        store.clone(),
        ServerOptions {
            listen: "127.0.0.1:0".parse().unwrap(),
            token: "t".into(),
            tls: Some((cert_pem.clone().into_bytes(), key_pem.into_bytes())),
        },
    )
    .await
    .unwrap();
    let port = server.addr.port();

    // Plain text against a TLS server fails.
    let mut plain = client(&format!("http://127.0.0.1:{port}"), "t", None).unwrap();
    assert!(plain.get_status(pb::StatusRequest {}).await.is_err());

    let (_stop, rx) = tokio::sync::watch::channel(false);
    let worker = tokio::spawn(run_worker(
        WorkerConfig {
            coordinator: format!("https://127.0.0.1:{port}"),
            token: "t".into(),
            name: "tls".into(),
            threads: 1,
            slots: 1,
            tls_ca: Some(cert_pem.into_bytes()),
            exit_when_finished: true,
            alive_file: None,
        },
        rx,
    ));
    let state = drive(hub, store, events, None).await.unwrap();
    assert_eq!(state.iteration, 2);
    let summary = worker.await.unwrap().unwrap();
    assert!(summary.jobs_done >= 3);
    server.stop().await;
}
