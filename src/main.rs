//! The `needle` binary: parse, set up logging, run the subcommand, map errors to one line
//! and an exit code. Nothing else lives here.

mod cli;

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    // A bug must not greet an operator with a backtrace: one line, then exit 101.
    std::panic::set_hook(Box::new(|info| {
        let msg = info
            .payload()
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| info.payload().downcast_ref::<String>().cloned())
            .unwrap_or_default();
        let at = info
            .location()
            .map(|l| format!(" at {}:{}", l.file(), l.line()))
            .unwrap_or_default();
        eprintln!("needle: internal error: {msg}{at} (please report this)");
    }));
    let cli = cli::Cli::parse();
    let filter = if cli.verbose {
        "needle=debug,info"
    } else {
        "needle=info,warn"
    };
    let env_filter = || {
        tracing_subscriber::EnvFilter::try_from_default_env()
            .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(filter))
    };
    // A command that owns the terminal logs to a file, so that no line tears its screen.
    let log_file = cli::log_file(&cli).and_then(|p| {
        std::fs::create_dir_all(p.parent()?).ok()?;
        use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
        // Private like every file of the home (the log names frames, classes and errors);
        // a log an older version left 0644 is made private too.
        let f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .mode(0o600)
            .open(p)
            .ok()?;
        let _ = f.set_permissions(std::fs::Permissions::from_mode(0o600));
        Some(f)
    });
    let _ = match log_file {
        Some(f) => tracing_subscriber::fmt()
            .with_env_filter(env_filter())
            .with_ansi(false)
            .with_writer(std::sync::Mutex::new(f))
            .try_init(),
        None => tracing_subscriber::fmt()
            .with_env_filter(env_filter())
            .with_writer(std::io::stderr)
            .try_init(),
    };
    match cli::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let code = if e.downcast_ref::<cli::BadInput>().is_some() {
                2
            } else if e.downcast_ref::<cli::Interrupted>().is_some() {
                130
            } else {
                1
            };
            eprintln!("needle: {e:#}");
            ExitCode::from(code)
        }
    }
}
