//! `needle serve`: the browser labeling page and the robot's JSON API.

use std::path::Path;

use anyhow::{bail, Result};
use clap::Args;

use super::{open_engine, runtime, stop_signal, BadInput, Home};

#[derive(Args, Debug)]
pub struct ServeArgs {
    /// Where to listen. Loopback by default; any other address requires the access token.
    #[arg(long, default_value = needle::web::DEFAULT_ADDR)]
    pub addr: std::net::SocketAddr,
    /// The shared camera: synth, synth:SEED, folder:DIR, sequence:DIR[@FPS], or none.
    #[arg(long, default_value = "synth")]
    pub camera: String,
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
        let engine = open_engine(home).await?;
        if a.camera != "none" {
            let source = camera_from_spec(&a.camera).map_err(|e| BadInput(e.to_string()))?;
            engine.start_camera(source, vec![])?;
        }
        let opts = ServeOptions {
            addr: a.addr,
            token: a.token.clone(),
            max_upload_bytes: a.max_upload_mb * 1024 * 1024,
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
        if let Some(t) = server.token() {
            if a.token.is_some() {
                println!("access token: the one given with --token / NEEDLE_TOKEN");
            } else {
                println!(
                    "access token: {t} (stored in {})",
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
