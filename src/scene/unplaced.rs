//! Vehicles heard where the site map has no carriageway for them (off the map, or heading against
//! the road): *tracked* — the tick lists each with its reason among the vehicles not predicted —
//! but never predicted, since the model needs a carriageway's straightened frame. An entry is
//! forgotten once its vehicle is matched again, or when it has not been heard for the stale timeout.
//! The table is bounded (`max_vehicles` entries; a full table drops its stalest entry first), and
//! only times within the scene's admission window are noted, so that no client can park entries.

use std::collections::HashMap;

use super::{vehicle_key, Call, Scene, Source};
use crate::grid::Skip;

#[derive(Debug, Default)]
pub struct Unplaced {
    /// Vehicle key -> (latest time heard, why it has no prediction).
    by_key: HashMap<String, (f64, Skip)>,
}

impl Unplaced {
    pub fn len(&self) -> usize {
        self.by_key.len()
    }

    pub fn is_empty(&self) -> bool {
        self.by_key.is_empty()
    }

    fn note(&mut self, key: String, t: f64, why: Skip, cap: usize) {
        if !self.by_key.contains_key(&key) && self.by_key.len() >= cap {
            let stalest = self
                .by_key
                .iter()
                .min_by(|a, b| a.1 .0.total_cmp(&b.1 .0))
                .map(|(k, _)| k.clone());
            if let Some(k) = stalest {
                self.by_key.remove(&k);
            }
        }
        let e = self.by_key.entry(key).or_insert((t, why));
        *e = (e.0.max(t), why);
    }

    pub fn forget(&mut self, key: &str) {
        if !self.by_key.is_empty() {
            self.by_key.remove(key);
        }
    }

    /// Drops entries not heard since `before`; the rest, sorted by key.
    pub fn current(&mut self, before: f64) -> Vec<(String, Skip)> {
        self.by_key.retain(|_, (t, _)| *t >= before);
        let mut out: Vec<(String, Skip)> =
            self.by_key.iter().map(|(k, v)| (k.clone(), v.1)).collect();
        out.sort_unstable_by(|a, b| a.0.cmp(&b.0));
        out
    }
}

impl Scene {
    /// Notes a vehicle of `src` heard at `t` that the site map could not place, and why.
    pub fn note_unplaced(&mut self, call: &Call, src: Source, id: &str, t: f64, why: Skip) {
        if call.window.check(t).is_err() {
            return;
        }
        let cap = self.max_vehicles;
        self.unplaced.note(vehicle_key(src.name, id), t, why, cap);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounded_newest_kept_and_expired() {
        let mut u = Unplaced::default();
        for k in 0..10 {
            u.note(format!("v{k}"), k as f64, Skip::OffMap, 4);
        }
        assert_eq!(u.len(), 4);
        let keys: Vec<String> = u.current(0.0).into_iter().map(|e| e.0).collect();
        assert_eq!(keys, ["v6", "v7", "v8", "v9"]);
        assert_eq!(u.current(8.0).len(), 2, "v6 and v7 not heard since 8 s");
        u.forget("v9");
        assert_eq!(u.current(0.0).len(), 1);
    }
}
