//! The browser labeling page and the robot's JSON API (`needle serve`, and the default app
//! that runs the terminal app and this server in one process on one [`Engine`]).
//!
//! What it owns: axum routes, the askama page structs (`templates/`), the embedded static
//! files (`static/`), the JSON API, turning errors into HTTP, and the server's security
//! (Host allowlist, same-origin check on every mutating request, the token, headers, upload
//! and decode limits).
//!
//! What it must not do: hold logic of its own. Anything that changes state goes through an
//! [`Engine`] method; lists and details are store reads. It never reads a file named by a
//! client: images are addressed by their database id, static files by a fixed embedded
//! table. Heavy work (image decoding, PNG encoding, inference) runs on the blocking pool,
//! at most [`ServeOptions::max_decodes`] decodes at once.
//!
//! ```no_run
//! # async fn demo(engine: needle::engine::Engine) -> Result<(), needle::web::WebError> {
//! let server = needle::web::bind(engine, needle::web::ServeOptions::default()).await?;
//! println!("open {}", server.url());
//! server.run(async { let _ = tokio::signal::ctrl_c().await; }).await?;
//! # Ok(()) }
//! ```

mod api;
mod assets;
mod conn;
mod error;
mod live;
mod pages;
mod security;

#[cfg(test)]
mod tests;

use std::future::Future;
use std::net::{IpAddr, SocketAddr};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::extract::DefaultBodyLimit;
use axum::http::{header, HeaderValue};
use axum::Router;
use tokio::net::TcpListener;
use tokio::sync::Semaphore;
use tower_http::set_header::SetResponseHeaderLayer;

use crate::engine::Engine;

pub use conn::{tls_acceptor, Peer};
pub use error::ApiError;
pub use security::{load_or_create_token, TOKEN_FILE};

/// The default address: loopback only.
pub const DEFAULT_ADDR: &str = "127.0.0.1:8080";

/// A certificate chain and its private key, both PEM files.
#[derive(Debug, Clone)]
pub struct TlsFiles {
    pub cert: PathBuf,
    pub key: PathBuf,
}

/// How the server is set up. `ServeOptions::default()` is `needle serve`'s defaults.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Where to listen. Loopback by default; any other address requires a token.
    pub addr: SocketAddr,
    /// The access token. `None` on a loopback address: no token (unless `require_token`,
    /// a public URL or a trusted proxy); `None` elsewhere: the home's token file (created
    /// on first start). Given on loopback: required there too.
    pub token: Option<String>,
    /// Require the home's token on loopback too (`needle serve --require-token`).
    pub require_token: bool,
    /// The address browsers use (`https://needle.example`) when a proxy in front of needle
    /// terminates TLS: the origin writes must come from, and a host name to answer to.
    /// Implies a token.
    pub public_url: Option<String>,
    /// Proxies whose `X-Forwarded-Proto` is believed (their peer address). Implies a token.
    pub trusted_proxies: Vec<IpAddr>,
    /// Speak TLS with this certificate (needle exposed without a proxy).
    pub tls: Option<TlsFiles>,
    /// The largest upload body (images for prototypes and segmentation).
    pub max_upload_bytes: usize,
    /// The largest JSON body (labels, commands).
    pub max_json_bytes: usize,
    /// At most this many image decodes (and the inference on them) at once; more wait.
    pub max_decodes: usize,
    /// A request body (upload, JSON or form) that takes longer than this to arrive is a 408.
    pub body_timeout: Duration,
    /// A request head, or the next one on an idle keep-alive connection, must arrive
    /// within this (and a TLS handshake too), else the connection is closed.
    pub header_timeout: Duration,
    /// At most this many open connections; more wait in the listen backlog.
    pub max_connections: usize,
    /// How long a login session lasts.
    pub session_ttl: Duration,
    /// Host names (without port) accepted besides the bound address and, on loopback,
    /// `localhost`/`127.0.0.1`/`[::1]`: the machine's name on the factory network, say.
    pub allowed_hosts: Vec<String>,
}

impl Default for ServeOptions {
    fn default() -> Self {
        Self {
            addr: DEFAULT_ADDR.parse().expect("a valid default address"),
            token: None,
            require_token: false,
            public_url: None,
            trusted_proxies: Vec::new(),
            tls: None,
            max_upload_bytes: 20 * 1024 * 1024,
            max_json_bytes: 1024 * 1024,
            // Decoding and inference are CPU work: more at once than cores only adds memory.
            max_decodes: std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(2)
                .clamp(1, 4),
            body_timeout: Duration::from_secs(30),
            header_timeout: Duration::from_secs(10),
            max_connections: 1024,
            session_ttl: Duration::from_secs(12 * 3600),
            allowed_hosts: Vec::new(),
        }
    }
}

/// Why the server could not start or stopped.
#[derive(Debug, thiserror::Error)]
pub enum WebError {
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error("the access token: {0}")]
    Token(String),
    #[error("the web server failed: {0}")]
    Serve(String),
    #[error("{0}")]
    Invalid(String),
}

/// What every handler shares.
#[derive(Clone)]
pub(crate) struct AppState {
    pub engine: Engine,
    /// Decodes of uploaded or stored images, held through the inference on them: what
    /// bounds the memory of concurrent segmentation requests.
    pub decodes: Arc<Semaphore>,
    /// Upload bodies in memory, in MiB: a budget of four of the largest uploads, so many
    /// clients sending large images at once wait their turn instead of filling memory.
    pub uploads: Arc<Semaphore>,
    pub upload_budget_mib: u32,
    pub live: Arc<live::Held>,
    pub security: Arc<security::Policy>,
    /// Becomes true when the server stops: long-lived responses (event streams) end then,
    /// so a graceful shutdown does not wait for a browser tab to close.
    pub closing: Arc<tokio::sync::watch::Sender<bool>>,
    pub body_timeout: Duration,
}

/// A bound server: it knows its address before it serves.
pub struct Server {
    listener: TcpListener,
    router: Router,
    addr: SocketAddr,
    token: Option<String>,
    closing: Arc<tokio::sync::watch::Sender<bool>>,
    conn: conn::ConnConfig,
}

impl Server {
    /// The address it listens on (the real port when 0 was asked for).
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// The page's address, e.g. `http://127.0.0.1:8080/` (`https://` with TLS).
    pub fn url(&self) -> String {
        let scheme = if self.conn.tls.is_some() {
            "https"
        } else {
            "http"
        };
        format!("{scheme}://{}/", self.addr)
    }

    /// The token clients must send, when one is required.
    pub fn token(&self) -> Option<&str> {
        self.token.as_deref()
    }

    /// Serves until `shutdown` completes, then finishes the requests in flight.
    pub async fn run(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), WebError> {
        let closing = self.closing;
        let shutdown = async move {
            shutdown.await;
            closing.send_replace(true);
        };
        conn::serve(self.listener, self.router, self.conn, shutdown).await
    }
}

/// Binds `opts.addr` and builds the routes; call [`Server::run`] to serve.
pub async fn bind(engine: Engine, opts: ServeOptions) -> Result<Server, WebError> {
    let tls = match &opts.tls {
        Some(f) => Some(tls_acceptor(&f.cert, &f.key)?),
        None => None,
    };
    let listener = TcpListener::bind(opts.addr)
        .await
        .map_err(|source| WebError::Bind {
            addr: opts.addr,
            source,
        })?;
    let addr = listener.local_addr().map_err(|source| WebError::Bind {
        addr: opts.addr,
        source,
    })?;
    let opts = ServeOptions { addr, ..opts };
    let token = resolve_token(&engine.workspace().root, &opts)?;
    let closing = Arc::new(tokio::sync::watch::channel(false).0);
    let router = router_with_token(engine, &opts, token.clone(), closing.clone())?;
    Ok(Server {
        listener,
        router,
        addr,
        token,
        closing,
        conn: conn::ConnConfig {
            max_connections: opts.max_connections,
            header_timeout: opts.header_timeout,
            drain: Duration::from_secs(10),
            tls,
        },
    })
}

/// The token in force for these options: the given one, else (off loopback, behind a
/// proxy, or when required) the home's.
fn resolve_token(home: &Path, opts: &ServeOptions) -> Result<Option<String>, WebError> {
    let exposed = !opts.addr.ip().is_loopback()
        || opts.require_token
        || opts.public_url.is_some()
        || !opts.trusted_proxies.is_empty();
    match &opts.token {
        Some(t) => {
            security::check_token_text(t)?;
            Ok(Some(t.clone()))
        }
        None if !exposed => Ok(None),
        None => Ok(Some(load_or_create_token(home)?)),
    }
}

/// The routes for these options, without binding (tests drive it with `oneshot`).
pub fn router(engine: Engine, opts: &ServeOptions) -> Result<Router, WebError> {
    let token = resolve_token(&engine.workspace().root, opts)?;
    let closing = Arc::new(tokio::sync::watch::channel(false).0);
    router_with_token(engine, opts, token, closing)
}

fn router_with_token(
    engine: Engine,
    opts: &ServeOptions,
    token: Option<String>,
    closing: Arc<tokio::sync::watch::Sender<bool>>,
) -> Result<Router, WebError> {
    if opts.max_decodes == 0 {
        return Err(WebError::Invalid("max_decodes must be at least 1".into()));
    }
    let upload_budget_mib = (4 * opts.max_upload_bytes as u64).div_ceil(1 << 20).max(1) as u32;
    let state = AppState {
        engine,
        decodes: Arc::new(Semaphore::new(opts.max_decodes)),
        uploads: Arc::new(Semaphore::new(upload_budget_mib as usize)),
        upload_budget_mib,
        live: Arc::new(live::Held::default()),
        security: Arc::new(security::Policy::new(opts, token)?),
        closing,
        body_timeout: opts.body_timeout,
    };
    let uploads = api::upload_routes().layer(DefaultBodyLimit::max(opts.max_upload_bytes));
    let fixed = HeaderValue::from_static;
    let app = Router::new()
        .merge(pages::routes())
        .merge(api::routes())
        .layer(DefaultBodyLimit::max(opts.max_json_bytes))
        .merge(uploads)
        .merge(assets::routes())
        .fallback(error::not_found)
        .method_not_allowed_fallback(error::method_not_allowed)
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            security::guard,
        ))
        // Every body, whatever route reads it (the login form too), arrives by this
        // deadline; handlers that read a body answer 408 a moment before it.
        .layer(
            tower::ServiceBuilder::new()
                .layer(tower_http::timeout::RequestBodyDeadlineLayer::new(
                    opts.body_timeout + Duration::from_secs(1),
                ))
                .layer(tower_http::map_request_body::MapRequestBodyLayer::new(
                    Body::new,
                )),
        )
        // On every answer, the guard's refusals included.
        .layer(SetResponseHeaderLayer::overriding(
            header::CONTENT_SECURITY_POLICY,
            fixed(security::CSP),
        ))
        .layer(SetResponseHeaderLayer::overriding(
            header::X_CONTENT_TYPE_OPTIONS,
            fixed("nosniff"),
        ))
        .layer(SetResponseHeaderLayer::overriding(
            header::X_FRAME_OPTIONS,
            fixed("DENY"),
        ))
        .layer(SetResponseHeaderLayer::overriding(
            header::REFERRER_POLICY,
            fixed("same-origin"),
        ))
        // Other sites may not embed frames, pictures or the event stream.
        .layer(SetResponseHeaderLayer::overriding(
            header::HeaderName::from_static("cross-origin-resource-policy"),
            fixed("same-origin"),
        ))
        .layer(SetResponseHeaderLayer::if_not_present(
            header::CACHE_CONTROL,
            fixed("no-store"),
        ))
        .with_state(state);
    Ok(app)
}
