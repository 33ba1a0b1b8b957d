//! The cross-site matrix: every writing route x method x Origin x Sec-Fetch-Site against a
//! real server on loopback. A request is cross-site when its Origin is present and not the
//! server's own, or its Sec-Fetch-Site says `same-site` or `cross-site`; every such write
//! must be a 403. Same-origin and header-less writes (curl, the robot) must not be refused
//! as cross-site. Bodies are deliberately invalid so that an accepted write changes nothing.

use std::time::Duration;

use super::http;
use super::server::Server;
use super::{Config, Ctx, Figure};

const T: Duration = Duration::from_secs(10);

pub fn run(ctx: &Ctx, _cfg: &Config) -> Vec<Figure> {
    let home = ctx.home_with_fixture("matrix");
    let server = Server::start(&ctx.bin, &home, &[], false);
    let addr = server.addr.clone();
    let port = addr.rsplit(':').next().unwrap().to_string();
    let routes = [
        "/api/frames/1/labels",
        "/api/segment",
        "/api/prototypes",
        "/api/prototypes/from-camera",
        "/api/live/keep",
        "/api/live/select",
        "/api/training",
        "/api/training/cancel",
        "/api/models/1/promote",
        "/api/models/1/rollback",
        "/login",
        "/logout",
        "/api/no-such-route",
    ];
    let methods = ["POST", "PUT", "DELETE", "PATCH"];
    let other_port = format!("http://127.0.0.1:{}", port.parse::<u32>().unwrap() + 1);
    let same = format!("http://{addr}");
    let https_same = format!("https://{addr}");
    let localhost = format!("http://localhost:{port}");
    let origins: Vec<Option<&str>> = vec![
        None,
        Some(same.as_str()),
        Some(https_same.as_str()),
        Some(other_port.as_str()),
        Some(localhost.as_str()),
        Some("http://evil.example"),
        Some("null"),
    ];
    let sites = [
        None,
        Some("same-origin"),
        Some("none"),
        Some("same-site"),
        Some("cross-site"),
    ];
    let (mut cross, mut cross_refused, mut same_total, mut same_refused) = (0, 0, 0, 0);
    let mut errors = 0;
    let mut leaks = Vec::new();
    for r in routes {
        for m in methods {
            for o in &origins {
                for s in &sites {
                    let mut h: Vec<(&str, &str)> = vec![("Content-Type", "application/json")];
                    if let Some(o) = o {
                        h.push(("Origin", o));
                    }
                    if let Some(s) = s {
                        h.push(("Sec-Fetch-Site", s));
                    }
                    let is_cross = o.is_some_and(|o| o != same)
                        || matches!(s, Some("same-site") | Some("cross-site"));
                    match http::request(&addr, m, r, &h, br#"{"nope": 1}"#, T) {
                        Ok(resp) => {
                            let refused = resp.status == 403
                                && resp.text().to_ascii_lowercase().contains("cross");
                            if is_cross {
                                cross += 1;
                                if refused {
                                    cross_refused += 1;
                                } else if leaks.len() < 5 {
                                    leaks.push(format!("{m} {r} {o:?} {s:?} -> {}", resp.status));
                                }
                            } else {
                                same_total += 1;
                                if refused {
                                    same_refused += 1;
                                }
                            }
                        }
                        Err(_) => errors += 1,
                    }
                }
            }
        }
    }
    let share = 100.0 * cross_refused as f64 / cross.max(1) as f64;
    vec![
        Figure::new(
            "matrix",
            format!(
                "cross-site writes refused ({} routes x {} methods x {} Origins x {} Sec-Fetch-Site)",
                routes.len(),
                methods.len(),
                origins.len(),
                sites.len()
            ),
            format!(
                "{cross_refused}/{cross} ({share:.1} %){}",
                if leaks.is_empty() {
                    String::new()
                } else {
                    format!("; e.g. {}", leaks.join(", "))
                }
            ),
            "100 %",
            cross > 0 && cross_refused == cross,
        ),
        Figure::new(
            "matrix",
            "same-origin or header-less writes refused as cross-site",
            format!("{same_refused}/{same_total}"),
            "0",
            same_refused == 0,
        ),
        Figure::new(
            "matrix",
            "requests without an answer",
            errors.to_string(),
            "0",
            errors == 0,
        ),
    ]
}
