//! The gRPC server: the coordinator service behind the token check, the standard health
//! service, optional TLS (rustls), message size limits.

use std::net::SocketAddr;
use std::sync::Arc;

use dexopt_proto::v1::coordinator_server::CoordinatorServer;
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tokio_stream::wrappers::TcpListenerStream;
use tonic::transport::{Identity, Server, ServerTlsConfig};

use crate::error::{CoordinatorError, Result};
use crate::hub::Hub;
use crate::service::{CoordinatorService, TokenCheck};
use crate::storage::Storage;

/// The largest request the server decodes (results are a few KB; anything much larger is
/// refused with `OutOfRange`/`ResourceExhausted` by tonic before it reaches the service).
pub const MAX_REQUEST_BYTES: usize = 4 << 20;

#[derive(Clone, Debug)]
pub struct ServerOptions {
    pub listen: SocketAddr,
    pub token: String,
    /// PEM certificate chain and private key.
    pub tls: Option<(Vec<u8>, Vec<u8>)>,
}

pub struct ServerHandle {
    pub addr: SocketAddr,
    shutdown: Option<oneshot::Sender<()>>,
    join: JoinHandle<std::result::Result<(), tonic::transport::Error>>,
}

impl ServerHandle {
    /// Stops accepting requests and waits for the server task.
    pub async fn stop(mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        let _ = self.join.await;
    }

    /// Stops the server task at once, as a crash would.
    pub fn abort(self) {
        self.join.abort();
    }
}

/// Binds `opts.listen` (port 0 picks a free port) and serves until stopped.
pub async fn serve<S: Storage>(
    hub: Arc<Hub>,
    store: Arc<S>,
    opts: ServerOptions,
) -> Result<ServerHandle> {
    let listener = TcpListener::bind(opts.listen).await.map_err(|e| {
        CoordinatorError::Transport(format!("cannot listen on {}: {e}", opts.listen))
    })?;
    let addr = listener
        .local_addr()
        .map_err(|e| CoordinatorError::Transport(e.to_string()))?;
    let server = CoordinatorServer::new(CoordinatorService { hub, store })
        .max_decoding_message_size(MAX_REQUEST_BYTES)
        .max_encoding_message_size(16 << 20);
    let svc = tonic::codegen::InterceptedService::new(server, TokenCheck::new(&opts.token));
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter
        .set_service_status(
            "dexopt.v1.Coordinator",
            tonic_health::ServingStatus::Serving,
        )
        .await;
    reporter
        .set_service_status("", tonic_health::ServingStatus::Serving)
        .await;
    let mut builder = Server::builder();
    if let Some((cert, key)) = &opts.tls {
        builder = builder
            .tls_config(ServerTlsConfig::new().identity(Identity::from_pem(cert, key)))
            .map_err(|e| CoordinatorError::Transport(format!("TLS: {e}")))?;
    }
    let router = builder.add_service(health).add_service(svc);
    let (tx, rx) = oneshot::channel::<()>();
    let join = tokio::spawn(router.serve_with_incoming_shutdown(
        TcpListenerStream::new(listener),
        async {
            let _ = rx.await;
        },
    ));
    Ok(ServerHandle {
        addr,
        shutdown: Some(tx),
        join,
    })
}
