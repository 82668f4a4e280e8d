//! The `deeptrack` command line: `serve` (the default) and `replay`.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};
use deeptrack::config::Config;

#[derive(Parser)]
#[command(
    name = "deeptrack",
    version,
    about = "DeepTrack trajectory prediction daemon"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
}

#[derive(Subcommand)]
enum Cmd {
    /// Serve predictions over HTTP/WebSocket (the default).
    Serve(ServeArgs),
}

#[derive(clap::Args, Default)]
struct ServeArgs {
    /// TOML config; keys missing from it take their defaults.
    #[arg(long, env = "DEEPTRACK_CONFIG", default_value = "config/default.toml")]
    config: PathBuf,
    /// ONNX model (overrides the config's `model`).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Listen address (overrides the config's `listen`).
    #[arg(long)]
    listen: Option<String>,
    /// JSON logs (overrides the config's `log_format`).
    #[arg(long)]
    log_json: bool,
}

fn load_config(a: &ServeArgs) -> Result<Config> {
    let mut cfg = if a.config.exists() {
        Config::from_file(&a.config)?
    } else if a.config == PathBuf::from("config/default.toml") {
        Config::default()
    } else {
        anyhow::bail!("config file {} does not exist", a.config.display());
    };
    cfg.apply_env(std::env::vars())?;
    if let Some(m) = &a.model {
        cfg.model = m.clone();
    }
    if let Some(l) = &a.listen {
        cfg.listen = l.clone();
    }
    if a.log_json {
        cfg.log_format = "json".into();
    }
    cfg.validate()?;
    Ok(cfg)
}

fn init_logs(json: bool) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let b = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    if json {
        b.json().init();
    } else {
        b.init();
    }
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    let rt = tokio::runtime::Runtime::new()?;
    match cli.cmd.unwrap_or(Cmd::Serve(ServeArgs {
        config: "config/default.toml".into(),
        ..Default::default()
    })) {
        Cmd::Serve(a) => {
            let cfg = load_config(&a)?;
            init_logs(cfg.log_format == "json");
            rt.block_on(async move {
                let running =
                    deeptrack::server::start(cfg, deeptrack::server::shutdown_signal()).await?;
                running.handle.await??;
                Ok(())
            })
        }
    }
}
