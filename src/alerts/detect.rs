//! The events one tick's served predictions announce, each with its probability and time: the
//! candidates the alert lifecycle ([`super::Alerts`]) raises, keeps or clears.

use geo::{BoundingRect, Contains, Coord, LineString, Point, Polygon};

use super::gauss::Gauss;
use super::{Found, Key, Kind};
use crate::config::{AlertsConfig, ZoneConfig};
use crate::kinematic::Pt;

/// What the alerts read of one served vehicle (road frame, metres).
#[derive(Debug, Clone, Copy)]
pub struct Subject<'a> {
    pub id: &'a str,
    pub carriageway: u16,
    pub lane: i32,
    /// Its front bumper at t0.
    pub origin: (f64, f64),
    pub length: f64,
    /// The served trajectory, relative to `origin`, one point a step.
    pub traj: &'a [Pt],
    /// Velocity along the road at t0 and the measured along-road acceleration (m/s, m/s²).
    pub vy: f64,
    pub ay: f64,
    /// Its last second ran backwards.
    pub reversing: bool,
}

/// Steps of `dt` within `horizon_s` (at most the trajectory's).
pub fn steps(horizon_s: f64, dt: f64, len: usize) -> usize {
    ((horizon_s / dt).round() as usize).min(len)
}

/// The along-road speed of each step of a trajectory (relative to its origin: the first step is
/// from the origin), m/s.
fn step_speeds(traj: &[Pt], dt: f64) -> impl Iterator<Item = f64> + '_ {
    let prev = std::iter::once(0.0).chain(traj.iter().map(|p| p.y));
    traj.iter().zip(prev).map(move |(p, y0)| (p.y - y0) / dt)
}

/// The pairs worth a conflict check: same carriageway, same or adjacent lane, at most
/// `conflict_range_m` apart along the road at t0, and kept by `keep` (the cheap tests that rule a
/// pair out without a step); at most `max_pairs` (the rest are counted), so the cap bounds the
/// pairs whose steps are walked.
pub fn pairs(
    s: &[Subject],
    cfg: &AlertsConfig,
    keep: impl Fn(usize, usize) -> bool,
) -> (Vec<(usize, usize)>, u64) {
    let mut order: Vec<usize> = (0..s.len()).collect();
    order.sort_unstable_by(|&a, &b| {
        let key = |i: usize| (s[i].carriageway, s[i].origin.1);
        key(a).0.cmp(&key(b).0).then(key(a).1.total_cmp(&key(b).1))
    });
    let (mut out, mut skipped) = (Vec::new(), 0u64);
    for (n, &a) in order.iter().enumerate() {
        for &b in &order[n + 1..] {
            let (sa, sb) = (&s[a], &s[b]);
            if sb.carriageway != sa.carriageway || sb.origin.1 - sa.origin.1 > cfg.conflict_range_m
            {
                break;
            }
            if (i64::from(sa.lane) - i64::from(sb.lane)).abs() > 1 || !keep(a, b) {
                continue;
            }
            if out.len() < cfg.max_pairs {
                out.push((a, b));
            } else {
                skipped += 1;
            }
        }
    }
    (out, skipped)
}

/// Where a subject's front can be across the road within the conflict horizon: the range of its
/// mean (now included) and its largest variance.
#[derive(Debug, Clone, Copy)]
pub struct Across {
    lo: f64,
    hi: f64,
    var: f64,
}

impl Across {
    pub fn of(s: &Subject, cfg: &AlertsConfig, dt: f64) -> Across {
        let n = steps(cfg.conflict_horizon_s, dt, s.traj.len());
        s.traj[..n].iter().fold(
            Across {
                lo: s.origin.0,
                hi: s.origin.0,
                var: 0.0,
            },
            |a, p| {
                let x = s.origin.0 + p.x;
                Across {
                    lo: a.lo.min(x),
                    hi: a.hi.max(x),
                    var: a.var.max(p.sx * p.sx),
                }
            },
        )
    }

    /// Whether no step of the pair can pass [`conflict`]'s test across: at every step the
    /// footprints' centres are at least the ranges' distance apart, and the variance at most the
    /// largest ones'. Most pairs of adjacent lanes are ruled out so, without a step.
    pub fn apart(&self, b: &Across, cfg: &AlertsConfig, clear_sigmas: f64) -> bool {
        let out = (b.lo - self.hi).max(self.lo - b.hi) - cfg.width_m;
        out > 0.0 && out * out > clear_sigmas * clear_sigmas * (self.var + b.var)
    }
}

/// How a subject's front moves along the road within the conflict horizon: its mean as a constant
/// speed (`mean_speed`, from now to the horizon's point) and the largest departure of the mean from
/// that line; its largest variance; the slowest and fastest it moves over one step (its measured
/// speed included), which bound the closing speed of any pair it is in.
#[derive(Debug, Clone, Copy)]
pub struct Along {
    y0: f64,
    mean_speed: f64,
    off_line: f64,
    horizon: f64,
    var: f64,
    slowest: f64,
    fastest: f64,
    length: f64,
}

impl Along {
    pub fn of(s: &Subject, cfg: &AlertsConfig, dt: f64) -> Along {
        let n = steps(cfg.conflict_horizon_s, dt, s.traj.len());
        let horizon = n as f64 * dt;
        let mean_speed = match n {
            0 => 0.0,
            _ => s.traj[n - 1].y / horizon,
        };
        let mut a = Along {
            y0: s.origin.1,
            mean_speed,
            off_line: 0.0,
            horizon,
            var: 0.0,
            slowest: s.vy,
            fastest: s.vy,
            length: s.length,
        };
        let steps = &s.traj[..n];
        for ((k, p), v) in steps.iter().enumerate().zip(step_speeds(steps, dt)) {
            (a.slowest, a.fastest) = (a.slowest.min(v), a.fastest.max(v));
            a.off_line = a
                .off_line
                .max((p.y - mean_speed * (k + 1) as f64 * dt).abs());
            a.var = a.var.max(p.sy * p.sy);
        }
        a
    }

    /// Whether no step of the pair (nor now) can pass [`conflict`]'s test along. The gap between
    /// the fronts (b's minus a's) lies between its value now and its value at the horizon on the
    /// two lines, widened by both departures from them. With `b` ahead, that range lies above the
    /// box's far edge (b's length, widened by the fastest a can close on it, a's fastest step
    /// against b's slowest, over `conflict_ttc_s`) by more than the sigmas the largest variances
    /// allow; or the same with `a` ahead. Symmetric. Most pairs of a jam are ruled out so, without
    /// a step.
    pub fn apart(&self, b: &Along, cfg: &AlertsConfig, clear_sigmas: f64) -> bool {
        let reach = |behind: &Along, ahead: &Along| {
            (behind.fastest - ahead.slowest).max(0.0) * cfg.conflict_ttc_s
        };
        let now = b.y0 - self.y0;
        let drift = (b.mean_speed - self.mean_speed) * self.horizon.max(b.horizon);
        let wobble = self.off_line + b.off_line;
        let (lo, hi) = (now + drift.min(0.0) - wobble, now + drift.max(0.0) + wobble);
        let b_ahead = lo - b.length - reach(self, b);
        let a_ahead = -hi - self.length - reach(b, self);
        let out = b_ahead.max(a_ahead);
        out > 0.0 && out * out > clear_sigmas * clear_sigmas * (self.var + b.var)
    }
}

/// Where `b`'s front may be, relative to `a`'s, for the time to collision to be at most `ttc_s`
/// when they close at `closing` m/s (b's front minus a's front shrinking by that much a second):
/// across within a width; along within `(-len_a, len_b)` where the footprints overlap (front
/// bumpers are tracked), widened on the side the follower comes from by what it closes in `ttc_s`.
/// Returned as (centre, half width) across and along.
fn conflict_box(
    a: &Subject,
    b: &Subject,
    d: f64,
    closing: f64,
    cfg: &AlertsConfig,
) -> ((f64, f64), (f64, f64)) {
    let reach = closing.max(0.0) * cfg.conflict_ttc_s;
    let (mut lo, mut hi) = (-a.length, b.length);
    if d >= 0.0 {
        hi += reach; // b ahead: a closes on b's rear
    } else {
        lo -= reach;
    }
    ((0.0, cfg.width_m), ((lo + hi) / 2.0, (hi - lo) / 2.0))
}

/// The conflict of a pair, as SUMO's SSM device and traffic engineers define one: a time to
/// collision of at most `conflict_ttc_s` (overlapping footprints included). Now, from the
/// measured positions and velocities: happening. Ahead, per step, the probability that the
/// predicted positions are that close given the predicted closing speed; the highest over the
/// steps, and its time (the first step past `raise_probability`, else the most likely one).
pub fn conflict(
    a: &Subject,
    b: &Subject,
    cfg: &AlertsConfig,
    dt: f64,
    clear_sigmas: f64,
) -> Option<Found> {
    let (dx, dy) = (b.origin.0 - a.origin.0, b.origin.1 - a.origin.1);
    let closing_now = if dy >= 0.0 { a.vy - b.vy } else { b.vy - a.vy };
    let (bx, by) = conflict_box(a, b, dy, closing_now, cfg);
    let mid = |p: (f64, f64), q: (f64, f64)| ((p.0 + q.0) / 2.0, (p.1 + q.1) / 2.0);
    let found = |p: f64, tte: f64, at: (f64, f64), happening: bool| Found {
        key: Key::pair(Kind::Conflict, a.id, b.id),
        probability: p,
        time_to_event_s: tte,
        vehicles: vec![a.id.to_string(), b.id.to_string()],
        zone: None,
        at,
        carriageway: a.carriageway,
        happening,
    };
    if (dx - bx.0).abs() < bx.1 && (dy - by.0).abs() < by.1 {
        return Some(found(1.0, 0.0, mid(a.origin, b.origin), true));
    }
    let n = steps(cfg.conflict_horizon_s, dt, a.traj.len().min(b.traj.len()));
    // a step matters only if its box can hold `clear_probability` of the difference: the box lies
    // in its strip across and its strip along, and a strip whose edge is z sigmas from the mean
    // holds less than the normal tail beyond z. Most pairs are that far at every step, so they
    // are ruled out by a few products, before any Gaussian is built.
    let z2 = clear_sigmas * clear_sigmas;
    let near = |m: f64, (c, h): (f64, f64), s1: f64, s2: f64| {
        let out = (m - c).abs() - h;
        out <= 0.0 || out * out <= z2 * (s1 * s1 + s2 * s2)
    };
    let (mut best, mut first) = ((0.0, 0usize), None);
    let mut gap = dy;
    for k in 0..n {
        let (pa, pb) = (&a.traj[k], &b.traj[k]);
        let d = (b.origin.1 + pb.y) - (a.origin.1 + pa.y);
        let closing = (gap - d) / dt * d.signum();
        gap = d;
        let (bx, by) = conflict_box(a, b, d, closing, cfg);
        let across = (b.origin.0 + pb.x) - (a.origin.0 + pa.x);
        if !(near(d, by, pa.sy, pb.sy) && near(across, bx, pa.sx, pb.sx)) {
            continue;
        }
        let g = Gauss::difference(&Gauss::at(a.origin, pa), &Gauss::at(b.origin, pb));
        // nor can a step whose exact strips hold less, or no more than the best so far (a best
        // past the raise probability has its first step already)
        let bound = g.box_bound(bx, by);
        if bound < cfg.clear_probability || bound <= best.0 {
            continue;
        }
        let p = g.in_box(bx, by);
        if p > best.0 {
            best = (p, k);
        }
        if first.is_none() && p >= cfg.raise_probability {
            first = Some(k);
        }
        if p > 0.999 {
            break; // nothing later can be more likely, and its time is known
        }
    }
    if best.0 < cfg.clear_probability || best.0 == 0.0 {
        return None;
    }
    let k = first.unwrap_or(best.1);
    let at = |s: &Subject| (s.origin.0 + s.traj[k].x, s.origin.1 + s.traj[k].y);
    Some(found(best.0, (k + 1) as f64 * dt, mid(at(a), at(b)), false))
}

/// The strongest deceleration over one second of the served mean within `braking_horizon_s`
/// (starting from the measured velocity) and when it starts (s from t0: the first second that
/// reaches `hard_braking_mps2`, else the strongest).
pub fn predicted_braking(s: &Subject, cfg: &AlertsConfig, dt: f64) -> (f64, f64) {
    let n = steps(cfg.braking_horizon_s, dt, s.traj.len());
    let mut v = Vec::with_capacity(n + 1);
    v.push(s.vy);
    v.extend(step_speeds(&s.traj[..n], dt));
    let w = ((1.0 / dt).round() as usize).max(1);
    let (mut best, mut first) = ((0.0f64, 0.0), None);
    for k in 0..v.len().saturating_sub(w) {
        let d = (v[k] - v[k + w]) / (w as f64 * dt);
        if d > best.0 {
            best = (d, k as f64 * dt);
        }
        if first.is_none() && d >= cfg.hard_braking_mps2 {
            first = Some(k as f64 * dt);
        }
    }
    (best.0, first.unwrap_or(best.1))
}

/// Hard braking of one vehicle: predicted (probability 1 on the served mean) or measured now
/// (happening). The deceleration is returned for the braking waves.
pub fn hard_braking(s: &Subject, cfg: &AlertsConfig, dt: f64) -> (f64, Option<Found>) {
    if s.vy < cfg.braking_min_speed_mps {
        return (0.0, None);
    }
    let (pred, when) = predicted_braking(s, cfg, dt);
    let measured = -s.ay;
    let decel = pred.max(measured);
    let happening = measured >= cfg.hard_braking_mps2;
    if !(happening || pred >= cfg.hard_braking_mps2) {
        return (decel, None);
    }
    let tte = if happening { 0.0 } else { when };
    let k = ((tte / dt).round() as usize).min(s.traj.len().saturating_sub(1));
    let at = match (tte > 0.0, s.traj.get(k)) {
        (true, Some(p)) => (s.origin.0 + p.x, s.origin.1 + p.y),
        _ => s.origin,
    };
    let found = Found {
        key: Key::one(Kind::HardBraking, s.id),
        probability: 1.0,
        time_to_event_s: tte,
        vehicles: vec![s.id.to_string()],
        zone: None,
        at,
        carriageway: s.carriageway,
        happening,
    };
    (decel, Some(found))
}

/// Braking waves: per carriageway and lane, runs of at least `wave_min_vehicles` consecutive
/// vehicles (in the lane's order, downstream first) each braking at `wave_braking_mps2` or more.
/// Each run is returned with its vehicles' indices, downstream first.
pub fn waves(s: &[Subject], decel: &[f64], cfg: &AlertsConfig) -> Vec<Vec<usize>> {
    let mut order: Vec<usize> = (0..s.len()).collect();
    order.sort_unstable_by(|&a, &b| {
        (s[a].carriageway, s[a].lane)
            .cmp(&(s[b].carriageway, s[b].lane))
            .then(s[b].origin.1.total_cmp(&s[a].origin.1))
    });
    let mut out = Vec::new();
    let mut run: Vec<usize> = Vec::new();
    let mut flush = |run: &mut Vec<usize>| {
        if run.len() >= cfg.wave_min_vehicles {
            out.push(std::mem::take(run));
        }
        run.clear();
    };
    for (n, &i) in order.iter().enumerate() {
        let same_lane = n > 0 && {
            let p = &s[order[n - 1]];
            (p.carriageway, p.lane) == (s[i].carriageway, s[i].lane)
        };
        if !same_lane {
            flush(&mut run);
        }
        if decel[i] >= cfg.wave_braking_mps2 {
            run.push(i);
        } else {
            flush(&mut run);
        }
    }
    flush(&mut run);
    out
}

/// A vehicle moving against the direction of travel faster than `wrong_way_mps` over its last
/// second (happening).
pub fn wrong_way(s: &Subject, cfg: &AlertsConfig) -> Option<Found> {
    (s.reversing && s.vy < -cfg.wrong_way_mps).then(|| Found {
        key: Key::one(Kind::WrongWay, s.id),
        probability: 1.0,
        time_to_event_s: 0.0,
        vehicles: vec![s.id.to_string()],
        zone: None,
        at: s.origin,
        carriageway: s.carriageway,
        happening: true,
    })
}

/// A vehicle heard against its carriageway on a site map (not predicted: the model has no
/// frame for it; [`crate::scene::unplaced`]), where it was last: happening.
pub fn against(id: &str, m: &crate::site::Matched) -> Found {
    Found {
        key: Key::one(Kind::WrongWay, id),
        probability: 1.0,
        time_to_event_s: 0.0,
        vehicles: vec![id.to_string()],
        zone: None,
        at: (m.d, m.s),
        carriageway: m.carriageway,
        happening: true,
    }
}

/// A configured zone, its polygon resolved once.
#[derive(Debug, Clone)]
pub struct Zone {
    pub name: String,
    /// The carriageway's index on the site map (0 without one).
    pub carriageway: u16,
    poly: Polygon<f64>,
    /// Its bounding box: x range, y range.
    bbox: ((f64, f64), (f64, f64)),
}

impl Zone {
    /// `carriageways`: the site map's names (empty without a map, where a zone must name none).
    pub fn new(z: &ZoneConfig, carriageways: &[String]) -> anyhow::Result<Zone> {
        let carriageway = match (z.carriageway.as_str(), carriageways.is_empty()) {
            ("", true) => 0,
            (name, false) => carriageways.iter().position(|c| c == name).ok_or_else(|| {
                anyhow::anyhow!(
                    "alerts.zones {:?}: no carriageway {name:?} on the site map",
                    z.name
                )
            })? as u16,
            (name, true) => anyhow::bail!(
                "alerts.zones {:?}: carriageway {name:?} given, but there is no site map",
                z.name
            ),
        };
        let ring: Vec<Coord<f64>> = z
            .polygon
            .iter()
            .map(|p| Coord { x: p[0], y: p[1] })
            .collect();
        let poly = Polygon::new(LineString::new(ring), vec![]);
        let r = poly
            .bounding_rect()
            .ok_or_else(|| anyhow::anyhow!("alerts.zones {:?}: an empty polygon", z.name))?;
        Ok(Zone {
            name: z.name.clone(),
            carriageway,
            bbox: ((r.min().x, r.max().x), (r.min().y, r.max().y)),
            poly,
        })
    }

    pub fn contains(&self, x: f64, y: f64) -> bool {
        let ((x0, x1), (y0, y1)) = self.bbox;
        x >= x0 && x <= x1 && y >= y0 && y <= y1 && self.poly.contains(&Point::new(x, y))
    }
}

/// A vehicle's front entering a zone: inside now (happening), or the highest probability over the
/// steps of `zone_horizon_s` and its time (the first step past `raise_probability`, else the
/// most likely one).
pub fn intrusion(s: &Subject, z: &Zone, cfg: &AlertsConfig, dt: f64) -> Option<Found> {
    if s.carriageway != z.carriageway {
        return None;
    }
    let found = |p: f64, tte: f64, at: (f64, f64), happening: bool| Found {
        key: Key::pair(Kind::ZoneIntrusion, s.id, &z.name),
        probability: p,
        time_to_event_s: tte,
        vehicles: vec![s.id.to_string()],
        zone: Some(z.name.clone()),
        at,
        carriageway: s.carriageway,
        happening,
    };
    if z.contains(s.origin.0, s.origin.1) {
        return Some(found(1.0, 0.0, s.origin, true));
    }
    let n = steps(cfg.zone_horizon_s, dt, s.traj.len());
    let (mut best, mut first) = ((0.0, 0usize), None);
    for k in 0..n {
        let g = Gauss::at(s.origin, &s.traj[k]);
        if !g.reaches(z.bbox.0, z.bbox.1) {
            continue;
        }
        let p = g.share(|x, y| z.contains(x, y));
        if p > best.0 {
            best = (p, k);
        }
        if first.is_none() && p >= cfg.raise_probability {
            first = Some(k);
        }
    }
    if best.0 < cfg.clear_probability || best.0 == 0.0 {
        return None;
    }
    let k = first.unwrap_or(best.1);
    let at = (s.origin.0 + s.traj[k].x, s.origin.1 + s.traj[k].y);
    Some(found(best.0, (k + 1) as f64 * dt, at, false))
}
