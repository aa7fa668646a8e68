//! `dexopt optimize`: coordinator and workers in one process. The workers are the same job
//! loop as `dexopt worker`, talking gRPC to the coordinator over loopback, and die with it.

use std::net::SocketAddr;
use std::sync::Arc;

use dexopt_worker::job_loop::{WorkerConfig, run_worker};
use tokio::sync::watch;
use tracing::warn;

use crate::asa::AsaState;
use crate::driver::drive;
use crate::error::{CoordinatorError, Result};
use crate::hub::ProgressFn;
use crate::run::{Timing, open_run};
use crate::server::{ServerOptions, serve};
use crate::settings::RunSettings;
use crate::storage::Storage;

pub struct LocalOptions {
    pub run: String,
    pub settings: RunSettings,
    pub blobs: Vec<Vec<u8>>,
    pub workers: usize,
    pub threads_per_worker: usize,
    pub timing: Timing,
}

/// A random hex token from the OS.
pub fn random_token() -> String {
    let mut b = [0u8; 24];
    if let Ok(mut f) = std::fs::File::open("/dev/urandom") {
        use std::io::Read;
        let _ = f.read_exact(&mut b);
    }
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    let mix = dexopt_common::rng::mix64(t ^ u64::from(std::process::id()));
    b[..8]
        .iter_mut()
        .zip(mix.to_le_bytes())
        .for_each(|(x, y)| *x ^= y);
    hex::encode(b)
}

/// Runs (or resumes) a whole optimisation locally; returns the final optimiser state.
pub async fn optimize<S: Storage>(
    store: Arc<S>,
    opts: LocalOptions,
    on_progress: Option<ProgressFn>,
) -> Result<AsaState> {
    // In-process workers on a private port: a predecessor's workers cannot reach this one.
    let timing = Timing {
        remote_workers: false,
        ..opts.timing
    };
    let (hub, events) = open_run(&*store, &opts.run, opts.settings, opts.blobs, timing).await?;
    let token = random_token();
    let server = serve(
        hub.clone(),
        store.clone(),
        ServerOptions {
            listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            token: token.clone(),
            tls: None,
        },
    )
    .await?;
    let (stop_tx, stop_rx) = watch::channel(false);
    let mut workers = tokio::task::JoinSet::new();
    for i in 0..opts.workers.max(1) {
        let cfg = WorkerConfig {
            coordinator: format!("http://{}", server.addr),
            token: token.clone(),
            name: format!("local-{i}"),
            threads: opts.threads_per_worker.max(1),
            slots: 1,
            tls_ca: None,
            exit_when_finished: true,
            alive_file: None,
        };
        let rx = stop_rx.clone();
        workers.spawn(async move { run_worker(cfg, rx).await });
    }
    // (A failed run's status is written by the driver, under the run's lock.) The workers are
    // watched beside the driver: should every one of them fail (a thread pool that cannot be
    // built, say), no result would ever come, and the driver would wait forever.
    let driver = drive(hub.clone(), store.clone(), events, on_progress);
    tokio::pin!(driver);
    let mut failure: Option<CoordinatorError> = None;
    let result = loop {
        tokio::select! {
            r = &mut driver => break r,
            Some(joined) = workers.join_next(), if !workers.is_empty() => {
                let error = match joined {
                    Ok(Ok(_)) => None,
                    Ok(Err(e)) => Some(CoordinatorError::Worker(e)),
                    Err(e) => Some(CoordinatorError::Transport(format!("local worker panicked: {e}"))),
                };
                if let Some(e) = error {
                    warn!(error = %e, "local worker ended with an error");
                    failure = Some(e);
                }
                if workers.is_empty()
                    && let Some(e) = failure.take()
                {
                    // The run stays resumable: nothing is marked, the lock goes with the hub.
                    break Err(e);
                }
            }
        }
    };
    let _ = stop_tx.send(true);
    while let Some(joined) = workers.join_next().await {
        match joined {
            Ok(Err(e)) => warn!(error = %e, "local worker ended with an error"),
            Err(e) => warn!(error = %e, "local worker panicked"),
            Ok(Ok(_)) => {}
        }
    }
    server.stop().await;
    result
}
