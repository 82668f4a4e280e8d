//! Vehicles heard where the site map has no carriageway for them (off the map, or heading against
//! the road): *tracked* — the tick lists each with its reason among the vehicles not predicted —
//! but never predicted, since the model needs a carriageway's straightened frame. An entry is
//! forgotten once its vehicle is matched again, or when it has not been heard for the stale timeout.
//! The table is bounded (`max_vehicles` entries; a full table drops its stalest entry first), and
//! only times within the scene's admission window are noted, so that no client can park entries.
//!
//! A vehicle whose heading runs against the carriageway it is on keeps that place: heard so for
//! [`WRONG_WAY_S`], it is a wrong-way driver, and the alerts raise it ([`Unplaced::wrong_way`]).

use std::collections::HashMap;

use super::{vehicle_key, Call, Scene, Source};
use crate::grid::Skip;
use crate::site::Matched;

/// Heard against its carriageway this long without a break: driving the wrong way.
pub const WRONG_WAY_S: f64 = 1.0;

#[derive(Debug, Clone, Copy)]
struct Entry {
    /// Latest time heard.
    t: f64,
    why: Skip,
    /// Where, when heading against its carriageway, and since when (s).
    against: Option<(Matched, f64)>,
}

#[derive(Debug, Default)]
pub struct Unplaced {
    by_key: HashMap<String, Entry>,
}

impl Unplaced {
    pub fn len(&self) -> usize {
        self.by_key.len()
    }

    pub fn is_empty(&self) -> bool {
        self.by_key.is_empty()
    }

    fn note(&mut self, key: String, t: f64, why: Skip, against: Option<Matched>, cap: usize) {
        if !self.by_key.contains_key(&key) && self.by_key.len() >= cap {
            let stalest = self
                .by_key
                .iter()
                .min_by(|a, b| a.1.t.total_cmp(&b.1.t))
                .map(|(k, _)| k.clone());
            if let Some(k) = stalest {
                self.by_key.remove(&k);
            }
        }
        let e = self.by_key.entry(key).or_insert(Entry {
            t,
            why,
            against: None,
        });
        let since = e.against.map(|(_, since)| since).filter(|_| t >= e.t);
        e.against = against.map(|m| (m, since.unwrap_or(t)));
        (e.t, e.why) = (e.t.max(t), why);
    }

    pub fn forget(&mut self, key: &str) {
        if !self.by_key.is_empty() {
            self.by_key.remove(key);
        }
    }

    /// Drops entries not heard since `before`; the rest, sorted by key.
    pub fn current(&mut self, before: f64) -> Vec<(String, Skip)> {
        self.by_key.retain(|_, e| e.t >= before);
        let mut out: Vec<(String, Skip)> = self
            .by_key
            .iter()
            .map(|(k, e)| (k.clone(), e.why))
            .collect();
        out.sort_unstable_by(|a, b| a.0.cmp(&b.0));
        out
    }

    /// The wrong-way drivers heard since `before`: against their carriageway for
    /// [`WRONG_WAY_S`] or more, and where they were last, sorted by key.
    pub fn wrong_way(&self, before: f64) -> Vec<(String, Matched)> {
        let mut out: Vec<(String, Matched)> = self
            .by_key
            .iter()
            .filter(|(_, e)| e.t >= before)
            .filter_map(|(k, e)| {
                let (m, since) = e.against?;
                (e.t - since >= WRONG_WAY_S - 1e-9).then(|| (k.clone(), m))
            })
            .collect();
        out.sort_unstable_by(|a, b| a.0.cmp(&b.0));
        out
    }
}

impl Scene {
    /// Notes a vehicle of `src` heard at `t` that the site map could not place, and why.
    /// `against`: where it is on the carriageway its heading runs against.
    pub fn note_unplaced(
        &mut self,
        call: &Call,
        src: Source,
        id: &str,
        t: f64,
        why: Skip,
        against: Option<Matched>,
    ) {
        if call.window.check(t).is_err() {
            return;
        }
        let cap = self.max_vehicles;
        self.unplaced
            .note(vehicle_key(src.name, id), t, why, against, cap);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounded_newest_kept_and_expired() {
        let mut u = Unplaced::default();
        for k in 0..10 {
            u.note(format!("v{k}"), k as f64, Skip::OffMap, None, 4);
        }
        assert_eq!(u.len(), 4);
        let keys: Vec<String> = u.current(0.0).into_iter().map(|e| e.0).collect();
        assert_eq!(keys, ["v6", "v7", "v8", "v9"]);
        assert_eq!(u.current(8.0).len(), 2, "v6 and v7 not heard since 8 s");
        u.forget("v9");
        assert_eq!(u.current(0.0).len(), 1);
    }

    #[test]
    fn heard_against_its_carriageway_for_a_second_is_wrong_way() {
        let mut u = Unplaced::default();
        let at = Matched {
            carriageway: 1,
            s: 100.0,
            d: 5.0,
            lane: 2,
        };
        for k in 0..=10 {
            let t = 5.0 + k as f64 * 0.1;
            u.note("w".into(), t, Skip::ImplausibleHeading, Some(at), 4);
            u.note("x".into(), t, Skip::ImplausibleHeading, None, 4); // across the road
            let ways = u.wrong_way(0.0);
            assert_eq!(ways.len(), usize::from(k == 10), "{k}: {ways:?}");
        }
        assert_eq!(u.wrong_way(0.0)[0], ("w".to_string(), at));
        assert!(u.wrong_way(6.5).is_empty(), "not heard since");
        // one update with a plausible heading in between starts it over
        u.note("w".into(), 6.1, Skip::ImplausibleHeading, None, 4);
        u.note("w".into(), 6.2, Skip::ImplausibleHeading, Some(at), 4);
        assert!(u.wrong_way(0.0).is_empty());
    }
}
