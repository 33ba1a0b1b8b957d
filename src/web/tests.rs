//! HTTP tests of every route over a real SQLite file in a temp home, driving the router
//! in process (`tower::ServiceExt::oneshot`): the answers, the 409, the 4xx, and the
//! security refusals (cross-origin writes, wrong Host, missing token off loopback,
//! oversized, malformed and bomb uploads, path tricks in ids and static names).

use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

use axum::body::{Body, Bytes};
use axum::http::{header, HeaderMap, Method, Request, StatusCode};
use axum::Router;
use candle_core::Device;
use serde_json::{json, Value};
use tower::ServiceExt;

use super::*;
use crate::data::synth::{render_scene, SynthConfig};
use crate::data::Frame;
use crate::engine::{EngineOptions, PrototypeImage, SynthSource};
use crate::model::preset::{Channels, ModelConfig, Preset};
use crate::modelfile::{self, ModelCard};
use crate::store::{ImageSource, LabelState, NewImage, Origin};
use crate::train::register_file;

const HOST: &str = "127.0.0.1:8080";

fn opts() -> EngineOptions {
    EngineOptions {
        bundled_model: crate::infer::BundledModel::Off,
        default_preset: "tiny".into(),
        // The gate's minimum evidence (20 validation queries) is off here: these tests gate
        // on a handful of frames to test the swap, not the evidence (its own test sets it).
        min_validation_queries: 0,
        ..Default::default()
    }
}

fn scene(index: u64) -> Frame {
    let cfg = SynthConfig {
        width: 160,
        height: 120,
        needle_share: 0.0,
        depth: false,
    };
    let s = render_scene(&cfg, 5, index);
    Frame {
        rgb: s.rgb,
        depth: None,
    }
}

fn png_of(frame: &Frame) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb8(frame.rgb.clone())
        .write_to(&mut out, image::ImageFormat::Png)
        .unwrap();
    out.into_inner()
}

fn jpeg_of(frame: &Frame) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb8(frame.rgb.clone())
        .write_to(&mut out, image::ImageFormat::Jpeg)
        .unwrap();
    out.into_inner()
}

async fn add_model(e: &Engine, seed: u64) -> i64 {
    let cfg = ModelConfig {
        preset: Preset::tiny(),
        channels: Channels::Rgb,
    };
    let bytes = crate::infer::method::random_weights(&cfg, seed, &Device::Cpu).unwrap();
    let card = ModelCard {
        format: modelfile::CARD_FORMAT.into(),
        version: 1,
        config: cfg,
        classes: vec!["Axis".into()],
        iterations: 0,
        training: Value::Null,
        metrics: Value::Null,
        sha256: String::new(),
        created_ms: modelfile::now_ms(),
    };
    let path = modelfile::write(&e.workspace().models_dir(), &bytes, card).unwrap();
    register_file(e.workspace(), e.store(), &path, &json!({"iou": 0.5}), None)
        .await
        .unwrap()
        .id
}

async fn add_image(e: &Engine, index: u64) -> i64 {
    let f = scene(index);
    let bytes = png_of(&f);
    let (sha, file) = e.workspace().put_file(&bytes, "png").unwrap();
    let (row, _) = e
        .store()
        .put_image(
            NewImage {
                sha256: sha,
                file,
                width: f.width(),
                height: f.height(),
                has_depth: false,
                depth_file: None,
                source: ImageSource::Import,
            },
            Origin::Import,
        )
        .await
        .unwrap();
    row.id
}

/// A home with a tiny active model, two frames and a prototype of class "Axis".
struct Fixture {
    _tmp: tempfile::TempDir,
    engine: Engine,
    app: Router,
    frame: i64,
    class: i64,
}

async fn fixture() -> Fixture {
    fixture_with(ServeOptions::default()).await
}

async fn fixture_with(so: ServeOptions) -> Fixture {
    let tmp = tempfile::tempdir().unwrap();
    let engine = Engine::open(tmp.path(), opts()).await.unwrap();
    let m = add_model(&engine, 1).await;
    engine.promote(m, Origin::Cli, "test").await.unwrap();
    let frame = add_image(&engine, 1).await;
    add_image(&engine, 2).await;
    let p = engine
        .capture_prototype(
            "Axis",
            PrototypeImage::Frame {
                frame: scene(3),
                crop: Some(crate::engine::CropBox {
                    x: 10,
                    y: 10,
                    width: 60,
                    height: 50,
                }),
            },
            Origin::Cli,
        )
        .await
        .unwrap();
    let app = router(engine.clone(), &so).unwrap();
    Fixture {
        _tmp: tmp,
        engine,
        app,
        frame,
        class: p.class_id,
    }
}

struct Resp {
    status: StatusCode,
    headers: HeaderMap,
    body: Bytes,
}

impl Resp {
    fn json(&self) -> Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {:?}", String::from_utf8_lossy(&self.body)))
    }
    fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }
    fn header(&self, h: header::HeaderName) -> String {
        self.headers
            .get(h)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_string()
    }
    /// A 4xx with a JSON error message.
    fn assert_error(&self, status: StatusCode) -> String {
        assert_eq!(self.status, status, "body: {}", self.text());
        assert!(
            self.header(header::CONTENT_TYPE)
                .starts_with("application/json"),
            "{}",
            self.text()
        );
        let msg = self.json()["error"].as_str().unwrap().to_string();
        assert!(!msg.is_empty());
        msg
    }
}

async fn send(app: &Router, req: Request<Body>) -> Resp {
    let resp = app.clone().oneshot(req).await.unwrap();
    let status = resp.status();
    let headers = resp.headers().clone();
    let body = axum::body::to_bytes(resp.into_body(), 64 * 1024 * 1024)
        .await
        .unwrap();
    Resp {
        status,
        headers,
        body,
    }
}

fn req(method: Method, uri: &str) -> axum::http::request::Builder {
    Request::builder()
        .method(method)
        .uri(uri)
        .header(header::HOST, HOST)
}

async fn get(app: &Router, uri: &str) -> Resp {
    send(app, req(Method::GET, uri).body(Body::empty()).unwrap()).await
}

async fn send_json(app: &Router, method: Method, uri: &str, body: Value) -> Resp {
    send(
        app,
        req(method, uri)
            .header(header::CONTENT_TYPE, "application/json")
            .header(header::ORIGIN, format!("http://{HOST}"))
            .header("sec-fetch-site", "same-origin")
            .body(Body::from(body.to_string()))
            .unwrap(),
    )
    .await
}

const BOUNDARY: &str = "needleTestBoundary7MA4YWxkTrZu0gW";

fn multipart(fields: &[(&str, &str)], image: Option<&[u8]>) -> Vec<u8> {
    let mut b = Vec::new();
    for (k, v) in fields {
        write!(
            b,
            "--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"{k}\"\r\n\r\n{v}\r\n"
        )
        .unwrap();
    }
    if let Some(img) = image {
        write!(
            b,
            "--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"image\"; filename=\"../../evil.png\"\r\nContent-Type: image/png\r\n\r\n"
        )
        .unwrap();
        b.extend_from_slice(img);
        b.extend_from_slice(b"\r\n");
    }
    write!(b, "--{BOUNDARY}--\r\n").unwrap();
    b
}

async fn upload(app: &Router, uri: &str, body: Vec<u8>) -> Resp {
    send(
        app,
        req(Method::POST, uri)
            .header(
                header::CONTENT_TYPE,
                format!("multipart/form-data; boundary={BOUNDARY}"),
            )
            .header(header::ORIGIN, format!("http://{HOST}"))
            .body(Body::from(body))
            .unwrap(),
    )
    .await
}

fn assert_secure_headers(r: &Resp) {
    let csp = r.header(header::CONTENT_SECURITY_POLICY);
    assert!(csp.contains("default-src 'self'"), "{csp}");
    assert!(csp.contains("script-src 'self'") && !csp.contains("unsafe-inline"));
    assert_eq!(r.header(header::X_CONTENT_TYPE_OPTIONS), "nosniff");
    assert_eq!(
        r.header(header::HeaderName::from_static(
            "cross-origin-resource-policy"
        )),
        "same-origin"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pages_render_escaped_with_security_headers() {
    let f = fixture().await;
    // A class name that is an attack: it must come out escaped everywhere.
    let evil = "<script>alert(1)</script>\"'&";
    f.engine
        .capture_prototype(evil, PrototypeImage::Bytes(png_of(&scene(9))), Origin::Web)
        .await
        .unwrap();
    for uri in [
        "/frames",
        "/frames?state=none&order=confidence",
        &format!("/frames/{}", f.frame),
        &format!("/frames/{}?state=none", f.frame),
        "/live",
        "/prototypes",
        "/training",
        "/models",
    ] {
        let r = get(&f.app, uri).await;
        assert_eq!(r.status, StatusCode::OK, "{uri}: {}", r.text());
        assert!(r.header(header::CONTENT_TYPE).starts_with("text/html"));
        assert_secure_headers(&r);
        let html = r.text();
        assert!(
            !html.contains("<script>alert"),
            "{uri} leaks the class name"
        );
        // No inline script: every <script> has a src under /static/.
        for (i, _) in html.match_indices("<script") {
            assert!(
                html[i..].starts_with("<script src=\"/static/"),
                "{uri}: inline script at {i}"
            );
        }
        if uri.contains("prototypes") || uri.starts_with("/frames/") {
            assert!(
                html.contains("&#60;script&#62;alert(1)&#60;/script&#62;&#34;&#39;&#38;"),
                "{uri}: the class name is missing or not escaped"
            );
        }
    }
    // The editor knows its neighbours in the filtered order.
    let r = get(&f.app, &format!("/frames/{}", f.frame)).await;
    assert!(r.text().contains("data-next=\""));
    let r = get(&f.app, "/").await;
    assert_eq!(r.status, StatusCode::SEE_OTHER);
    assert_eq!(r.header(header::LOCATION), "/frames");
    // Without a token the login page just sends you in.
    assert_eq!(get(&f.app, "/login").await.status, StatusCode::SEE_OTHER);
    get(&f.app, "/frames/999")
        .await
        .assert_error(StatusCode::NOT_FOUND);
    get(&f.app, "/frames/..%2f..%2fetc%2fpasswd")
        .await
        .assert_error(StatusCode::BAD_REQUEST);
    get(&f.app, "/frames?state=bogus")
        .await
        .assert_error(StatusCode::BAD_REQUEST);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn static_files_are_a_fixed_table() {
    let f = fixture().await;
    for name in assets::names() {
        let r = get(&f.app, &format!("/static/{name}")).await;
        assert_eq!(r.status, StatusCode::OK, "{name}");
        let ty = r.header(header::CONTENT_TYPE);
        assert!(
            (name.ends_with(".js") && ty.starts_with("text/javascript"))
                || (name.ends_with(".css") && ty.starts_with("text/css")),
            "{name}: {ty}"
        );
        assert_eq!(r.header(header::X_CONTENT_TYPE_OPTIONS), "nosniff");
    }
    for bad in [
        "/static/../Cargo.toml",
        "/static/..%2fCargo.toml",
        "/static/%2e%2e%2fCargo.toml",
        "/static/%252e%252e%252fCargo.toml",
        "/static/fonts/DejaVuSans.ttf",
        "/static/fonts%2fDejaVuSans.ttf",
        "/static/..%5c..%5cCargo.toml",
        "/static/%2fetc%2fpasswd",
        "/static/C:%5cwindows",
        "/static/app.css%00.js",
        "/static/",
        "/../../etc/passwd",
    ] {
        let r = get(&f.app, bad).await;
        assert!(
            r.status == StatusCode::NOT_FOUND || r.status == StatusCode::BAD_REQUEST,
            "{bad}: {}",
            r.status
        );
        assert!(!r.text().contains("[package]") && !r.text().contains("root:"));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frames_images_and_labels_with_versions() {
    let f = fixture().await;
    let r = get(&f.app, "/api/frames").await;
    assert_eq!(r.status, StatusCode::OK);
    let list = r.json();
    // Two frames and the prototype's image.
    assert_eq!(list.as_array().unwrap().len(), 3);
    let r = get(&f.app, "/api/frames?state=confirmed").await;
    assert_eq!(r.json().as_array().unwrap().len(), 0);
    let r = get(&f.app, "/api/frames?order=confidence&limit=1").await;
    assert_eq!(r.json().as_array().unwrap().len(), 1);
    get(&f.app, "/api/frames?order=sideways")
        .await
        .assert_error(StatusCode::BAD_REQUEST);
    get(&f.app, "/api/frames?class_id=x")
        .await
        .assert_error(StatusCode::BAD_REQUEST);
    get(&f.app, "/api/frames?limit=-4")
        .await
        .assert_error(StatusCode::BAD_REQUEST);

    // The image with its real type.
    let r = get(&f.app, &format!("/api/frames/{}/image", f.frame)).await;
    assert_eq!(r.status, StatusCode::OK);
    assert_eq!(r.header(header::CONTENT_TYPE), "image/png");
    assert!(r.body.starts_with(b"\x89PNG"));
    // Ids are ids: path tricks are 400s, unknown ids 404s.
    for bad in [
        "/api/frames/..%2f..%2fetc%2fpasswd/image",
        "/api/frames/%2e%2e/image",
        "/api/frames/%252e%252e/image",
        "/api/frames/..%5c..%5cwindows/image",
        "/api/frames/-1/image",
        "/api/frames/1.0/image",
        "/api/frames/0x10/image",
        "/api/frames/1%00/image",
        "/api/frames/99999999999999999999999/image",
        "/api/frames/images%2f00%2fabc.png",
        "/api/frames/%2fetc%2fpasswd",
    ] {
        get(&f.app, bad).await.assert_error(StatusCode::BAD_REQUEST);
    }
    for missing in [
        "/api/frames/999/image",
        "/api/frames/999",
        "/api/frames/999/labels",
    ] {
        get(&f.app, missing)
            .await
            .assert_error(StatusCode::NOT_FOUND);
    }
    get(&f.app, "/api/frames/1/../../../etc/passwd")
        .await
        .assert_error(StatusCode::NOT_FOUND);

    // Labels: read, save at the version read, then a stale save is a 409 with the current.
    let uri = format!("/api/frames/{}/labels", f.frame);
    let r = get(&f.app, &uri).await;
    assert_eq!(r.status, StatusCode::OK);
    let v0 = r.json()["labels_version"].as_i64().unwrap();
    let circles = json!([{ "class_id": f.class, "x": 40.0, "y": 30.0, "radius": 9.0 }]);
    let r = send_json(
        &f.app,
        Method::PUT,
        &uri,
        json!({ "version": v0, "state": "confirmed", "labels": circles }),
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text());
    let v1 = r.json()["labels_version"].as_i64().unwrap();
    assert!(v1 > v0);
    assert_eq!(r.json()["label_state"], "confirmed");
    let stale = send_json(
        &f.app,
        Method::PUT,
        &uri,
        json!({ "version": v0, "labels": [] }),
    )
    .await;
    let msg = stale.assert_error(StatusCode::CONFLICT);
    assert!(msg.contains("changed by someone else"), "{msg}");
    let cur = &stale.json()["current"];
    assert_eq!(cur["labels_version"].as_i64(), Some(v1));
    assert_eq!(cur["labels"][0]["x"].as_f64(), Some(40.0));
    assert_eq!(cur["labels"][0]["origin"], "web");
    // Nothing was overwritten.
    let fl = f.engine.store().frame_labels(f.frame).await.unwrap();
    assert_eq!(fl.labels.len(), 1);
    assert_eq!(fl.label_state, LabelState::Confirmed);
    // The frame detail and the filters see it.
    let r = get(&f.app, &format!("/api/frames/{}", f.frame)).await;
    assert_eq!(r.json()["labels"]["labels_version"].as_i64(), Some(v1));
    let r = get(
        &f.app,
        &format!("/api/frames?state=confirmed&class_id={}", f.class),
    )
    .await;
    assert_eq!(r.json().as_array().unwrap().len(), 1);

    // Bad bodies are 4xx with a message.
    for (body, status) in [
        (json!({ "labels": [] }), StatusCode::UNPROCESSABLE_ENTITY),
        (
            json!({ "version": v1, "labels": [{ "class_id": f.class, "x": 1e6, "y": 1.0, "radius": 5.0 }] }),
            StatusCode::UNPROCESSABLE_ENTITY,
        ),
        (
            json!({ "version": v1, "labels": [{ "class_id": 424242, "x": 1.0, "y": 1.0, "radius": 5.0 }] }),
            StatusCode::UNPROCESSABLE_ENTITY,
        ),
        (
            json!({ "version": v1, "state": "perfect", "labels": [] }),
            StatusCode::UNPROCESSABLE_ENTITY,
        ),
        (
            json!({ "version": v1, "labels": [], "extra": 1 }),
            StatusCode::UNPROCESSABLE_ENTITY,
        ),
    ] {
        send_json(&f.app, Method::PUT, &uri, body)
            .await
            .assert_error(status);
    }
    let r = send(
        &f.app,
        req(Method::PUT, &uri)
            .header(header::CONTENT_TYPE, "application/json")
            .body(Body::from("{not json"))
            .unwrap(),
    )
    .await;
    r.assert_error(StatusCode::BAD_REQUEST);
    let r = send(
        &f.app,
        req(Method::PUT, &uri).body(Body::from("{}")).unwrap(),
    )
    .await;
    r.assert_error(StatusCode::UNSUPPORTED_MEDIA_TYPE);
    // A body above the JSON limit.
    let big = format!(
        "{{\"version\":1,\"labels\":[],\"pad\":\"{}\"}}",
        "x".repeat(2 << 20)
    );
    let r = send(
        &f.app,
        req(Method::PUT, &uri)
            .header(header::CONTENT_TYPE, "application/json")
            .body(Body::from(big))
            .unwrap(),
    )
    .await;
    r.assert_error(StatusCode::PAYLOAD_TOO_LARGE);
    // Unknown routes and methods are JSON too.
    get(&f.app, "/api/nothing")
        .await
        .assert_error(StatusCode::NOT_FOUND);
    send_json(&f.app, Method::DELETE, &uri, json!({}))
        .await
        .assert_error(StatusCode::METHOD_NOT_ALLOWED);
    let r = get(&f.app, "/api/classes").await;
    let classes = r.json();
    assert_eq!(classes[0]["name"], "Axis");
    assert_eq!(classes[0]["color"], "#e6194b");
    let r = get(&f.app, "/api/status").await;
    assert_eq!(r.status, StatusCode::OK);
    assert!(r.json()["model_id"].as_i64().is_some());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cross_origin_writes_and_foreign_hosts_are_refused() {
    let f = fixture().await;
    let uri = format!("/api/frames/{}/labels", f.frame);
    let body = json!({ "version": 0, "labels": [] }).to_string();
    let mutating: Vec<(Method, String)> = vec![
        (Method::PUT, uri.clone()),
        (Method::POST, "/api/segment".into()),
        (Method::POST, "/api/prototypes".into()),
        (Method::POST, "/api/prototypes/from-camera".into()),
        (Method::POST, "/api/live/keep".into()),
        (Method::POST, "/api/live/select".into()),
        (Method::POST, "/api/training".into()),
        (Method::POST, "/api/training/cancel".into()),
        (Method::POST, "/api/models/1/promote".into()),
        (Method::POST, "/api/models/1/rollback".into()),
        (Method::POST, "/login".into()),
    ];
    for (m, u) in &mutating {
        for (h, v) in [
            ("origin", "http://evil.example"),
            ("origin", "null"),
            ("origin", "http://127.0.0.1:8081"),
            ("sec-fetch-site", "cross-site"),
            ("sec-fetch-site", "same-site"),
        ] {
            let r = send(
                &f.app,
                req(m.clone(), u)
                    .header(header::CONTENT_TYPE, "application/json")
                    .header(h, v)
                    .body(Body::from(body.clone()))
                    .unwrap(),
            )
            .await;
            let msg = r.assert_error(StatusCode::FORBIDDEN);
            assert!(msg.contains("cross"), "{m} {u} {h}={v}: {msg}");
        }
    }
    // Nothing changed.
    let fl = f.engine.store().frame_labels(f.frame).await.unwrap();
    assert_eq!(fl.labels_version, 0);
    assert_eq!(f.engine.training_run(), None);

    // A DNS-rebinding page's Host, and no Host at all.
    for host in [
        "evil.example",
        "evil.example:8080",
        "127.0.0.1.evil.example",
        "10.1.2.3:8080",
    ] {
        let r = send(
            &f.app,
            Request::builder()
                .uri("/api/frames")
                .header(header::HOST, host)
                .body(Body::empty())
                .unwrap(),
        )
        .await;
        let msg = r.assert_error(StatusCode::FORBIDDEN);
        assert!(msg.contains("host name"), "{msg}");
        assert_secure_headers(&r);
    }
    let r = send(
        &f.app,
        Request::builder()
            .uri("/api/frames")
            .body(Body::empty())
            .unwrap(),
    )
    .await;
    r.assert_error(StatusCode::BAD_REQUEST);
    for host in ["localhost:8080", "[::1]:8080", "127.0.0.1"] {
        let r = send(
            &f.app,
            Request::builder()
                .uri("/api/frames")
                .header(header::HOST, host)
                .body(Body::empty())
                .unwrap(),
        )
        .await;
        assert_eq!(r.status, StatusCode::OK, "{host}");
    }
    // Same-origin and plain (curl, robot) writes go through.
    let r = send_json(
        &f.app,
        Method::PUT,
        &uri,
        json!({ "version": 0, "labels": [] }),
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text());
    let r = send(
        &f.app,
        req(Method::PUT, &uri)
            .header(header::CONTENT_TYPE, "application/json")
            .body(Body::from(
                json!({ "version": 1, "labels": [] }).to_string(),
            ))
            .unwrap(),
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn off_loopback_every_request_needs_the_token() {
    let so = ServeOptions {
        addr: "0.0.0.0:8080".parse().unwrap(),
        ..ServeOptions::default()
    };
    let f = fixture_with(so).await;
    let token_file = f.engine.workspace().root.join(TOKEN_FILE);
    let token = std::fs::read_to_string(&token_file)
        .unwrap()
        .trim()
        .to_string();
    assert_eq!(token.len(), 64);
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&token_file).unwrap().permissions().mode();
        assert_eq!(mode & 0o077, 0, "the token file is readable by others");
    }
    let host = "192.0.2.10:8080";
    let get_with = |uri: &str, h: Option<(&'static str, String)>| {
        let mut b = Request::builder().uri(uri).header(header::HOST, host);
        if let Some((k, v)) = h {
            b = b.header(k, v);
        }
        b.body(Body::empty()).unwrap()
    };
    let r = send(&f.app, get_with("/api/frames", None)).await;
    r.assert_error(StatusCode::UNAUTHORIZED);
    assert_eq!(r.header(header::WWW_AUTHENTICATE), "Bearer");
    let r = send(
        &f.app,
        get_with(
            "/api/frames",
            Some(("authorization", "Bearer wrong-token-123456".into())),
        ),
    )
    .await;
    r.assert_error(StatusCode::UNAUTHORIZED);
    let r = send(
        &f.app,
        get_with(
            "/api/frames",
            Some(("authorization", format!("Bearer {token}"))),
        ),
    )
    .await;
    assert_eq!(r.status, StatusCode::OK);
    // The scheme of Authorization is case-insensitive.
    let r = send(
        &f.app,
        get_with(
            "/api/frames",
            Some(("authorization", format!("bearer {token}"))),
        ),
    )
    .await;
    assert_eq!(r.status, StatusCode::OK);
    // The token itself is no cookie: only a session is.
    for name in ["needle_token", "needle_session"] {
        let r = send(
            &f.app,
            get_with(
                "/api/frames",
                Some(("cookie", format!("a=b; {name}={token}"))),
            ),
        )
        .await;
        r.assert_error(StatusCode::UNAUTHORIZED);
    }
    // Pages send you to the login page; the login page and its stylesheet are open.
    let r = send(&f.app, get_with("/frames", None)).await;
    assert_eq!(r.status, StatusCode::SEE_OTHER);
    assert_eq!(r.header(header::LOCATION), "/login");
    let r = send(&f.app, get_with("/login", None)).await;
    assert_eq!(r.status, StatusCode::OK);
    assert_secure_headers(&r);
    assert_eq!(
        send(&f.app, get_with("/static/app.css", None)).await.status,
        StatusCode::OK
    );
    let login = |t: &str| {
        Request::builder()
            .method(Method::POST)
            .uri("/login")
            .header(header::HOST, host)
            .header(header::ORIGIN, format!("http://{host}"))
            .header(header::CONTENT_TYPE, "application/x-www-form-urlencoded")
            .body(Body::from(format!("token={t}")))
            .unwrap()
    };
    let r = send(&f.app, login("nope")).await;
    assert_eq!(r.status, StatusCode::UNAUTHORIZED);
    assert!(r.text().contains("not the token"));
    let r = send(&f.app, login(&token)).await;
    assert_eq!(r.status, StatusCode::SEE_OTHER);
    let cookie = r.header(header::SET_COOKIE);
    assert!(
        cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"),
        "{cookie}"
    );
    // An opaque session id with an expiry, not the token.
    assert!(!cookie.contains(&token), "{cookie}");
    assert!(cookie.contains("Max-Age="), "{cookie}");
    let session = cookie
        .split(';')
        .next()
        .unwrap()
        .strip_prefix("needle_session=")
        .unwrap()
        .to_string();
    assert_eq!(session.len(), 64);
    let with_session =
        |uri: &str| get_with(uri, Some(("cookie", format!("needle_session={session}"))));
    assert_eq!(
        send(&f.app, with_session("/api/frames")).await.status,
        StatusCode::OK
    );
    assert_eq!(
        send(&f.app, with_session("/frames")).await.status,
        StatusCode::OK
    );
    // Logging out ends it.
    let r = send(
        &f.app,
        Request::builder()
            .method(Method::POST)
            .uri("/logout")
            .header(header::HOST, host)
            .header(header::ORIGIN, format!("http://{host}"))
            .header("cookie", format!("needle_session={session}"))
            .body(Body::empty())
            .unwrap(),
    )
    .await;
    assert_eq!(r.status, StatusCode::SEE_OTHER);
    assert!(r.header(header::SET_COOKIE).contains("Max-Age=0"));
    send(&f.app, with_session("/api/frames"))
        .await
        .assert_error(StatusCode::UNAUTHORIZED);
    // Guessing is rate-limited: after the burst, 429 with Retry-After, right token or not.
    let mut limited = None;
    for _ in 0..10 {
        let r = send(&f.app, login("still-not-it")).await;
        if r.status == StatusCode::TOO_MANY_REQUESTS {
            limited = Some(r);
            break;
        }
        assert_eq!(r.status, StatusCode::UNAUTHORIZED);
    }
    let r = limited.expect("the login form is rate-limited");
    assert!(r.json()["error"].as_str().unwrap().contains("too many"));
    assert!(!r.header(header::RETRY_AFTER).is_empty());
    assert_eq!(
        send(&f.app, login(&token)).await.status,
        StatusCode::TOO_MANY_REQUESTS
    );
    // A write with the token but from another site is still refused.
    let r = send(
        &f.app,
        Request::builder()
            .method(Method::POST)
            .uri("/api/training/cancel")
            .header(header::HOST, host)
            .header(header::ORIGIN, "http://evil.example")
            .header("authorization", format!("Bearer {token}"))
            .body(Body::empty())
            .unwrap(),
    )
    .await;
    r.assert_error(StatusCode::FORBIDDEN);
    // A second start reuses the stored token.
    assert_eq!(
        load_or_create_token(&f.engine.workspace().root).unwrap(),
        token
    );
    // A given token is required even on loopback.
    let tmp = tempfile::tempdir().unwrap();
    let e2 = Engine::open(tmp.path(), opts()).await.unwrap();
    let app = router(
        e2,
        &ServeOptions {
            token: Some("a-given-token-0123456789".into()),
            ..ServeOptions::default()
        },
    )
    .unwrap();
    get(&app, "/api/frames")
        .await
        .assert_error(StatusCode::UNAUTHORIZED);
    assert!(router(
        f.engine.clone(),
        &ServeOptions {
            token: Some("short".into()),
            ..ServeOptions::default()
        }
    )
    .is_err());
}

/// A PNG whose header claims `w`x`h` and whose IDAT is a real zlib stream of zeros: it
/// would inflate to `w*h` bytes (and the decoder's buffer to more).
fn bomb_png(w: u32, h: u32, zeros: usize) -> Vec<u8> {
    fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        let mut crc = flate2::Crc::new();
        crc.update(kind);
        crc.update(data);
        out.extend_from_slice(&crc.sum().to_be_bytes());
    }
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 0, 0, 0, 0]); // 8-bit grey
    chunk(&mut out, b"IHDR", &ihdr);
    let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::best());
    z.write_all(&vec![0u8; zeros]).unwrap();
    chunk(&mut out, b"IDAT", &z.finish().unwrap());
    chunk(&mut out, b"IEND", &[]);
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn uploads_are_limited_checked_and_never_crash_the_server() {
    let so = ServeOptions {
        max_upload_bytes: 256 * 1024,
        ..ServeOptions::default()
    };
    let f = fixture_with(so).await;
    // A good prototype upload.
    let png = png_of(&scene(4));
    let r = upload(
        &f.app,
        "/api/prototypes",
        multipart(&[("class_name", "M20")], Some(&png)),
    )
    .await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text());
    assert_eq!(r.json()["class_name"], "M20");
    let r = get(&f.app, "/api/prototypes").await;
    let names: Vec<String> = r
        .json()
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["class_name"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(names, vec!["Axis", "M20"]);
    // The client's file name is never used: the file lives under its content address.
    assert!(!f.engine.workspace().root.join("../evil.png").exists());

    let before = f.engine.store().count_images().await.unwrap();
    let mut truncated = png.clone();
    truncated.truncate(png.len() / 2);
    let mut corrupt = png.clone();
    for b in corrupt.iter_mut().skip(60).take(200) {
        *b ^= 0x5a;
    }
    // A JPEG cut before its end: the decoder would grey-fill the rest.
    let jpeg = jpeg_of(&scene(4));
    let cut_jpeg = jpeg[..jpeg.len() * 4 / 5].to_vec();
    // Each refusal with its kind: a bomb is "larger than the limit" (refused from its
    // header), a broken file "corrupt or truncated"; the two are never confused.
    const BIG: &str = "larger than the limit";
    const BROKEN: &str = "corrupt or truncated";
    let cases: Vec<(&str, Vec<u8>, StatusCode, &str)> = vec![
        (
            "text",
            b"hello, not an image".to_vec(),
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "not a PNG or JPEG",
        ),
        (
            "gif",
            b"GIF89a\x01\x00\x01\x00".to_vec(),
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "not a PNG or JPEG",
        ),
        (
            "truncated",
            truncated,
            StatusCode::UNPROCESSABLE_ENTITY,
            BROKEN,
        ),
        ("corrupt", corrupt, StatusCode::UNPROCESSABLE_ENTITY, BROKEN),
        (
            "truncated jpeg",
            cut_jpeg,
            StatusCode::UNPROCESSABLE_ENTITY,
            "truncated",
        ),
        (
            "jpeg stub",
            vec![0xFF, 0xD8, 0xFF, 0xE0, 0, 0x10],
            StatusCode::UNPROCESSABLE_ENTITY,
            BROKEN,
        ),
        (
            "empty",
            Vec::new(),
            StatusCode::UNPROCESSABLE_ENTITY,
            "empty",
        ),
        // 50000 x 50000 grey: 2.5 GB once inflated, 3 kB on the wire.
        (
            "bomb",
            bomb_png(50_000, 50_000, 4 << 20),
            StatusCode::UNPROCESSABLE_ENTITY,
            BIG,
        ),
        // Within the side limit but above the pixel limit.
        (
            "bomb 2",
            bomb_png(8000, 8000, 1 << 20),
            StatusCode::UNPROCESSABLE_ENTITY,
            BIG,
        ),
        // A complete, valid 49 MP image (within the decoder's allocation limit): only the
        // 40 MP check before decoding refuses it.
        (
            "bomb 3",
            bomb_png(8192, 6000, (8192 + 1) * 6000),
            StatusCode::UNPROCESSABLE_ENTITY,
            BIG,
        ),
    ];
    for (what, bytes, status, kind) in &cases {
        for uri in ["/api/prototypes", "/api/segment"] {
            let fields: &[(&str, &str)] = if uri == "/api/segment" {
                &[("class_id", "1")]
            } else {
                &[("class_name", "Bomb")]
            };
            let r = upload(&f.app, uri, multipart(fields, Some(bytes))).await;
            let msg = r.assert_error(*status);
            assert!(msg.contains(kind), "{what} at {uri}: {msg}");
            assert!(!msg.contains("/tmp"), "{what}: {msg}");
        }
    }
    // Over the upload limit: 413, before anything is decoded.
    let big = vec![0x89u8; 300 * 1024];
    for uri in ["/api/prototypes", "/api/segment"] {
        upload(&f.app, uri, multipart(&[("class_name", "Big")], Some(&big)))
            .await
            .assert_error(StatusCode::PAYLOAD_TOO_LARGE);
    }
    // Malformed multipart, missing fields.
    upload(&f.app, "/api/prototypes", b"--nope\r\n".to_vec())
        .await
        .assert_error(StatusCode::BAD_REQUEST);
    upload(&f.app, "/api/prototypes", multipart(&[], Some(&png)))
        .await
        .assert_error(StatusCode::BAD_REQUEST);
    upload(
        &f.app,
        "/api/prototypes",
        multipart(&[("class_name", "X")], None),
    )
    .await
    .assert_error(StatusCode::BAD_REQUEST);
    upload(
        &f.app,
        "/api/prototypes",
        multipart(&[("class_name", "bad\u{7}name")], Some(&png)),
    )
    .await
    .assert_error(StatusCode::UNPROCESSABLE_ENTITY);
    // Nothing was stored, and the server still serves.
    assert_eq!(f.engine.store().count_images().await.unwrap(), before);
    assert!(f
        .engine
        .store()
        .class_by_name("Bomb")
        .await
        .unwrap()
        .is_none());
    assert_eq!(get(&f.app, "/api/status").await.status, StatusCode::OK);
}

/// The live form without a camera is a 503 with the reason (the robot waits it out), and
/// a body that names both a stored frame and the live one is refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_live_form_of_segment_without_a_camera_is_a_503() {
    let f = fixture().await;
    let msg = send_json(
        &f.app,
        Method::POST,
        "/api/segment",
        json!({ "class_id": f.class, "live": true }),
    )
    .await
    .assert_error(StatusCode::SERVICE_UNAVAILABLE);
    assert!(msg.contains("no camera is running"), "{msg}");
    let msg = send_json(
        &f.app,
        Method::POST,
        "/api/segment",
        json!({ "class_id": f.class, "live": true, "image_id": f.frame }),
    )
    .await
    .assert_error(StatusCode::UNPROCESSABLE_ENTITY);
    assert!(msg.contains("either image_id"), "{msg}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn segment_a_stored_frame_or_an_upload() {
    let f = fixture().await;
    let r = send_json(
        &f.app,
        Method::POST,
        "/api/segment",
        json!({ "class_id": f.class, "image_id": f.frame }),
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text());
    let v = r.json();
    assert_eq!(v["model_id"].as_i64(), f.engine.active_model_id());
    assert_eq!(v["image_id"].as_i64(), Some(f.frame));
    assert_eq!(v["width"], 160);
    assert_eq!(v["detections"][0]["class_id"].as_i64(), Some(f.class));
    assert!(v["detections"][0]["instances"].is_array());
    let png = png_of(&scene(6));
    let r = upload(
        &f.app,
        "/api/segment",
        multipart(&[("class_id", &f.class.to_string())], Some(&png)),
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text());
    assert_eq!(r.json()["image_id"], Value::Null);

    // Thresholds: the request's own, else the class's (kept in the home), else the default.
    let found = |v: Value| v["detections"][0]["instances"].as_array().unwrap().clone();
    let at = |t: Option<f64>| {
        let mut body = json!({ "class_id": f.class, "image_id": f.frame });
        if let Some(t) = t {
            body["threshold"] = json!(t);
        }
        let app = f.app.clone();
        async move {
            let r = send_json(&app, Method::POST, "/api/segment", body).await;
            assert_eq!(r.status, StatusCode::OK, "{}", r.text());
            found(r.json())
        }
    };
    let all = at(Some(0.0)).await;
    let strict = at(Some(0.9)).await;
    assert!(strict.len() <= all.len());
    assert!(strict.iter().all(|i| i["score"].as_f64().unwrap() > 0.9));
    assert!(all.iter().all(|i| i["score"].as_f64().unwrap() > 0.0));
    let uri = format!("/api/classes/{}/threshold", f.class);
    let r = send_json(&f.app, Method::PUT, &uri, json!({ "threshold": 0.9 })).await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text());
    assert!((r.json()["effective_threshold"].as_f64().unwrap() - 0.9).abs() < 1e-6);
    assert_eq!(
        at(None).await,
        strict,
        "the class's threshold serves requests without one"
    );
    assert_eq!(at(Some(0.0)).await, all, "a request's own threshold wins");
    let classes = get(&f.app, "/api/classes").await.json();
    let c = classes
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["id"].as_i64() == Some(f.class))
        .unwrap()
        .clone();
    assert!((c["threshold"].as_f64().unwrap() - 0.9).abs() < 1e-6, "{c}");
    assert!(f
        .engine
        .store()
        .events(10_000, None)
        .await
        .unwrap()
        .iter()
        .any(|e| e.kind == "class.threshold" && e.origin == crate::store::Origin::Web));
    for (body, status) in [
        (json!({ "threshold": 1.0 }), StatusCode::BAD_REQUEST),
        (json!({ "threshold": -0.5 }), StatusCode::BAD_REQUEST),
        (
            json!({ "threshold": "high" }),
            StatusCode::UNPROCESSABLE_ENTITY,
        ),
        (json!({ "level": 0.5 }), StatusCode::UNPROCESSABLE_ENTITY),
    ] {
        send_json(&f.app, Method::PUT, &uri, body)
            .await
            .assert_error(status);
    }
    send_json(
        &f.app,
        Method::PUT,
        "/api/classes/999/threshold",
        json!({ "threshold": 0.5 }),
    )
    .await
    .assert_error(StatusCode::NOT_FOUND);
    let r = send_json(&f.app, Method::PUT, &uri, json!({ "threshold": null })).await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text());
    assert_eq!(r.json()["threshold"], Value::Null);
    send_json(
        &f.app,
        Method::POST,
        "/api/segment",
        json!({ "class_id": f.class, "image_id": f.frame, "threshold": 2 }),
    )
    .await
    .assert_error(StatusCode::BAD_REQUEST);

    for (body, status) in [
        (json!({ "image_id": f.frame }), StatusCode::BAD_REQUEST),
        (
            json!({ "class_id": 99, "image_id": f.frame }),
            StatusCode::UNPROCESSABLE_ENTITY,
        ),
        (
            json!({ "class_id": f.class, "image_id": 999 }),
            StatusCode::NOT_FOUND,
        ),
        (
            json!({ "class_id": f.class }),
            StatusCode::UNPROCESSABLE_ENTITY,
        ),
        (
            json!({ "class_id": f.class, "image_id": "../1" }),
            StatusCode::UNPROCESSABLE_ENTITY,
        ),
    ] {
        send_json(&f.app, Method::POST, "/api/segment", body)
            .await
            .assert_error(status);
    }
    upload(
        &f.app,
        "/api/segment",
        multipart(&[("class_id", "..%2f1")], Some(&png)),
    )
    .await
    .assert_error(StatusCode::BAD_REQUEST);
    // Without a model: a clear 409.
    let tmp = tempfile::tempdir().unwrap();
    let e2 = Engine::open(tmp.path(), opts()).await.unwrap();
    let id = add_image(&e2, 1).await;
    e2.capture_prototype("Axis", PrototypeImage::Bytes(png.clone()), Origin::Web)
        .await
        .unwrap();
    let app = router(e2, &ServeOptions::default()).unwrap();
    let msg = send_json(
        &app,
        Method::POST,
        "/api/segment",
        json!({ "class_id": 1, "image_id": id }),
    )
    .await
    .assert_error(StatusCode::CONFLICT);
    assert!(msg.contains("no model yet"), "{msg}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn live_camera_keep_and_capture() {
    let f = fixture().await;
    get(&f.app, "/api/live")
        .await
        .assert_error(StatusCode::NOT_FOUND);
    let cfg = SynthConfig {
        width: 160,
        height: 120,
        needle_share: 0.0,
        depth: false,
    };
    f.engine
        .start_camera(Box::new(SynthSource::new(cfg, 3, 20.0, 20.0)), vec![])
        .unwrap();
    let t0 = Instant::now();
    let v = loop {
        let r = get(&f.app, "/api/live").await;
        if r.status == StatusCode::OK {
            break r.json();
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "no live frame");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let seq = v["seq"].as_u64().unwrap();
    assert_eq!(v["width"], 160);
    assert!(v["camera"].as_str().unwrap().contains("synthetic"));
    let r = get(&f.app, v["frame_url"].as_str().unwrap()).await;
    assert_eq!(r.status, StatusCode::OK);
    assert_eq!(r.header(header::CONTENT_TYPE), "image/png");
    get(&f.app, "/api/live/99999/frame.png")
        .await
        .assert_error(StatusCode::GONE);
    get(&f.app, "/api/live/..%2f1/frame.png")
        .await
        .assert_error(StatusCode::BAD_REQUEST);

    let before = f.engine.store().count_images().await.unwrap();
    let r = send_json(
        &f.app,
        Method::POST,
        "/api/live/keep",
        json!({ "seq": seq }),
    )
    .await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text());
    let kept = r.json()["image_id"].as_i64().unwrap();
    assert_eq!(f.engine.store().count_images().await.unwrap(), before + 1);
    assert_eq!(f.engine.store().image(kept).await.unwrap().width, 160);
    send_json(
        &f.app,
        Method::POST,
        "/api/live/keep",
        json!({ "seq": 999_999 }),
    )
    .await
    .assert_error(StatusCode::GONE);

    let r = send_json(
        &f.app,
        Method::POST,
        "/api/prototypes/from-camera",
        json!({ "class_name": "Motor", "seq": seq, "crop": { "x": 20, "y": 20, "width": 50, "height": 40 } }),
    )
    .await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text());
    let motor = r.json()["class_id"].as_i64().unwrap();
    let img = r.json()["image_id"].as_i64().unwrap();
    // The whole frame is kept, the box stored as a label of the class on it.
    assert_eq!(f.engine.store().image(img).await.unwrap().width, 160);
    let labels = f.engine.store().labels_for_image(img).await.unwrap();
    assert!(
        labels
            .iter()
            .any(|l| l.class_id == motor && (l.x, l.y) == (45.0, 40.0)),
        "{labels:?}"
    );
    send_json(
        &f.app,
        Method::POST,
        "/api/prototypes/from-camera",
        json!({ "class_name": "Motor", "seq": seq, "crop": { "x": 150, "y": 20, "width": 50, "height": 40 } }),
    )
    .await
    .assert_error(StatusCode::UNPROCESSABLE_ENTITY);

    let r = send_json(
        &f.app,
        Method::POST,
        "/api/live/select",
        json!({ "class_ids": [motor] }),
    )
    .await;
    assert_eq!(r.status, StatusCode::OK);
    assert_eq!(f.engine.camera().unwrap().selection(), vec![motor]);
    send_json(
        &f.app,
        Method::POST,
        "/api/live/select",
        json!({ "class_ids": [12345] }),
    )
    .await
    .assert_error(StatusCode::UNPROCESSABLE_ENTITY);
    f.engine.stop_camera();
}

/// Reads server-sent events from a response body until `stop` says so.
async fn read_sse(body: Body, stop: impl Fn(&[(String, Value)]) -> bool) -> Vec<(String, Value)> {
    use futures_util::StreamExt;
    let mut stream = body.into_data_stream();
    let mut buf = String::new();
    let mut out = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(240);
    while !stop(&out) {
        let left = deadline.saturating_duration_since(Instant::now());
        let chunk = tokio::time::timeout(left, stream.next())
            .await
            .expect("events in time")
            .expect("the stream goes on")
            .unwrap();
        buf.push_str(&String::from_utf8_lossy(&chunk));
        while let Some(i) = buf.find("\n\n") {
            let block: String = buf.drain(..i + 2).collect();
            let mut name = String::new();
            let mut data = String::new();
            for line in block.lines() {
                if let Some(n) = line.strip_prefix("event: ") {
                    name = n.to_string();
                } else if let Some(d) = line.strip_prefix("data: ") {
                    data.push_str(d);
                }
            }
            if !name.is_empty() {
                out.push((name, serde_json::from_str(&data).unwrap_or(Value::Null)));
            }
        }
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn training_with_live_events_and_models() {
    let f = fixture().await;
    // Confirmed labels to train on: the committed fixture.
    let items = crate::data::import::read_dir(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/fixture"),
        crate::data::import::Format::Needle,
        &crate::data::DecodeLimits::default(),
    )
    .unwrap();
    f.engine
        .workspace()
        .import(f.engine.store(), items, ImageSource::Import, &mut |_| {})
        .await
        .unwrap();

    send_json(&f.app, Method::POST, "/api/training/cancel", json!({}))
        .await
        .assert_error(StatusCode::CONFLICT);
    send_json(
        &f.app,
        Method::POST,
        "/api/training",
        json!({ "iterations": 0 }),
    )
    .await
    .assert_error(StatusCode::UNPROCESSABLE_ENTITY);
    send_json(
        &f.app,
        Method::POST,
        "/api/training",
        json!({ "preset": "huge" }),
    )
    .await
    .assert_error(StatusCode::UNPROCESSABLE_ENTITY);

    let sse = f
        .app
        .clone()
        .oneshot(req(Method::GET, "/api/events").body(Body::empty()).unwrap())
        .await
        .unwrap();
    assert_eq!(sse.status(), StatusCode::OK);
    assert!(sse.headers()[header::CONTENT_TYPE]
        .to_str()
        .unwrap()
        .starts_with("text/event-stream"));
    let events = tokio::spawn(read_sse(sse.into_body(), |ev| {
        ev.iter()
            .any(|(n, _)| n == "promoted" || n == "rejected" || n == "job_failed")
    }));

    // A second start while one runs is a 409, always: the first is far from done (it is
    // cancelled before it could finish).
    let r = send_json(
        &f.app,
        Method::POST,
        "/api/training",
        json!({ "iterations": 1_000_000, "preset": "tiny" }),
    )
    .await;
    assert_eq!(r.status, StatusCode::ACCEPTED, "{}", r.text());
    let long = r.json()["id"].as_i64().unwrap();
    let busy = send_json(
        &f.app,
        Method::POST,
        "/api/training",
        json!({ "iterations": 3 }),
    )
    .await;
    let msg = busy.assert_error(StatusCode::CONFLICT);
    assert!(msg.contains("already"), "{msg}");
    send_json(&f.app, Method::POST, "/api/training/cancel", json!({})).await;
    let end = f.engine.wait_training().await;
    assert!(
        matches!(end, Some(crate::engine::JobEnd::Cancelled { run_id, .. }) if run_id == long),
        "{end:?}"
    );

    let r = send_json(
        &f.app,
        Method::POST,
        "/api/training",
        json!({ "iterations": 3, "preset": "tiny" }),
    )
    .await;
    assert_eq!(r.status, StatusCode::ACCEPTED, "{}", r.text());
    let run = r.json()["id"].as_i64().unwrap();
    let r = get(&f.app, "/api/training").await;
    assert_eq!(r.json()["runs"][0]["id"].as_i64(), Some(run));
    let ev = events.await.unwrap();
    let names: Vec<&str> = ev.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names[0], "hello");
    assert!(names.contains(&"job_started"), "{names:?}");
    assert!(names.contains(&"training"), "{names:?}");
    assert!(names.contains(&"job_finished"), "{names:?}");
    let it = ev
        .iter()
        .find(|(n, v)| n == "training" && v["progress"]["event"] == "iteration")
        .expect("an iteration event");
    assert_eq!(it.1["run_id"].as_i64(), Some(run));
    assert!(it.1["progress"]["losses"].is_array());
    assert!(it.1["progress"]["eta_seconds"].is_number());
    f.engine.wait_training().await;

    // Models: the list, promote, rollback, and their refusals.
    let r = get(&f.app, "/api/models").await;
    assert_eq!(r.status, StatusCode::OK);
    let v = r.json();
    let models = v["models"].as_array().unwrap();
    assert_eq!(models.len(), 2);
    let first = models
        .iter()
        .find(|m| m["training_run_id"].is_null())
        .unwrap()["id"]
        .as_i64()
        .unwrap();
    let trained = models
        .iter()
        .find(|m| !m["training_run_id"].is_null())
        .unwrap();
    let trained_id = trained["id"].as_i64().unwrap();
    assert!(trained["metrics"]["iterations"].is_number());
    if trained["state"] == "rejected" {
        // The gate refused it: promote it by hand, then roll back.
        let r = send_json(
            &f.app,
            Method::POST,
            &format!("/api/models/{trained_id}/promote"),
            json!({}),
        )
        .await;
        assert_eq!(r.status, StatusCode::OK, "{}", r.text());
    }
    assert_eq!(f.engine.active_model_id(), Some(trained_id));
    let r = send_json(
        &f.app,
        Method::POST,
        &format!("/api/models/{first}/rollback"),
        json!({}),
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text());
    assert_eq!(f.engine.active_model_id(), Some(first));
    assert_eq!(
        get(&f.app, "/api/models").await.json()["active_model_id"].as_i64(),
        Some(first)
    );
    send_json(
        &f.app,
        Method::POST,
        &format!("/api/models/{first}/rollback"),
        json!({}),
    )
    .await
    .assert_error(StatusCode::UNPROCESSABLE_ENTITY);
    send_json(&f.app, Method::POST, "/api/models/999/promote", json!({}))
        .await
        .assert_error(StatusCode::NOT_FOUND);
    send_json(
        &f.app,
        Method::POST,
        "/api/models/..%2f1/promote",
        json!({}),
    )
    .await
    .assert_error(StatusCode::BAD_REQUEST);
    get(&f.app, &format!("/api/models/{first}/report/0"))
        .await
        .assert_error(StatusCode::NOT_FOUND);
    get(&f.app, &format!("/api/models/{first}/report/..%2f..%2fetc"))
        .await
        .assert_error(StatusCode::BAD_REQUEST);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn model_report_pictures_stay_inside_the_home() {
    let f = fixture().await;
    let id = f.engine.active_model_id().unwrap();
    let dir = f.engine.workspace().root.join("reports");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("curve.png"), png_of(&scene(1))).unwrap();
    f.engine
        .store()
        .set_model_metrics(
            id,
            &json!({ "report_files": ["reports/curve.png", "../outside.png", "/etc/x.png"] })
                .to_string(),
        )
        .await
        .unwrap();
    let r = get(&f.app, "/api/models").await;
    assert_eq!(r.json()["models"][0]["report_pictures"], 3);
    let r = get(&f.app, &format!("/api/models/{id}/report/0")).await;
    assert_eq!(r.status, StatusCode::OK);
    assert_eq!(r.header(header::CONTENT_TYPE), "image/png");
    for n in [1, 2] {
        let r = get(&f.app, &format!("/api/models/{id}/report/{n}")).await;
        assert!(r.status.is_client_error(), "{n}: {}", r.status);
    }
    get(&f.app, &format!("/api/models/{id}/report/3"))
        .await
        .assert_error(StatusCode::NOT_FOUND);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bind_reports_its_address_and_stops() {
    let tmp = tempfile::tempdir().unwrap();
    let engine = Engine::open(tmp.path(), opts()).await.unwrap();
    let server = bind(
        engine,
        ServeOptions {
            addr: "127.0.0.1:0".parse().unwrap(),
            ..ServeOptions::default()
        },
    )
    .await
    .unwrap();
    let addr = server.local_addr();
    assert_ne!(addr.port(), 0);
    assert_eq!(server.url(), format!("http://{addr}/"));
    assert!(server.token().is_none());
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let task = tokio::spawn(server.run(async {
        let _ = rx.await;
    }));
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    s.write_all(
        format!("GET /api/status HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").as_bytes(),
    )
    .await
    .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    assert!(out.starts_with("HTTP/1.1 200"), "{out}");
    // An open event stream (a browser tab on the training page) must not hold up the stop.
    let mut sse = tokio::net::TcpStream::connect(addr).await.unwrap();
    sse.write_all(format!("GET /api/events HTTP/1.1\r\nHost: {addr}\r\n\r\n").as_bytes())
        .await
        .unwrap();
    let mut buf = vec![0u8; 4096];
    let n = sse.read(&mut buf).await.unwrap();
    assert!(String::from_utf8_lossy(&buf[..n]).contains("text/event-stream"));
    tx.send(()).unwrap();
    tokio::time::timeout(Duration::from_secs(10), task)
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    // The same port twice is a clear error.
    let tmp2 = tempfile::tempdir().unwrap();
    let e2 = Engine::open(tmp2.path(), opts()).await.unwrap();
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let taken = l.local_addr().unwrap();
    let err = bind(
        e2,
        ServeOptions {
            addr: taken,
            ..ServeOptions::default()
        },
    )
    .await
    .err()
    .unwrap();
    assert!(err.to_string().contains("cannot listen"), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_body_that_never_finishes_is_a_408() {
    use futures_util::StreamExt;
    let so = ServeOptions {
        body_timeout: Duration::from_millis(300),
        ..ServeOptions::default()
    };
    let f = fixture_with(so).await;
    let stalled = |first: Vec<u8>| {
        let s =
            futures_util::stream::once(async move { Ok::<_, std::io::Error>(Bytes::from(first)) })
                .chain(futures_util::stream::pending());
        Body::from_stream(s)
    };
    let head = multipart(&[("class_name", "Slow")], None);
    let r = send(
        &f.app,
        req(Method::POST, "/api/prototypes")
            .header(
                header::CONTENT_TYPE,
                format!("multipart/form-data; boundary={BOUNDARY}"),
            )
            .body(stalled(head[..head.len() / 2].to_vec()))
            .unwrap(),
    )
    .await;
    r.assert_error(StatusCode::REQUEST_TIMEOUT);
    let r2 = send(
        &f.app,
        req(Method::PUT, &format!("/api/frames/{}/labels", f.frame))
            .header(header::CONTENT_TYPE, "application/json")
            .body(stalled(b"{\"version\": 0, \"labels\": [".to_vec()))
            .unwrap(),
    )
    .await;
    r2.assert_error(StatusCode::REQUEST_TIMEOUT);
    assert_eq!(get(&f.app, "/api/status").await.status, StatusCode::OK);
    // The login form too (it reads a body only when a token is required).
    let so = ServeOptions {
        body_timeout: Duration::from_millis(300),
        token: Some("a-token-for-the-test-0123456789".into()),
        ..ServeOptions::default()
    };
    let f = fixture_with(so).await;
    let r = send(
        &f.app,
        req(Method::POST, "/login")
            .header(header::CONTENT_TYPE, "application/x-www-form-urlencoded")
            .body(stalled(b"token=a-tok".to_vec()))
            .unwrap(),
    )
    .await;
    r.assert_error(StatusCode::REQUEST_TIMEOUT);
}

/// A write carrying `origin`, from `peer` (None: no connection, as `oneshot` sends), with
/// the given forwarded scheme and the token.
fn write_from(
    uri: &str,
    host: &str,
    origin: &str,
    peer: Option<&str>,
    forwarded: Option<&str>,
    token: &str,
) -> Request<Body> {
    let mut b = Request::builder()
        .method(Method::PUT)
        .uri(uri)
        .header(header::HOST, host)
        .header(header::ORIGIN, origin)
        .header(header::CONTENT_TYPE, "application/json")
        .header("authorization", format!("Bearer {token}"));
    if let Some(p) = forwarded {
        b = b.header("x-forwarded-proto", p);
    }
    let mut r = b
        .body(Body::from(
            json!({ "version": 0, "labels": [] }).to_string(),
        ))
        .unwrap();
    if let Some(p) = peer {
        r.extensions_mut().insert(Peer {
            addr: p.parse().unwrap(),
            tls: false,
        });
    }
    r
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn writes_behind_tls_need_the_https_origin() {
    let token = "a-token-for-the-test-0123456789";
    // Behind a proxy that terminates TLS, named by --public-url.
    let f = fixture_with(ServeOptions {
        public_url: Some("https://needle.example".into()),
        token: Some(token.into()),
        ..ServeOptions::default()
    })
    .await;
    let uri = format!("/api/frames/{}/labels", f.frame);
    let ok = |o: &str| write_from(&uri, "needle.example", o, None, None, token);
    let r = send(&f.app, ok("https://needle.example")).await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text());
    for bad in ["http://needle.example", "https://evil.example", "null"] {
        let r = send(&f.app, ok(bad)).await;
        r.assert_error(StatusCode::FORBIDDEN);
    }
    // A public URL means exposed: no token, no entry.
    let f2 = fixture_with(ServeOptions {
        public_url: Some("https://needle.example".into()),
        ..ServeOptions::default()
    })
    .await;
    send(
        &f2.app,
        Request::builder()
            .uri("/api/frames")
            .header(header::HOST, "needle.example")
            .body(Body::empty())
            .unwrap(),
    )
    .await
    .assert_error(StatusCode::UNAUTHORIZED);

    // A trusted proxy's X-Forwarded-Proto is believed; anyone else's is not.
    let f = fixture_with(ServeOptions {
        trusted_proxies: vec!["127.0.0.1".parse().unwrap()],
        token: Some(token.into()),
        ..ServeOptions::default()
    })
    .await;
    let uri = format!("/api/frames/{}/labels", f.frame);
    let origin = format!("https://{HOST}");
    let r = send(
        &f.app,
        write_from(
            &uri,
            HOST,
            &origin,
            Some("127.0.0.1:40000"),
            Some("https"),
            token,
        ),
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text());
    let r = send(
        &f.app,
        write_from(
            &uri,
            HOST,
            &origin,
            Some("127.0.0.9:40000"),
            Some("https"),
            token,
        ),
    )
    .await;
    r.assert_error(StatusCode::FORBIDDEN);
    let r = send(
        &f.app,
        write_from(&uri, HOST, &origin, None, Some("https"), token),
    )
    .await;
    r.assert_error(StatusCode::FORBIDDEN);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn class_names_with_bidi_controls_are_refused() {
    let f = fixture().await;
    let png = png_of(&scene(5));
    for name in ["Axis\u{202E}gnp.exe", "\u{2067}M20", "R20\u{200F}"] {
        let r = upload(
            &f.app,
            "/api/prototypes",
            multipart(&[("class_name", name)], Some(&png)),
        )
        .await;
        let msg = r.assert_error(StatusCode::UNPROCESSABLE_ENTITY);
        assert!(msg.contains("bidirectional"), "{msg}");
    }
    assert_eq!(f.engine.store().classes().await.unwrap().len(), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_large_upload_is_reduced_while_decoding_and_answers_in_its_own_pixels() {
    let f = fixture().await;
    let small = scene(6);
    let big = image::imageops::resize(&small.rgb, 4100, 3000, image::imageops::FilterType::Nearest);
    let png = png_of(&Frame {
        rgb: big,
        depth: None,
    });
    let class = f.class.to_string();
    let r = upload(
        &f.app,
        "/api/segment",
        multipart(&[("class_id", &class)], Some(&png)),
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text());
    let v = r.json();
    assert_eq!(
        (v["width"].as_u64(), v["height"].as_u64()),
        (Some(4100), Some(3000))
    );
    for d in v["detections"].as_array().unwrap() {
        for i in d["instances"].as_array().unwrap() {
            let (x, y) = (i["x"].as_f64().unwrap(), i["y"].as_f64().unwrap());
            assert!(
                (0.0..=4100.0).contains(&x) && (0.0..=3000.0).contains(&y),
                "{i}"
            );
        }
    }
    // As a prototype: stored whole (its content address), kept small in memory.
    let r = upload(
        &f.app,
        "/api/prototypes",
        multipart(&[("class_name", "Big")], Some(&png)),
    )
    .await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text());
    let row = f
        .engine
        .store()
        .image(r.json()["image_id"].as_i64().unwrap())
        .await
        .unwrap();
    assert_eq!((row.width, row.height), (4100, 3000));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn segment_refuses_cheaply_before_it_decodes() {
    let f = fixture().await;
    // A class without a prototype: refused as such, though the image is a bomb.
    let nope = f
        .engine
        .store()
        .ensure_class("Nope", Origin::Cli)
        .await
        .unwrap()
        .id
        .to_string();
    let bomb = bomb_png(8192, 6000, (8192 + 1) * 6000);
    let r = upload(
        &f.app,
        "/api/segment",
        multipart(&[("class_id", &nope)], Some(&bomb)),
    )
    .await;
    let msg = r.assert_error(StatusCode::UNPROCESSABLE_ENTITY);
    assert!(msg.contains("no prototype"), "{msg}");
    // No model: a 409 before any decoding.
    let tmp = tempfile::tempdir().unwrap();
    let e = Engine::open(tmp.path(), opts()).await.unwrap();
    let app = router(e, &ServeOptions::default()).unwrap();
    let r = upload(
        &app,
        "/api/segment",
        multipart(&[("class_id", "1")], Some(&bomb)),
    )
    .await;
    let msg = r.assert_error(StatusCode::CONFLICT);
    assert!(msg.contains("no model"), "{msg}");
}
