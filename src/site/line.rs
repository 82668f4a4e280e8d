//! A carriageway's reference line as a polyline with arc length: projection of a point onto it
//! (`s` along, `d` to the right of the direction of travel) and back.
//!
//! Written here rather than taken from `geo`: matching needs the arc length, the signed offset and
//! the segment in one pass per point, on every update; `geo`'s `LineLocatePoint` gives a fraction
//! of the length only, and its checks (crossings, overlaps) are used where the map is read.
//!
//! Projection is onto the nearest segment. Within a segment's strip the two directions are exact
//! inverses; a point in the wedge outside a bend (beyond both strips) projects onto the vertex,
//! so a map should bend in steps of a few degrees at most (SUMO and OpenDRIVE exports do).

use anyhow::{ensure, Result};

#[derive(Debug, Clone)]
pub struct Polyline {
    pts: Vec<(f64, f64)>,
    /// Arc length at each vertex.
    cum: Vec<f64>,
    /// Unit direction of each segment.
    dir: Vec<(f64, f64)>,
}

/// Where a point lies relative to the line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    /// Arc length of the foot point; below 0 or above the length past the line's ends.
    pub s: f64,
    /// Signed distance, positive to the right of the direction of travel.
    pub d: f64,
    /// The segment's unit direction.
    pub dir: (f64, f64),
}

impl Polyline {
    /// A polyline through `pts`; consecutive repeated points are dropped.
    pub fn new(mut pts: Vec<(f64, f64)>) -> Result<Polyline> {
        pts.dedup_by(|a, b| (a.0 - b.0).hypot(a.1 - b.1) < 1e-6);
        ensure!(pts.len() >= 2, "a reference line needs two distinct points");
        let mut cum = vec![0.0];
        let mut dir = Vec::with_capacity(pts.len() - 1);
        for w in pts.windows(2) {
            let (dx, dy) = (w[1].0 - w[0].0, w[1].1 - w[0].1);
            let len = dx.hypot(dy);
            cum.push(cum.last().unwrap() + len);
            dir.push((dx / len, dy / len));
        }
        Ok(Polyline { pts, cum, dir })
    }

    pub fn points(&self) -> Vec<(f64, f64)> {
        self.pts.clone()
    }

    pub fn length(&self) -> f64 {
        *self.cum.last().unwrap()
    }

    /// The nearest foot point on the line; the end segments extend past the ends (so that `s` says
    /// how far beyond an end a point is).
    pub fn project(&self, p: (f64, f64)) -> Projection {
        let last = self.dir.len() - 1;
        let mut best = (
            f64::INFINITY,
            Projection {
                s: 0.0,
                d: 0.0,
                dir: self.dir[0],
            },
        );
        for (k, &(ux, uy)) in self.dir.iter().enumerate() {
            let a = self.pts[k];
            let (rx, ry) = (p.0 - a.0, p.1 - a.1);
            let seg = self.cum[k + 1] - self.cum[k];
            let along = rx * ux + ry * uy;
            let lo = if k == 0 { f64::NEG_INFINITY } else { 0.0 };
            let hi = if k == last { f64::INFINITY } else { seg };
            let t = along.clamp(lo, hi);
            let d = rx * uy - ry * ux;
            let dist2 = (along - t).powi(2) + d * d;
            if dist2 < best.0 {
                let d = if t == along {
                    d
                } else {
                    d.signum() * dist2.sqrt()
                };
                best = (
                    dist2,
                    Projection {
                        s: self.cum[k] + t,
                        d,
                        dir: (ux, uy),
                    },
                );
            }
        }
        best.1
    }

    /// The point at arc length `s` (clamped to the line, extended past its ends) and offset `d`,
    /// with the direction of travel there.
    pub fn point_at(&self, s: f64, d: f64) -> ((f64, f64), (f64, f64)) {
        let k = self.cum[1..self.cum.len() - 1].partition_point(|&c| c <= s);
        let (ux, uy) = self.dir[k];
        let a = self.pts[k];
        let t = s - self.cum[k];
        ((a.0 + t * ux + d * uy, a.1 + t * uy - d * ux), (ux, uy))
    }

    /// The line moved `d` to the right (mitred corners): a carriageway's right edge.
    pub fn offset(&self, d: f64) -> Vec<(f64, f64)> {
        let n = self.pts.len();
        (0..n)
            .map(|i| {
                let a = self.dir[i.saturating_sub(1).min(n - 2)];
                let b = self.dir[i.min(n - 2)];
                let (nx, ny) = (a.1 + b.1, -(a.0 + b.0));
                let len = nx.hypot(ny);
                // the mitre: the bisector, scaled so that both segments move by d
                let cos_half = (len / 2.0).max(0.1);
                let k = d / cos_half / len;
                (self.pts[i].0 + nx * k, self.pts[i].1 + ny * k)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arc(r: f64, deg: f64, step_deg: f64) -> Polyline {
        // a left-hand curve of radius r around (0, r), starting at the origin heading east
        let n = (deg / step_deg).round() as usize;
        let pts = (0..=n)
            .map(|i| {
                let a = (i as f64 * step_deg).to_radians();
                (r * a.sin(), r - r * a.cos())
            })
            .collect();
        Polyline::new(pts).unwrap()
    }

    #[test]
    fn a_straight_line_is_the_road_frame() {
        let l = Polyline::new(vec![(0.0, 0.0), (100.0, 0.0), (300.0, 0.0)]).unwrap();
        let p = l.project((150.0, -5.0));
        assert!((p.s - 150.0).abs() < 1e-12 && (p.d - 5.0).abs() < 1e-12);
        assert_eq!(l.point_at(150.0, 5.0).0, (150.0, -5.0));
        // past the ends: s goes on
        assert!((l.project((-10.0, 1.0)).s + 10.0).abs() < 1e-12);
        assert!((l.project((310.0, 1.0)).s - 310.0).abs() < 1e-12);
    }

    #[test]
    fn on_an_arc_s_and_d_follow_the_curve_and_come_back() {
        let r = 500.0;
        let l = arc(r, 60.0, 0.5);
        assert!((l.length() - r * 60f64.to_radians()).abs() < 0.1);
        for (s, d) in [(10.0, 1.8), (200.0, 5.5), (400.0, 9.1), (500.0, -0.5)] {
            let (p, _) = l.point_at(s, d);
            let q = l.project(p);
            assert!(
                (q.s - s).abs() < 1e-9 && (q.d - d).abs() < 1e-9,
                "{s},{d}: {q:?}"
            );
            // on the true circle the radius at offset d (to the right = outside) is r + d
            let radius = (p.0).hypot(p.1 - r);
            assert!((radius - (r + d)).abs() < 0.02, "{s},{d}: radius {radius}");
        }
    }

    #[test]
    fn the_offset_line_is_parallel() {
        let l = arc(300.0, 90.0, 1.0);
        let right = l.offset(10.0);
        for p in right.iter().step_by(7) {
            let q = l.project(*p);
            assert!((q.d - 10.0).abs() < 1e-3, "{q:?}");
        }
    }
}
