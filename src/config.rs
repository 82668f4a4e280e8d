//! Daemon configuration: TOML file, then `DEEPTRACK_*` environment variables, then CLI flags.
//!
//! Every key is documented in `config/default.toml`. Environment variables use the key path in upper
//! case with `_` between levels, e.g. `DEEPTRACK_SCENE_TICK_DELAY_S=0.5` or `DEEPTRACK_LISTEN=...`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub listen: String,
    pub model: PathBuf,
    pub log_format: String,
    pub scene: SceneConfig,
    pub lanes: LaneConfig,
    pub limits: Limits,
    pub inference: InferenceConfig,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SceneConfig {
    pub tick_period_s: f64,
    pub history_s: f64,
    pub tick_delay_s: f64,
    pub stale_timeout_s: f64,
    pub max_vehicles: usize,
    pub max_samples_per_vehicle: usize,
    pub quiet_fallback_s: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LaneConfig {
    pub edges_m: Vec<f64>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Limits {
    pub x_min_m: f64,
    pub x_max_m: f64,
    pub y_min_m: f64,
    pub y_max_m: f64,
    pub max_id_len: usize,
    pub max_batch: usize,
    pub max_body_bytes: usize,
    pub ws_client_queue: usize,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct InferenceConfig {
    pub batch_buckets: Vec<usize>,
    pub occupied_slots_only: bool,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            listen: "0.0.0.0:8080".into(),
            model: PathBuf::from("models/deeptrack.onnx"),
            log_format: "text".into(),
            scene: SceneConfig::default(),
            lanes: LaneConfig::default(),
            limits: Limits::default(),
            inference: InferenceConfig::default(),
        }
    }
}

impl Default for SceneConfig {
    fn default() -> Self {
        SceneConfig {
            tick_period_s: 0.2,
            history_s: 3.0,
            tick_delay_s: 0.1,
            stale_timeout_s: 2.0,
            max_vehicles: 1000,
            max_samples_per_vehicle: 128,
            quiet_fallback_s: 1.0,
        }
    }
}

impl Default for LaneConfig {
    fn default() -> Self {
        LaneConfig {
            edges_m: (0..=6).map(|k| k as f64 * 3.66).collect(),
        }
    }
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            x_min_m: -10.0,
            x_max_m: 60.0,
            y_min_m: -1000.0,
            y_max_m: 10000.0,
            max_id_len: 64,
            max_batch: 5000,
            max_body_bytes: 2 * 1024 * 1024,
            ws_client_queue: 16,
        }
    }
}

impl Default for InferenceConfig {
    fn default() -> Self {
        InferenceConfig {
            batch_buckets: vec![1, 8, 32, 64],
            occupied_slots_only: true,
        }
    }
}

impl Config {
    /// Reads a TOML file (missing keys take their defaults).
    pub fn from_file(path: &Path) -> Result<Config> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading config {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("parsing config {}", path.display()))
    }

    /// Applies `DEEPTRACK_*` overrides from an environment (a list of (key, value) pairs).
    pub fn apply_env<I: IntoIterator<Item = (String, String)>>(&mut self, vars: I) -> Result<()> {
        // Round-trip through a TOML value so that every key is overridable without a list here.
        let mut value = toml::Value::try_from(&*self)?;
        for (k, v) in vars {
            let Some(rest) = k.strip_prefix("DEEPTRACK_") else {
                continue;
            };
            let path = rest.to_ascii_lowercase();
            if matches!(path.as_str(), "config") {
                continue; // the config file path itself, handled by the CLI
            }
            set_path(&mut value, &path, &v).with_context(|| format!("environment variable {k}"))?;
        }
        *self = value.try_into().context("environment overrides")?;
        Ok(())
    }

    /// Checks values that would make the daemon misbehave.
    pub fn validate(&self) -> Result<()> {
        let s = &self.scene;
        if !(s.tick_period_s > 0.0) || !(s.history_s > 0.0) || !(s.stale_timeout_s > 0.0) {
            bail!("scene: tick_period_s, history_s and stale_timeout_s must be > 0");
        }
        if !(s.tick_delay_s >= 0.0) || s.tick_delay_s > 5.0 {
            bail!("scene.tick_delay_s must be in [0, 5]");
        }
        if s.max_vehicles == 0 || s.max_samples_per_vehicle < 4 {
            bail!("scene: max_vehicles >= 1 and max_samples_per_vehicle >= 4 required");
        }
        let e = &self.lanes.edges_m;
        if e.len() < 2 || e.windows(2).any(|w| !(w[1] > w[0])) {
            bail!("lanes.edges_m must hold at least 2 increasing values");
        }
        let l = &self.limits;
        if !(l.x_max_m > l.x_min_m) || !(l.y_max_m > l.y_min_m) {
            bail!("limits: min must be below max");
        }
        if l.max_batch == 0 || l.max_body_bytes < 1024 || l.ws_client_queue == 0 {
            bail!("limits: max_batch, ws_client_queue >= 1 and max_body_bytes >= 1024 required");
        }
        let b = &self.inference.batch_buckets;
        if b.is_empty() || b.iter().any(|&x| x == 0 || x > 4096) {
            bail!("inference.batch_buckets must be 1..=4096");
        }
        Ok(())
    }
}

/// Sets `a_b_c` (underscore-separated, matched greedily against existing keys) to a parsed value.
fn set_path(root: &mut toml::Value, path: &str, raw: &str) -> Result<()> {
    let table = root.as_table_mut().context("config is not a table")?;
    // a nested key: the first segment names a table if one exists by that name
    if let Some((head, tail)) = path.split_once('_') {
        if let Some(sub) = table.get_mut(head) {
            if sub.is_table() {
                return set_path(sub, tail, raw);
            }
        }
    }
    let Some(old) = table.get(path) else {
        bail!("unknown config key {path:?}")
    };
    let new = match old {
        toml::Value::String(_) => toml::Value::String(raw.to_string()),
        toml::Value::Integer(_) => toml::Value::Integer(raw.trim().parse().context("integer")?),
        toml::Value::Float(_) => toml::Value::Float(raw.trim().parse().context("number")?),
        toml::Value::Boolean(_) => toml::Value::Boolean(raw.trim().parse().context("bool")?),
        toml::Value::Array(_) => {
            toml::from_str::<toml::Table>(&format!("v = {raw}")).context("array")?["v"].clone()
        }
        _ => bail!("key {path:?} cannot be set from the environment"),
    };
    table.insert(path.to_string(), new);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_default_file_equals_builtin_defaults() {
        let f = Config::from_file(Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/config/default.toml"
        )))
        .unwrap();
        assert_eq!(f, Config::default());
        f.validate().unwrap();
    }

    #[test]
    fn env_overrides_nested_and_top_level_keys() {
        let mut c = Config::default();
        c.apply_env(vec![
            ("DEEPTRACK_LISTEN".into(), "127.0.0.1:9".into()),
            ("DEEPTRACK_SCENE_TICK_DELAY_S".into(), "0.5".into()),
            ("DEEPTRACK_SCENE_MAX_VEHICLES".into(), "7".into()),
            ("DEEPTRACK_INFERENCE_BATCH_BUCKETS".into(), "[1, 16]".into()),
            ("OTHER".into(), "x".into()),
        ])
        .unwrap();
        assert_eq!(c.listen, "127.0.0.1:9");
        assert_eq!(c.scene.tick_delay_s, 0.5);
        assert_eq!(c.scene.max_vehicles, 7);
        assert_eq!(c.inference.batch_buckets, vec![1, 16]);
    }

    #[test]
    fn env_rejects_unknown_keys_and_bad_values() {
        let mut c = Config::default();
        assert!(c
            .apply_env(vec![("DEEPTRACK_NOPE".into(), "1".into())])
            .is_err());
        assert!(c
            .apply_env(vec![("DEEPTRACK_SCENE_MAX_VEHICLES".into(), "many".into())])
            .is_err());
    }

    #[test]
    fn validate_catches_bad_geometry() {
        let mut c = Config::default();
        c.lanes.edges_m = vec![0.0, 3.0, 2.0];
        assert!(c.validate().is_err());
        let mut c = Config::default();
        c.scene.tick_period_s = 0.0;
        assert!(c.validate().is_err());
    }

    #[test]
    fn unknown_toml_keys_are_errors() {
        assert!(toml::from_str::<Config>("lisen = \"x\"").is_err());
    }
}
