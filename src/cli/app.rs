//! `needle` alone and `needle app`: the terminal app and the web page in one process.

use std::io::IsTerminal;

use anyhow::Result;
use clap::Args;

use needle::store::Origin;

use super::{open_camera_engine, runtime, stop_signal, BadInput, CameraArgs, Home};

#[derive(Args, Debug)]
pub struct AppArgs {
    #[command(flatten)]
    pub place: super::HomeArgs,
    #[command(flatten)]
    pub gate: super::GateArgs,
    #[command(flatten)]
    pub trainer_args: super::TrainerArgs,
    /// Where the web page listens (loopback by default; elsewhere it needs the token). When
    /// the default port is taken, a free one is used and shown in the status bar.
    #[arg(long, default_value = needle::web::DEFAULT_ADDR)]
    pub addr: std::net::SocketAddr,
    #[command(flatten)]
    pub camera: CameraArgs,
    /// The web page only, even on a terminal.
    #[arg(long)]
    pub no_tui: bool,
    /// How the terminal app draws the frame: auto or halfblocks.
    #[arg(long, default_value = "auto")]
    pub graphics: String,
}

impl AppArgs {
    /// What `needle` with no subcommand runs: the embedded default.
    pub(super) fn embedded_default() -> Self {
        Self {
            place: Default::default(),
            gate: Default::default(),
            trainer_args: Default::default(),
            addr: std::net::SocketAddr::from(([127, 0, 0, 1], 8080)),
            camera: CameraArgs::embedded_default(),
            no_tui: false,
            graphics: "auto".into(),
        }
    }

    /// The terminal app runs when asked and when there is a terminal to run it in.
    pub(super) fn with_tui(&self) -> bool {
        !self.no_tui && std::io::stdout().is_terminal() && std::io::stdin().is_terminal()
    }
}

/// `needle` alone: the terminal app and the web page in one process sharing one engine,
/// on the home's SQLite file, the shared camera and the active (else the bundled) model.
/// Without a terminal (a service, a pipe) it serves the web page only, until Ctrl-C or
/// SIGTERM.
pub(super) fn run(home: &Home, a: AppArgs) -> Result<()> {
    use needle::engine::camera_from_spec;
    use needle::tui::{GraphicsMode, TuiOptions};
    use needle::web::{self, ServeOptions};
    let graphics: GraphicsMode = a.graphics.parse().map_err(BadInput)?;
    let source = camera_from_spec(&a.camera.camera).map_err(|e| BadInput(e.to_string()))?;
    let with_tui = a.with_tui();
    let rt = runtime()?;
    let engine = rt.block_on(open_camera_engine(home, &a.camera))?;
    engine.start_camera(source, vec![])?;
    let bind = |addr| {
        web::bind(
            engine.clone(),
            ServeOptions {
                addr,
                ..ServeOptions::default()
            },
        )
    };
    let server = match rt.block_on(bind(a.addr)) {
        Ok(s) => s,
        // Another app (or a second needle) holds the default port: any free one will do,
        // the status bar says which.
        Err(web::WebError::Bind { source, .. })
            if source.kind() == std::io::ErrorKind::AddrInUse && a.addr.ip().is_loopback() =>
        {
            rt.block_on(bind(std::net::SocketAddr::new(a.addr.ip(), 0)))?
        }
        Err(e @ (web::WebError::Token(_) | web::WebError::Invalid(_))) => {
            return Err(BadInput(e.to_string()).into())
        }
        Err(e) => return Err(e.into()),
    };
    let url = server.url();
    if server.token().is_some() {
        // Never the token itself: logs are read by more people than the home is.
        tracing::info!(
            "the web page needs the access token in {}",
            home.dir.join(web::TOKEN_FILE).display()
        );
    }
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let serving = rt.spawn(server.run(async move {
        let _ = stop_rx.await;
    }));
    let res: Result<()> = if with_tui {
        needle::tui::run(
            engine.clone(),
            rt.handle().clone(),
            TuiOptions {
                web_url: Some(url),
                graphics,
            },
        )
        .map_err(Into::into)
    } else {
        println!("needle serves {url} (no terminal for the terminal app here: the web page only; Ctrl-C stops)");
        use std::io::Write;
        let _ = std::io::stdout().flush();
        rt.block_on(stop_signal());
        Ok(())
    };
    // A training job stops at a checkpoint (resumable) rather than dying with the process.
    if engine.training_run().is_some() {
        let _ = rt.block_on(engine.cancel_training(Origin::Tui));
        let _ = rt.block_on(engine.wait_training());
    }
    let _ = stop_tx.send(());
    if let Ok(Err(e)) = rt.block_on(serving) {
        tracing::warn!("the web page stopped with an error: {e}");
    }
    engine.stop_camera();
    rt.block_on(engine.store().close());
    res
}
