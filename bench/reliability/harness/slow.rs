//! Slow and idle connections: half of them connect and send nothing, half trickle a
//! request head one byte a second (slowloris), a few send a body at one byte a second.
//! Meanwhile the page must answer within a second; after the header timeout the slow and
//! idle ones must have been closed by the server, and the slow bodies answered 408.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use super::http;
use super::server::Server;
use super::{pause, Config, Ctx, Figure};

pub fn run(ctx: &Ctx, cfg: &Config) -> Vec<Figure> {
    let home = ctx.dir("slow").join("home");
    let ht = cfg.header_timeout_s.to_string();
    let bt = cfg.body_timeout_s.to_string();
    let server = Server::start(
        &ctx.bin,
        &home,
        &["--header-timeout-s", &ht, "--body-timeout-s", &bt],
        false,
    );
    let addr = server.addr.clone();
    let n = cfg.slow_connections;
    let mut idle = Vec::new();
    let mut slow = Vec::new();
    for i in 0..n {
        let Ok(s) = TcpStream::connect(&addr) else {
            continue;
        };
        let _ = s.set_nonblocking(true);
        if i.is_multiple_of(2) {
            idle.push(s);
        } else {
            slow.push(s);
        }
    }
    let opened = idle.len() + slow.len();
    // Slow bodies: a complete head, then a byte a second of a long body.
    let mut bodies: Vec<TcpStream> = (0..10)
        .filter_map(|_| TcpStream::connect(&addr).ok())
        .collect();
    for b in &mut bodies {
        let _ = write!(
            b,
            "PUT /api/frames/1/labels HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: 100000\r\n\r\n{{"
        );
        let _ = b.set_nonblocking(true);
    }
    let head = format!("GET /api/status HTTP/1.1\r\nHost: {addr}\r\n");
    let start = Instant::now();
    let mut worst_ms: f64 = 0.0;
    let mut page_fail = 0;
    let mut sent = 0usize;
    let mut i = 0usize;
    // Trickle for the header timeout and a margin, probing the page meanwhile.
    let until = Duration::from_secs(cfg.header_timeout_s + 3);
    let mut body_codes: Vec<Option<u16>> = vec![None; bodies.len()];
    while start.elapsed() < until.max(Duration::from_secs(cfg.body_timeout_s + 3)) {
        let byte = head.as_bytes()[sent % head.len()];
        for s in &mut slow {
            let _ = s.write(&[byte]);
        }
        for b in &mut bodies {
            let _ = b.write(b" ");
        }
        sent += 1;
        for _ in 0..2 {
            let t = Instant::now();
            let path = if i.is_multiple_of(2) {
                "/frames"
            } else {
                "/api/status"
            };
            i += 1;
            match http::get(&addr, path, Duration::from_secs(5)) {
                Ok(r) if r.status == 200 => {}
                _ => page_fail += 1,
            }
            worst_ms = worst_ms.max(t.elapsed().as_secs_f64() * 1e3);
        }
        for (k, b) in bodies.iter_mut().enumerate() {
            if body_codes[k].is_none() {
                let mut buf = [0u8; 512];
                if let Ok(n) = b.read(&mut buf) {
                    if n > 12 {
                        body_codes[k] = String::from_utf8_lossy(&buf[9..12]).parse().ok();
                    }
                }
            }
        }
        pause(Duration::from_millis(1000));
    }
    // Which of the idle and slow connections the server has closed (EOF or reset).
    let closed = |s: &mut TcpStream| {
        let mut buf = [0u8; 256];
        loop {
            match s.read(&mut buf) {
                Ok(0) => return true,
                Ok(_) => continue,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return false,
                Err(_) => return true,
            }
        }
    };
    let closed_idle = idle.iter_mut().map(closed).filter(|c| *c).count();
    let closed_slow = slow.iter_mut().map(closed).filter(|c| *c).count();
    let timed_out_bodies = body_codes.iter().filter(|c| **c == Some(408)).count();
    vec![
        Figure::new(
            "slow",
            format!("page latency, worst of {i} requests beside {opened} idle/slow connections"),
            format!("{worst_ms:.0} ms ({page_fail} failed)"),
            "< 1000 ms, 0 failed",
            worst_ms < 1000.0 && page_fail == 0,
        ),
        Figure::new(
            "slow",
            format!(
                "idle and slowloris connections closed by the server within {} s + 3 s",
                cfg.header_timeout_s
            ),
            format!(
                "{}/{opened} (idle {closed_idle}/{}, slow {closed_slow}/{})",
                closed_idle + closed_slow,
                idle.len(),
                slow.len()
            ),
            "all",
            opened > 0 && closed_idle + closed_slow == opened,
        ),
        Figure::new(
            "slow",
            format!(
                "1 B/s bodies answered 408 (body timeout {} s)",
                cfg.body_timeout_s
            ),
            format!("{timed_out_bodies}/{}", bodies.len()),
            "all",
            timed_out_bodies == bodies.len(),
        ),
    ]
}
