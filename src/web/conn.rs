//! The server's connections: its own accept loop over hyper's HTTP/1 connection, so that a
//! client cannot hold the server with half-sent or idle connections.
//!
//! What it owns: the connection cap (a semaphore: at the cap the loop stops accepting and
//! new clients wait in the kernel's backlog), hyper's header-read timeout with tokio's timer
//! (it covers the first request's head and the idle time between keep-alive requests), the
//! TLS handshake and its deadline when the server speaks TLS (rustls), what each request
//! learns of its connection ([`Peer`]: the client's address, TLS or not), and the graceful
//! shutdown (stop accepting, let requests in flight finish, then close the rest).
//!
//! What it must not do: look at requests. Routes, limits on bodies and the security checks
//! are the router's (`web/mod.rs`, `web/security.rs`).

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::server::graceful::GracefulShutdown;
use tokio::net::TcpListener;
use tokio::sync::Semaphore;
use tokio_rustls::TlsAcceptor;
use tower::ServiceExt;

use super::WebError;

/// What a request knows of the connection it came on (a request extension).
#[derive(Debug, Clone, Copy)]
pub struct Peer {
    pub addr: SocketAddr,
    /// The connection speaks TLS (this server terminated it).
    pub tls: bool,
}

/// The connection settings of [`serve`].
#[derive(Clone)]
pub(crate) struct ConnConfig {
    pub max_connections: usize,
    /// A request head (or the next one on an idle keep-alive connection) must arrive
    /// within this; so must a TLS handshake.
    pub header_timeout: Duration,
    /// After the shutdown signal, requests in flight get this long to finish.
    pub drain: Duration,
    pub tls: Option<TlsAcceptor>,
}

/// Accepts connections and serves `router` on each until `shutdown` completes.
pub(crate) async fn serve(
    listener: TcpListener,
    router: Router,
    cfg: ConnConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), WebError> {
    let slots = Arc::new(Semaphore::new(cfg.max_connections.max(1)));
    let graceful = GracefulShutdown::new();
    let mut shutdown = std::pin::pin!(shutdown);
    loop {
        // At the cap, stop accepting: the kernel's backlog holds new clients until a slot
        // frees (an idle or slow one is closed by the header timeout).
        let permit = tokio::select! {
            p = slots.clone().acquire_owned() => match p {
                Ok(p) => p,
                Err(_) => break,
            },
            _ = &mut shutdown => break,
        };
        let (stream, addr) = tokio::select! {
            r = listener.accept() => match r {
                Ok(x) => x,
                Err(e) => {
                    // Out of file descriptors and the like: wait a moment, do not spin.
                    tracing::warn!("accepting a connection failed: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            _ = &mut shutdown => break,
        };
        let _ = stream.set_nodelay(true);
        let router = router.clone();
        let watcher = graceful.watcher();
        let cfg = cfg.clone();
        tokio::spawn(async move {
            let _permit = permit;
            match cfg.tls.clone() {
                None => {
                    let peer = Peer { addr, tls: false };
                    serve_one(TokioIo::new(stream), peer, router, &cfg, watcher).await
                }
                Some(acceptor) => {
                    let tls =
                        tokio::time::timeout(cfg.header_timeout, acceptor.accept(stream)).await;
                    match tls {
                        Ok(Ok(s)) => {
                            let peer = Peer { addr, tls: true };
                            serve_one(TokioIo::new(s), peer, router, &cfg, watcher).await
                        }
                        Ok(Err(e)) => tracing::debug!("TLS handshake with {addr} failed: {e}"),
                        Err(_) => tracing::debug!("TLS handshake with {addr} timed out"),
                    }
                }
            }
        });
    }
    drop(listener);
    // Requests in flight finish; connections that stay open past the drain time are cut.
    if tokio::time::timeout(cfg.drain, graceful.shutdown())
        .await
        .is_err()
    {
        tracing::info!("some connections were still open after the shutdown grace period");
    }
    Ok(())
}

async fn serve_one<I>(
    io: TokioIo<I>,
    peer: Peer,
    router: Router,
    cfg: &ConnConfig,
    watcher: hyper_util::server::graceful::Watcher,
) where
    I: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
{
    let svc = hyper::service::service_fn(move |mut req: hyper::Request<Incoming>| {
        req.extensions_mut().insert(peer);
        router.clone().oneshot(req)
    });
    let mut b = hyper::server::conn::http1::Builder::new();
    b.timer(TokioTimer::new())
        .header_read_timeout(cfg.header_timeout)
        .keep_alive(true)
        .max_headers(100);
    let conn = b.serve_connection(io, svc);
    if let Err(e) = watcher.watch(conn).await {
        // Timeouts, resets and garbage from a client are the client's business.
        tracing::debug!("connection from {} ended: {e}", peer.addr);
    }
}

/// The TLS settings from a PEM certificate chain and a PEM private key.
pub fn tls_acceptor(
    cert: &std::path::Path,
    key: &std::path::Path,
) -> Result<TlsAcceptor, WebError> {
    use rustls_pki_types::pem::PemObject;
    use rustls_pki_types::{CertificateDer, PrivateKeyDer};
    use tokio_rustls::rustls;
    let bad = |what: &std::path::Path, e: String| {
        WebError::Invalid(format!("the TLS file {}: {e}", what.display()))
    };
    let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(cert)
        .map_err(|e| bad(cert, e.to_string()))?
        .collect::<Result<_, _>>()
        .map_err(|e| bad(cert, e.to_string()))?;
    if certs.is_empty() {
        return Err(bad(cert, "it holds no certificate".into()));
    }
    let key = PrivateKeyDer::from_pem_file(key).map_err(|e| bad(key, e.to_string()))?;
    // ring rather than aws-lc (which needs cmake and a long C build); ring has no
    // post-quantum key exchange, hence rustls's deprecation note.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let config = rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(|e| WebError::Invalid(format!("TLS: {e}")))?
        .with_no_client_auth()
        .with_single_cert(certs, key)
        .map_err(|e| WebError::Invalid(format!("the TLS certificate and key: {e}")))?;
    Ok(TlsAcceptor::from(Arc::new(config)))
}
