//! The service end to end: an in-process cluster (coordinator and workers on port 0, real gRPC
//! over loopback, real SQLite), compared against a sequential reference computed directly.

mod common;

use std::net::SocketAddr;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use dexopt_common::anatomy;
use dexopt_common::environment::Environment;
use dexopt_common::robot::RobotModel;
use dexopt_coordinator::asa::{Asa, evaluation_seed};
use dexopt_coordinator::driver::drive;
use dexopt_coordinator::export::{Results, export};
use dexopt_coordinator::run::{Timing, open_run, resolve_anatomies};
use dexopt_coordinator::server::{ServerHandle, ServerOptions, serve};
use dexopt_coordinator::settings::{AsaSettings, BudgetSchedule, RunSettings};
use dexopt_coordinator::storage::{SqliteStore, Storage};
use dexopt_worker::evaluate::EvalOptions;
use dexopt_worker::job_loop::{WorkerConfig, run_worker};
use dexopt_worker::{EvalRequest, Objective, PlannerSettings, evaluate, thread_pool};
use tokio::sync::watch;

const ANATOMIES: [&str; 2] = ["synthetic-3", "synthetic-1"];
const TOKEN: &str = "test-token";

fn settings(iterations: u64) -> (RunSettings, Vec<Vec<u8>>) {
    settings_with_budget(iterations, 1500)
}

fn settings_with_budget(iterations: u64, initial_budget: u64) -> (RunSettings, Vec<Vec<u8>>) {
    settings_with(iterations, initial_budget, 17)
}

fn settings_with(iterations: u64, initial_budget: u64, seed: u64) -> (RunSettings, Vec<Vec<u8>>) {
    let names: Vec<String> = ANATOMIES.iter().map(|s| s.to_string()).collect();
    let (anatomies, blobs): (Vec<_>, Vec<_>) =
        resolve_anatomies(&names).unwrap().into_iter().unzip();
    (
        RunSettings {
            anatomies,
            iterations,
            seed,
            budget: BudgetSchedule {
                initial: initial_budget,
                step: 100,
            },
            planner: PlannerSettings {
                batch_size: 32,
                ..PlannerSettings::default()
            },
            objective: Objective::Rvdsa,
            asa: AsaSettings {
                anneal_iterations: 40,
                ..AsaSettings::default()
            },
            evaluator: dexopt_worker::EVALUATOR_REVISION,
            robot: robot(),
        },
        blobs,
    )
}

/// Not the SPEC's robot (slimmer inner tubes, a shorter insertion range), so that every
/// cluster test proves the robot reaches the workers: the sequential reference evaluates with
/// it directly, and a worker that scored the SPEC's robot would leave its trajectory.
fn robot() -> RobotModel {
    let mut r = RobotModel::default();
    r.left.inner_radius = 1.0;
    r.right.inner_radius = 0.9;
    r.insertion_max = 24.0;
    r
}

/// The run's anatomies, prepared.
fn environments() -> Vec<Environment> {
    ANATOMIES
        .iter()
        .map(|n| Environment::new(&anatomy::load(n).unwrap()))
        .collect()
}

/// One evaluation with the run's planner settings.
fn evaluate_in(
    env: &Environment,
    s: &RunSettings,
    design: dexopt_common::robot::Design,
    budget: u64,
    seed: u64,
    pool: &rayon::ThreadPool,
) -> dexopt_worker::Evaluation {
    let req = EvalRequest {
        design,
        budget,
        seed,
        planner: s.planner,
        objective: s.objective,
    };
    evaluate(env, &s.robot, &req, &EvalOptions::default(), pool, None).unwrap()
}

/// Settings whose first job is long: a seed whose initial design does not collide at its start
/// configuration on either anatomy (that of seed 17 does, and scores 0 at once), and a budget
/// of 2e6 nodes per arm, which takes one thread tens of seconds.
fn long_first_job() -> (RunSettings, Vec<Vec<u8>>) {
    let envs = environments();
    let pool = thread_pool(1).unwrap();
    for seed in 1..1000 {
        let (s, blobs) = settings_with(1, 2_000_000, seed);
        let design = Asa::new(s.asa, s.seed).initial();
        let free = envs.iter().all(|env| {
            let e = evaluate_in(env, &s, design, 1, 1, &pool);
            e.arms.iter().all(|a| !a.start_collides)
        });
        if free {
            return (s, blobs);
        }
    }
    panic!("no seed below 1000 has an initial design with a free start");
}

/// The sequential trajectory, evaluated directly: `(candidate, value, accepted)` per
/// iteration. An independent oracle for the speculative, distributed pipeline.
fn reference(s: &RunSettings) -> &'static Vec<([f64; 3], f64, bool)> {
    static REF: OnceLock<Vec<([f64; 3], f64, bool)>> = OnceLock::new();
    REF.get_or_init(|| {
        let envs = environments();
        let pool = thread_pool(2).unwrap();
        let f = |design, i: u64| {
            envs.iter()
                .map(|env| {
                    evaluate_in(
                        env,
                        s,
                        design,
                        s.budget.at(i),
                        evaluation_seed(s.seed, i),
                        &pool,
                    )
                    .rvdsa_sr
                })
                .sum::<f64>()
                / envs.len() as f64
        };
        let asa = Asa::new(s.asa, s.seed);
        let x0 = asa.initial();
        let v0 = f(x0, 0);
        let mut out = vec![(x0.to_array(), v0, true)];
        let mut state = asa.initial_state(x0, v0);
        for i in 1..=s.iterations {
            let c = asa.candidate(&state, i);
            let v = f(c, i);
            let (next, acc) = asa.decide(&state, i, c, v);
            out.push((c.to_array(), v, acc));
            state = next;
        }
        out
    })
}

struct Cluster {
    store: Arc<SqliteStore>,
    addr: SocketAddr,
    stop: watch::Sender<bool>,
    workers:
        Vec<tokio::task::JoinHandle<dexopt_worker::Result<dexopt_worker::job_loop::WorkerSummary>>>,
    driver: tokio::task::JoinHandle<dexopt_coordinator::Result<dexopt_coordinator::asa::AsaState>>,
    hub: Arc<dexopt_coordinator::hub::Hub>,
    /// When the server began to listen.
    serving_since: std::time::Instant,
    /// Serving until this is stopped or dropped.
    server: Option<ServerHandle>,
}

async fn cluster(workers: usize, iterations: u64, heartbeat_ms: u64) -> Cluster {
    cluster_with(workers, settings(iterations), heartbeat_ms).await
}

async fn cluster_with(
    workers: usize,
    settings: (RunSettings, Vec<Vec<u8>>),
    heartbeat_ms: u64,
) -> Cluster {
    cluster_at("127.0.0.1:0", workers, settings, heartbeat_ms).await
}

async fn cluster_at(
    listen: &str,
    workers: usize,
    (s, blobs): (RunSettings, Vec<Vec<u8>>),
    heartbeat_ms: u64,
) -> Cluster {
    let (store, _) = common::sqlite().await;
    let store = Arc::new(store);
    let timing = Timing {
        heartbeat_ms,
        ..Timing::default()
    };
    let (hub, events) = open_run(&*store, "t", s, blobs, timing).await.unwrap();
    let server = serve(
        hub.clone(),
        store.clone(),
        ServerOptions {
            listen: listen.parse().unwrap(),
            token: TOKEN.into(),
            tls: None,
        },
    )
    .await
    .unwrap();
    let serving_since = std::time::Instant::now();
    let addr = server.addr;
    let (stop, rx) = watch::channel(false);
    let ws = (0..workers)
        .map(|i| spawn_worker(addr, i, rx.clone()))
        .collect();
    let driver = tokio::spawn(drive(hub.clone(), store.clone(), events, None));
    Cluster {
        store,
        addr,
        stop,
        workers: ws,
        driver,
        hub,
        serving_since,
        server: Some(server),
    }
}

fn spawn_worker(
    addr: SocketAddr,
    i: usize,
    rx: watch::Receiver<bool>,
) -> tokio::task::JoinHandle<dexopt_worker::Result<dexopt_worker::job_loop::WorkerSummary>> {
    let cfg = WorkerConfig {
        coordinator: format!("http://{addr}"),
        token: TOKEN.into(),
        name: format!("t{i}"),
        threads: 1,
        slots: 1,
        tls_ca: None,
        exit_when_finished: true,
        alive_file: None,
    };
    tokio::spawn(run_worker(cfg, rx))
}

async fn trajectory<S: Storage>(store: &S) -> Vec<([f64; 3], f64, bool)> {
    export(store, "t", Results::Omit)
        .await
        .unwrap()
        .iterations
        .iter()
        .map(|i| (i.design, i.objective, i.accepted))
        .collect()
}

/// Every decided iteration has exactly one non-speculative evaluation per anatomy, and it
/// is the decided candidate's.
async fn no_evaluation_missing_or_duplicated<S: Storage>(store: &S) {
    let e = export(store, "t", Results::Omit).await.unwrap();
    for it in &e.iterations {
        let mine: Vec<_> = e
            .evaluations
            .iter()
            .filter(|v| v.iteration == it.iteration && !v.speculative)
            .collect();
        assert_eq!(mine.len(), ANATOMIES.len(), "iteration {}", it.iteration);
        assert!(mine.iter().all(|v| v.design == it.design));
        let mean = mine.iter().map(|v| v.rvdsa_sr).sum::<f64>() / mine.len() as f64;
        assert_eq!(mean, it.objective);
    }
    let mut keys: Vec<_> = e
        .evaluations
        .iter()
        .map(|v| (v.iteration, v.design.map(f64::to_bits), v.anatomy.clone()))
        .collect();
    let n = keys.len();
    keys.sort();
    keys.dedup();
    assert_eq!(keys.len(), n, "duplicated evaluations");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn one_and_three_workers_follow_the_sequential_trajectory() {
    let (s, _) = settings(8);
    let want = reference(&s);
    for workers in [1usize, 3] {
        let c = cluster(workers, 8, 500).await;
        let state = c.driver.await.unwrap().unwrap();
        assert_eq!(state.iteration, 8);
        for w in c.workers {
            w.await.unwrap().unwrap();
        }
        assert_eq!(&trajectory(&*c.store).await, want, "{workers} workers");
        no_evaluation_missing_or_duplicated(&*c.store).await;
        let _ = c.stop.send(true);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_killed_worker_loses_nothing() {
    let (s, _) = settings(8);
    let want = reference(&s);
    // One worker alone, killed while it holds its first lease: the first iteration's job,
    // which the run needs, so the lease must be re-queued. (Killing "one of two busy workers"
    // raced: the victim could by then hold a speculative job that was later cancelled, whose
    // expired lease is rightly dropped, not re-queued.) Jobs take milliseconds, so the lease
    // is polled every millisecond.
    let mut c = cluster(1, 8, 150).await;
    let t0 = std::time::Instant::now();
    loop {
        let counts = c.hub.scheduler.lock().unwrap().counts();
        if counts.leased >= 1 {
            assert_eq!(counts.done, 0, "the first lease was missed: {counts:?}");
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the worker never leased a job"
        );
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    c.workers.remove(0).abort();
    c.workers.push(spawn_worker(c.addr, 1, c.stop.subscribe()));
    let state = c.driver.await.unwrap().unwrap();
    assert_eq!(state.iteration, 8);
    let counts = c.hub.scheduler.lock().unwrap().counts();
    assert!(
        counts.requeued >= 1,
        "the killed worker's lease was never re-queued: {counts:?}"
    );
    assert_eq!(
        counts.failed, 0,
        "a lost worker must not count as a failure"
    );
    assert_eq!(&trajectory(&*c.store).await, want);
    no_evaluation_missing_or_duplicated(&*c.store).await;
    let _ = c.stop.send(true);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_cancelled_job_is_dropped_not_finished() {
    // One job of 2e6 nodes per arm on one thread takes tens of seconds; cancelled, it must
    // stop within a heartbeat and one planner batch. It is cancelled once it is running.
    let mut c = cluster_with(1, long_first_job(), 100).await;
    let t0 = std::time::Instant::now();
    while c.hub.scheduler.lock().unwrap().counts().leased == 0 {
        assert!(t0.elapsed() < Duration::from_secs(60), "nothing was leased");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    c.hub.scheduler.lock().unwrap().cancel_all();
    // The worker stops heartbeating the job it dropped, so its lease expires and, being
    // cancelled, is removed rather than re-queued.
    while c.hub.scheduler.lock().unwrap().counts().leased > 0 {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "the cancelled job was never dropped"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let _ = c.stop.send(true);
    let summary = c.workers.remove(0).await.unwrap().unwrap();
    assert_eq!(summary.jobs_cancelled, 1, "{summary:?}");
    assert_eq!(summary.jobs_done, 0, "{summary:?}");
    c.driver.abort();
    let e = export(&*c.store, "t", Results::Include).await.unwrap();
    assert!(e.evaluations.is_empty(), "a cancelled job was stored");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn workers_exit_when_the_coordinator_stops_after_the_run() {
    // Three one-slot workers keep speculative jobs running up to the end of the run; the
    // server then goes as `dexopt coordinator` does. Every worker must have heard that the run
    // is over (or it would wait for the gone coordinator forever) and exit.
    let mut c = cluster_with(3, settings(4), 100).await;
    let state = (&mut c.driver).await.unwrap().unwrap();
    assert_eq!(state.iteration, 4);
    c.hub
        .wait_until_workers_told(c.serving_since, Duration::from_secs(60))
        .await;
    all_told(&c.hub);
    c.server.take().unwrap().stop().await;
    for w in c.workers.drain(..) {
        tokio::time::timeout(Duration::from_secs(60), w)
            .await
            .expect("a worker did not exit after the coordinator stopped")
            .unwrap()
            .unwrap();
    }
    no_evaluation_missing_or_duplicated(&*c.store).await;
    // Opened again (a coordinator served on after the run, or rescheduled), the finished run
    // shows its stored progress at once: it decides nothing more that would fill it in.
    let (s, blobs) = settings(4);
    let (hub, events) = open_run(&*c.store, "t", s, blobs, Timing::default())
        .await
        .unwrap();
    let again = drive(hub.clone(), c.store.clone(), events, None)
        .await
        .unwrap();
    assert_eq!(again, state);
    let p = hub.progress.lock().unwrap().clone();
    assert_eq!((p.iteration, p.iterations), (4, 4));
    assert_eq!(
        (p.best_objective, p.best_design),
        (state.best_value, state.best)
    );
    assert_eq!(p.accepted, state.accepted);
    assert!(p.evaluations >= 5, "{p:?}");
    // And so do its metrics, the best labelled with the run's objective.
    let text = dexopt_coordinator::metrics::render(&hub);
    assert!(text.contains("dexopt_iteration{run=\"t\"} 4\n"), "{text}");
    assert!(
        text.contains(&format!(
            "dexopt_best_objective{{run=\"t\",objective=\"rvdsa\"}} {}\n",
            state.best_value
        )),
        "{text}"
    );
}

/// Every worker the hub still counts as live has been told that the run is over.
fn all_told(hub: &dexopt_coordinator::hub::Hub) {
    let s = hub.scheduler.lock().unwrap();
    let live = s.lease_timeout() + hub.reconnect_window();
    assert!(
        s.all_told_finished(std::time::Instant::now(), live),
        "the coordinator stopped waiting before every worker was told"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_worker_backing_off_while_a_resumed_run_ends_at_once_is_told() {
    // A coordinator restarted on a run whose evaluations were all stored finishes at once,
    // while its workers, which kept retrying while it was down, wait up to their longest
    // retry interval before they call again. It must serve on until they have heard that the
    // run is over, or they would wait for it forever (a CI failure of crash.rs).
    let mut c = cluster_with(1, settings(1), 100).await;
    (&mut c.driver).await.unwrap().unwrap();
    c.hub
        .wait_until_workers_told(c.serving_since, Duration::from_secs(60))
        .await;
    c.server.take().unwrap().stop().await;
    let first = c.workers.remove(0);
    tokio::time::timeout(Duration::from_secs(60), first)
        .await
        .expect("the first worker did not exit")
        .unwrap()
        .unwrap();
    // A worker of the run, retrying against the address while no coordinator listens there
    // (an address of its own, so that no other test's server takes the port meanwhile).
    let addr = {
        let l = std::net::TcpListener::bind("127.0.0.3:0").unwrap();
        l.local_addr().unwrap()
    };
    let (_stop, rx) = watch::channel(false);
    let waiting = spawn_worker(addr, 9, rx);
    // The coordinator's downtime, not a synchronisation: long enough for the worker's
    // retries to back off to their longest interval (0.1 s doubling: 6.3 s in all).
    tokio::time::sleep(dexopt_worker::job_loop::MAX_RETRY_INTERVAL + Duration::from_secs(2)).await;
    // The restart on the same address: the run is decided from the store alone.
    let (s, blobs) = settings(1);
    let (hub, events) = open_run(
        &*c.store,
        "t",
        s,
        blobs,
        Timing {
            heartbeat_ms: 100,
            ..Timing::default()
        },
    )
    .await
    .unwrap();
    let server = serve(
        hub.clone(),
        c.store.clone(),
        ServerOptions {
            listen: addr,
            token: TOKEN.into(),
            tls: None,
        },
    )
    .await
    .unwrap();
    let serving_since = std::time::Instant::now();
    drive(hub.clone(), c.store.clone(), events, None)
        .await
        .unwrap();
    hub.wait_until_workers_told(serving_since, Duration::from_secs(60))
        .await;
    all_told(&hub);
    server.stop().await;
    let summary = tokio::time::timeout(Duration::from_secs(60), waiting)
        .await
        .expect("a worker that was backing off when the run ended was never told")
        .unwrap()
        .unwrap();
    assert_eq!(summary.jobs_done, 0, "{summary:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_restart_with_a_shorter_heartbeat_waits_for_the_longer_one_until_it_is_safe() {
    // A predecessor's busy workers first call back at the interval it gave them. So a
    // coordinator restarted with a shorter `--heartbeat-ms` keeps the longer one stored (for a
    // coordinator restarted again meanwhile) and in its reconnect window, and stores its own
    // once no worker can still be calling at the old one: the window plus one old interval.
    use dexopt_worker::job_loop::reconnect_window;
    let (store, _) = common::sqlite().await;
    let store = Arc::new(store);
    let timing = |heartbeat_ms| Timing {
        heartbeat_ms,
        ..Timing::default()
    };
    let stored = |store: Arc<SqliteStore>, run: &'static str| async move {
        store
            .get_run(run)
            .await
            .unwrap()
            .unwrap()
            .serving_heartbeat_ms
    };
    // The window follows the longer interval (6 s: past the 5 s retry cap).
    let (s, blobs) = settings(1);
    let (hub, _events) = open_run(&*store, "u", s, blobs, timing(6_000))
        .await
        .unwrap();
    assert_eq!(
        hub.predecessor_heartbeat_ms, 0,
        "a new run has no predecessor"
    );
    assert_eq!(stored(store.clone(), "u").await, Some(6_000));
    drop(hub); // releases the run's lock, as a killed coordinator's process does
    let (s, blobs) = settings(1);
    let (hub, _events) = open_run(&*store, "u", s, blobs, timing(100)).await.unwrap();
    assert_eq!(hub.predecessor_heartbeat_ms, 6_000);
    assert_eq!(
        hub.reconnect_window(),
        reconnect_window(Duration::from_secs(6))
    );
    assert_eq!(
        stored(store.clone(), "u").await,
        Some(6_000),
        "kept while unsafe"
    );
    drop(hub);
    // `dexopt optimize`'s own workers: nobody else reaches it, so it never lowers the value.
    let (s, blobs) = settings(1);
    let local = Timing {
        remote_workers: false,
        ..timing(100)
    };
    let (hub, _events) = open_run(&*store, "u", s, blobs, local).await.unwrap();
    assert_eq!(hub.heartbeat_to_settle(Duration::from_secs(3600)), None);
    drop(hub);

    // Lowered by the driver after the window plus the old interval (3 s: 11 s + 3 s).
    let (s, blobs) = settings(1);
    let (hub, _events) = open_run(&*store, "t", s, blobs, timing(3_000))
        .await
        .unwrap();
    drop(hub);
    let (s, blobs) = settings(1);
    let opened = std::time::Instant::now();
    let (hub, events) = open_run(&*store, "t", s, blobs, timing(100)).await.unwrap();
    let safe = reconnect_window(Duration::from_secs(3)) + Duration::from_secs(3);
    assert_eq!(
        hub.heartbeat_to_settle(safe - Duration::from_millis(1)),
        None
    );
    assert_eq!(hub.heartbeat_to_settle(safe), Some(100));
    // No workers: the driver waits for evaluations for ever, and lowers the stored interval
    // once it has served that long.
    let driver = tokio::spawn(drive(hub.clone(), store.clone(), events, None));
    let deadline = opened + safe + Duration::from_secs(30);
    // One read per round: a second read could see the driver's write that the first missed.
    loop {
        let now = stored(store.clone(), "t").await;
        if now == Some(100) {
            break;
        }
        assert_eq!(now, Some(3_000));
        assert!(
            std::time::Instant::now() < deadline,
            "the stored heartbeat was never lowered"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(
        opened.elapsed() >= safe,
        "lowered after {:?}",
        opened.elapsed()
    );
    driver.abort();
    let _ = driver.await;
    // A longer heartbeat than the stored one: stored at once, nothing to wait for.
    let (s, blobs) = settings(1);
    let (hub, _events) = open_run(&*store, "t", s, blobs, timing(3_000))
        .await
        .unwrap();
    assert_eq!(hub.predecessor_heartbeat_ms, 100);
    assert_eq!(
        hub.reconnect_window(),
        reconnect_window(Duration::from_secs(3))
    );
    assert_eq!(hub.heartbeat_to_settle(Duration::from_secs(3600)), None);
    assert_eq!(stored(store.clone(), "t").await, Some(3_000));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_restarted_coordinator_adopts_the_jobs_in_flight() {
    // One one-slot worker busy with a 2e6-node job (tens of seconds) when the coordinator goes
    // and comes back on the same address. A busy worker does not poll for leases, so only its
    // heartbeats can tell the new coordinator that the job is already running.
    let (s, blobs) = long_first_job();
    // On an address of its own: another test's coordinator could otherwise take the port while
    // this one is down, and the worker would talk to it. The first coordinator asks for
    // heartbeats every 4 s, the second every 100 ms.
    let mut c = cluster_at("127.0.0.2:0", 1, (s.clone(), blobs.clone()), 4_000).await;
    let t0 = std::time::Instant::now();
    while c.hub.scheduler.lock().unwrap().counts().leased == 0 {
        assert!(t0.elapsed() < Duration::from_secs(60), "nothing was leased");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    // The coordinator goes: its driver at once, its server closing every connection (an
    // in-process abort would leave the connection tasks serving the old state); the store
    // keeps what was written.
    c.driver.abort();
    c.server.take().unwrap().stop().await;
    let timing = Timing {
        heartbeat_ms: 100,
        ..Timing::default()
    };
    let (hub, events) = open_run(&*c.store, "t", s, blobs, timing).await.unwrap();
    let server = loop {
        let opts = ServerOptions {
            listen: c.addr,
            token: TOKEN.into(),
            tls: None,
        };
        match serve(hub.clone(), c.store.clone(), opts).await {
            Ok(server) => break server,
            // The old listener may take a moment to close.
            Err(e) => {
                assert!(t0.elapsed() < Duration::from_secs(60), "cannot listen: {e}");
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        }
    };
    let driver = tokio::spawn(drive(hub.clone(), c.store.clone(), events, None));
    while hub.scheduler.lock().unwrap().active_workers() == 0 {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "the worker never registered again"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let registered = std::time::Instant::now();
    loop {
        let counts = hub.scheduler.lock().unwrap().counts();
        if counts.adopted > 0 {
            // Registered again, the worker heartbeats at once and at the new interval; it used
            // to wait one more tick of the old one (4 s; 3 s leaves room for a loaded machine).
            assert!(
                registered.elapsed() < Duration::from_secs(3),
                "adopted {:?} after the worker registered again",
                registered.elapsed()
            );
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "the job in flight was never adopted: {counts:?}"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let counts = hub.scheduler.lock().unwrap().counts();
    assert_eq!(
        (counts.leased, counts.queued),
        (1, 1),
        "the running job is leased to its worker, the other one waits: {counts:?}"
    );
    let _ = c.stop.send(true);
    let summary = c.workers.remove(0).await.unwrap().unwrap();
    assert_eq!(summary.jobs_done, 0, "{summary:?}");
    driver.abort();
    server.stop().await;
}

/// The library face of the run lock: a second `open_run` on a live run is refused after the
/// lock wait, and one that starts while the lock is being given up gets it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn open_run_refuses_a_live_run_and_waits_for_a_released_one() {
    let (store, _) = common::sqlite().await;
    let (s, blobs) = settings(1);
    let timing = Timing {
        lock_wait_ms: 300,
        ..Timing::default()
    };
    let (hub, _events) = open_run(&store, "t", s.clone(), blobs.clone(), timing)
        .await
        .unwrap();
    let err = open_run(&store, "t", s.clone(), blobs.clone(), timing)
        .await
        .err()
        .expect("a second coordinator on a live run");
    assert!(
        matches!(err, dexopt_coordinator::CoordinatorError::RunLocked { .. }),
        "{err}"
    );
    // Released while the next one waits: it gets the run.
    let waiting = Timing {
        lock_wait_ms: 30_000,
        ..Timing::default()
    };
    let next = tokio::spawn({
        let store = store.clone();
        async move { open_run(&store, "t", s, blobs, waiting).await.map(|_| ()) }
    });
    // (Only so that the release likely falls inside the wait; the outcome does not depend on it.)
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(!next.is_finished(), "the run was taken while still locked");
    drop(hub);
    next.await.unwrap().unwrap();
}

/// A resume may ask for more iterations, or fewer down to those already decided; below
/// that it is refused (the driver would take the run for finished and tell the workers so),
/// and the stored count is left as it was.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resume_cannot_end_a_run_before_its_decided_iterations() {
    let (store, _) = common::sqlite().await;
    let timing = Timing::default();
    let (s, blobs) = settings(5);
    let (hub, _events) = open_run(&store, "t", s, blobs.clone(), timing)
        .await
        .unwrap();
    for iteration in 0..=3 {
        store
            .insert_iteration(&dexopt_coordinator::storage::IterationRecord {
                run_id: hub.run_id,
                iteration,
                candidate: [1.0; 3],
                objective: 0.5,
                accepted: true,
                current: [1.0; 3],
                current_objective: 0.5,
                best: [1.0; 3],
                best_objective: 0.5,
                budget: 100,
                temperature: 1.0,
                acceptance_temperature: 1.0,
                state: "{}".into(),
                created_ms: 0,
            })
            .await
            .unwrap();
    }
    drop(hub);
    let stored_iterations = |store: SqliteStore| async move {
        let rec = store.get_run("t").await.unwrap().unwrap();
        serde_json::from_str::<RunSettings>(&rec.settings)
            .unwrap()
            .iterations
    };
    let err = open_run(&store, "t", settings(2).0, blobs.clone(), timing)
        .await
        .err()
        .expect("ending before decided iterations");
    assert!(
        matches!(
            err,
            dexopt_coordinator::CoordinatorError::SettingsConflict { .. }
        ) && err.to_string().contains("3 are already decided"),
        "{err}"
    );
    assert_eq!(stored_iterations(store.clone()).await, 5);
    for (ask, then) in [(3, 3), (9, 9)] {
        let (hub, _events) = open_run(&store, "t", settings(ask).0, blobs.clone(), timing)
            .await
            .unwrap();
        drop(hub);
        assert_eq!(stored_iterations(store.clone()).await, then);
    }
}

/// `dexopt optimize`'s library face ends with its workers' error when all of them fail
/// (here: a thread count the pools refuse), instead of waiting for results forever.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn local_optimisation_ends_when_every_worker_fails() {
    let (store, _) = common::sqlite().await;
    let (s, blobs) = settings(2);
    let opts = dexopt_coordinator::local::LocalOptions {
        run: "t".into(),
        settings: s,
        blobs,
        workers: 2,
        threads_per_worker: 5000,
        timing: Timing::default(),
    };
    let err = tokio::time::timeout(
        Duration::from_secs(60),
        dexopt_coordinator::local::optimize(Arc::new(store), opts, None),
    )
    .await
    .expect("the run ended")
    .expect_err("an error");
    assert!(
        matches!(err, dexopt_coordinator::CoordinatorError::Worker(_))
            && err.to_string().contains("threads"),
        "{err}"
    );
}

/// A coordinator whose run lock is taken from under it (here: the SQLite lock directory
/// deleted, so that a second coordinator could lock a new file) stops driving instead of
/// writing beside the next holder, and leaves the run's status to that holder.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_driver_that_lost_its_run_lock_stops() {
    let (store, url) = common::sqlite().await;
    let store = Arc::new(store);
    let (s, blobs) = settings(3);
    let timing = Timing {
        lock_check_ms: 20,
        ..Timing::default()
    };
    let (hub, events) = open_run(&*store, "t", s, blobs, timing).await.unwrap();
    // No worker: the driver only waits for the first results.
    let driver = tokio::spawn(drive(hub.clone(), store.clone(), events, None));
    let db = url.strip_prefix("sqlite://").unwrap();
    std::fs::remove_dir_all(format!("{db}.locks")).unwrap();
    let err = tokio::time::timeout(Duration::from_secs(60), driver)
        .await
        .expect("the driver stops")
        .unwrap()
        .expect_err("a lost lock ends the driver");
    assert!(
        matches!(
            err,
            dexopt_coordinator::CoordinatorError::RunLockLost { .. }
        ),
        "{err}"
    );
    let run = store.get_run("t").await.unwrap().unwrap();
    assert_eq!(
        run.status, "running",
        "the status is the next holder's to write"
    );
    assert!(store.iterations(run.id).await.unwrap().is_empty());
}

/// A resume reads the decisions back in order, each holding the state after it: a gap in the
/// iterations, or a state of another iteration, is refused as corrupt instead of skipping or
/// repeating iterations.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resume_refuses_decisions_with_a_gap_or_a_foreign_state() {
    use dexopt_coordinator::asa::AsaState;
    use dexopt_coordinator::storage::IterationRecord;
    let row = |run_id: i64, i: u64, state_iteration: u64| {
        let d = [10.0, 20.0, 30.0];
        let state = AsaState {
            iteration: state_iteration,
            current: d,
            current_value: 0.1,
            best: d,
            best_value: 0.1,
            accepted: 0,
            anneal_offset: [0.0; 3],
            history: Vec::new(),
        };
        IterationRecord {
            run_id,
            iteration: i,
            candidate: d,
            objective: 0.1,
            accepted: true,
            current: d,
            current_objective: 0.1,
            best: d,
            best_objective: 0.1,
            budget: 1000,
            temperature: 0.5,
            acceptance_temperature: 0.05,
            state: serde_json::to_string(&state).unwrap(),
            created_ms: 1,
        }
    };
    for (name, rows, want) in [
        ("gap", vec![(0, 0), (2, 2)], "skip from iteration 0 to 2"),
        ("late", vec![(1, 1)], "skip from iteration"),
        (
            "foreign",
            vec![(0, 0), (1, 5)],
            "iteration 1 holds the state of iteration 5",
        ),
    ] {
        let (store, _) = common::sqlite().await;
        let store = Arc::new(store);
        let (s, blobs) = settings(10);
        let (hub, events) = open_run(&*store, name, s, blobs, Timing::default())
            .await
            .unwrap();
        for &(i, si) in &rows {
            store
                .insert_iteration(&row(hub.run_id, i, si))
                .await
                .unwrap();
        }
        let err = drive(hub.clone(), store.clone(), events, None)
            .await
            .expect_err(name)
            .to_string();
        assert!(err.contains(want), "{name}: {err}");
    }
}

/// The real service behind a front that refuses every result for good, as a coordinator
/// whose checks a worker's results fail would (`invalid_argument`), and counts the refusals.
struct RefuseResults {
    inner: dexopt_coordinator::service::CoordinatorService<SqliteStore>,
    refused: Arc<std::sync::atomic::AtomicU32>,
}

#[tonic::async_trait]
impl dexopt_proto::v1::coordinator_server::Coordinator for RefuseResults {
    async fn register(
        &self,
        req: tonic::Request<dexopt_proto::v1::RegisterRequest>,
    ) -> Result<tonic::Response<dexopt_proto::v1::RegisterResponse>, tonic::Status> {
        self.inner.register(req).await
    }
    async fn lease_jobs(
        &self,
        req: tonic::Request<dexopt_proto::v1::LeaseRequest>,
    ) -> Result<tonic::Response<dexopt_proto::v1::LeaseResponse>, tonic::Status> {
        self.inner.lease_jobs(req).await
    }
    async fn heartbeat(
        &self,
        req: tonic::Request<dexopt_proto::v1::HeartbeatRequest>,
    ) -> Result<tonic::Response<dexopt_proto::v1::HeartbeatResponse>, tonic::Status> {
        self.inner.heartbeat(req).await
    }
    async fn submit_result(
        &self,
        _req: tonic::Request<dexopt_proto::v1::SubmitRequest>,
    ) -> Result<tonic::Response<dexopt_proto::v1::SubmitResponse>, tonic::Status> {
        self.refused
            .fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        Err(tonic::Status::invalid_argument(
            "design: does not match the job",
        ))
    }
    async fn report_failure(
        &self,
        req: tonic::Request<dexopt_proto::v1::FailureRequest>,
    ) -> Result<tonic::Response<dexopt_proto::v1::FailureResponse>, tonic::Status> {
        self.inner.report_failure(req).await
    }
    type FetchAnatomyStream = <dexopt_coordinator::service::CoordinatorService<SqliteStore> as dexopt_proto::v1::coordinator_server::Coordinator>::FetchAnatomyStream;
    async fn fetch_anatomy(
        &self,
        req: tonic::Request<dexopt_proto::v1::FetchAnatomyRequest>,
    ) -> Result<tonic::Response<Self::FetchAnatomyStream>, tonic::Status> {
        self.inner.fetch_anatomy(req).await
    }
    async fn get_status(
        &self,
        req: tonic::Request<dexopt_proto::v1::StatusRequest>,
    ) -> Result<tonic::Response<dexopt_proto::v1::StatusResponse>, tonic::Status> {
        self.inner.get_status(req).await
    }
}

/// A result the coordinator refuses for good is reported as the job's failure, not submitted
/// again and again: the same inputs give the same result, so the job is given up after
/// `max_failures` attempts and the run ends with the refusal as its reason, nothing stored.
/// (A real coordinator cannot be made to refuse a real worker's result, hence the front.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_permanently_refused_result_ends_the_run_with_the_reason() {
    use dexopt_proto::v1::coordinator_server::CoordinatorServer;
    let (store, _) = common::sqlite().await;
    let store = Arc::new(store);
    let (s, blobs) = settings(1);
    let timing = Timing {
        max_failures: 2,
        ..Timing::default()
    };
    let (hub, events) = open_run(&*store, "t", s, blobs, timing).await.unwrap();
    let refused = Arc::new(std::sync::atomic::AtomicU32::new(0));
    let front = RefuseResults {
        inner: dexopt_coordinator::service::CoordinatorService {
            hub: hub.clone(),
            store: store.clone(),
        },
        refused: refused.clone(),
    };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let svc = tonic::codegen::InterceptedService::new(
        CoordinatorServer::new(front),
        dexopt_coordinator::service::TokenCheck::new(TOKEN),
    );
    let server = tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(svc)
            .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
    );
    let (stop, rx) = watch::channel(false);
    let worker = spawn_worker(addr, 0, rx);
    let err = tokio::time::timeout(
        Duration::from_secs(120),
        drive(hub.clone(), store.clone(), events, None),
    )
    .await
    .expect("the run ended")
    .expect_err("the run failed");
    match &err {
        dexopt_coordinator::CoordinatorError::JobFailed {
            attempts, error, ..
        } => {
            assert_eq!(*attempts, 2, "{err}");
            assert!(
                error.contains("result refused") && error.contains("does not match the job"),
                "{err}"
            );
        }
        other => panic!("expected JobFailed, got {other}"),
    }
    let e = export(&*store, "t", Results::Include).await.unwrap();
    assert!(e.evaluations.is_empty(), "a refused result was stored");
    let _ = stop.send(true);
    let summary = tokio::time::timeout(Duration::from_secs(60), worker)
        .await
        .expect("the worker stopped")
        .unwrap()
        .unwrap();
    // Each attempt (of either anatomy's job) was one evaluation and one refused submission,
    // reported as a failure.
    assert_eq!(summary.jobs_done, 0, "{summary:?}");
    assert!(summary.jobs_failed >= 2, "{summary:?}");
    assert_eq!(
        u64::from(refused.load(std::sync::atomic::Ordering::SeqCst)),
        summary.jobs_failed,
        "{summary:?}"
    );
    server.abort();
}
