//! The server's guard, in front of every route:
//! - the Host header must name this server (its bound address, `localhost` on loopback,
//!   or a configured name), so a DNS-rebinding page cannot talk to it;
//! - a mutating request (anything but GET/HEAD/OPTIONS) must be same-origin: a
//!   `Sec-Fetch-Site` other than `same-origin`/`none`, or an `Origin` other than this
//!   server's, is a 403, so a page on another site cannot change labels or start training;
//! - with a token (always off loopback), every request but the login page and the static
//!   files must carry it: `Authorization: Bearer TOKEN` or the `needle_token` cookie that
//!   the login page sets (HttpOnly, SameSite=Strict);
//! - every response gets a Content-Security-Policy (scripts only from `/static/`, no inline
//!   script or style), `nosniff`, `X-Frame-Options: DENY` and `Referrer-Policy`.

use std::net::IpAddr;
use std::path::Path;

use axum::extract::{Request, State};
use axum::http::header::{self, HeaderMap, HeaderValue};
use axum::http::{Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Redirect, Response};

use super::{ApiError, AppState, ServeOptions, WebError};

/// The file in the home that holds the generated token.
pub const TOKEN_FILE: &str = "web-token";

/// The cookie the login page sets.
pub const COOKIE: &str = "needle_token";

const CSP: &str = "default-src 'self'; script-src 'self'; style-src 'self'; \
                   img-src 'self' blob: data:; connect-src 'self'; font-src 'self'; \
                   object-src 'none'; base-uri 'none'; frame-ancestors 'none'; \
                   form-action 'self'";

/// What the guard enforces.
#[derive(Debug)]
pub struct Policy {
    bound: IpAddr,
    names: Vec<String>,
    token: Option<String>,
}

impl Policy {
    pub fn new(opts: &ServeOptions, token: Option<String>) -> Self {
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
        Self {
            bound,
            names,
            token,
        }
    }

    pub fn token_required(&self) -> bool {
        self.token.is_some()
    }

    /// Whether `token` is the one in force (in constant time).
    pub fn token_matches(&self, token: &str) -> bool {
        self.token
            .as_deref()
            .is_some_and(|t| constant_time_eq(t.as_bytes(), token.as_bytes()))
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

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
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
/// written there readable by the owner only.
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
    let mut bytes = [0u8; 32];
    getrandom::fill(&mut bytes)
        .map_err(|e| WebError::Token(format!("no random numbers for a token: {e}")))?;
    let token: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
    std::fs::create_dir_all(home)
        .map_err(|e| WebError::Token(format!("{}: {e}", home.display())))?;
    crate::data::write_atomic(&path, format!("{token}\n").as_bytes())
        .map_err(|e| WebError::Token(e.to_string()))?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let _ = std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600));
    }
    Ok(token)
}

fn header_str(h: &HeaderMap, name: header::HeaderName) -> Option<&str> {
    h.get(name).and_then(|v| v.to_str().ok())
}

/// The token a request carries: the bearer header, else the cookie.
fn request_token(h: &HeaderMap) -> Option<&str> {
    if let Some(v) = header_str(h, header::AUTHORIZATION) {
        if let Some(t) = v.strip_prefix("Bearer ") {
            return Some(t.trim());
        }
    }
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
    let mut resp = match check(&state, &req) {
        Ok(()) => next.run(req).await,
        Err(r) => r,
    };
    let h = resp.headers_mut();
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CSP),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("same-origin"),
    );
    if !h.contains_key(header::CACHE_CONTROL) {
        h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    }
    resp
}

fn check(state: &AppState, req: &Request) -> Result<(), Response> {
    let policy = &state.security;
    let headers = req.headers();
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
            let expected = format!("http://{host}");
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
            let ok = request_token(headers).is_some_and(|t| policy.token_matches(t));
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

/// The `Set-Cookie` value after a good login.
pub fn login_cookie(token: &str) -> String {
    format!("{COOKIE}={token}; Path=/; HttpOnly; SameSite=Strict")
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
        let p = Policy::new(&opts, None);
        assert!(p.host_allowed("127.0.0.1:8080"));
        assert!(p.host_allowed("LOCALHOST:1"));
        assert!(p.host_allowed("[::1]:8080"));
        assert!(!p.host_allowed("evil.example:8080"));
        assert!(!p.host_allowed("10.0.0.1"));
        assert!(!p.token_required());
        let p = Policy::new(&opts, Some("a".repeat(20)));
        assert!(p.token_matches(&"a".repeat(20)));
        assert!(!p.token_matches(&"a".repeat(19)));
        assert!(check_token_text("short").is_err());
        assert!(check_token_text(&"x".repeat(16)).is_ok());
        let tmp = tempfile::tempdir().unwrap();
        let t = load_or_create_token(tmp.path()).unwrap();
        assert_eq!(t.len(), 64);
        assert_eq!(load_or_create_token(tmp.path()).unwrap(), t);
    }
}
