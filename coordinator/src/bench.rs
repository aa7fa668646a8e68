//! `dexopt bench coordinator`: jobs per second through gRPC and the database with trivial
//! evaluations (each fake worker answers a lease at once with a result derived from the job
//! id), to show the coordinator is not the bottleneck for a hundred workers.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use dexopt_proto::v1 as pb;
use dexopt_worker::convert::JobSpec;
use dexopt_worker::job_loop::client;
use dexopt_worker::{Objective, PlannerSettings};

use crate::driver::drive;
use crate::error::Result;
use crate::run::{Timing, open_run, resolve_anatomies};
use crate::server::{ServerOptions, serve};
use crate::settings::{AsaSettings, BudgetSchedule, RunSettings};
use crate::storage::{AnyStore, Storage};

#[derive(Clone, Debug)]
pub struct CoordinatorBench {
    pub db: String,
    pub workers: usize,
    pub seconds: f64,
}

#[derive(Clone, Debug)]
pub struct BenchReport {
    pub workers: usize,
    pub seconds: f64,
    pub results: u64,
    pub iterations: u64,
    pub stored: u64,
}

fn fake_result(worker_id: &str, job: &JobSpec) -> pb::SubmitRequest {
    let h = dexopt_common::rng::mix64(
        job.job_id
            .bytes()
            .fold(0u64, |a, b| a.rotate_left(5) ^ u64::from(b)),
    );
    let l = (h % 1000) as f64 / 1000.0;
    let r = ((h >> 10) % 1000) as f64 / 1000.0;
    let arm = |name: &str, v: f64| pb::ArmScore {
        arm: name.into(),
        rvdsa_sr: v,
        voxel_coverage: v / 4.0,
        ..Default::default()
    };
    let mut req = pb::SubmitRequest {
        worker_id: worker_id.to_string(),
        job_id: job.job_id.clone(),
        design: Some(dexopt_worker::convert::design_to(&job.request.design)),
        anatomy_hash: job.anatomy_hash.clone(),
        budget: job.request.budget,
        seed: job.request.seed,
        rvdsa_sr: 0.5 * (l + r),
        voxel_coverage: (l + r) / 8.0,
        arms: vec![arm("left", l), arm("right", r)],
        elapsed_s: 0.0,
        result_json: String::new(),
    };
    req.result_json = dexopt_worker::convert::result_echo(&req);
    req
}

/// The longest coordinator bench, seconds (a day).
pub const MAX_SECONDS: f64 = 86_400.0;

pub async fn run(cfg: &CoordinatorBench) -> Result<BenchReport> {
    // (Before anything is prepared or stored; `Duration::from_secs_f64` would panic.)
    if !(cfg.seconds > 0.0 && cfg.seconds <= MAX_SECONDS) {
        return Err(crate::error::CoordinatorError::InvalidSetting {
            field: "seconds",
            reason: format!("{} is not in (0, {MAX_SECONDS}]", cfg.seconds),
        });
    }
    if !(1..=1024).contains(&cfg.workers) {
        return Err(crate::error::CoordinatorError::InvalidSetting {
            field: "workers",
            reason: format!("{} is not in 1 ..= 1024", cfg.workers),
        });
    }
    let store = Arc::new(AnyStore::connect(&cfg.db).await?);
    let names: Vec<String> = (0..5)
        .map(dexopt_common::anatomy::synthetic::name)
        .collect();
    let (anatomies, blobs): (Vec<_>, Vec<_>) = resolve_anatomies(&names)?.into_iter().unzip();
    let settings = RunSettings {
        anatomies,
        iterations: 1_000_000,
        seed: 1,
        budget: BudgetSchedule {
            initial: 1,
            step: 0,
        },
        planner: PlannerSettings::default(),
        objective: Objective::Rvdsa,
        asa: AsaSettings::default(),
        evaluator: dexopt_worker::EVALUATOR_REVISION,
        robot: Default::default(),
    };
    let run_name = format!("bench-{}", crate::local::random_token());
    let (hub, events) = open_run(&*store, &run_name, settings, blobs, Timing::default()).await?;
    let token = crate::local::random_token();
    let server = serve(
        hub.clone(),
        store.clone(),
        ServerOptions {
            listen: "127.0.0.1:0".parse().expect("valid address"),
            token: token.clone(),
            tls: None,
        },
    )
    .await?;
    let driver = tokio::spawn(drive(hub.clone(), store.clone(), events, None));
    let url = format!("http://{}", server.addr);
    let results = Arc::new(AtomicU64::new(0));
    let stop_at = Instant::now() + Duration::from_secs_f64(cfg.seconds);
    let mut tasks = Vec::new();
    for i in 0..cfg.workers {
        let mut c = client(&url, &token, None)?;
        let results = results.clone();
        tasks.push(tokio::spawn(async move {
            let id = c
                .register(pb::RegisterRequest {
                    name: format!("bench{i}"),
                    cores: 128,
                    slots: 1,
                    version: dexopt_worker::evaluator_version(),
                })
                .await
                .ok()?
                .into_inner()
                .worker_id;
            while Instant::now() < stop_at {
                let jobs = c
                    .lease_jobs(pb::LeaseRequest {
                        worker_id: id.clone(),
                        max_jobs: 1,
                    })
                    .await
                    .ok()?
                    .into_inner()
                    .jobs;
                if jobs.is_empty() {
                    tokio::time::sleep(Duration::from_millis(5)).await;
                }
                for j in jobs {
                    let spec = JobSpec::try_from(j).ok()?;
                    if c.submit_result(fake_result(&id, &spec)).await.is_ok() {
                        results.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }
            Some(())
        }));
    }
    let start = Instant::now();
    for t in tasks {
        let _ = t.await;
    }
    let secs = start.elapsed().as_secs_f64();
    let iterations = hub.progress.lock().unwrap().iteration;
    driver.abort();
    server.stop().await;
    let stored = store.evaluations(hub.run_id).await?.len() as u64;
    Ok(BenchReport {
        workers: cfg.workers,
        seconds: secs,
        results: results.load(Ordering::Relaxed),
        iterations,
        stored,
    })
}
