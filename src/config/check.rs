//! Checks of a configuration: every number finite and in its range, per section, and the rules
//! that tie two sections together. A value out of range stops the daemon at start, with the key.

use anyhow::{bail, Result};

use super::*;

impl Config {
    /// Checks values that would make the daemon misbehave: every number finite and in its range.
    /// Each section checks its own values; what ties two sections together is checked here.
    pub fn validate(&self) -> Result<()> {
        self.scene.check()?;
        self.lanes.check()?;
        self.site.check()?;
        self.limits.check()?;
        self.inference.check()?;
        self.server.check()?;
        self.validate_client_costs()?;
        self.tracker.check()?;
        self.kinematic.check()?;
        self.plausibility.check()?;
        self.quality.check()?;
        self.fallback.check(&self.quality)?;
        self.mixture.check()?;
        self.mqtt.check()?;
        self.alerts.check()?;
        range(
            "auth.reload_interval_s",
            self.auth.reload_interval_s,
            0.1,
            3600.0,
        )?;
        if self.tls.cert_file.is_empty() != self.tls.key_file.is_empty() {
            bail!("tls.cert_file and tls.key_file go together");
        }
        let v = &self.server;
        if v.stream_max_lag_ticks > self.limits.ws_client_queue {
            bail!("server.stream_max_lag_ticks must not exceed limits.ws_client_queue");
        }
        if !(self.tracker.coast_s < self.scene.stale_timeout_s) {
            bail!("tracker.coast_s must be below scene.stale_timeout_s (a coasted track must still be tracked)");
        }
        Ok(())
    }
}

impl MixtureConfig {
    fn check(&self) -> Result<()> {
        range("mixture.eta", self.eta, 0.0, 1.0)?;
        range("mixture.share", self.share, 0.0, 0.5)?;
        range("mixture.prior_points", self.prior_points, 0.0, 1e6)?;
        range("mixture.max_gradient", self.max_gradient, 0.01, 100.0)?;
        range("mixture.calibration_rate", self.calibration_rate, 0.0, 1.0)?;
        range("mixture.min_scale", self.min_scale, 0.01, 1.0)?;
        range("mixture.max_scale", self.max_scale, 1.0, 100.0)?;
        range(
            "mixture.save_interval_s",
            self.save_interval_s,
            1.0,
            86400.0,
        )
    }
}

impl AlertsConfig {
    fn check(&self) -> Result<()> {
        range(
            "alerts.raise_probability",
            self.raise_probability,
            0.01,
            1.0,
        )?;
        range(
            "alerts.clear_probability",
            self.clear_probability,
            0.0,
            self.raise_probability,
        )?;
        count("alerts.clear_ticks", self.clear_ticks as usize, 1, 1000)?;
        count("alerts.max_active", self.max_active, 1, 100_000)?;
        range(
            "alerts.conflict_horizon_s",
            self.conflict_horizon_s,
            0.2,
            5.0,
        )?;
        range(
            "alerts.conflict_range_m",
            self.conflict_range_m,
            1.0,
            1000.0,
        )?;
        count("alerts.max_pairs", self.max_pairs, 1, 1_000_000)?;
        range("alerts.default_length_m", self.default_length_m, 0.5, 40.0)?;
        range("alerts.width_m", self.width_m, 0.5, 5.0)?;
        range(
            "alerts.hard_braking_mps2",
            self.hard_braking_mps2,
            0.5,
            15.0,
        )?;
        range("alerts.braking_horizon_s", self.braking_horizon_s, 1.0, 5.0)?;
        range(
            "alerts.braking_min_speed_mps",
            self.braking_min_speed_mps,
            0.0,
            90.0,
        )?;
        count("alerts.wave_min_vehicles", self.wave_min_vehicles, 2, 1000)?;
        range(
            "alerts.wave_braking_mps2",
            self.wave_braking_mps2,
            0.5,
            15.0,
        )?;
        range("alerts.wrong_way_mps", self.wrong_way_mps, 0.5, 90.0)?;
        range("alerts.zone_horizon_s", self.zone_horizon_s, 0.2, 5.0)?;
        count("alerts.zones", self.zones.len(), 0, 256)?;
        for z in &self.zones {
            if z.name.is_empty() || z.name.len() > 64 || z.kind.is_empty() || z.kind.len() > 32 {
                bail!("alerts.zones: name 1..=64 and kind 1..=32 characters");
            }
            let ok = (3..=256).contains(&z.polygon.len())
                && z.polygon
                    .iter()
                    .flatten()
                    .all(|v| v.is_finite() && v.abs() <= 1e7);
            if !ok {
                bail!("alerts.zones {:?}: 3..=256 finite corners [x, y]", z.name);
            }
        }
        let mut names: Vec<&str> = self.zones.iter().map(|z| z.name.as_str()).collect();
        names.sort_unstable();
        if names.windows(2).any(|w| w[0] == w[1]) {
            bail!("alerts.zones: names must be unique");
        }
        Ok(())
    }
}

impl MqttConfig {
    fn check(&self) -> Result<()> {
        let m = self;
        if m.host.is_empty() {
            if !m.ingest.is_empty() {
                bail!("mqtt.ingest needs mqtt.host (the broker to subscribe at)");
            }
            return Ok(());
        }
        self.check_ingest()?;
        // a topic level may not hold MQTT's wildcards or NUL; the site is one level
        let bad = |v: &str| v.is_empty() || v.len() > 64 || v.contains(['+', '#', '\0']);
        if bad(&m.topic_prefix) || bad(&m.site) || m.site.contains('/') {
            bail!("mqtt.topic_prefix and mqtt.site: 1..=64 characters without + # NUL (site without /)");
        }
        if m.client_id.is_empty() || m.client_id.len() > 64 {
            bail!("mqtt.client_id: 1..=64 characters");
        }
        if m.qos > 2 {
            bail!("mqtt.qos must be 0, 1 or 2");
        }
        if m.port == 0 {
            bail!("mqtt.port must be 1..=65535");
        }
        range("mqtt.keep_alive_s", m.keep_alive_s, 5.0, 3600.0)?;
        count("mqtt.queue", m.queue, 1, 1000)?;
        range("mqtt.reconnect_min_s", m.reconnect_min_s, 0.01, 60.0)?;
        range(
            "mqtt.reconnect_max_s",
            m.reconnect_max_s,
            m.reconnect_min_s,
            600.0,
        )?;
        count(
            "mqtt.max_message_bytes",
            m.max_message_bytes,
            1024,
            256 << 20,
        )?;
        Ok(())
    }
}

impl MqttConfig {
    fn check_ingest(&self) -> Result<()> {
        if self.ingest.len() > 16 {
            bail!("mqtt.ingest: at most 16 topics");
        }
        let mut seen = std::collections::HashSet::new();
        for i in &self.ingest {
            let t = &i.topic;
            if t.is_empty() || t.len() > 256 || t.contains(['+', '#', '\0']) || t.starts_with('$') {
                bail!(
                    "mqtt.ingest topic {t:?}: 1..=256 bytes, an exact topic (no + # NUL, not $...)"
                );
            }
            if !seen.insert(t) {
                bail!("mqtt.ingest topic {t:?} is listed twice");
            }
            if !crate::scene::Source::valid_name(&i.source) {
                bail!(
                    "mqtt.ingest source {:?}: 1..=32 of [A-Za-z0-9_.-]",
                    i.source
                );
            }
        }
        count("mqtt.ingest_queue", self.ingest_queue, 1, 10_000)?;
        count(
            "mqtt.max_ingest_bytes",
            self.max_ingest_bytes,
            1024,
            64 << 20,
        )
    }
}

impl SceneConfig {
    fn check(&self) -> Result<()> {
        let s = self;
        range("scene.tick_period_s", s.tick_period_s, 0.01, 10.0)?;
        range("scene.history_s", s.history_s, 0.01, 600.0)?;
        range("scene.tick_delay_s", s.tick_delay_s, 0.0, 5.0)?;
        range("scene.stale_timeout_s", s.stale_timeout_s, 0.05, 3600.0)?;
        range("scene.quiet_fallback_s", s.quiet_fallback_s, 0.1, 3600.0)?;
        range("scene.max_lead_s", s.max_lead_s, 0.0, 3600.0)?;
        count("scene.max_vehicles", s.max_vehicles, 1, 1_000_000)?;
        count(
            "scene.max_samples_per_vehicle",
            s.max_samples_per_vehicle,
            4,
            100_000,
        )?;
        Ok(())
    }
}

impl LaneConfig {
    fn check(&self) -> Result<()> {
        let e = &self.edges_m;
        if e.len() < 2 || e.len() > 65 || e.iter().any(|x| !x.is_finite()) {
            bail!("lanes.edges_m must hold 2..=65 finite values");
        }
        if e.windows(2).any(|w| !(w[1] > w[0])) {
            bail!("lanes.edges_m must be increasing");
        }
        Ok(())
    }
}

impl Limits {
    fn check(&self) -> Result<()> {
        let l = self;
        for (n, v) in [
            ("limits.x_min_m", l.x_min_m),
            ("limits.x_max_m", l.x_max_m),
            ("limits.y_min_m", l.y_min_m),
            ("limits.y_max_m", l.y_max_m),
        ] {
            range(n, v, -1e7, 1e7)?;
        }
        if !(l.x_max_m > l.x_min_m) || !(l.y_max_m > l.y_min_m) {
            bail!("limits: min must be below max");
        }
        // above 4e9 s an f64 no longer resolves the model's time tolerance (1e-6 s)
        range("limits.t_min_s", l.t_min_s, -4.0e9, 4.0e9)?;
        range("limits.t_max_s", l.t_max_s, -4.0e9, 4.0e9)?;
        if !(l.t_max_s > l.t_min_s) {
            bail!("limits.t_min_s must be below limits.t_max_s");
        }
        range("limits.max_speed_mps", l.max_speed_mps, 1.0, 1000.0)?;
        range("limits.jump_tolerance_m", l.jump_tolerance_m, 0.0, 1000.0)?;
        count("limits.max_id_len", l.max_id_len, 1, 1024)?;
        count("limits.max_batch", l.max_batch, 1, 1_000_000)?;
        count("limits.max_body_bytes", l.max_body_bytes, 1024, 1 << 30)?;
        count("limits.ws_client_queue", l.ws_client_queue, 1, 4096)?;
        count("limits.max_json_depth", l.max_json_depth, 2, 128)?;
        count(
            "limits.max_vehicles_per_source",
            l.max_vehicles_per_source,
            1,
            1_000_000,
        )?;
        range(
            "limits.updates_per_s_per_source",
            l.updates_per_s_per_source,
            1.0,
            1e9,
        )?;
        range(
            "limits.update_burst_per_source",
            l.update_burst_per_source,
            1.0,
            1e9,
        )?;
        Ok(())
    }
}

impl InferenceConfig {
    fn check(&self) -> Result<()> {
        let b = &self.batch_buckets;
        if b.is_empty() || b.iter().any(|&x| x == 0 || x > 4096) {
            bail!("inference.batch_buckets must be 1..=4096");
        }
        Ok(())
    }
}

impl ServerConfig {
    fn check(&self) -> Result<()> {
        let v = self;
        count("server.max_connections", v.max_connections, 16, 1_000_000)?;
        count("server.max_ws_clients", v.max_ws_clients, 1, 100_000)?;
        count(
            "server.stream_max_lag_ticks",
            v.stream_max_lag_ticks,
            1,
            4096,
        )?;
        for (n, x) in [
            ("server.header_read_timeout_s", v.header_read_timeout_s),
            ("server.body_read_timeout_s", v.body_read_timeout_s),
            ("server.tls_handshake_timeout_s", v.tls_handshake_timeout_s),
            ("server.ws_ping_interval_s", v.ws_ping_interval_s),
            ("server.ws_pong_timeout_s", v.ws_pong_timeout_s),
            ("server.ws_send_timeout_s", v.ws_send_timeout_s),
            ("server.shutdown_drain_s", v.shutdown_drain_s),
            ("server.worker_stall_s", v.worker_stall_s),
            ("server.unhealthy_after_s", v.unhealthy_after_s),
        ] {
            range(n, x, 0.05, 86_400.0)?;
        }
        if !(v.ws_pong_timeout_s > v.ws_ping_interval_s) {
            bail!("server.ws_pong_timeout_s must exceed server.ws_ping_interval_s");
        }
        Ok(())
    }
}

impl TrackerConfig {
    fn check(&self) -> Result<()> {
        let t = self;
        range("tracker.coast_s", t.coast_s, 0.0, 10.0)?;
        range("tracker.coast_sigma_mps", t.coast_sigma_mps, 0.0, 100.0)?;
        range(
            "tracker.restitch_max_gap_s",
            t.restitch_max_gap_s,
            0.0,
            60.0,
        )?;
        range("tracker.gate_lon_m", t.gate_lon_m, 0.01, 100.0)?;
        range("tracker.gate_lat_m", t.gate_lat_m, 0.01, 100.0)?;
        range("tracker.gate_growth_mps", t.gate_growth_mps, 0.0, 100.0)?;
        Ok(())
    }
}

impl KinematicConfig {
    fn check(&self) -> Result<()> {
        let k = self;
        range("kinematic.fit_s", k.fit_s, 0.2, 60.0)?;
        range("kinematic.decay_tau_s", k.decay_tau_s, 0.01, 1000.0)?;
        range("kinematic.lateral_tau_s", k.lateral_tau_s, 0.01, 1000.0)?;
        range("kinematic.max_accel_mps2", k.max_accel_mps2, 0.0, 100.0)?;
        range("kinematic.max_decel_mps2", k.max_decel_mps2, 0.0, 100.0)?;
        range("kinematic.sigma_floor_m", k.sigma_floor_m, 0.001, 100.0)?;
        for (n, tab) in [
            ("kinematic.sigma_lon_m", &k.sigma_lon_m),
            ("kinematic.sigma_lat_m", &k.sigma_lat_m),
        ] {
            if tab.is_empty()
                || tab.len() > 60
                || tab.iter().any(|x| !(*x >= 0.001 && *x <= 1000.0))
            {
                bail!("{n} must hold 1..=60 sigmas (m, at 1, 2, ... s) in [0.001, 1000]");
            }
        }
        Ok(())
    }
}

impl PlausibilityConfig {
    fn check(&self) -> Result<()> {
        let p = self;
        range("plausibility.max_speed_mps", p.max_speed_mps, 1.0, 1000.0)?;
        range(
            "plausibility.max_lateral_speed_mps",
            p.max_lateral_speed_mps,
            0.1,
            1000.0,
        )?;
        range("plausibility.max_accel_mps2", p.max_accel_mps2, 0.1, 1000.0)?;
        range("plausibility.max_decel_mps2", p.max_decel_mps2, 0.1, 1000.0)?;
        range("plausibility.min_sigma_m", p.min_sigma_m, 1e-4, 100.0)?;
        range("plausibility.max_abs_rho", p.max_abs_rho, 0.0, 0.999_999)?;
        range(
            "plausibility.reverse_threshold_m",
            p.reverse_threshold_m,
            0.0,
            1000.0,
        )?;
        Ok(())
    }
}

impl QualityConfig {
    fn check(&self) -> Result<()> {
        let q = self;
        range("quality.bucket_s", q.bucket_s, 0.2, 3600.0)?;
        range("quality.window_s", q.window_s, q.bucket_s, 86_400.0)?;
        range("quality.miss_radius_m", q.miss_radius_m, 0.01, 1000.0)?;
        let sb = &q.speed_bands_mps;
        if sb.len() > 8
            || sb.iter().any(|x| !(*x > 0.0 && *x < 1000.0))
            || sb.windows(2).any(|w| !(w[1] > w[0]))
        {
            bail!("quality.speed_bands_mps must hold up to 8 increasing speeds in (0, 1000)");
        }
        Ok(())
    }
}

impl FallbackConfig {
    fn check(&self, q: &QualityConfig) -> Result<()> {
        let f = self;
        range("fallback.window_s", f.window_s, q.bucket_s, q.window_s)?;
        count("fallback.min_samples", f.min_samples, 1, 100_000_000)?;
        if f.horizons_s.is_empty() || f.horizons_s.iter().any(|h| !(1..=5).contains(h)) {
            bail!("fallback.horizons_s must name horizons among 1..=5 s");
        }
        range("fallback.enter_margin", f.enter_margin, 0.0, 10.0)?;
        range("fallback.exit_margin", f.exit_margin, 0.0, 0.99)?;
        range("fallback.min_hold_s", f.min_hold_s, 0.0, 86_400.0)?;
        Ok(())
    }
}

fn range(name: &str, v: f64, lo: f64, hi: f64) -> Result<()> {
    if !(v >= lo && v <= hi) {
        bail!("{name} = {v} must be a finite number in [{lo}, {hi}]");
    }
    Ok(())
}

fn count(name: &str, v: usize, lo: usize, hi: usize) -> Result<()> {
    if !(lo..=hi).contains(&v) {
        bail!("{name} = {v} must be in {lo}..={hi}");
    }
    Ok(())
}

impl Config {
    /// The `[server]` keys that bound what one client may cost (second hardening ring).
    fn validate_client_costs(&self) -> Result<()> {
        let v = &self.server;
        range(
            "server.response_timeout_s",
            v.response_timeout_s,
            1.0,
            3600.0,
        )?;
        if !(v.response_timeout_s > v.body_read_timeout_s) {
            bail!("server.response_timeout_s must exceed server.body_read_timeout_s");
        }
        count("server.h2_max_streams", v.h2_max_streams as usize, 1, 1000)?;
        count("server.ws_per_source", v.ws_per_source, 1, 100_000)?;
        count(
            "server.ws_reserved_ingest",
            v.ws_reserved_ingest,
            0,
            100_000,
        )?;
        range(
            "server.ws_max_control_per_s",
            v.ws_max_control_per_s,
            0.1,
            10_000.0,
        )?;
        count(
            "server.ws_max_write_buffer_bytes",
            v.ws_max_write_buffer_bytes,
            128 * 1024, // two frames of http::ws::FRAME_BYTES
            1 << 30,
        )?;
        count("server.max_stream_formats", v.max_stream_formats, 0, 1024)?;
        range(
            "server.stream_bytes_per_s",
            v.stream_bytes_per_s,
            1024.0,
            1e12,
        )?;
        range(
            "server.stream_bytes_per_s_per_source",
            v.stream_bytes_per_s_per_source,
            1024.0,
            1e12,
        )?;
        if v.socket_send_buffer_bytes != 0 {
            count(
                "server.socket_send_buffer_bytes",
                v.socket_send_buffer_bytes,
                4096,
                1 << 30,
            )?;
        }
        for h in &self.auth.allowed_hosts {
            if h.is_empty() || h.contains(['/', ' ', ':']) {
                bail!("auth.allowed_hosts: {h:?} is not a host name (no scheme, port or path)");
            }
        }
        Ok(())
    }
}

impl SiteConfig {
    fn check(&self) -> Result<()> {
        if !matches!(self.map_frame.as_str(), "wgs84" | "local") {
            bail!("site.map_frame must be \"wgs84\" or \"local\"");
        }
        if self.origin_lat_deg.is_some() != self.origin_lon_deg.is_some() {
            bail!("site.origin_lat_deg and site.origin_lon_deg go together");
        }
        if let Some(lat) = self.origin_lat_deg {
            range("site.origin_lat_deg", lat, -89.0, 89.0)?;
        }
        if let Some(lon) = self.origin_lon_deg {
            range("site.origin_lon_deg", lon, -180.0, 180.0)?;
        }
        let xodr = self.map_file.ends_with(".xodr");
        if xodr && self.carriageways.is_empty() {
            bail!("an OpenDRIVE site map needs site.carriageways: each a name and its roads in the direction of travel");
        }
        if !xodr && !self.carriageways.is_empty() {
            bail!("site.carriageways is for an OpenDRIVE (.xodr) map; a GeoJSON map names its carriageways in its features");
        }
        if xodr && self.map_frame != "local" {
            bail!("an OpenDRIVE map is in metres: site.map_frame must be \"local\" (georeference it with site.origin_lat_deg and site.origin_lon_deg)");
        }
        if self.carriageways.len() > crate::site::map::MAX_CARRIAGEWAYS
            || self
                .carriageways
                .iter()
                .any(|c| c.roads.is_empty() || c.roads.len() > 256)
        {
            bail!(
                "site.carriageways: at most {} carriageways of 1..=256 roads",
                crate::site::map::MAX_CARRIAGEWAYS
            );
        }
        range("site.rotation_deg", self.rotation_deg, -360.0, 360.0)?;
        range("site.max_offset_m", self.max_offset_m, 0.0, 20.0)?;
        range(
            "site.max_heading_deviation_deg",
            self.max_heading_deviation_deg,
            1.0,
            180.0,
        )
    }
}
