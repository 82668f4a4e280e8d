//! The kinematic fallback: the daemon never serves worse than a straight line for long.
//!
//! Per scope (the whole scene, or each lane band with `fallback.scope = "lane_band"`), over the last
//! `fallback.window_s` of scored predictions: `ratio` = the mean over `fallback.horizons_s` of the
//! network's RMSE divided by the kinematic model's (`fallback.model`: `cv`, `decay`, or `best` = the
//! one with the lower errors). All three predictors are scored on every vehicle whatever is
//! served, so the decision never feeds back on itself.
//! - network served, `n >= min_samples` and `ratio > 1 + enter_margin` -> the kinematic model is
//!   served;
//! - kinematic served, `n >= min_samples` and `ratio < 1 - exit_margin` -> the network again.
//!
//! No decision is taken before the first whole window of scores ([`super::Quality::decide`]).
//! Either switch waits `min_hold_s` after the previous one (hysteresis in time as well as in the
//! margin). Switches are logged and counted (`deeptrack_fallback_switches_total{scope,to}`), the state
//! is a gauge (`deeptrack_fallback_active{scope}`), and every prediction names its model.

use super::{Table, HORIZONS, LANE_BANDS};
use crate::config::{FallbackConfig, FallbackModel, FallbackScope};
use crate::kinematic::Kind;

/// One scope's state (reported as [`crate::api::ScopeState`]).
#[derive(Debug, Clone, PartialEq)]
pub struct State {
    pub scope: &'static str,
    /// What this scope is served: `network`, `cv` or `decay`.
    pub serving: &'static str,
    pub kind: Kind,
    /// Scene time of the latest switch (None: never switched).
    pub since_s: Option<f64>,
    /// The latest decision's figures (NaN until the window has samples).
    pub ratio: f64,
    pub n: u64,
    pub switches: u64,
    pub ticks_fallback: u64,
    pub ticks: u64,
}

impl State {
    /// As `GET /v1/quality` reports it.
    pub fn info(&self) -> crate::api::ScopeState {
        crate::api::ScopeState {
            scope: self.scope.into(),
            serving: self.serving.into(),
            since_s: self.since_s,
            ratio: self
                .ratio
                .is_finite()
                .then(|| (self.ratio * 1e4).round() / 1e4),
            n: self.n,
            switches: self.switches,
            ticks: self.ticks,
            ticks_on_fallback: self.ticks_fallback,
        }
    }
}

/// A switch made by [`Fallback::update`].
#[derive(Debug, Clone, PartialEq)]
pub struct Switch {
    pub scope: &'static str,
    pub from: Kind,
    pub to: Kind,
    pub ratio: f64,
    pub n: u64,
}

pub struct Fallback {
    pub enabled: bool,
    model: FallbackModel,
    scope: FallbackScope,
    pub window_s: f64,
    min_samples: u64,
    horizons: Vec<usize>,
    enter: f64,
    exit: f64,
    hold: f64,
    pub states: Vec<State>,
}

impl Fallback {
    pub fn new(cfg: &FallbackConfig) -> Fallback {
        let scopes: Vec<&'static str> = match cfg.scope {
            FallbackScope::Scene => vec!["scene"],
            FallbackScope::LaneBand => LANE_BANDS.to_vec(),
        };
        Fallback {
            enabled: cfg.enabled,
            model: cfg.model,
            scope: cfg.scope,
            window_s: cfg.window_s,
            min_samples: cfg.min_samples as u64,
            horizons: cfg
                .horizons_s
                .iter()
                .map(|h| h - 1)
                .filter(|&h| h < HORIZONS)
                .collect(),
            enter: cfg.enter_margin,
            exit: cfg.exit_margin,
            hold: cfg.min_hold_s,
            states: scopes
                .into_iter()
                .map(|scope| State {
                    scope,
                    serving: Kind::Network.as_str(),
                    kind: Kind::Network,
                    since_s: None,
                    ratio: f64::NAN,
                    n: 0,
                    switches: 0,
                    ticks_fallback: 0,
                    ticks: 0,
                })
                .collect(),
        }
    }

    /// The scope index of a lane band.
    pub fn scope_of(&self, lane_band: usize) -> usize {
        match self.scope {
            FallbackScope::Scene => 0,
            FallbackScope::LaneBand => lane_band.min(self.states.len() - 1),
        }
    }

    /// What a vehicle in `lane_band` is served.
    pub fn serving(&self, lane_band: usize) -> Kind {
        self.states[self.scope_of(lane_band)].kind
    }

    /// Counts one tick per scope (for the share of ticks on the fallback).
    pub fn count_tick(&mut self) {
        for s in &mut self.states {
            s.ticks += 1;
            if s.kind != Kind::Network {
                s.ticks_fallback += 1;
            }
        }
    }

    /// Re-decides every scope from the windowed figures at scene time `now`.
    pub fn update(&mut self, table: &Table, now: f64) -> Vec<Switch> {
        if !self.enabled {
            return Vec::new();
        }
        (0..self.states.len())
            .filter_map(|i| self.decide(i, table, now))
            .collect()
    }

    /// One scope's decision; Some when it switched to or from the network.
    fn decide(&mut self, i: usize, table: &Table, now: f64) -> Option<Switch> {
        let lanes: Vec<usize> = match self.scope {
            FallbackScope::Scene => (0..LANE_BANDS.len()).collect(),
            FallbackScope::LaneBand => vec![i],
        };
        let sums = |k: Kind| table.sum(k as usize, &lanes);
        let (net, cv, dc) = (sums(Kind::Network), sums(Kind::Cv), sums(Kind::Decay));
        let n = net[self.horizons[0]].n;
        let kin = match self.model {
            FallbackModel::Cv => Kind::Cv,
            FallbackModel::Decay => Kind::Decay,
            FallbackModel::Best if mean_ratio(&self.horizons, &dc, &cv) < 1.0 => Kind::Decay,
            FallbackModel::Best => Kind::Cv,
        };
        let ratio = mean_ratio(
            &self.horizons,
            &net,
            if kin == Kind::Cv { &cv } else { &dc },
        );
        let (hold, enter, exit, min_samples) = (self.hold, self.enter, self.exit, self.min_samples);
        let st = &mut self.states[i];
        st.n = n;
        if n == 0 {
            return None;
        }
        st.ratio = ratio;
        let held = st.since_s.is_none_or(|s| now - s >= hold);
        let ready = n >= min_samples && held;
        let from = st.kind;
        let to = match from {
            Kind::Network if ready && ratio > 1.0 + enter => kin,
            Kind::Network => Kind::Network,
            _ if ready && ratio < 1.0 - exit => Kind::Network,
            _ => kin,
        };
        if to == from {
            return None;
        }
        st.kind = to;
        st.serving = to.as_str();
        // a change between the two kinematic models is not a switch away from the network
        if from != Kind::Network && to != Kind::Network {
            return None;
        }
        st.since_s = Some(now);
        st.switches += 1;
        Some(Switch {
            scope: st.scope,
            from,
            to,
            ratio,
            n,
        })
    }
}

/// The mean over `horizons` of `a`'s RMSE relative to `b`'s: each horizon counts alike, so a
/// network much worse at 1 s is not hidden by the large squared errors at 5 s.
fn mean_ratio(horizons: &[usize], a: &[super::Acc; HORIZONS], b: &[super::Acc; HORIZONS]) -> f64 {
    let r: f64 = horizons
        .iter()
        .map(|&h| {
            let (x, y) = (a[h].rmse(), b[h].rmse());
            if y > 0.0 {
                x / y
            } else if x > 0.0 {
                f64::INFINITY
            } else {
                1.0
            }
        })
        .sum();
    r / horizons.len() as f64
}

#[cfg(test)]
mod tests {
    use super::super::{Acc, Table, MODELS};
    use super::*;

    fn table(net: f64, cv: f64, dc: f64, n: u64) -> Table {
        let mut t = Table::new(1);
        for (m, e) in [(0, net), (1, cv), (2, dc)] {
            for h in 0..HORIZONS {
                let i = (t.n_speed * MODELS + m) * HORIZONS + h; // middle lane band, speed band 0
                t.cells[i] = Acc {
                    n,
                    se: e * e * n as f64 * (h + 1) as f64,
                    ..Default::default()
                };
            }
        }
        t
    }

    #[test]
    fn switches_with_margin_hold_and_back() {
        let cfg = FallbackConfig {
            model: FallbackModel::Best,
            ..Default::default()
        };
        let mut f = Fallback::new(&cfg);
        // too few samples: no decision
        assert!(f.update(&table(2.0, 1.0, 1.5, 10), 0.0).is_empty());
        // 4 % worse: inside the margin
        assert!(f.update(&table(1.02, 1.0, 1.5, 1000), 1.0).is_empty());
        let s = f.update(&table(2.0, 1.0, 1.5, 1000), 2.0);
        assert_eq!(s.len(), 1);
        assert_eq!((s[0].from, s[0].to), (Kind::Network, Kind::Cv));
        assert_eq!(f.serving(1), Kind::Cv);
        // better again, but within the hold time
        assert!(f.update(&table(0.5, 1.0, 1.5, 1000), 5.0).is_empty());
        // decay becomes the better kinematic model: served without a switch
        assert!(f.update(&table(2.0, 1.0, 0.9, 1000), 6.0).is_empty());
        assert_eq!(f.serving(0), Kind::Decay);
        let s = f.update(&table(0.5, 1.0, 0.9, 1000), 13.0);
        assert_eq!((s[0].from, s[0].to), (Kind::Decay, Kind::Network));
        assert_eq!(f.states[0].switches, 2);
    }

    /// The network 60 % worse at 1 s and 2 % worse at 5 s (round 1's model on real whole scenes):
    /// the squared errors at 5 s would hide it; the mean of per-horizon ratios does not.
    #[test]
    fn a_short_horizon_failure_is_not_hidden_by_the_long_ones() {
        let mut f = Fallback::new(&FallbackConfig::default());
        let mut t = table(1.0, 1.0, 1.0, 5000);
        let net = [1.04, 2.00, 3.16, 4.63, 6.27];
        let cv = [0.65, 1.64, 2.89, 4.40, 6.16];
        for h in 0..HORIZONS {
            for (m, e) in [(0, net[h]), (1, cv[h])] {
                let i = (t.n_speed * MODELS + m) * HORIZONS + h;
                t.cells[i].se = e * e * 5000.0;
            }
        }
        let s = f.update(&t, 100.0);
        assert_eq!(s.len(), 1, "ratio {}", f.states[0].ratio);
        assert_eq!(s[0].to, Kind::Cv);
        assert!(
            (f.states[0].ratio - 1.196).abs() < 0.01,
            "{}",
            f.states[0].ratio
        );
    }

    #[test]
    fn disabled_never_switches() {
        let cfg = FallbackConfig {
            enabled: false,
            ..Default::default()
        };
        let mut f = Fallback::new(&cfg);
        assert!(f.update(&table(9.0, 1.0, 1.0, 10_000), 100.0).is_empty());
        assert_eq!(f.serving(0), Kind::Network);
    }
}
