//! Re-stitching after tracker faults: a sample that falls outside its own track's motion gate but
//! inside another track's of the same source (not yet updated at that time) means the tracker
//! swapped ids, and the two tracks change keys; a new id whose first sample falls inside the gate
//! of a track that stopped updating continues that track (a split). See [`super`] for the gates.

use super::{Call, Scene};
use crate::grid;
use crate::tracks::{Sample, Track};

impl Scene {
    /// Whether `s` falls inside the motion gate of `tr` (constant-velocity extrapolation to `s.t`);
    /// returns the normalised distance (<= 1 inside).
    fn gate(&self, tr: &Track, s: &Sample) -> Option<f64> {
        let last = tr.last()?;
        if tr.len() < 2 || !(s.t > last.t) || s.carriageway != last.carriageway {
            return None;
        }
        let gap = s.t - last.t;
        let (vx, vy) = grid::coast_velocity(tr, self.iface.dt_s, self.iface.time_eps_s);
        let (px, py) = (last.x + vx * gap, last.y + vy * gap);
        let t = &self.tracker;
        let g_lon = t.gate_lon_m + t.gate_growth_mps * gap;
        let g_lat = t.gate_lat_m + 0.5 * t.gate_growth_mps * gap;
        let d = ((s.y - py) / g_lon).powi(2) + ((s.x - px) / g_lat).powi(2);
        d.is_finite().then_some(d)
    }

    /// Re-stitches `sample` of vehicle `key` onto the track it belongs to, when another track of the
    /// same source fits it and its own does not (an id swap), or when it is a new id continuing a track
    /// that stopped (a split). Moves the tracks between keys and says which it was.
    pub(super) fn restitch(
        &mut self,
        call: &mut Call,
        key: &str,
        source: &str,
        sample: &Sample,
    ) -> Option<&'static str> {
        let own = self.vehicles.get(key);
        let kind = match own {
            Some(v) => {
                if v.track.len() < 2 || self.gate(&v.track, sample).is_some_and(|d| d <= 1.0) {
                    return None;
                }
                if !v.track.last().is_some_and(|l| sample.t > l.t) {
                    return None;
                }
                "swap"
            }
            None => "split",
        };
        call.stitch_budget -= 1;
        let max_gap = self.tracker.restitch_max_gap_s;
        let mut best: Option<(f64, &String)> = None;
        for (k, v) in &self.vehicles {
            if k == key || v.source != source {
                continue;
            }
            let Some(last) = v.track.last() else { continue };
            // a track already updated at this time belongs to another object; one silent for long
            // is gone
            if !(sample.t > last.t) || sample.t - last.t > max_gap {
                continue;
            }
            if kind == "split" && sample.t - last.t < self.iface.dt_s * 0.5 {
                // a track updated within the last half step is alive: not a split
                continue;
            }
            if let Some(d) = self.gate(&v.track, sample) {
                if d <= 1.0 && best.is_none_or(|b| d < b.0) {
                    best = Some((d, k));
                }
            }
        }
        let other = best?.1.clone();
        if kind == "swap" {
            let mut a = self.vehicles.remove(key).expect("present");
            let b = self.vehicles.get_mut(&other).expect("present");
            std::mem::swap(&mut a, b);
            self.vehicles.insert(key.to_string(), a);
        } else {
            let v = self.vehicles.remove(&other).expect("present");
            self.vehicles.insert(key.to_string(), v);
        }
        Some(kind)
    }
}
