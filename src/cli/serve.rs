//! `needle serve`: the browser labeling page and the robot's JSON API.

use anyhow::{bail, Result};
use clap::Args;

use super::{open_camera_engine, runtime, stop_signal, BadInput, CameraArgs, Home};

#[derive(Args, Debug)]
pub struct ServeArgs {
    #[command(flatten)]
    pub place: super::HomeArgs,
    #[command(flatten)]
    pub gate: super::GateArgs,
    #[command(flatten)]
    pub trainer_args: super::TrainerArgs,
    /// Where to listen. Loopback by default; any other address requires the access token.
    #[arg(long, default_value = needle::web::DEFAULT_ADDR)]
    pub addr: std::net::SocketAddr,
    /// The shared camera (`--camera none`: no camera) and its calibration.
    #[command(flatten)]
    pub camera: CameraArgs,
    /// The access token (16+ characters); without it, off loopback, the home's web-token
    /// file is used (created on first start).
    #[arg(long, env = "NEEDLE_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// The largest upload in MB.
    #[arg(long, default_value_t = 20)]
    pub max_upload_mb: usize,
    /// Further host names the server answers to (the machine's name on the network).
    #[arg(long, value_delimiter = ',')]
    pub allow_host: Vec<String>,
    /// Require the access token on loopback too (the home's web-token file unless --token).
    #[arg(long)]
    pub require_token: bool,
    /// The address browsers use when a proxy in front of needle terminates TLS, e.g.
    /// https://needle.example: writes must come from this origin. Implies the token.
    #[arg(long, value_name = "URL")]
    pub public_url: Option<String>,
    /// A proxy's address whose X-Forwarded-Proto is believed (repeat or comma-separate).
    /// Implies the token.
    #[arg(long, value_delimiter = ',', value_name = "IP")]
    pub trusted_proxy: Vec<std::net::IpAddr>,
    /// Speak TLS with this certificate chain (PEM; needs --tls-key), when needle is
    /// reached without a proxy.
    #[arg(long, value_name = "PEM", requires = "tls_key")]
    pub tls_cert: Option<std::path::PathBuf>,
    /// The private key of --tls-cert (PEM).
    #[arg(long, value_name = "PEM", requires = "tls_cert")]
    pub tls_key: Option<std::path::PathBuf>,
    /// At most this many open connections (more wait).
    #[arg(long, default_value_t = 1024)]
    pub max_connections: usize,
    /// Seconds a client has to send a request's head (and between requests on an idle
    /// connection) before the connection is closed.
    #[arg(long, default_value_t = 10)]
    pub header_timeout_s: u64,
    /// Seconds a request body (upload, JSON, login form) has to arrive, else 408.
    #[arg(long, default_value_t = 30)]
    pub body_timeout_s: u64,
}

pub(super) fn run(home: &Home, a: ServeArgs) -> Result<()> {
    use needle::engine::camera_from_spec;
    use needle::web::{self, ServeOptions};
    if a.max_upload_mb == 0 || a.max_upload_mb > 1024 {
        bail!(BadInput(
            "--max-upload-mb must be between 1 and 1024".into()
        ));
    }
    let rt = runtime()?;
    rt.block_on(async {
        // The camera first: a typo in its spelling is reported before the store opens.
        let source = match a.camera.camera.as_str() {
            "none" => None,
            spec => Some(camera_from_spec(spec).map_err(|e| BadInput(e.to_string()))?),
        };
        let engine = open_camera_engine(home, &a.camera).await?;
        if let Some(source) = source {
            engine.start_camera(source, vec![])?;
        }
        if a.max_connections == 0 || a.header_timeout_s == 0 || a.body_timeout_s == 0 {
            bail!(BadInput(
                "--max-connections, --header-timeout-s and --body-timeout-s must be at least 1"
                    .into()
            ));
        }
        let tls = match (&a.tls_cert, &a.tls_key) {
            (Some(cert), Some(key)) => Some(web::TlsFiles {
                cert: cert.clone(),
                key: key.clone(),
            }),
            _ => None,
        };
        let opts = ServeOptions {
            addr: a.addr,
            token: a.token.clone(),
            require_token: a.require_token,
            public_url: a.public_url.clone(),
            trusted_proxies: a.trusted_proxy.clone(),
            tls,
            max_upload_bytes: a.max_upload_mb * 1024 * 1024,
            max_connections: a.max_connections,
            header_timeout: std::time::Duration::from_secs(a.header_timeout_s),
            body_timeout: std::time::Duration::from_secs(a.body_timeout_s),
            allowed_hosts: a.allow_host.clone(),
            ..ServeOptions::default()
        };
        let server = web::bind(engine.clone(), opts).await.map_err(|e| match e {
            web::WebError::Token(_) | web::WebError::Invalid(_) => {
                anyhow::Error::new(BadInput(e.to_string()))
            }
            e => anyhow::Error::new(e),
        })?;
        println!("needle serves {}", server.url());
        // Never the token itself: stdout ends up in service logs.
        if server.token().is_some() {
            if a.token.is_some() {
                println!("access token: the one given with --token / NEEDLE_TOKEN");
            } else {
                println!(
                    "access token: in {} (readable by you only)",
                    home.dir.join(web::TOKEN_FILE).display()
                );
            }
        }
        use std::io::Write;
        let _ = std::io::stdout().flush();
        server.run(stop_signal()).await?;
        engine.stop_camera();
        engine.store().close().await;
        Ok(())
    })
}
