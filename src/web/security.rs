//! The server's guard, in front of every route:
//! - the Host header must name this server (its bound address, `localhost` on loopback,
//!   the `--public-url`'s host, or a configured name), so a DNS-rebinding page cannot talk
//!   to it;
//! - a mutating request (anything but GET/HEAD/OPTIONS) must be same-origin: a
//!   `Sec-Fetch-Site` other than `same-origin`/`none`, or an `Origin` other than this
//!   server's, is a 403, so a page on another site cannot change labels or start training.
//!   This server's origin is the `--public-url` when given; otherwise the Host with
//!   `https` when this server speaks TLS or a trusted proxy says it does
//!   (`X-Forwarded-Proto`), else `http`;
//! - with a token (always off loopback, behind a proxy, or when asked for), every request
//!   but the login page and the static files must carry it (`Authorization: Bearer TOKEN`,
//!   the scheme in any case) or a session: the login page exchanges the token for an
//!   opaque random session id with an expiry (cookie `needle_session`, HttpOnly,
//!   SameSite=Strict, Secure over https); the token itself is never a cookie and never
//!   logged;
//! - the headers every response gets (CSP, `nosniff`, `X-Frame-Options`, Referrer-Policy,
//!   `Cross-Origin-Resource-Policy: same-origin`) are set by tower-http layers in
//!   [`super::router`].
//!
//! What it must not do: decide anything about a route's content; compare secrets in
//! variable time (the token compare is `subtle`'s).

use std::collections::HashMap;
use std::net::IpAddr;
use std::path::Path;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use axum::extract::{Request, State};
use axum::http::header::{self, HeaderMap, HeaderValue};
use axum::http::{Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Redirect, Response};
use subtle::ConstantTimeEq;

use super::conn::Peer;
use super::{ApiError, AppState, ServeOptions, WebError};

/// The file in the home that holds the generated token.
pub const TOKEN_FILE: &str = "web-token";

/// The session cookie the login page sets.
pub const COOKIE: &str = "needle_session";

pub(super) const CSP: &str = "default-src 'self'; script-src 'self'; style-src 'self'; \
                   img-src 'self' blob: data:; connect-src 'self'; font-src 'self'; \
                   object-src 'none'; base-uri 'none'; frame-ancestors 'none'; \
                   form-action 'self'";

/// At most this many live sessions; the oldest go first.
const MAX_SESSIONS: usize = 10_000;

/// What the guard enforces.
#[derive(Debug)]
pub struct Policy {
    bound: IpAddr,
    names: Vec<String>,
    token: Option<String>,
    /// `scheme://host[:port]` of `--public-url`, lowercase.
    public_origin: Option<String>,
    trusted_proxies: Vec<IpAddr>,
    pub(super) sessions: Sessions,
}

/// The login sessions: opaque random ids and when each expires. In memory: a restart
/// logs everyone out, which is the safe side.
#[derive(Debug)]
pub(super) struct Sessions {
    ttl: Duration,
    map: Mutex<HashMap<String, Instant>>,
}

impl Sessions {
    fn new(ttl: Duration) -> Self {
        Self {
            ttl,
            map: Mutex::new(HashMap::new()),
        }
    }

    pub(super) fn ttl(&self) -> Duration {
        self.ttl
    }

    /// A new session id (32 random bytes, hex).
    pub(super) fn create(&self) -> Result<String, ApiError> {
        let id = random_hex().map_err(ApiError::internal)?;
        let now = Instant::now();
        let mut m = self.map.lock().unwrap_or_else(|p| p.into_inner());
        if m.len() >= MAX_SESSIONS {
            m.retain(|_, exp| *exp > now);
            while m.len() >= MAX_SESSIONS {
                let oldest = m.iter().min_by_key(|(_, e)| **e).map(|(k, _)| k.clone());
                match oldest {
                    Some(k) => m.remove(&k),
                    None => break,
                };
            }
        }
        m.insert(id.clone(), now + self.ttl);
        Ok(id)
    }

    pub(super) fn valid(&self, id: &str) -> bool {
        let mut m = self.map.lock().unwrap_or_else(|p| p.into_inner());
        match m.get(id) {
            Some(exp) if *exp > Instant::now() => true,
            Some(_) => {
                m.remove(id);
                false
            }
            None => false,
        }
    }

    pub(super) fn end(&self, id: &str) {
        self.map
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .remove(id);
    }
}

impl Policy {
    pub fn new(opts: &ServeOptions, token: Option<String>) -> Result<Self, WebError> {
        let bound = opts.addr.ip();
        let mut names: Vec<String> = opts
            .allowed_hosts
            .iter()
            .map(|h| h.trim().to_ascii_lowercase())
            .filter(|h| !h.is_empty())
            .collect();
        if bound.is_loopback() {
            names.push("localhost".into());
        }
        let public_origin = match &opts.public_url {
            Some(u) => {
                let (origin, host) = parse_public_url(u)?;
                names.push(host_name(&host).to_string());
                Some(origin)
            }
            None => None,
        };
        Ok(Self {
            bound,
            names,
            token,
            public_origin,
            trusted_proxies: opts.trusted_proxies.clone(),
            sessions: Sessions::new(opts.session_ttl),
        })
    }

    pub fn token_required(&self) -> bool {
        self.token.is_some()
    }

    /// Whether `token` is the one in force (in constant time).
    pub fn token_matches(&self, token: &str) -> bool {
        self.token
            .as_deref()
            .is_some_and(|t| bool::from(t.as_bytes().ct_eq(token.as_bytes())))
    }

    /// Whether a Host header's name (port stripped) is one this server answers to.
    fn host_allowed(&self, host: &str) -> bool {
        let name = host_name(host).to_ascii_lowercase();
        if self.names.contains(&name) {
            return true;
        }
        // An address literal cannot be rebound by DNS: accept it when it is the address
        // bound (or any address when bound to all, or loopback for loopback).
        let literal = name.trim_start_matches('[').trim_end_matches(']');
        match literal.parse::<IpAddr>() {
            Ok(ip) => {
                self.bound.is_unspecified()
                    || ip == self.bound
                    || (ip.is_loopback() && self.bound.is_loopback())
            }
            Err(_) => false,
        }
    }

    fn trusted(&self, peer: Option<&Peer>) -> bool {
        peer.is_some_and(|p| self.trusted_proxies.contains(&p.addr.ip()))
    }

    /// Whether the client reached this server over https: its own TLS, a trusted proxy's
    /// `X-Forwarded-Proto`, or a `--public-url` that says so.
    pub(super) fn is_https(&self, req_headers: &HeaderMap, peer: Option<&Peer>) -> bool {
        if peer.is_some_and(|p| p.tls) {
            return true;
        }
        if let Some(o) = &self.public_origin {
            return o.starts_with("https://");
        }
        self.trusted(peer)
            && header_str(
                req_headers,
                header::HeaderName::from_static("x-forwarded-proto"),
            )
            .is_some_and(|p| {
                p.split(',')
                    .next()
                    .is_some_and(|p| p.trim().eq_ignore_ascii_case("https"))
            })
    }

    /// The origin a same-origin request of this one carries.
    fn expected_origin(&self, headers: &HeaderMap, host: &str, peer: Option<&Peer>) -> String {
        if let Some(o) = &self.public_origin {
            return o.clone();
        }
        let scheme = if self.is_https(headers, peer) {
            "https"
        } else {
            "http"
        };
        format!("{scheme}://{}", host.to_ascii_lowercase())
    }
}

/// `https://name[:port][/path]` to (`https://name[:port]`, `name[:port]`), lowercase.
fn parse_public_url(u: &str) -> Result<(String, String), WebError> {
    let bad = || {
        WebError::Invalid(format!(
            "--public-url {u:?} is not an http:// or https:// address (e.g. https://needle.example)"
        ))
    };
    let lower = u.trim().to_ascii_lowercase();
    let (scheme, rest) = lower.split_once("://").ok_or_else(bad)?;
    if scheme != "http" && scheme != "https" {
        return Err(bad());
    }
    let host = rest.split(['/', '?', '#']).next().unwrap_or("");
    if host.is_empty() || host.contains('@') || host.chars().any(|c| c.is_whitespace()) {
        return Err(bad());
    }
    // The default port is not part of a browser's Origin.
    let host = match (scheme, host.rsplit_once(':')) {
        ("https", Some((h, "443"))) | ("http", Some((h, "80"))) => h.to_string(),
        _ => host.to_string(),
    };
    Ok((format!("{scheme}://{host}"), host))
}

/// `host:port`, `[v6]:port` or a bare name, to the name.
fn host_name(host: &str) -> &str {
    if let Some(rest) = host.strip_prefix('[') {
        return match rest.find(']') {
            Some(i) => &host[..i + 2],
            None => host,
        };
    }
    match host.rsplit_once(':') {
        Some((name, port)) if port.bytes().all(|b| b.is_ascii_digit()) => name,
        _ => host,
    }
}

fn random_hex() -> Result<String, WebError> {
    let mut bytes = [0u8; 32];
    getrandom::fill(&mut bytes)
        .map_err(|e| WebError::Token(format!("no random numbers for a secret: {e}")))?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// A token given on the command line or in the environment must be usable as one.
pub fn check_token_text(t: &str) -> Result<(), WebError> {
    if t.len() < 16 || t.len() > 256 || !t.bytes().all(|b| b.is_ascii_graphic() && b != b';') {
        return Err(WebError::Token(
            "a token must be 16 to 256 visible ASCII characters, without ';'".into(),
        ));
    }
    Ok(())
}

/// The home's token: read from [`TOKEN_FILE`], or generated (32 random bytes, hex) and
/// written there, readable by the owner only from its creation (`data::write_atomic`
/// creates files 0600).
pub fn load_or_create_token(home: &Path) -> Result<String, WebError> {
    let path = home.join(TOKEN_FILE);
    match std::fs::read_to_string(&path) {
        Ok(s) => {
            let t = s.trim().to_string();
            check_token_text(&t)
                .map_err(|e| WebError::Token(format!("{}: {e}", path.display())))?;
            return Ok(t);
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(WebError::Token(format!("{}: {e}", path.display()))),
    }
    let token = random_hex()?;
    crate::workspace::create_private_dir(home)
        .map_err(|e| WebError::Token(format!("{}: {e}", home.display())))?;
    crate::data::write_atomic(&path, format!("{token}\n").as_bytes())
        .map_err(|e| WebError::Token(e.to_string()))?;
    Ok(token)
}

fn header_str(h: &HeaderMap, name: header::HeaderName) -> Option<&str> {
    h.get(name).and_then(|v| v.to_str().ok())
}

/// The bearer token of `Authorization` (the scheme is case-insensitive, RFC 9110 §11.1).
fn bearer(h: &HeaderMap) -> Option<&str> {
    let v = header_str(h, header::AUTHORIZATION)?.trim();
    let (scheme, rest) = v.split_once([' ', '\t'])?;
    scheme
        .eq_ignore_ascii_case("bearer")
        .then(|| rest.trim())
        .filter(|t| !t.is_empty())
}

/// The session id of the request's cookie.
pub(super) fn session_cookie(h: &HeaderMap) -> Option<&str> {
    for v in h.get_all(header::COOKIE) {
        let Ok(v) = v.to_str() else { continue };
        for part in v.split(';') {
            if let Some((k, val)) = part.trim().split_once('=') {
                if k == COOKIE {
                    return Some(val);
                }
            }
        }
    }
    None
}

fn is_safe(m: &Method) -> bool {
    matches!(*m, Method::GET | Method::HEAD | Method::OPTIONS)
}

/// The middleware in front of every route.
pub async fn guard(State(state): State<AppState>, req: Request, next: Next) -> Response {
    match check(&state, &req) {
        Ok(()) => next.run(req).await,
        Err(r) => r,
    }
}

fn check(state: &AppState, req: &Request) -> Result<(), Response> {
    let policy = &state.security;
    let headers = req.headers();
    let peer = req.extensions().get::<Peer>();
    let host = header_str(headers, header::HOST)
        .map(str::to_string)
        .or_else(|| req.uri().authority().map(|a| a.to_string()));
    let Some(host) = host else {
        return Err(ApiError::bad_request("the request has no Host header").into_response());
    };
    if !policy.host_allowed(&host) {
        return Err(ApiError::forbidden(format!(
            "this server does not answer to the host name '{}'",
            host.chars().take(100).collect::<String>()
        ))
        .into_response());
    }
    if !is_safe(req.method()) {
        if let Some(site) = header_str(headers, header::HeaderName::from_static("sec-fetch-site")) {
            if site != "same-origin" && site != "none" {
                return Err(ApiError::forbidden(
                    "cross-site requests may not change anything (Sec-Fetch-Site)",
                )
                .into_response());
            }
        }
        if let Some(origin) = headers.get(header::ORIGIN) {
            let expected = policy.expected_origin(headers, &host, peer);
            let same = origin
                .to_str()
                .is_ok_and(|o| o.eq_ignore_ascii_case(&expected));
            if !same {
                return Err(ApiError::forbidden(
                    "cross-origin requests may not change anything (Origin)",
                )
                .into_response());
            }
        }
    }
    if policy.token_required() {
        let path = req.uri().path();
        let open = path == "/login" || path.starts_with("/static/");
        if !open {
            let ok = bearer(headers).is_some_and(|t| policy.token_matches(t))
                || session_cookie(headers).is_some_and(|s| policy.sessions.valid(s));
            if !ok {
                if path.starts_with("/api/") {
                    let mut r = ApiError::new(
                        StatusCode::UNAUTHORIZED,
                        "this server needs its access token: send Authorization: Bearer TOKEN",
                    )
                    .into_response();
                    r.headers_mut()
                        .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
                    return Err(r);
                }
                return Err(Redirect::to("/login").into_response());
            }
        }
    }
    Ok(())
}

/// The `Set-Cookie` value of a new session.
pub fn session_set_cookie(id: &str, ttl: Duration, secure: bool) -> String {
    format!(
        "{COOKIE}={id}; Path=/; HttpOnly; SameSite=Strict; Max-Age={}{}",
        ttl.as_secs(),
        if secure { "; Secure" } else { "" }
    )
}

/// The `Set-Cookie` value that ends a session in the browser.
pub fn session_clear_cookie(secure: bool) -> String {
    format!(
        "{COOKIE}=; Path=/; HttpOnly; SameSite=Strict; Max-Age=0{}",
        if secure { "; Secure" } else { "" }
    )
}

/// The login form's rate limit: its key is the client's address (one key for requests
/// that come without a connection, as the in-process tests' do).
#[derive(Debug, Clone, Copy)]
pub(super) struct PeerKey;

impl tower_governor::key_extractor::KeyExtractor for PeerKey {
    type Key = IpAddr;

    fn extract<T>(
        &self,
        req: &axum::http::Request<T>,
    ) -> Result<Self::Key, tower_governor::GovernorError> {
        Ok(req
            .extensions()
            .get::<Peer>()
            .map(|p| p.addr.ip())
            .unwrap_or(IpAddr::V4(std::net::Ipv4Addr::UNSPECIFIED)))
    }
}

/// The login route's limiter: bursts of `burst`, then one attempt per `every`.
pub(super) fn login_limiter(
    burst: u32,
    every: Duration,
) -> tower_governor::GovernorLayer<
    PeerKey,
    governor::middleware::NoOpMiddleware<governor::clock::QuantaInstant>,
    axum::body::Body,
> {
    let config = tower_governor::governor::GovernorConfigBuilder::default()
        .key_extractor(PeerKey)
        .period(every)
        .burst_size(burst.max(1))
        .methods(vec![Method::POST])
        .finish()
        .expect("a positive burst and period");
    tower_governor::GovernorLayer::new(std::sync::Arc::new(config)).error_handler(|e| {
        let wait = match &e {
            tower_governor::GovernorError::TooManyRequests { wait_time, .. } => *wait_time,
            _ => 1,
        };
        let mut r = ApiError::new(
            StatusCode::TOO_MANY_REQUESTS,
            format!("too many login attempts: wait {wait} s and try again"),
        )
        .into_response();
        if let Ok(v) = HeaderValue::from_str(&wait.to_string()) {
            r.headers_mut().insert(header::RETRY_AFTER, v);
        }
        r
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn host_names_and_tokens() {
        assert_eq!(host_name("localhost:8080"), "localhost");
        assert_eq!(host_name("[::1]:8080"), "[::1]");
        assert_eq!(host_name("example"), "example");
        let opts = ServeOptions::default();
        let p = Policy::new(&opts, None).unwrap();
        assert!(p.host_allowed("127.0.0.1:8080"));
        assert!(p.host_allowed("LOCALHOST:1"));
        assert!(p.host_allowed("[::1]:8080"));
        assert!(!p.host_allowed("evil.example:8080"));
        assert!(!p.host_allowed("10.0.0.1"));
        assert!(!p.token_required());
        let p = Policy::new(&opts, Some("a".repeat(20))).unwrap();
        assert!(p.token_matches(&"a".repeat(20)));
        assert!(!p.token_matches(&"a".repeat(19)));
        assert!(!p.token_matches(&"b".repeat(20)));
        assert!(check_token_text("short").is_err());
        assert!(check_token_text(&"x".repeat(16)).is_ok());
        let tmp = tempfile::tempdir().unwrap();
        let t = load_or_create_token(tmp.path()).unwrap();
        assert_eq!(t.len(), 64);
        assert_eq!(load_or_create_token(tmp.path()).unwrap(), t);
    }

    #[test]
    fn the_bearer_scheme_is_case_insensitive() {
        let mut h = HeaderMap::new();
        for v in ["Bearer abc", "bearer abc", "BEARER  abc ", "BeArEr\tabc"] {
            h.insert(header::AUTHORIZATION, HeaderValue::from_str(v).unwrap());
            assert_eq!(bearer(&h), Some("abc"), "{v}");
        }
        for v in ["Basic abc", "Bearerabc", "Bearer ", "abc"] {
            h.insert(header::AUTHORIZATION, HeaderValue::from_str(v).unwrap());
            assert_eq!(bearer(&h), None, "{v}");
        }
    }

    #[test]
    fn public_urls_give_the_origin_browsers_send() {
        let ok = |u: &str| parse_public_url(u).unwrap().0;
        assert_eq!(ok("https://Needle.Example/"), "https://needle.example");
        assert_eq!(ok("https://needle.example:443/x"), "https://needle.example");
        assert_eq!(
            ok("https://needle.example:8443"),
            "https://needle.example:8443"
        );
        assert_eq!(ok("http://10.0.0.5:80"), "http://10.0.0.5");
        for bad in [
            "needle.example",
            "ftp://x",
            "https://",
            "https://a b",
            "https://u@h",
        ] {
            assert!(parse_public_url(bad).is_err(), "{bad}");
        }
        let opts = ServeOptions {
            public_url: Some("https://needle.example".into()),
            ..ServeOptions::default()
        };
        let p = Policy::new(&opts, None).unwrap();
        assert!(p.host_allowed("needle.example"));
        assert_eq!(
            p.expected_origin(&HeaderMap::new(), "needle.example", None),
            "https://needle.example"
        );
    }

    #[test]
    fn a_trusted_proxy_may_say_https_and_nobody_else() {
        let opts = ServeOptions {
            trusted_proxies: vec!["127.0.0.1".parse().unwrap()],
            ..ServeOptions::default()
        };
        let p = Policy::new(&opts, None).unwrap();
        let mut h = HeaderMap::new();
        h.insert("x-forwarded-proto", HeaderValue::from_static("https"));
        let proxy = Peer {
            addr: "127.0.0.1:5000".parse().unwrap(),
            tls: false,
        };
        let other = Peer {
            addr: "127.0.0.2:5000".parse().unwrap(),
            tls: false,
        };
        assert_eq!(
            p.expected_origin(&h, "h:1", Some(&proxy)),
            "https://h:1".to_string()
        );
        assert_eq!(p.expected_origin(&h, "h:1", Some(&other)), "http://h:1");
        assert_eq!(p.expected_origin(&h, "h:1", None), "http://h:1");
        let tls = Peer {
            addr: "127.0.0.2:5000".parse().unwrap(),
            tls: true,
        };
        assert_eq!(
            p.expected_origin(&HeaderMap::new(), "h:1", Some(&tls)),
            "https://h:1"
        );
    }

    #[test]
    fn sessions_are_opaque_and_end() {
        let s = Sessions::new(Duration::from_secs(60));
        let a = s.create().unwrap();
        let b = s.create().unwrap();
        assert_ne!(a, b);
        assert_eq!(a.len(), 64);
        assert!(s.valid(&a) && s.valid(&b));
        s.end(&a);
        assert!(!s.valid(&a) && s.valid(&b));
        assert!(!s.valid("0123"));
        // An expired one is refused: a zero lifetime expires at once.
        let s = Sessions::new(Duration::ZERO);
        let c = s.create().unwrap();
        assert!(!s.valid(&c));
    }
}
