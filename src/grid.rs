//! The 13x3 neighbour grid and the model inputs of one tick — the training convention, exactly.
//!
//! For tick `g` (time `T = g * dt`), a vehicle *takes part* when its track covers every grid time from
//! `T - history` to `T`. Each taking part vehicle is an ego; its neighbours are the other taking part
//! vehicles in its lane or the lanes left/right of it with `|dy| < half_range`, put in slot
//! `(lane_n - lane_e + 1) * cells + floor((dy + half_range) / cell + 0.5)`; the ego's own cell is never
//! filled; two vehicles in one cell: the one nearest the cell centre wins (ties: smaller dy, then the
//! smaller id). Everything is relative to the ego's interpolated position at `T`.
//! `training/deeptrack_train/data.py` is the other implementation; `tests/parity.rs` holds them equal.

use crate::kinematic;
use crate::model::{Interface, ModelInput};
use crate::spare::Buffers;
use crate::tracks::Track;

/// A vehicle's resampled state at one tick.
#[derive(Debug, Clone)]
pub struct Resampled<'a> {
    pub id: &'a str,
    pub lane: i32,
    /// Its carriageway: neighbours are on the same one only (each is its own scene).
    pub carriageway: u16,
    /// Positions at `T - (hist_len-1) dt ..= T`, absolute (x, y).
    pub hist: Vec<(f64, f64)>,
    /// Seconds from the track's latest sample to `T` when the track is coasted through a dropout
    /// (its history extrapolated at constant velocity past that sample); 0 when observed at `T`.
    pub coasted_s: f64,
}

impl Resampled<'_> {
    pub fn origin(&self) -> (f64, f64) {
        *self.hist.last().expect("history is never empty")
    }
}

/// Why a tracked vehicle has no prediction at a tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Skip {
    /// Its track does not reach the tick time (no sample at or after it yet, or it left).
    NotAtTick,
    /// Tracked for less than the model's history.
    InsufficientHistory,
    /// Off every carriageway of the site map ([`crate::site`]).
    OffMap,
    /// Heading against every carriageway it is on.
    ImplausibleHeading,
}

impl Skip {
    pub fn as_str(&self) -> &'static str {
        match self {
            Skip::NotAtTick => "no sample around the tick time",
            Skip::InsufficientHistory => "less than the model's history (3 s) tracked",
            Skip::OffMap => "off every carriageway of the site map",
            Skip::ImplausibleHeading => "heading against the direction of its carriageway",
        }
    }
}

/// Resamples one track for tick `g`, or says why it does not take part.
///
/// A track whose latest sample is at most `coast_s` before the tick (a tracker dropout) is
/// *coasted*: grid times after that sample are extrapolated at the velocity of its last 0.2-0.5 s of
/// samples, and `coasted_s` says by how much. Coasted vehicles are predicted (flagged, with inflated
/// uncertainty) but are nobody's neighbour: training never saw extrapolated neighbours, and the
/// model is trained with missed neighbours (`data.NoiseModel.p_miss`).
pub fn resample<'a>(
    id: &'a str,
    tr: &Track,
    g: i64,
    iface: &Interface,
    coast_s: f64,
) -> Result<Resampled<'a>, Skip> {
    let (ga, gb) = tr
        .grid_span(iface.dt_s, iface.time_eps_s)
        .ok_or(Skip::NotAtTick)?;
    let t = g as f64 * iface.dt_s;
    let last = tr.last().ok_or(Skip::NotAtTick)?;
    let coasted_s = if g > gb { t - last.t } else { 0.0 };
    if g < ga || (g > gb && !(coasted_s <= coast_s + iface.time_eps_s)) {
        return Err(Skip::NotAtTick);
    }
    let h = iface.hist_len as i64;
    if g - (h - 1) < ga {
        return Err(Skip::InsufficientHistory);
    }
    let vel = if coasted_s > 0.0 {
        coast_velocity(tr, iface.dt_s, iface.time_eps_s)
    } else {
        (0.0, 0.0)
    };
    let times = (g - (h - 1)..=g).map(|k| k as f64 * iface.dt_s);
    let hist = times
        .clone()
        .zip(tr.positions_at(times, iface.time_eps_s))
        .map(|(tk, p)| {
            if tk > last.t + iface.time_eps_s {
                let w = tk - last.t;
                (last.x + vel.0 * w, last.y + vel.1 * w)
            } else {
                p.expect("covered")
            }
        })
        .collect();
    let lane = tr.lane_at(t, iface.time_eps_s).expect("non-empty");
    Ok(Resampled {
        id,
        lane,
        carriageway: last.carriageway,
        hist,
        coasted_s,
    })
}

/// Velocity of a track's end: its displacement over the last model step `dt` (or over the whole
/// track when it is shorter), read from the interpolated track. The same finite difference
/// [`kinematic::velocity`] takes over the resampled history, so a coasted vehicle goes on at the
/// speed its next prediction would have read; between sparse samples it is their segment's slope.
pub fn coast_velocity(tr: &Track, dt: f64, eps: f64) -> (f64, f64) {
    let (Some(first), Some(last)) = (tr.first(), tr.last()) else {
        return (0.0, 0.0);
    };
    let span = (last.t - first.t).min(dt);
    if !(span > 1e-6) {
        return (0.0, 0.0);
    }
    match tr.position_at(last.t - span, eps) {
        Some(from) => kinematic::finite_velocity(from, (last.x, last.y), span),
        None => (0.0, 0.0),
    }
}

/// Slot of a neighbour relative to an ego, or None when outside the grid or in the ego's cell.
pub fn slot_of(dy: f64, dlane: i32, iface: &Interface) -> Option<(usize, f64)> {
    if dlane.abs() > 1 || !(dy.abs() < iface.half_range_m) {
        return None;
    }
    let cell = ((dy + iface.half_range_m) / iface.cell_m + 0.5).floor() as i64;
    let slot = (dlane as i64 + 1) * iface.grid_cells as i64 + cell;
    if slot as usize == iface.ego_slot() {
        return None;
    }
    let centre = cell as f64 * iface.cell_m - iface.half_range_m;
    Some((slot as usize, (dy - centre).abs()))
}

/// Model inputs for every vehicle of `parts` (all vehicles taking part in the tick).
/// `spare`: the inputs of the tick before, filled again (else new ones).
pub fn build_inputs(
    parts: &[Resampled<'_>],
    iface: &Interface,
    spare: &mut Buffers<ModelInput>,
) -> Vec<ModelInput> {
    // sort indices by carriageway, then longitudinal position, so that each ego scans only the
    // vehicles of its own carriageway within +-half_range
    let key = |p: &Resampled| (p.carriageway, p.origin().1);
    let mut by_y: Vec<usize> = (0..parts.len()).collect();
    by_y.sort_by(|&a, &b| {
        let (ka, kb) = (key(&parts[a]), key(&parts[b]));
        ka.0.cmp(&kb.0).then(ka.1.total_cmp(&kb.1))
    });
    let sorted: Vec<(u16, f64)> = by_y.iter().map(|&i| key(&parts[i])).collect();
    // best candidate per slot: (distance to centre, dy, id, index); one buffer for every ego
    let mut best: Vec<Option<(f64, f64, &str, usize)>> = vec![None; iface.n_slots()];
    parts
        .iter()
        .map(|ego| {
            let (ox, oy) = ego.origin();
            let cw = ego.carriageway;
            let mut inp = match spare.pop() {
                Some(mut used) => {
                    used.reset(iface);
                    used
                }
                None => ModelInput::empty(iface),
            };
            best.fill(None);
            let (lo_y, hi_y) = (oy - iface.half_range_m, oy + iface.half_range_m);
            let lo = sorted.partition_point(|&(c, y)| c < cw || (c == cw && y <= lo_y));
            let hi = sorted.partition_point(|&(c, y)| c < cw || (c == cw && y < hi_y));
            for &j in &by_y[lo..hi] {
                let n = &parts[j];
                if std::ptr::eq(n, ego) || n.coasted_s > 0.0 {
                    continue;
                }
                let dy = n.origin().1 - oy;
                let Some((slot, dist)) = slot_of(dy, n.lane - ego.lane, iface) else {
                    continue;
                };
                let cand = (dist, dy, n.id, j);
                let better = match &best[slot] {
                    None => true,
                    Some(b) => (cand.0, cand.1, cand.2) < (b.0, b.1, b.2),
                };
                if better {
                    best[slot] = Some(cand);
                }
            }
            for (k, p) in ego.hist.iter().enumerate() {
                inp.ego[k] = [(p.0 - ox) as f32, (p.1 - oy) as f32];
            }
            for (slot, b) in best.iter().enumerate() {
                let Some((_, _, _, j)) = b else { continue };
                inp.mask[slot] = 1.0;
                inp.nbr_src[slot] = Some(*j as u32);
                inp.nbr[slot].extend(
                    (parts[*j].hist.iter()).map(|p| [(p.0 - ox) as f32, (p.1 - oy) as f32]),
                );
            }
            inp
        })
        .collect()
}

#[cfg(test)]
pub(crate) mod tests_support {
    use crate::model::Interface;

    pub(crate) fn iface() -> Interface {
        Interface {
            dt_s: 0.2,
            hist_len: 16,
            fut_len: 25,
            grid_lanes: 3,
            grid_cells: 13,
            cell_m: 4.572,
            half_range_m: 27.432,
            time_eps_s: 1e-6,
            model_version: "test".into(),
            training_data_sha256: String::new(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::tests_support::iface;
    use super::*;
    use crate::tracks::Sample;

    fn track(y0: f64, v: f64, lane: i32, t0: f64, t1: f64) -> Track {
        let mut tr = Track::new(256);
        let mut k = 0;
        loop {
            let t = t0 + k as f64 * 0.1;
            if t > t1 + 1e-9 {
                break;
            }
            tr.push(
                Sample {
                    t,
                    x: lane as f64 * 3.66 - 1.83,
                    y: y0 + v * (t - t0),
                    lane,
                    carriageway: 0,
                },
                100.0,
            )
            .unwrap();
            k += 1;
        }
        tr
    }

    #[test]
    fn slots_follow_the_convention() {
        let i = iface();
        assert_eq!(slot_of(0.0, 0, &i), None, "own cell");
        assert_eq!(slot_of(0.0, -1, &i).unwrap().0, 6);
        assert_eq!(slot_of(0.0, 1, &i).unwrap().0, 32);
        assert_eq!(slot_of(4.572, 0, &i).unwrap().0, 20);
        assert_eq!(slot_of(-4.572, 0, &i).unwrap().0, 18);
        // +-90 ft exactly is outside (|dy| < 90 ft)
        assert_eq!(slot_of(27.432, 0, &i), None);
        assert_eq!(slot_of(-27.432, 0, &i), None);
        assert_eq!(slot_of(27.43, 0, &i).unwrap().0, 25);
        assert_eq!(slot_of(-27.43, 1, &i).unwrap().0, 26);
        assert_eq!(slot_of(0.0, 2, &i), None, "two lanes away");
        // cell boundary rounds up (floor(x + 0.5))
        assert_eq!(slot_of(2.286, 0, &i).unwrap().0, 20);
    }

    #[test]
    fn builds_relative_inputs_and_resolves_shared_cells() {
        let i = iface();
        let tracks = [
            ("ego", track(100.0, 20.0, 2, 0.0, 4.0)),
            ("a", track(110.0, 20.0, 2, 0.0, 4.0)), // dy = 10 m same lane -> cell 8 (slot 21)
            ("b", track(110.5, 20.0, 2, 0.0, 4.0)), // same cell, farther from centre 9.144
            ("c", track(95.0, 20.0, 1, 0.0, 4.0)),  // left lane, dy -5 -> cell 5 (slot 5)
            ("young", track(100.0, 20.0, 3, 2.0, 4.0)), // less than 3 s: not a neighbour
        ];
        let g = 20; // T = 4.0
        let parts: Vec<_> = tracks
            .iter()
            .filter_map(|(id, tr)| resample(id, tr, g, &i, 0.0).ok())
            .collect();
        assert_eq!(parts.len(), 4);
        assert_eq!(
            resample("young", &tracks[4].1, g, &i, 0.0).unwrap_err(),
            Skip::InsufficientHistory
        );
        assert_eq!(
            resample("ego", &tracks[0].1, 21, &i, 0.0).unwrap_err(),
            Skip::NotAtTick
        );
        let inputs = build_inputs(&parts, &i, &mut Default::default());
        let e = &inputs[0];
        assert_eq!(e.ego[15], [0.0, 0.0]);
        assert!(
            (e.ego[0][1] + 60.0).abs() < 1e-4,
            "3 s at 20 m/s behind: {:?}",
            e.ego[0]
        );
        let filled: Vec<usize> = (0..39).filter(|&s| e.mask[s] == 1.0).collect();
        assert_eq!(filled, vec![5, 21]);
        assert!(
            (e.nbr[21][15][1] - 10.0).abs() < 1e-4,
            "nearest to the centre wins"
        );
        assert!((e.nbr[5][15][0] + 3.66).abs() < 1e-4);
        // the next tick fills the inputs of this one again, each for another vehicle (the last
        // given is taken first): the same inputs as fresh ones, in the allocations given
        let spare = crate::spare::Spare::default();
        let used: Vec<ModelInput> = inputs.to_vec();
        let mut given: Vec<*const [f32; 2]> = used.iter().map(|x| x.ego.as_ptr()).collect();
        spare.give(used);
        let mut b = spare.draw();
        let again = build_inputs(&parts, &i, &mut b);
        assert_eq!(again, inputs, "a filled input equals a fresh one");
        let mut got: Vec<*const [f32; 2]> = again.iter().map(|x| x.ego.as_ptr()).collect();
        given.sort();
        got.sort();
        assert_eq!(got, given, "in the allocations of the tick before");
        assert!(b.pop().is_none(), "every spare input was taken");
    }
}
