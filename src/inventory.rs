//! What a daemon is and what it would run: `deeptrack version` and `deeptrack check-config`.
//!
//! An operator changing a roadside unit's config, model or map wants to know before the restart
//! whether the daemon will start and what it will do; support wants to know which binary, model
//! and interface a unit runs. Both answers are typed (serde) and printed as JSON, so a fleet script
//! reads them as well as a person. `check-config` goes through the start's own steps (config
//! checks, tokens, TLS files, the site map, the model loaded and checked against the config) and
//! stops at the first that fails, with its reason; it binds nothing.

use std::net::ToSocketAddrs;
use std::path::Path;

use anyhow::{Context, Result};
use serde::Serialize;

use crate::config::Config;

/// The binary: version, target and how it was built (`build.rs` records the compiler and flags).
#[derive(Debug, Serialize)]
pub struct Build {
    pub version: &'static str,
    pub target: &'static str,
    pub profile: &'static str,
    pub rustc: &'static str,
    pub rustflags: &'static str,
    /// CPU features compiled in (`target_feature`); tract also picks kernels at run time.
    pub compiled_features: Vec<&'static str>,
    /// Product-kernel features this CPU has (what tract's run-time dispatch can use).
    pub cpu_features: Vec<&'static str>,
    pub model_interface: &'static str,
}

/// The model file: where, which, and its interface.
#[derive(Debug, Serialize)]
pub struct ModelInfo {
    pub path: String,
    pub sha256: String,
    pub version: String,
    pub interface: crate::model::Interface,
}

/// `deeptrack version`.
#[derive(Debug, Serialize)]
pub struct Version {
    pub build: Build,
    /// The config's model; `None` with the reason when it cannot be read.
    pub model: Option<ModelInfo>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model_error: Option<String>,
}

/// One token's name and roles (never its secret).
#[derive(Debug, Serialize)]
pub struct TokenInfo {
    pub name: String,
    pub roles: Vec<&'static str>,
}

#[derive(Debug, Serialize)]
pub struct Listen {
    pub configured: String,
    /// What the daemon would bind: loopback when it has no token.
    pub bound: String,
    pub tls: bool,
    pub authenticated: bool,
    pub tokens: Vec<TokenInfo>,
}

#[derive(Debug, Serialize)]
pub struct SiteInfo {
    pub map_file: String,
    pub georeferenced: bool,
    /// Name, lanes and reference-line length (m) of each carriageway.
    pub carriageways: Vec<(String, usize, f64)>,
}

#[derive(Debug, Serialize)]
pub struct Serving {
    /// `split` (encoders and head, occupied slots only: the split graphs, or when they are not
    /// shipped the same parts read from the dense graph) or `dense` (tract runs the whole graph).
    pub graphs: &'static str,
    pub batch_buckets: Vec<usize>,
    pub scene_level: bool,
    pub load_s: f64,
    pub clock: crate::config::ClockMode,
    pub tick_period_s: f64,
    pub max_vehicles: usize,
    pub max_batch: usize,
    pub max_body_bytes: usize,
    pub max_connections: usize,
}

/// Where the ticks go over MQTT.
#[derive(Debug, Serialize)]
pub struct MqttInfo {
    pub broker: String,
    pub topics: Vec<String>,
    pub qos: u8,
    pub retain: bool,
    pub queue: usize,
    /// The topics subscribed for ingest and the source each one feeds.
    pub ingest: Vec<crate::config::MqttIngest>,
}

/// `deeptrack check-config`: what the daemon would run with this config.
#[derive(Debug, Serialize)]
pub struct Plan {
    pub ok: bool,
    pub listen: Listen,
    pub model: ModelInfo,
    pub serving: Serving,
    pub site: Option<SiteInfo>,
    pub mqtt: Option<MqttInfo>,
}

pub fn build() -> Build {
    Build {
        version: env!("CARGO_PKG_VERSION"),
        target: env!("DEEPTRACK_TARGET"),
        profile: env!("DEEPTRACK_PROFILE"),
        rustc: env!("DEEPTRACK_RUSTC"),
        rustflags: env!("DEEPTRACK_RUSTFLAGS"),
        compiled_features: compiled_features(),
        cpu_features: cpu_features(),
        model_interface: crate::model::INTERFACE_VERSION,
    }
}

#[allow(clippy::vec_init_then_push)]
fn compiled_features() -> Vec<&'static str> {
    let mut f = Vec::new();
    #[cfg(target_feature = "sse2")]
    f.push("sse2");
    #[cfg(target_feature = "avx2")]
    f.push("avx2");
    #[cfg(target_feature = "fma")]
    f.push("fma");
    #[cfg(target_feature = "avx512f")]
    f.push("avx512f");
    #[cfg(target_feature = "neon")]
    f.push("neon");
    f
}

fn cpu_features() -> Vec<&'static str> {
    #[cfg(target_arch = "x86_64")]
    {
        let known = [
            ("sse2", std::arch::is_x86_feature_detected!("sse2")),
            ("avx2", std::arch::is_x86_feature_detected!("avx2")),
            ("fma", std::arch::is_x86_feature_detected!("fma")),
            ("avx512f", std::arch::is_x86_feature_detected!("avx512f")),
        ];
        known
            .iter()
            .filter(|(_, on)| *on)
            .map(|(n, _)| *n)
            .collect()
    }
    #[cfg(target_arch = "aarch64")]
    {
        let known = [("neon", std::arch::is_aarch64_feature_detected!("neon"))];
        known
            .iter()
            .filter(|(_, on)| *on)
            .map(|(n, _)| *n)
            .collect()
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    Vec::new()
}

/// The model file's identity and interface, from its metadata only (fast).
pub fn model_info(path: &Path) -> Result<ModelInfo> {
    let md =
        crate::model::read_metadata(path).with_context(|| format!("model {}", path.display()))?;
    let interface = crate::model::Interface::from_metadata(&md)
        .with_context(|| format!("model {} does not fit this daemon", path.display()))?;
    Ok(ModelInfo {
        path: path.display().to_string(),
        sha256: crate::model::sha256_file(path)?,
        version: interface.model_version.clone(),
        interface,
    })
}

pub fn version(cfg: &Config) -> Version {
    let (model, model_error) = match model_info(&cfg.model) {
        Ok(m) => (Some(m), None),
        Err(e) => (None, Some(format!("{e:#}"))),
    };
    Version {
        build: build(),
        model,
        model_error,
    }
}

fn listen(cfg: &Config) -> Result<Listen> {
    let auth = crate::http::auth::Auth::new(&cfg.auth)?;
    anyhow::ensure!(
        auth.required || !cfg.auth.require_tokens,
        "{}",
        crate::server::NO_TOKENS
    );
    if !cfg.tls.cert_file.is_empty() {
        crate::http::tls::Tls::load(cfg.tls.cert_file.as_ref(), cfg.tls.key_file.as_ref())?;
    }
    let addr = cfg
        .listen
        .to_socket_addrs()
        .with_context(|| format!("listen address {:?}", cfg.listen))?
        .next()
        .context("listen address resolves to nothing")?;
    let set = crate::http::auth::load(&cfg.auth)?;
    let tokens = set
        .principals()
        .map(|p| TokenInfo {
            name: p.name.to_string(),
            roles: p.roles.names(),
        })
        .collect();
    Ok(Listen {
        configured: cfg.listen.clone(),
        bound: crate::server::effective_addr(addr, auth.required).to_string(),
        tls: !cfg.tls.cert_file.is_empty(),
        authenticated: auth.required,
        tokens,
    })
}

fn site(cfg: &Config) -> Result<Option<SiteInfo>> {
    let Some(site) = crate::site::Site::load(&cfg.site)? else {
        return Ok(None);
    };
    let carriageways = site
        .carriageways
        .iter()
        .map(|c| (c.name.clone(), c.lanes.len(), c.line.length()))
        .collect();
    Ok(Some(SiteInfo {
        map_file: cfg.site.map_file.clone(),
        georeferenced: site.frame.georeferenced(),
        carriageways,
    }))
}

fn mqtt(cfg: &Config, site: Option<&SiteInfo>) -> Option<MqttInfo> {
    let m = &cfg.mqtt;
    if m.host.is_empty() {
        return None;
    }
    let names: Vec<String> = site
        .map(|s| s.carriageways.iter().map(|c| c.0.clone()).collect())
        .unwrap_or_default();
    let topics = crate::mqtt::Topics::new(m, &names);
    Some(MqttInfo {
        broker: format!("{}:{}", m.host, m.port),
        topics: topics.names().map(String::from).collect(),
        qos: m.qos,
        retain: m.retain,
        queue: m.queue,
        ingest: m.ingest.clone(),
    })
}

/// Runs the start's checks in its order (the config itself is checked by the caller's loading).
pub fn check(cfg: &Config) -> Result<Plan> {
    cfg.validate()?;
    let site = site(cfg)?;
    let listen = listen(cfg)?;
    let info = model_info(&cfg.model)?;
    let t = std::time::Instant::now();
    let model = crate::server::load_model_blocking(cfg)?;
    let serving = Serving {
        graphs: if model.is_split() { "split" } else { "dense" },
        batch_buckets: cfg.inference.batch_buckets.clone(),
        scene_level: model.is_scene_level(),
        load_s: t.elapsed().as_secs_f64(),
        clock: cfg.scene.clock,
        tick_period_s: cfg.scene.tick_period_s,
        max_vehicles: cfg.scene.max_vehicles,
        max_batch: cfg.limits.max_batch,
        max_body_bytes: cfg.limits.max_body_bytes,
        max_connections: cfg.server.max_connections,
    };
    let mqtt = mqtt(cfg, site.as_ref());
    Ok(Plan {
        ok: true,
        listen,
        model: info,
        serving,
        site,
        mqtt,
    })
}
