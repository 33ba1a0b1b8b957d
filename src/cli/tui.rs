//! `needle tui`: the floor terminal app on the shared camera.

use std::io::IsTerminal;

use anyhow::{bail, Result};
use clap::Args;

use super::{open_camera_engine, runtime, BadInput, CameraArgs, Home};

#[derive(Args, Debug)]
pub struct TuiArgs {
    #[command(flatten)]
    pub place: super::HomeArgs,
    #[command(flatten)]
    pub gate: super::GateArgs,
    #[command(flatten)]
    pub trainer_args: super::TrainerArgs,
    #[command(flatten)]
    pub camera: CameraArgs,
    /// How the live frame is drawn: auto (sixel or kitty where the terminal answers, else
    /// half blocks) or halfblocks.
    #[arg(long, default_value = "auto")]
    pub graphics: String,
}

pub(super) fn run(home: &Home, a: TuiArgs) -> Result<()> {
    use needle::engine::camera_from_spec;
    use needle::tui::{GraphicsMode, TuiOptions};
    let graphics: GraphicsMode = a.graphics.parse().map_err(BadInput)?;
    let source = camera_from_spec(&a.camera.camera).map_err(|e| BadInput(e.to_string()))?;
    if !std::io::stdout().is_terminal() || !std::io::stdin().is_terminal() {
        bail!(BadInput(
            "needle tui needs a terminal (stdin and stdout must be a TTY)".into()
        ));
    }
    let rt = runtime()?;
    let engine = rt.block_on(open_camera_engine(home, &a.camera))?;
    engine.start_camera(source, vec![])?;
    let res = needle::tui::run(
        engine.clone(),
        rt.handle().clone(),
        TuiOptions {
            web_url: None,
            graphics,
        },
    );
    engine.stop_camera();
    rt.block_on(engine.store().close());
    res?;
    Ok(())
}
