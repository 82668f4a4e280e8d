//! Map matching of one position: the carriageway (position, then direction of motion), the
//! straightened coordinates on it (`s` along its left edge, `d` to the right of it) and the lane.
//!
//! A position is on a carriageway when its foot point lies within the reference line and its
//! offset within the lanes, give or take `site.max_offset_m` (shoulders, tracker noise), and two
//! sigma more where the sender reports its position error. Where
//! two carriageways qualify (they never overlap, but their tolerances may), the heading decides,
//! then the vehicle's carriageway so far, then the nearer one. A heading more than
//! `site.max_heading_deviation_deg` from every qualifying carriageway's direction is implausible
//! (a wrong-way driver, or a bad heading): the update is refused with that reason, and counted.

use super::map::Carriageway;
use super::Site;
use crate::grid::Skip;
use crate::ingest::{lane_from_x, Reject};

/// A position matched on the map, in the straightened frame the model works in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Matched {
    pub carriageway: u16,
    /// Arc length along the carriageway's left edge (the road frame's `y`).
    pub s: f64,
    /// Offset from the left edge, to the right (the road frame's `x`).
    pub d: f64,
    /// 1 = leftmost.
    pub lane: i32,
}

struct Candidate {
    k: usize,
    s: f64,
    d: f64,
    /// Metres outside the lanes (0 inside).
    outside: f64,
    /// Degrees between the heading and the carriageway's direction (0 without a heading).
    deviation: f64,
}

/// How far a sender's position error may widen the tolerance: two sigma, at most this.
pub const MAX_EXTRA_OFFSET_M: f64 = 10.0;

impl Site {
    /// Matches a local position; `heading` in degrees clockwise from north, `prev` the vehicle's
    /// carriageway so far.
    pub fn locate(
        &self,
        p: (f64, f64),
        heading: Option<f64>,
        prev: Option<u16>,
    ) -> Result<Matched, Reject> {
        self.locate_within(p, heading, prev, None)
    }

    /// [`Site::locate`] for a position whose sender reports its 1-sigma error: a position that
    /// uncertain may lie two sigma further off the lanes (at most [`MAX_EXTRA_OFFSET_M`]) and
    /// still be on the carriageway.
    pub fn locate_within(
        &self,
        p: (f64, f64),
        heading: Option<f64>,
        prev: Option<u16>,
        pos_sigma_m: Option<f64>,
    ) -> Result<Matched, Reject> {
        let extra = extra_offset(pos_sigma_m);
        let tolerance = self.max_offset_m + extra;
        let mut cands: Vec<Candidate> = Vec::new();
        let mut nearest = f64::INFINITY;
        for (k, cw) in self.carriageways.iter().enumerate() {
            let pr = cw.line.project(p);
            let (outside, beyond) = off_by(cw, pr.s, pr.d);
            nearest = nearest.min(outside.hypot(beyond));
            if beyond > 0.0 || outside > tolerance {
                continue;
            }
            let deviation = heading.map_or(0.0, |h| self.deviation_deg(h, pr.dir));
            cands.push(Candidate {
                k,
                s: pr.s,
                d: pr.d,
                outside,
                deviation,
            });
        }
        if cands.is_empty() {
            let place = format!("({:.1}, {:.1})", p.0, p.1);
            return Err(self.off_map(&place, nearest, "every carriageway", extra));
        }
        let max_dev = self.max_heading_deviation_deg;
        if cands.iter().all(|c| c.deviation > max_dev) {
            let c = &cands[0];
            return Err(Reject::new(
                "implausible_heading",
                format!(
                    "heading {:.0} deg is {:.0} deg off the direction of carriageway {:?} (site.max_heading_deviation_deg = {max_dev})",
                    heading.unwrap_or(f64::NAN),
                    c.deviation,
                    self.carriageways[c.k].name
                ),
            ));
        }
        cands.retain(|c| c.deviation <= max_dev);
        let best = cands
            .iter()
            .min_by(|a, b| {
                let pa = prev != Some(a.k as u16);
                let pb = prev != Some(b.k as u16);
                pa.cmp(&pb)
                    .then(a.outside.total_cmp(&b.outside))
                    .then(a.deviation.total_cmp(&b.deviation))
            })
            .expect("non-empty");
        let cw = &self.carriageways[best.k];
        let lane = lane_on(cw, best.s, best.d)?;
        Ok(Matched {
            carriageway: best.k as u16,
            s: best.s,
            d: best.d,
            lane,
        })
    }
}

impl Site {
    /// The place of `p` on its carriageway, by position alone, if `heading` runs against that
    /// carriageway's direction there (see [`against`](super::against)).
    pub fn against(
        &self,
        p: (f64, f64),
        heading: f64,
        pos_sigma_m: Option<f64>,
    ) -> Option<Matched> {
        let m = self.locate_within(p, None, None, pos_sigma_m).ok()?;
        let dir = self.carriageways[m.carriageway as usize]
            .line
            .project(p)
            .dir;
        (self.deviation_deg(heading, dir) >= 180.0 - self.max_heading_deviation_deg).then_some(m)
    }

    /// Degrees between a heading (clockwise from north) and a direction of the site frame.
    fn deviation_deg(&self, heading: f64, dir: (f64, f64)) -> f64 {
        let (hx, hy) = self.frame.heading_dir(heading);
        (hx * dir.0 + hy * dir.1)
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees()
    }

    /// Places a road-frame position (`x` from the left edge, `y` along) on the first carriageway,
    /// the frame road-frame updates are in on a mapped site; it must lie on that carriageway by the
    /// same rule as a matched position. `lane` as sent, or the lane at (y, x).
    pub fn place_on_first(
        &self,
        x: f64,
        y: f64,
        lane: Option<i32>,
        pos_sigma_m: Option<f64>,
    ) -> Result<Matched, Reject> {
        let cw = &self.carriageways[0];
        let extra = extra_offset(pos_sigma_m);
        let (outside, beyond) = off_by(cw, y, x);
        if beyond > 0.0 || outside > self.max_offset_m + extra {
            let place = format!("road-frame (x {x:.1}, y {y:.1})");
            let what = format!("carriageway {:?}, the road frame's", cw.name);
            return Err(self.off_map(&place, outside.hypot(beyond), &what, extra));
        }
        let lane = match lane {
            Some(lane) => lane,
            None => lane_on(cw, y, x)?,
        };
        Ok(Matched {
            carriageway: 0,
            s: y,
            d: x,
            lane,
        })
    }

    /// The refusal of a position `nearest` metres off `what`.
    fn off_map(&self, place: &str, nearest: f64, what: &str, extra: f64) -> Reject {
        let error = match extra > 0.0 {
            true => format!(", plus {extra:.1} m for the position's error"),
            false => String::new(),
        };
        Reject::new(
            "off_map",
            format!(
                "{place} is {nearest:.1} m off {what} of the site map (site.max_offset_m = {}{error})",
                self.max_offset_m
            ),
        )
    }
}

/// The rule of being on a carriageway: metres outside its lanes (across) and beyond its ends
/// (along) of the straightened position (s, d); 0 inside.
fn off_by(cw: &Carriageway, s: f64, d: f64) -> (f64, f64) {
    let outside = (-d).max(d - cw.width()).max(0.0);
    let beyond = (-s).max(s - cw.line.length()).max(0.0);
    (outside, beyond)
}

/// How much further off the lanes a position reported with this 1-sigma error may lie.
fn extra_offset(pos_sigma_m: Option<f64>) -> f64 {
    pos_sigma_m.map_or(0.0, |s| (2.0 * s).clamp(0.0, MAX_EXTRA_OFFSET_M))
}

/// Why a refusal of [`Site::locate`] leaves its vehicle tracked but unpredicted (off the map, or
/// heading against the road), None for a refusal of the update itself.
pub fn unplaced(r: &Reject) -> Option<Skip> {
    match r.label {
        "off_map" => Some(Skip::OffMap),
        "implausible_heading" => Some(Skip::ImplausibleHeading),
        _ => None,
    }
}

/// The lane at (s, d): the one lane rule over the carriageway's edges, then whether that lane
/// exists there (a ramp lane only along its stretches).
fn lane_on(cw: &Carriageway, s: f64, d: f64) -> Result<i32, Reject> {
    let lane = lane_from_x(d, &cw.edges);
    if !cw.lanes[lane as usize - 1].exists_at(s) {
        return Err(Reject::new(
            "off_map",
            format!(
                "lane {lane} of carriageway {:?} does not exist at s = {s:.1} m (its stretches)",
                cw.name
            ),
        ));
    }
    Ok(lane)
}
