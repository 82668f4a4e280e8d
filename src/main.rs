//! The `deeptrack` command line: `serve` (the default), `replay`, `check-config`, `version` and
//! `healthcheck`.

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
    /// Stream a recording through a running daemon and score its predictions.
    Replay(Box<ReplayCli>),
    /// Check a config, its model, tokens, TLS files and site map as `serve` would, and print (JSON)
    /// what it would run; exit 1 with the reason at the first that fails. Binds nothing.
    CheckConfig(ServeArgs),
    /// Print (JSON) the binary's version, target and build flags, and the config's model
    /// (sha256, version, interface).
    Version(ServeArgs),
    /// Print the OpenAPI 3 document of the routes (as GET /openapi.json serves it).
    Openapi,
    /// Exit 0 when the daemon answers its health check (for Docker's HEALTHCHECK).
    Healthcheck {
        #[arg(long, default_value = "http://127.0.0.1:8080/healthz")]
        url: String,
    },
}

#[derive(clap::Args)]
struct ReplayCli {
    /// Recording: raw NGSIM file (also our SUMO scenes), a per-vehicle metric CSV directory, or
    /// SUMO FCD (`--fcd-output`, XML or CSV) in the frame of the daemon's site map.
    path: PathBuf,
    /// ngsim | ngsim-metric-dir | sumo-fcd | auto
    #[arg(long, default_value = "auto")]
    format: String,
    /// The daemon's base URL.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    url: String,
    /// Real-time multiple (1, 10, ...) or max.
    #[arg(long, default_value = "max")]
    speed: String,
    /// Start of the replayed window, seconds from the recording's start.
    #[arg(long, default_value_t = 0.0)]
    from_s: f64,
    /// Length of the replayed window, seconds (default: to the end).
    #[arg(long)]
    duration_s: Option<f64>,
    /// Also write the figures as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Bearer token with the ingest and read roles (for an authenticated daemon).
    #[arg(long, env = "DEEPTRACK_TOKEN")]
    token: Option<String>,
    /// Message form: json (the ingest schema), sdsm (SAE J3224 JSON) or cpm (ETSI CPM, UPER),
    /// the last two through the site map of --site-config.
    #[arg(long, default_value = "json")]
    send: String,
    /// The daemon's config, for its [site] map (needed by --send sdsm and cpm).
    #[arg(long)]
    site_config: Option<PathBuf>,
    /// Inject tracker faults, e.g. drop=0.1,swap=0.01,jitter_ms=50,delay_ms=300 (keys: drop, burst,
    /// swap, swap_radius_m, jitter_ms, delay_ms, delay_share, noise_m, drift_m, drift_tau_s, seed);
    /// scored against the clean recording.
    #[arg(long)]
    faults: Option<String>,
    /// Reset the daemon's mixture first (weights and calibration start over; needs the clock role).
    #[arg(long)]
    fresh: bool,
    /// Score the alerts against these conflicts (CSV t,ego,foe,min_ttc_s in the recording's times
    /// and ids: `deeptrack_train.sumo_incidents` writes it from SUMO's SSM device).
    #[arg(long)]
    conflicts: Option<PathBuf>,
    /// Score zone alerts against the vehicles that entered the zones of this daemon config (and
    /// hard-braking alerts with its thresholds).
    #[arg(long)]
    zones_config: Option<PathBuf>,
    /// A conflict of --conflicts counts for recall at this time to collision or less.
    #[arg(long, default_value_t = 1.5)]
    max_ttc_s: f64,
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
    } else if a.config == std::path::Path::new("config/default.toml") {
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

/// What `--conflicts` and `--zones-config` give the alerts to be scored against (the braking
/// thresholds of that config, too).
fn alert_truth(a: &ReplayCli) -> Result<Option<deeptrack::replay::alerts::AlertTruth>> {
    use deeptrack::replay::alerts;
    if a.conflicts.is_none() && a.zones_config.is_none() {
        return Ok(None);
    }
    let conflicts = a
        .conflicts
        .as_deref()
        .map(alerts::read_conflicts)
        .transpose()?
        .unwrap_or_default();
    let cfg = a
        .zones_config
        .as_deref()
        .map(Config::from_file)
        .transpose()?;
    alerts::AlertTruth::new(conflicts, cfg.as_ref(), a.max_ttc_s).map(Some)
}

/// The site map of a daemon's config file, for a replay that sends through it.
fn site_of(config: Option<PathBuf>) -> Result<Option<deeptrack::site::Site>> {
    let Some(path) = config else {
        return Ok(None);
    };
    let cfg = Config::from_file(&path)?;
    let site = deeptrack::site::Site::load(&cfg.site)?;
    anyhow::ensure!(site.is_some(), "{}: no [site] map", path.display());
    Ok(site)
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

/// Errors end the process with status 1 and one line (the reason and its causes), not a backtrace:
/// an operator reads it in `docker logs` or the journal.
fn main() {
    if let Err(e) = run(Cli::parse()) {
        eprintln!("deeptrack: {e:#}");
        std::process::exit(1);
    }
}

/// `serve`: runs the daemon until a shutdown signal.
fn serve(rt: &tokio::runtime::Runtime, a: &ServeArgs) -> Result<()> {
    let cfg = load_config(a)?;
    init_logs(cfg.log_format == "json");
    rt.block_on(async move {
        let running =
            deeptrack::server::start(cfg, deeptrack::server::shutdown_signal()).await?;
        // a dead or stuck inference worker ends the process after the grace period, so that
        // the supervisor (Docker's restart policy, systemd) starts a fresh one
        let state = running.state.clone();
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(std::time::Duration::from_secs(1)).await;
                if !state.healthy() {
                    tracing::error!(
                        after_s = state.cfg.server.unhealthy_after_s,
                        "inference worker dead or stuck; exiting so the supervisor restarts the daemon"
                    );
                    std::process::exit(70);
                }
            }
        });
        running.handle.await??;
        Ok(())
    })
}

fn run(cli: Cli) -> Result<()> {
    let rt = tokio::runtime::Runtime::new()?;
    match cli.cmd.unwrap_or(Cmd::Serve(ServeArgs {
        config: "config/default.toml".into(),
        ..Default::default()
    })) {
        Cmd::Serve(a) => serve(&rt, &a),
        Cmd::Replay(a) => {
            init_logs(false);
            let alert_truth = alert_truth(&a)?;
            let args = deeptrack::replay::ReplayArgs {
                path: a.path,
                format: if a.format == "auto" {
                    None
                } else {
                    Some(a.format.parse()?)
                },
                url: a.url,
                speed: deeptrack::replay::parse_speed(&a.speed)?,
                from_s: a.from_s,
                duration_s: a.duration_s,
                progress: true,
                token: a.token,
                faults: a.faults.as_deref().map(str::parse).transpose()?,
                send: deeptrack::replay::standards::Sender::new(&a.send, site_of(a.site_config)?)?,
                fresh: a.fresh,
                alert_truth,
            };
            let report = rt.block_on(deeptrack::replay::run(&args))?;
            print!("{}", deeptrack::replay::table(&report));
            if let Some(p) = a.json {
                std::fs::write(&p, serde_json::to_string_pretty(&report)? + "\n")?;
            }
            Ok(())
        }
        Cmd::CheckConfig(a) => {
            let plan = deeptrack::inventory::check(&load_config(&a)?)?;
            println!("{}", serde_json::to_string_pretty(&plan)?);
            Ok(())
        }
        Cmd::Version(a) => {
            let v = deeptrack::inventory::version(&load_config(&a)?);
            println!("{}", serde_json::to_string_pretty(&v)?);
            Ok(())
        }
        Cmd::Openapi => {
            print!("{}", deeptrack::http::openapi::document());
            Ok(())
        }
        Cmd::Healthcheck { url } => rt.block_on(async move {
            let r = reqwest::Client::builder()
                .timeout(std::time::Duration::from_secs(2))
                .build()?
                .get(&url)
                .send()
                .await?;
            anyhow::ensure!(r.status().is_success(), "{url}: {}", r.status());
            Ok(())
        }),
    }
}
