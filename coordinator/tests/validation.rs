//! Bad and unauthenticated requests get the right status codes, and nothing is stored.

mod common;

use std::sync::Arc;

use dexopt_coordinator::run::{Timing, open_run, resolve_anatomies};
use dexopt_coordinator::server::{ServerOptions, serve};
use dexopt_coordinator::settings::{AsaSettings, BudgetSchedule, RunSettings};
use dexopt_coordinator::storage::Storage;
use dexopt_proto::v1 as pb;
use dexopt_proto::v1::coordinator_client::CoordinatorClient;
use dexopt_worker::job_loop::client;
use dexopt_worker::{Objective, PlannerSettings};
use tonic::Code;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_and_unauthenticated_requests_are_refused() {
    let (store, _) = common::sqlite().await;
    let store = Arc::new(store);
    let (anatomies, blobs): (Vec<_>, Vec<_>) = resolve_anatomies(&["synthetic-3".to_string()])
        .unwrap()
        .into_iter()
        .unzip();
    let hash = anatomies[0].hash.clone();
    let settings = RunSettings {
        anatomies,
        iterations: 3,
        seed: 1,
        budget: BudgetSchedule {
            initial: 100,
            step: 0,
        },
        planner: PlannerSettings::default(),
        objective: Objective::Rvdsa,
        asa: AsaSettings::default(),
        evaluator: dexopt_worker::EVALUATOR_REVISION,
        robot: Default::default(),
    };
    let (hub, mut events) = open_run(&*store, "v", settings, blobs, Timing::default())
        .await
        .unwrap();
    let server = serve(
        hub.clone(),
        store.clone(),
        ServerOptions {
            listen: "127.0.0.1:0".parse().unwrap(),
            token: "right".into(),
            tls: None,
        },
    )
    .await
    .unwrap();
    let url = format!("http://{}", server.addr);
    let reg = || pb::RegisterRequest {
        name: "v".into(),
        cores: 2,
        slots: 1,
        version: dexopt_worker::evaluator_version(),
    };

    // No token, wrong token.
    let mut bare = CoordinatorClient::connect(url.clone()).await.unwrap();
    assert_eq!(
        bare.register(reg()).await.unwrap_err().code(),
        Code::Unauthenticated
    );
    let mut wrong = client(&url, "wrong", None).unwrap();
    assert_eq!(
        wrong.register(reg()).await.unwrap_err().code(),
        Code::Unauthenticated
    );
    assert_eq!(
        wrong
            .fetch_anatomy(pb::FetchAnatomyRequest { hash: hash.clone() })
            .await
            .unwrap_err()
            .code(),
        Code::Unauthenticated
    );

    let mut c = client(&url, "right", None).unwrap();
    // Registration limits.
    let mut r = reg();
    r.name = String::new();
    assert_eq!(
        c.register(r).await.unwrap_err().code(),
        Code::InvalidArgument
    );
    let mut r = reg();
    r.cores = 0;
    assert_eq!(
        c.register(r).await.unwrap_err().code(),
        Code::InvalidArgument
    );
    // Another evaluator revision would mix two evaluators' scores in one run.
    let mut r = reg();
    r.version = "0.1.0+eval1".into();
    assert_eq!(
        c.register(r).await.unwrap_err().code(),
        Code::FailedPrecondition
    );
    let worker_id = c.register(reg()).await.unwrap().into_inner().worker_id;

    // Unknown workers, bad lease sizes.
    let lease = |w: &str, n| pb::LeaseRequest {
        worker_id: w.into(),
        max_jobs: n,
    };
    assert_eq!(
        c.lease_jobs(lease("ghost", 1)).await.unwrap_err().code(),
        Code::NotFound
    );
    assert_eq!(
        c.lease_jobs(lease(&worker_id, 0)).await.unwrap_err().code(),
        Code::InvalidArgument
    );
    assert_eq!(
        c.heartbeat(pb::HeartbeatRequest {
            worker_id: "ghost".into(),
            job_ids: vec![]
        })
        .await
        .unwrap_err()
        .code(),
        Code::NotFound
    );

    // Anatomies.
    assert_eq!(
        c.fetch_anatomy(pb::FetchAnatomyRequest { hash: "xyz".into() })
            .await
            .unwrap_err()
            .code(),
        Code::InvalidArgument
    );
    assert_eq!(
        c.fetch_anatomy(pb::FetchAnatomyRequest {
            hash: "0".repeat(64)
        })
        .await
        .unwrap_err()
        .code(),
        Code::NotFound
    );
    let mut s = c
        .fetch_anatomy(pb::FetchAnatomyRequest { hash: hash.clone() })
        .await
        .unwrap()
        .into_inner();
    let mut n = 0;
    while let Some(ch) = s.message().await.unwrap() {
        n += ch.data.len();
    }
    assert_eq!(n, hub.anatomy_blob(&hash).unwrap().len());

    // Results: a valid-looking submission for iteration 0's job, then broken variants.
    let design = dexopt_coordinator::asa::Asa::new(AsaSettings::default(), 1).initial();
    let key = dexopt_coordinator::storage::EvaluationRecord::design_key(&design.to_array());
    let good = pb::SubmitRequest {
        worker_id: worker_id.clone(),
        job_id: hub.job_id(0, 0, &key),
        design: Some(pb::Design {
            d1: design.d1,
            d2: design.d2,
            d3: design.d3,
        }),
        anatomy_hash: hash.clone(),
        budget: 100,
        seed: dexopt_coordinator::asa::evaluation_seed(1, 0),
        rvdsa_sr: 0.5,
        voxel_coverage: 0.5,
        arms: vec![
            pb::ArmScore {
                arm: "left".into(),
                rvdsa_sr: 0.4,
                voxel_coverage: 0.5,
                ..Default::default()
            },
            pb::ArmScore {
                arm: "right".into(),
                rvdsa_sr: 0.6,
                voxel_coverage: 0.5,
                ..Default::default()
            },
        ],
        elapsed_s: 1.0,
        result_json: String::new(),
    };
    let mut good = good;
    good.result_json = dexopt_worker::convert::result_echo(&good);
    type Mutation = Box<dyn Fn(&mut pb::SubmitRequest)>;
    let late_job = hub.job_id(99, 0, &"0".repeat(48));
    let foreign_job = dexopt_coordinator::hub::job_id("r000000000000", 0, 0, &key);
    assert_ne!(foreign_job, good.job_id);
    let variants: Vec<(Mutation, Code)> = vec![
        // The stored result must be a JSON object (exports parse it).
        (
            Box::new(|r| r.result_json = "x".into()),
            Code::InvalidArgument,
        ),
        (
            Box::new(|r| r.result_json = "[1]".into()),
            Code::InvalidArgument,
        ),
        (
            Box::new(|r| r.result_json = String::new()),
            Code::InvalidArgument,
        ),
        // The audit record must repeat the submission (the other variants keep it in step).
        (
            Box::new(|r| r.result_json = "{}".into()),
            Code::InvalidArgument,
        ),
        (
            Box::new(|r| {
                r.result_json = r
                    .result_json
                    .replace("\"rvdsa_sr\":0.5", "\"rvdsa_sr\":0.55")
            }),
            Code::InvalidArgument,
        ),
        (
            Box::new(|r| r.result_json = r.result_json.replace("\"budget\":100", "\"budget\":99")),
            Code::InvalidArgument,
        ),
        (
            Box::new(|r| r.design.as_mut().unwrap().d1 = f64::NAN),
            Code::InvalidArgument,
        ),
        (
            Box::new(|r| r.design.as_mut().unwrap().d2 = 51.0),
            Code::InvalidArgument,
        ),
        (Box::new(|r| r.design = None), Code::InvalidArgument),
        (
            Box::new(|r| r.design.as_mut().unwrap().d3 += 1e-9),
            Code::InvalidArgument,
        ),
        (Box::new(|r| r.budget = 0), Code::InvalidArgument),
        (Box::new(|r| r.budget = 101), Code::InvalidArgument),
        (Box::new(|r| r.seed ^= 1), Code::InvalidArgument),
        (
            Box::new(|r| r.anatomy_hash = "0".repeat(64)),
            Code::InvalidArgument,
        ),
        (
            Box::new(|r| r.rvdsa_sr = f64::INFINITY),
            Code::InvalidArgument,
        ),
        (Box::new(|r| r.rvdsa_sr = 0.7), Code::InvalidArgument),
        (Box::new(|r| r.voxel_coverage = 0.9), Code::InvalidArgument),
        (
            Box::new(|r| r.arms[0].voxel_coverage = 1.5),
            Code::InvalidArgument,
        ),
        (
            Box::new(|r| r.arms.pop().map(|_| ()).unwrap_or(())),
            Code::InvalidArgument,
        ),
        (
            Box::new(|r| r.arms[1].arm = "left".into()),
            Code::InvalidArgument,
        ),
        (Box::new(|r| r.job_id = "nonsense".into()), Code::NotFound),
        (
            Box::new(move |r| r.job_id = late_job.clone()),
            Code::NotFound,
        ),
        // Another run's job (same iteration, anatomy and design: another run tag).
        (
            Box::new(move |r| r.job_id = foreign_job.clone()),
            Code::NotFound,
        ),
        (Box::new(|r| r.worker_id.clear()), Code::InvalidArgument),
        (
            Box::new(|r| r.worker_id = "w".repeat(100_000)),
            Code::InvalidArgument,
        ),
        (
            Box::new(|r| r.job_id = "i".repeat(100_000)),
            Code::InvalidArgument,
        ),
    ];
    // Until the driver has loaded the stored run, a submission could be marked or numbered
    // wrongly: it is refused as retryable. (No driver runs here; the flag is what it sets.)
    assert_eq!(
        c.submit_result(good.clone()).await.unwrap_err().code(),
        Code::Unavailable
    );
    hub.loaded.store(true, std::sync::atomic::Ordering::SeqCst);
    for (i, (mutate, want)) in variants.iter().enumerate() {
        let mut r = good.clone();
        mutate(&mut r);
        // A variant of another field carries a matching audit record, so that it meets the
        // check it is about, not this one.
        if r.result_json == good.result_json {
            r.result_json = dexopt_worker::convert::result_echo(&r);
        }
        let got = c.submit_result(r).await.unwrap_err().code();
        assert_eq!(got, *want, "variant {i}");
    }
    // An oversized message is refused by the transport.
    let mut big = good.clone();
    big.result_json = "x".repeat(5 << 20);
    let got = c.submit_result(big).await.unwrap_err().code();
    assert!(
        matches!(got, Code::OutOfRange | Code::ResourceExhausted),
        "{got:?}"
    );
    assert!(
        store.evaluations(hub.run_id).await.unwrap().is_empty(),
        "nothing may be stored"
    );

    // The good one is stored once; a repeat is a duplicate; a different result is refused.
    let r = c.submit_result(good.clone()).await.unwrap().into_inner();
    assert!(r.accepted && !r.duplicate);
    let r = c.submit_result(good.clone()).await.unwrap().into_inner();
    assert!(r.accepted && r.duplicate);
    // Both tell the driver: the stored row may be one it never heard of (a handler dropped
    // between its commit and its event, or a retry after a lost reply).
    let mut evaluated = Vec::new();
    while let Ok(ev) = events.try_recv() {
        if let dexopt_coordinator::hub::DriverEvent::Evaluated(e) = ev {
            evaluated.push((e.iteration, e.rvdsa_sr));
        }
    }
    assert_eq!(evaluated, vec![(0, 0.5); 2]);
    let mut other = good.clone();
    other.rvdsa_sr = 0.55;
    other.arms[0].rvdsa_sr = 0.5;
    other.result_json = dexopt_worker::convert::result_echo(&other);
    assert_eq!(
        c.submit_result(other).await.unwrap_err().code(),
        Code::FailedPrecondition
    );
    assert_eq!(store.evaluations(hub.run_id).await.unwrap().len(), 1);
    // The refused one still tells the driver of the stored row: the job is done now, and if
    // the first submission's event was lost the driver would otherwise wait for it forever.
    let mut evaluated = Vec::new();
    while let Ok(ev) = events.try_recv() {
        if let dexopt_coordinator::hub::DriverEvent::Evaluated(e) = ev {
            evaluated.push((e.iteration, e.rvdsa_sr));
        }
    }
    assert_eq!(
        evaluated,
        vec![(0, 0.5)],
        "the stored score, not the refused one"
    );
    // Postgres text cannot hold NUL (SQLite can): refused the same way on both backends.
    let mut nul = good.clone();
    nul.result_json = "{\"x\":\"\0\"}".into();
    assert_eq!(
        c.submit_result(nul).await.unwrap_err().code(),
        Code::InvalidArgument
    );

    // Failure reports for unknown jobs.
    assert_eq!(
        c.report_failure(pb::FailureRequest {
            worker_id: worker_id.clone(),
            job_id: "nope".into(),
            error: "x".into()
        })
        .await
        .unwrap_err()
        .code(),
        Code::NotFound
    );
    // Health service answers.
    let status = c
        .get_status(pb::StatusRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(status.run, "v");
    server.stop().await;
}
