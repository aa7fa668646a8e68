//! `dexopt optimize`, `dexopt coordinator`, `dexopt worker`, `dexopt runs`.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use clap::Args;
use dexopt_common::coverage::cone_angle_deg;
use dexopt_common::robot::RobotModel;
use dexopt_coordinator::driver::drive;
use dexopt_coordinator::export::Results;
use dexopt_coordinator::local::{LocalOptions, optimize};
use dexopt_coordinator::run::{Timing, open_run, resolve_anatomies_for};
use dexopt_coordinator::server::{ServerOptions, serve};
use dexopt_coordinator::settings::{AsaSettings, BudgetSchedule, RunSettings};
use dexopt_coordinator::storage::{AnyStore, Storage, redact};
use dexopt_worker::Objective;
use dexopt_worker::job_loop::{WorkerConfig, run_worker};

use crate::evaluate_cmd::PlannerArgs;

/// Settings that define a run.
#[derive(Args, Clone)]
pub struct RunArgs {
    /// Database: a SQLite path or sqlite://PATH (the default), or postgres://...
    #[arg(long, default_value = "dexopt.db", env = "DEXOPT_DB")]
    pub db: String,
    /// Run name; re-running with the same name resumes it.
    #[arg(long, default_value = "study", env = "DEXOPT_RUN")]
    pub run: String,
    /// Comma-separated anatomies (synthetic-N or manifests).
    #[arg(
        long,
        env = "DEXOPT_ANATOMIES",
        value_delimiter = ',',
        default_value = "synthetic-0,synthetic-1,synthetic-2,synthetic-3,synthetic-4"
    )]
    pub anatomies: Vec<String>,
    /// Robot file (TOML: `insertion_max`, `[left]` / `[right]` with `outer_curvature_max`,
    /// `inner_curvature_max`, `outer_radius`, `inner_radius`, `channel = [x, y]`); values it
    /// leaves out keep the SPEC's robot. Part of the run's identity.
    #[arg(long, env = "DEXOPT_ROBOT")]
    pub robot: Option<PathBuf>,
    /// Design iterations after the initial design.
    #[arg(long, default_value_t = 110, env = "DEXOPT_ITERATIONS")]
    pub iterations: u64,
    #[arg(long, default_value_t = 1, env = "DEXOPT_SEED")]
    pub seed: u64,
    /// Node budget per arm at iteration 0.
    #[arg(long, default_value_t = 20_000, env = "DEXOPT_INITIAL_BUDGET")]
    pub initial_budget: u64,
    /// Node budget increase per iteration.
    #[arg(long, default_value_t = 150, env = "DEXOPT_BUDGET_STEP")]
    pub budget_step: u64,
    #[command(flatten)]
    pub planner: PlannerArgs,
    /// rvdsa | voxel
    #[arg(long, default_value = "rvdsa", env = "DEXOPT_OBJECTIVE")]
    pub objective: Objective,
    /// Annealing time scale in iterations (temperatures reach their final ratio there).
    #[arg(long, default_value_t = 4000, env = "DEXOPT_ANNEAL_ITERATIONS")]
    pub anneal_iterations: u64,
    /// Re-anneal every N iterations (0: off).
    #[arg(long, default_value_t = 0, env = "DEXOPT_REANNEAL")]
    pub reanneal: u64,
    /// Initial generating temperature of each design dimension (a fraction of the design box).
    #[arg(long, default_value_t = AsaSettings::default().t0, env = "DEXOPT_GENERATING_T0")]
    pub generating_t0: f64,
    /// Generating temperatures reach this fraction of their start at --anneal-iterations.
    #[arg(long, default_value_t = AsaSettings::default().final_ratio, env = "DEXOPT_GENERATING_FINAL_RATIO")]
    pub generating_final_ratio: f64,
    /// Initial acceptance temperature in objective units [default: 0.2 for rvdsa (sr), 0.9 for
    /// voxel (a fraction of goal voxels), scaled by the objectives' measured spread]
    #[arg(long, env = "DEXOPT_ACCEPTANCE_T0")]
    pub acceptance_t0: Option<f64>,
    /// The acceptance temperature reaches this fraction of its start at --anneal-iterations.
    #[arg(long, default_value_t = AsaSettings::default().acceptance_final_ratio, env = "DEXOPT_ACCEPTANCE_FINAL_RATIO")]
    pub acceptance_final_ratio: f64,
    /// Probability of a candidate drawn uniformly from the whole design box (SPEC section 6's
    /// asymptotic guarantee needs it above 0).
    #[arg(long, default_value_t = AsaSettings::default().uniform_probability, env = "DEXOPT_UNIFORM_PROBABILITY")]
    pub uniform_probability: f64,
}

impl RunArgs {
    pub fn settings(&self) -> Result<(RunSettings, Vec<Vec<u8>>)> {
        let robot = RobotModel::load_or_spec(self.robot.as_deref())?;
        let resolved = resolve_anatomies_for(&self.anatomies, &robot)?;
        let (anatomies, blobs): (Vec<_>, Vec<_>) = resolved.into_iter().unzip();
        let s = RunSettings {
            anatomies,
            iterations: self.iterations,
            seed: self.seed,
            budget: BudgetSchedule {
                initial: self.initial_budget,
                step: self.budget_step,
            },
            planner: self.planner.settings(),
            objective: self.objective,
            asa: {
                let d = AsaSettings::for_objective(self.objective);
                AsaSettings {
                    t0: self.generating_t0,
                    final_ratio: self.generating_final_ratio,
                    acceptance_t0: self.acceptance_t0.unwrap_or(d.acceptance_t0),
                    acceptance_final_ratio: self.acceptance_final_ratio,
                    anneal_iterations: self.anneal_iterations,
                    uniform_probability: self.uniform_probability,
                    reanneal_interval: self.reanneal,
                }
            },
            evaluator: dexopt_worker::EVALUATOR_REVISION,
            robot,
        };
        s.validate()?;
        Ok((s, blobs))
    }
}

#[derive(Args)]
pub struct OptimizeArgs {
    #[command(flatten)]
    run: RunArgs,
    /// In-process workers (default: one per core, one thread each).
    #[arg(long)]
    local_workers: Option<usize>,
    /// Threads per local worker.
    #[arg(long, default_value_t = 1)]
    threads_per_worker: usize,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

/// Resolves at the next SIGINT or SIGTERM. `docker stop` and a pod's deletion send SIGTERM,
/// and a process that is PID 1 in its container (as `dexopt` is, its image's entrypoint)
/// ignores a signal it has no handler for, so both are handled.
async fn stop_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        if let Ok(mut term) = signal(SignalKind::terminate()) {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
            return;
        }
    }
    let _ = tokio::signal::ctrl_c().await;
}

/// A coordinator stops at once on SIGINT or SIGTERM: every evaluation and decision is
/// committed as it arrives (the design survives SIGKILL, which the crash tests use), so there
/// is nothing to flush, and the same command resumes the run.
fn exit_on_stop_signal() {
    tokio::spawn(async {
        stop_signal().await;
        tracing::warn!(
            "signal: the coordinator exits; the stored run is kept, and the same command resumes it"
        );
        std::process::exit(143);
    });
}

pub fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?)
}

pub fn run_optimize(a: OptimizeArgs) -> Result<()> {
    // (Checked before the anatomies are prepared, which takes a while.)
    let max = dexopt_worker::evaluate::MAX_THREADS;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let workers = a.local_workers.unwrap_or(cores);
    anyhow::ensure!(
        (1..=max).contains(&workers),
        "--local-workers must be in 1 ..= {max}"
    );
    anyhow::ensure!(
        (1..=max).contains(&a.threads_per_worker),
        "--threads-per-worker must be in 1 ..= {max}"
    );
    let (settings, blobs) = a.run.settings()?;
    let iterations = settings.iterations;
    let objective = settings.objective;
    let asa = settings.asa;
    let bar = (!a.quiet).then(|| {
        let b = indicatif::ProgressBar::new(iterations + 1);
        b.set_style(
            indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} it  {msg}  eta {eta}")
                .expect("valid template"),
        );
        b
    });
    let cb_bar = bar.clone();
    let on_progress: dexopt_coordinator::hub::ProgressFn = Box::new(move |p| {
        if let Some(b) = &cb_bar {
            b.set_position(p.iteration + 1);
            b.set_message(format!(
                "best {:.4} at ({:.1}, {:.1}, {:.1})  T {:.2e}  {:.2} evals/s",
                p.best_objective,
                p.best_design[0],
                p.best_design[1],
                p.best_design[2],
                p.temperature,
                p.evaluations_per_s
            ));
        } else {
            tracing::info!(
                iteration = p.iteration,
                best = p.best_objective,
                "iteration"
            );
        }
    });
    let db = a.run.db.clone();
    let name = a.run.run.clone();
    let state = runtime()?.block_on(async move {
        let store = Arc::new(AnyStore::connect(&db).await?);
        let opts = LocalOptions {
            run: name,
            settings,
            blobs,
            workers,
            threads_per_worker: a.threads_per_worker,
            timing: Timing::default(),
        };
        anyhow::Ok(optimize(store, opts, Some(on_progress)).await?)
    })?;
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    let b = state.best;
    println!(
        "run '{}' finished {} iterations",
        a.run.run, state.iteration
    );
    match objective {
        Objective::Rvdsa => println!(
            "best design ({:.3}, {:.3}, {:.3}) mm: RVDSA {:.4} sr, cone angle {:.1} degrees",
            b[0],
            b[1],
            b[2],
            state.best_value,
            cone_angle_deg(state.best_value)
        ),
        Objective::Voxel => println!(
            "best design ({:.3}, {:.3}, {:.3}) mm: voxel coverage {:.4}",
            b[0], b[1], b[2], state.best_value
        ),
    }
    if state.iteration < asa.anneal_iterations {
        // A short run ends while the schedule is still hot: say so, so that its best is not
        // read as a converged optimisation.
        let asa_model = dexopt_coordinator::asa::Asa::new(asa, a.run.seed);
        println!(
            "annealing: unfinished (the schedule spans {} iterations; at iteration {} the \
             acceptance temperature is {:.3e}, {:.1}% of its start); a study sets --iterations \
             near --anneal-iterations",
            asa.anneal_iterations,
            state.iteration,
            asa_model.acceptance_temperature(state.iteration),
            100.0 * asa_model.acceptance_temperature(state.iteration) / asa.acceptance_t0,
        );
    }
    // (Redacted: a Postgres URL may hold a password, and this reaches logs.)
    let db = redact(&a.run.db);
    println!("database: {db}");
    println!(
        "resume or extend: the same command (e.g. with --iterations {}); inspect: dexopt runs show {} --db {db}; export: dexopt runs export {} --db {db} --json",
        (state.iteration * 2).max(1),
        a.run.run,
        a.run.run,
    );
    Ok(())
}

/// The shared token: `--token-file`, else `$DEXOPT_TOKEN`.
fn token(file: &Option<PathBuf>) -> Result<String> {
    let t = match file {
        Some(f) => std::fs::read_to_string(f)
            .with_context(|| format!("cannot read token file {}", f.display()))?,
        None => std::env::var("DEXOPT_TOKEN").unwrap_or_default(),
    };
    let t = t.trim().to_string();
    if t.is_empty() {
        bail!("no token: give --token-file FILE or set DEXOPT_TOKEN");
    }
    Ok(t)
}

#[derive(Args)]
pub struct CoordinatorArgs {
    #[command(flatten)]
    run: RunArgs,
    /// Address to listen on.
    #[arg(long, env = "DEXOPT_LISTEN", default_value = "0.0.0.0:50051")]
    listen: SocketAddr,
    /// File holding the shared token (else $DEXOPT_TOKEN).
    #[arg(long, env = "DEXOPT_TOKEN_FILE")]
    token_file: Option<PathBuf>,
    /// PEM certificate chain for TLS (with --tls-key).
    #[arg(long, env = "DEXOPT_TLS_CERT")]
    tls_cert: Option<PathBuf>,
    #[arg(long, env = "DEXOPT_TLS_KEY")]
    tls_key: Option<PathBuf>,
    /// Also serve /metrics (Prometheus) and /healthz over HTTP here.
    #[arg(long, env = "DEXOPT_METRICS_LISTEN")]
    metrics_listen: Option<SocketAddr>,
    /// Heartbeat interval requested from workers, ms (leases expire after three misses).
    #[arg(long, env = "DEXOPT_HEARTBEAT_MS", default_value_t = 2000,
          value_parser = clap::value_parser!(u64).range(50..=600_000))]
    heartbeat_ms: u64,
    /// Keep serving status and metrics after the run is over (for long-lived services).
    #[arg(long, env = "DEXOPT_STAY")]
    stay: bool,
}

pub fn run_coordinator(a: CoordinatorArgs) -> Result<()> {
    let token = token(&a.token_file)?;
    let tls = match (&a.tls_cert, &a.tls_key) {
        (Some(c), Some(k)) => Some((
            std::fs::read(c).with_context(|| format!("--tls-cert {}", c.display()))?,
            std::fs::read(k).with_context(|| format!("--tls-key {}", k.display()))?,
        )),
        (None, None) => None,
        _ => bail!("--tls-cert and --tls-key go together"),
    };
    let (settings, blobs) = a.run.settings()?;
    let timing = Timing {
        heartbeat_ms: a.heartbeat_ms,
        ..Timing::default()
    };
    runtime()?.block_on(async move {
        exit_on_stop_signal();
        let store = Arc::new(AnyStore::connect(&a.run.db).await?);
        let (hub, events) = open_run(&*store, &a.run.run, settings, blobs, timing).await?;
        let server = serve(
            hub.clone(),
            store.clone(),
            ServerOptions {
                listen: a.listen,
                token,
                tls,
            },
        )
        .await?;
        let serving_since = std::time::Instant::now();
        let _metrics = match a.metrics_listen {
            Some(m) => Some(dexopt_coordinator::metrics::serve_metrics(hub.clone(), m).await?),
            None => None,
        };
        // Announce the address on stdout (tests and scripts read it).
        println!("listening on {}", server.addr);
        tracing::info!(run = %a.run.run, addr = %server.addr, "coordinator serving");
        // (A failed run's status is written by the driver, under the run's lock.)
        let result = drive(hub.clone(), store.clone(), events, None).await;
        if let Err(e) = &result
            && !e.ends_run()
        {
            // The run goes on when this coordinator is started again: its workers keep
            // retrying (and keep their jobs in flight), so they must not hear "finished".
            tracing::error!(error = %e, "the coordinator stops; start it again to resume the run");
            server.stop().await;
            return Err(result.unwrap_err().into());
        }
        if result.is_err() {
            // A run that failed for good is over too: workers should stop, not wait.
            hub.finished
                .store(true, std::sync::atomic::Ordering::SeqCst);
            hub.scheduler.lock().unwrap().cancel_all();
        }
        if let Ok(state) = &result {
            println!(
                "run '{}' finished: best {:.4} at ({:.3}, {:.3}, {:.3})",
                a.run.run, state.best_value, state.best[0], state.best[1], state.best[2]
            );
            if a.stay {
                tracing::info!("run over; still serving status and metrics (--stay)");
                std::future::pending::<()>().await;
            }
        }
        // Let workers learn that the run is over before the server goes: a worker that missed
        // it would wait for this coordinator forever.
        hub.wait_until_workers_told(serving_since, hub.end_wait_bound())
            .await;
        server.stop().await;
        result?;
        anyhow::Ok(())
    })
}

#[derive(Args)]
pub struct WorkerArgs {
    /// Coordinator URL, e.g. http://coordinator:50051 (https:// for TLS).
    #[arg(long, env = "DEXOPT_COORDINATOR")]
    coordinator: String,
    #[arg(long, env = "DEXOPT_TOKEN_FILE")]
    token_file: Option<PathBuf>,
    /// Evaluation threads (default: all cores).
    #[arg(long, env = "DEXOPT_THREADS")]
    threads: Option<usize>,
    /// Jobs held at once, the threads split evenly between them (default: one per 16
    /// threads, where one job's speed-up levels off: docs/DEPLOY.md, "Sizing").
    #[arg(long, env = "DEXOPT_JOBS")]
    jobs: Option<usize>,
    /// Worker name (default: the host name).
    #[arg(long, env = "DEXOPT_WORKER_NAME")]
    name: Option<String>,
    /// CA certificate (PEM) to verify the coordinator's TLS certificate.
    #[arg(long, env = "DEXOPT_TLS_CA")]
    tls_ca: Option<PathBuf>,
    /// Keep running after the run finishes (wait for the next coordinator).
    #[arg(long, env = "DEXOPT_STAY")]
    stay: bool,
    /// File touched at every heartbeat tick (for liveness probes: dexopt health --file).
    #[arg(long, env = "DEXOPT_ALIVE_FILE")]
    alive_file: Option<PathBuf>,
}

pub fn run_worker_cmd(a: WorkerArgs) -> Result<()> {
    let token = token(&a.token_file)?;
    let threads = a
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    anyhow::ensure!(threads > 0, "--threads must be at least 1");
    let jobs = a
        .jobs
        .unwrap_or_else(|| dexopt_worker::job_loop::default_jobs(threads));
    anyhow::ensure!(jobs > 0, "--jobs must be at least 1");
    tracing::info!(threads, jobs, "worker pools");
    let name = a.name.clone().unwrap_or_else(|| {
        std::fs::read_to_string("/etc/hostname")
            .map(|s| s.trim().to_string())
            .unwrap_or_else(|_| "worker".into())
    });
    let tls_ca = a
        .tls_ca
        .as_ref()
        .map(|p| std::fs::read(p).with_context(|| format!("--tls-ca {}", p.display())))
        .transpose()?;
    let cfg = WorkerConfig {
        coordinator: a.coordinator.clone(),
        token,
        name,
        threads,
        slots: jobs,
        tls_ca,
        exit_when_finished: !a.stay,
        alive_file: a.alive_file.clone(),
    };
    let rt = runtime()?;
    let result = rt.block_on(async move {
        let (tx, rx) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            stop_signal().await;
            tracing::info!("stopping: jobs in flight are dropped (a second signal exits at once)");
            let _ = tx.send(true);
            stop_signal().await;
            std::process::exit(130);
        });
        let s = run_worker(cfg, rx).await?;
        tracing::info!(done = s.jobs_done, failed = s.jobs_failed, "worker stopped");
        anyhow::Ok(())
    });
    // Without waiting for blocking threads: the evaluations still on them are cancelled (they
    // stop within a batch, but an anatomy's preparation cannot be), and nothing is left to
    // submit, so the process need not wait for them to exit.
    rt.shutdown_background();
    result
}

#[derive(clap::Subcommand)]
pub enum RunsCmd {
    /// All runs in a database.
    List {
        #[arg(long, default_value = "dexopt.db", env = "DEXOPT_DB")]
        db: String,
        #[arg(long)]
        json: bool,
    },
    /// One run: settings, progress, best design.
    Show {
        name: String,
        #[arg(long, default_value = "dexopt.db", env = "DEXOPT_DB")]
        db: String,
        #[arg(long)]
        json: bool,
    },
    /// Every iteration and every evaluation of a run (JSON, or CSV of the iterations).
    Export {
        name: String,
        #[arg(long, default_value = "dexopt.db", env = "DEXOPT_DB")]
        db: String,
        #[arg(long)]
        json: bool,
        /// With --json: each evaluation's stored result too (both arms' figures, timings and
        /// convergence curves; a few KB each).
        #[arg(long, requires = "json")]
        results: bool,
    },
}

pub fn run_runs(cmd: RunsCmd) -> Result<()> {
    runtime()?.block_on(async move {
        match cmd {
            RunsCmd::List { db, json } => {
                let store = AnyStore::connect_existing(&db).await?;
                let runs = store.list_runs().await?;
                if json {
                    println!("{}", serde_json::to_string(&runs)?);
                } else {
                    println!("{:<24} {:<10} {:>10}", "run", "status", "iterations");
                    for r in runs {
                        // (As `runs show` counts.)
                        let n = dexopt_coordinator::run::last_decided(&store, r.id).await?;
                        println!("{:<24} {:<10} {:>10}", r.name, r.status, n);
                    }
                }
            }
            RunsCmd::Show { name, db, json } => {
                let store = AnyStore::connect_existing(&db).await?;
                let export =
                    dexopt_coordinator::export::export(&store, &name, Results::Omit).await?;
                if json {
                    println!("{}", serde_json::to_string(&export.summary)?);
                } else {
                    let s = &export.summary;
                    println!("run          {} ({})", s.run, s.status);
                    println!("iterations   {} of {}", s.iterations_done, s.iterations);
                    println!(
                        "evaluations  {} ({} speculative)",
                        s.evaluations, s.speculative
                    );
                    let cone = s
                        .best_cone_angle_deg
                        .map(|c| format!(" sr, cone angle {c:.1} degrees"))
                        .unwrap_or_else(|| " of the goal voxels (voxel coverage)".into());
                    println!(
                        "best         {:.4}{cone} at ({:.3}, {:.3}, {:.3})",
                        s.best_objective, s.best_design[0], s.best_design[1], s.best_design[2],
                    );
                    println!("settings     {}", s.settings);
                }
            }
            RunsCmd::Export {
                name,
                db,
                json,
                results,
            } => {
                let store = AnyStore::connect_existing(&db).await?;
                let results = if results {
                    Results::Include
                } else {
                    Results::Omit
                };
                let export = dexopt_coordinator::export::export(&store, &name, results).await?;
                if json {
                    // Written as it is serialised: with --results the text is large.
                    use std::io::Write;
                    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
                    serde_json::to_writer(&mut out, &export)?;
                    writeln!(out)?;
                    out.flush()?;
                } else {
                    println!(
                        "iteration,d1,d2,d3,objective,accepted,best_objective,budget,temperature"
                    );
                    for it in &export.iterations {
                        println!(
                            "{},{},{},{},{},{},{},{},{}",
                            it.iteration,
                            it.design[0],
                            it.design[1],
                            it.design[2],
                            it.objective,
                            it.accepted,
                            it.best_objective,
                            it.budget,
                            it.temperature
                        );
                    }
                }
            }
        }
        anyhow::Ok(())
    })
}

#[derive(Args)]
pub struct HealthArgs {
    /// gRPC health check of a coordinator (http://HOST:PORT, or https:// with --tls-ca); exits
    /// 0 when it is serving.
    #[arg(long)]
    url: Option<String>,
    /// PEM of the CA that signed the coordinator's certificate (for an https URL).
    #[arg(long, env = "DEXOPT_TLS_CA")]
    tls_ca: Option<PathBuf>,
    /// Liveness of a worker: the file it touches at every heartbeat tick.
    #[arg(long)]
    file: Option<PathBuf>,
    /// Largest accepted age of --file, seconds.
    #[arg(long, default_value_t = 60)]
    max_age_s: u64,
}

pub fn run_health(a: HealthArgs) -> Result<()> {
    if let Some(f) = &a.file {
        let age = std::fs::metadata(f)
            .and_then(|m| m.modified())
            .with_context(|| format!("no liveness file {}", f.display()))?
            .elapsed()
            .unwrap_or_default();
        anyhow::ensure!(
            age.as_secs() <= a.max_age_s,
            "liveness file is {} s old",
            age.as_secs()
        );
    }
    if let Some(url) = a.url.clone() {
        let mut ep = tonic::transport::Endpoint::from_shared(url.clone())
            .with_context(|| format!("--url '{url}'"))?
            .connect_timeout(std::time::Duration::from_secs(3))
            .timeout(std::time::Duration::from_secs(3));
        if url.starts_with("https://") {
            let ca = a
                .tls_ca
                .as_ref()
                .context("an https URL needs --tls-ca (the CA that signed its certificate)")?;
            let pem = std::fs::read(ca).with_context(|| format!("cannot read {}", ca.display()))?;
            ep = ep.tls_config(
                tonic::transport::ClientTlsConfig::new()
                    .ca_certificate(tonic::transport::Certificate::from_pem(pem)),
            )?;
        }
        runtime()?.block_on(async move {
            let channel = ep
                .connect()
                .await
                .with_context(|| format!("cannot reach {url}"))?;
            let mut c = tonic_health::pb::health_client::HealthClient::new(channel);
            let r = c
                .check(tonic_health::pb::HealthCheckRequest {
                    service: String::new(),
                })
                .await?
                .into_inner();
            anyhow::ensure!(r.status == 1, "not serving (status {})", r.status);
            anyhow::Ok(())
        })?;
    }
    anyhow::ensure!(a.url.is_some() || a.file.is_some(), "give --url or --file");
    println!("ok");
    Ok(())
}
