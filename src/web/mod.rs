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
mod error;
mod live;
mod pages;
mod security;

#[cfg(test)]
mod tests;

use std::future::Future;
use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;

use axum::extract::DefaultBodyLimit;
use axum::Router;
use tokio::net::TcpListener;
use tokio::sync::Semaphore;

use crate::engine::Engine;

pub use error::ApiError;
pub use security::{load_or_create_token, TOKEN_FILE};

/// The default address: loopback only.
pub const DEFAULT_ADDR: &str = "127.0.0.1:8080";

/// How the server is set up. `ServeOptions::default()` is `needle serve`'s defaults.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Where to listen. Loopback by default; any other address requires a token.
    pub addr: SocketAddr,
    /// The access token. `None` on a loopback address: no token; `None` elsewhere: the
    /// home's token file (created on first start). Given on loopback: required there too.
    pub token: Option<String>,
    /// The largest upload body (images for prototypes and segmentation).
    pub max_upload_bytes: usize,
    /// The largest JSON body (labels, commands).
    pub max_json_bytes: usize,
    /// At most this many image decodes at once; more wait their turn.
    pub max_decodes: usize,
    /// A request body (upload or JSON) that takes longer than this to arrive is a 408.
    pub body_timeout: std::time::Duration,
    /// Host names (without port) accepted besides the bound address and, on loopback,
    /// `localhost`/`127.0.0.1`/`[::1]`: the machine's name on the factory network, say.
    pub allowed_hosts: Vec<String>,
}

impl Default for ServeOptions {
    fn default() -> Self {
        Self {
            addr: DEFAULT_ADDR.parse().expect("a valid default address"),
            token: None,
            max_upload_bytes: 20 * 1024 * 1024,
            max_json_bytes: 1024 * 1024,
            max_decodes: 4,
            body_timeout: std::time::Duration::from_secs(30),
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
    pub decodes: Arc<Semaphore>,
    pub live: Arc<live::Held>,
    pub security: Arc<security::Policy>,
    /// Becomes true when the server stops: long-lived responses (event streams) end then,
    /// so a graceful shutdown does not wait for a browser tab to close.
    pub closing: Arc<tokio::sync::watch::Sender<bool>>,
    pub body_timeout: std::time::Duration,
}

/// A bound server: it knows its address before it serves.
pub struct Server {
    listener: TcpListener,
    router: Router,
    addr: SocketAddr,
    token: Option<String>,
    closing: Arc<tokio::sync::watch::Sender<bool>>,
}

impl Server {
    /// The address it listens on (the real port when 0 was asked for).
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// The page's address, e.g. `http://127.0.0.1:8080/`.
    pub fn url(&self) -> String {
        format!("http://{}/", self.addr)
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
        axum::serve(self.listener, self.router)
            .with_graceful_shutdown(shutdown)
            .await
            .map_err(|e| WebError::Serve(e.to_string()))
    }
}

/// Binds `opts.addr` and builds the routes; call [`Server::run`] to serve.
pub async fn bind(engine: Engine, opts: ServeOptions) -> Result<Server, WebError> {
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
    })
}

/// The token in force for these options: the given one, else (off loopback) the home's.
fn resolve_token(home: &Path, opts: &ServeOptions) -> Result<Option<String>, WebError> {
    match &opts.token {
        Some(t) => {
            security::check_token_text(t)?;
            Ok(Some(t.clone()))
        }
        None if opts.addr.ip().is_loopback() => Ok(None),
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
    let state = AppState {
        engine,
        decodes: Arc::new(Semaphore::new(opts.max_decodes)),
        live: Arc::new(live::Held::default()),
        security: Arc::new(security::Policy::new(opts, token)),
        closing,
        body_timeout: opts.body_timeout,
    };
    let uploads = api::upload_routes().layer(DefaultBodyLimit::max(opts.max_upload_bytes));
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
        .with_state(state);
    Ok(app)
}
