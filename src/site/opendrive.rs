//! OpenDRIVE (`.xodr`) site maps, read with the `xodr` crate: each configured carriageway
//! (`site.carriageways`) is a chain of roads in the direction of travel, and becomes the same
//! [`Carriageway`] a GeoJSON map gives, under the same checks.
//!
//! The crate bakes every lane of every lane section into a centre line and width, and links the
//! lanes in the direction traffic drives. From one side of each listed road (`-<id>`: the lanes
//! that run along its reference line, `<id>`: against it), in travel order:
//! - **the reference line** is the left edge of the leftmost drivable lane of each lane section
//!   (its centre moved half its width to the left), joined across each junction along the
//!   connecting lane its leftmost lane drives into;
//! - **the lanes**, counted from the left, are the drivable lanes of each section; a lane that
//!   only some sections have exists on stretches (from the first such section's start to the last
//!   one's end), `on_ramp` where a lane off the chain feeds it, `off_ramp` where it leads off it,
//!   `auxiliary` otherwise; its width is its median nominal width where it exists.
//!
//! This is `deeptrack_train.net_map`'s rule for a SUMO network (where netconvert imports the
//! `.xodr`), so both readers draw the same map of the same road.
//!
//! The map's x/y are the site frame. The crate keeps points in `f32`, whose step is 4 mm at 32 km
//! from the origin, so a map reaching further out is refused (move its origin, e.g. netconvert
//! `--offset.x`).

use std::collections::{HashMap, HashSet};
use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use xodr::{Direction, Lane as XLane, LaneId, RoadId, RoadNetwork};

use super::line::Polyline;
use super::map::{check_all, Carriageway, Lane, Stretch};
use crate::config::RoadChain;

/// The farthest a map point may be from the map's origin (the `f32` step there is 4 mm).
pub const MAX_EXTENT_M: f64 = 32_000.0;

/// Reads `path` and draws the carriageways `chains` on it.
pub fn read(path: &Path, chains: &[RoadChain]) -> Result<Vec<Carriageway>> {
    let (net, prov) = xodr::load_file_with_provenance(path)
        .with_context(|| format!("reading OpenDRIVE map {}", path.display()))?;
    for w in prov.warnings.iter().take(8) {
        tracing::warn!(map = %path.display(), "OpenDRIVE: {w}");
    }
    carriageways(&net, chains).with_context(|| path.display().to_string())
}

/// The carriageways `chains` of a baked network, checked as a GeoJSON map's are.
pub fn carriageways(net: &RoadNetwork, chains: &[RoadChain]) -> Result<Vec<Carriageway>> {
    let sections = Sections::of(net);
    let mut out = Vec::with_capacity(chains.len());
    for c in chains {
        let cw =
            carriageway(net, &sections, c).with_context(|| format!("carriageway {:?}", c.name))?;
        out.push(cw);
    }
    check_all(&out)?;
    Ok(out)
}

/// One listed road's side: the road, and whether its traffic runs along the reference line.
#[derive(Debug, Clone, Copy)]
struct Side {
    road: RoadId,
    along: bool,
}

impl Side {
    fn parse(net: &RoadNetwork, entry: &str) -> Result<Side> {
        let (id, along) = match entry.strip_prefix('-') {
            Some(id) => (id, true),
            None => (entry, false),
        };
        let road = net
            .road_by_od_id(id)
            .with_context(|| format!("{entry:?}: no road {id:?} in the map"))?;
        ensure!(
            road.junction().is_none(),
            "{entry:?}: road {id:?} is a junction's connecting road (list the roads either side of it)"
        );
        Ok(Side {
            road: road.id(),
            along,
        })
    }

    fn direction(&self) -> Direction {
        if self.along {
            Direction::Forward
        } else {
            Direction::Backward
        }
    }
}

/// The network's lanes by (road, lane section), each with its `<lane id>`.
struct Sections<'a> {
    by_section: HashMap<(RoadId, usize), Vec<(i32, &'a XLane)>>,
    count: HashMap<RoadId, usize>,
}

impl<'a> Sections<'a> {
    fn of(net: &'a RoadNetwork) -> Sections<'a> {
        let mut by_section: HashMap<(RoadId, usize), Vec<(i32, &XLane)>> = HashMap::new();
        let mut count: HashMap<RoadId, usize> = HashMap::new();
        for l in net.lanes() {
            let Some(rl) = net.road_lane(l.id) else {
                continue;
            };
            by_section
                .entry((rl.road, rl.section))
                .or_default()
                .push((rl.od_id, l));
            let n = count.entry(rl.road).or_default();
            *n = (*n).max(rl.section + 1);
        }
        Sections { by_section, count }
    }

    /// The side's drivable lanes of each of its lane sections, in travel order, left to right.
    fn of_side(&self, side: Side) -> Vec<Vec<&'a XLane>> {
        let n = self.count.get(&side.road).copied().unwrap_or(0);
        let mut out: Vec<Vec<&XLane>> = (0..n)
            .map(|k| {
                let mut lanes: Vec<(i32, &XLane)> = self
                    .by_section
                    .get(&(side.road, k))
                    .into_iter()
                    .flatten()
                    .filter(|(_, l)| l.kind.is_drivable() && l.direction == side.direction())
                    .copied()
                    .collect();
                // the lane ids grow to the left of the reference line (+t); travelling against
                // it, the left is -t
                lanes.sort_by_key(|&(id, _)| if side.along { -id } else { id });
                lanes.into_iter().map(|(_, l)| l).collect()
            })
            .filter(|v: &Vec<&XLane>| !v.is_empty())
            .collect();
        if !side.along {
            out.reverse();
        }
        out
    }
}

/// A stretch of the carriageway drawn from one lane section (or one junction's connecting lane).
struct Piece<'a> {
    /// Its drivable lanes, left to right; a connecting lane's piece has one and counts no lanes.
    lanes: Vec<&'a XLane>,
    junction: bool,
}

fn carriageway(net: &RoadNetwork, sections: &Sections, c: &RoadChain) -> Result<Carriageway> {
    let sides: Vec<Side> = c
        .roads
        .iter()
        .map(|e| Side::parse(net, e))
        .collect::<Result<_>>()?;
    let mut pieces: Vec<Piece> = Vec::new();
    for (k, (side, entry)) in sides.iter().zip(&c.roads).enumerate() {
        let own = sections.of_side(*side);
        ensure!(
            !own.is_empty(),
            "{entry:?}: the road has no drivable lanes {} its reference line",
            if side.along { "along" } else { "against" }
        );
        if let Some(prev) = pieces.last() {
            let via = connection(net, prev.lanes[0], &own[0], side.road)
                .with_context(|| format!("{:?} does not lead into {entry:?}", c.roads[k - 1]))?;
            pieces.extend(via.map(|l| Piece {
                lanes: vec![l],
                junction: true,
            }));
        }
        pieces.extend(own.into_iter().map(|lanes| Piece {
            lanes,
            junction: false,
        }));
    }
    let (line, ends) = reference_line(&pieces)?;
    let lanes = lanes(net, &pieces, &ends, &line);
    Carriageway::checked(c.name.clone(), line, lanes)
}

/// How the leftmost lane `from` leads into the next road's first section `to` (on `road`):
/// directly (None), or through a junction's connecting lane (that lane).
fn connection<'a>(
    net: &'a RoadNetwork,
    from: &XLane,
    to: &[&XLane],
    road: RoadId,
) -> Result<Option<&'a XLane>> {
    let on_road = |id: LaneId| net.road_lane(id).is_some_and(|r| r.road == road);
    if from.successors.iter().any(|&s| on_road(s)) || to[0].predecessors.contains(&from.id) {
        return Ok(None);
    }
    for &s in &from.successors {
        let Some(l) = net.lane(s) else { continue };
        if l.successors.iter().any(|&n| on_road(n)) {
            return Ok(Some(l));
        }
    }
    bail!("their leftmost lanes are not linked (directly or through one junction)")
}

/// A lane's centre line in its direction of travel, moved `frac` of its width to the left.
fn edge_of(l: &XLane, frac: f64) -> Vec<(f64, f64)> {
    let pts = l.center.points();
    let tan = l.center.tangents();
    let back = l.direction == Direction::Backward;
    let mut out: Vec<(f64, f64)> = (0..pts.len())
        .map(|i| {
            let w = l
                .widths
                .get(i)
                .or(l.widths.last())
                .copied()
                .unwrap_or(l.width) as f64;
            let (mut tx, mut ty) = (tan[i].x as f64, tan[i].y as f64);
            if back {
                (tx, ty) = (-tx, -ty);
            }
            let h = frac * w / tx.hypot(ty).max(1e-9);
            (pts[i].x as f64 - ty * h, pts[i].y as f64 + tx * h)
        })
        .collect();
    if back {
        out.reverse();
    }
    out
}

/// Where a piece's stretch of the left edge starts and ends.
type Ends = ((f64, f64), (f64, f64));

/// The joined left edge of `pieces`, and each piece's ends of it.
fn reference_line(pieces: &[Piece]) -> Result<(Polyline, Vec<Ends>)> {
    let mut pts: Vec<(f64, f64)> = Vec::new();
    let mut ends = Vec::with_capacity(pieces.len());
    for p in pieces {
        let e = edge_of(p.lanes[0], 0.5);
        for &q in &e {
            ensure!(
                q.0.abs() <= MAX_EXTENT_M && q.1.abs() <= MAX_EXTENT_M,
                "({:.0}, {:.0}) is over {MAX_EXTENT_M} m from the map's origin, where the importer's f32 points step by more than 4 mm: move the origin",
                q.0,
                q.1
            );
            if pts.last().is_none_or(|l| dist(*l, q) > 0.01) {
                pts.push(q);
            }
        }
        ends.push((e[0], *e.last().expect("a centre line has points")));
    }
    let line = Polyline::new(thinned(without_folds(pts), 1.0))?;
    Ok((line, ends))
}

fn dist(a: (f64, f64), b: (f64, f64)) -> f64 {
    (a.0 - b.0).hypot(a.1 - b.1)
}

/// Drops the vertices where the line turns back sharper than 45 degrees: where one lane's centre
/// line overlaps the next one's by a few centimetres at a junction, the joined line steps back.
fn without_folds(mut pts: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    let turn = |a: (f64, f64), b: (f64, f64), c: (f64, f64)| {
        let (u, v) = ((b.0 - a.0, b.1 - a.1), (c.0 - b.0, c.1 - b.1));
        (u.0 * v.1 - u.1 * v.0).atan2(u.0 * v.0 + u.1 * v.1).abs()
    };
    let mut i = 1;
    while i + 1 < pts.len() {
        if turn(pts[i - 1], pts[i], pts[i + 1]) > 45f64.to_radians() {
            pts.remove(i);
            i = i.saturating_sub(1).max(1);
        } else {
            i += 1;
        }
    }
    pts
}

/// Vertices at least `min_gap_m` apart, the ends kept: a junction's lanes bend within
/// centimetres, and a bend that tight folds the carriageway's right edge.
fn thinned(pts: Vec<(f64, f64)>, min_gap_m: f64) -> Vec<(f64, f64)> {
    let Some(&end) = pts.last() else { return pts };
    let mut keep: Vec<(f64, f64)> = Vec::with_capacity(pts.len());
    for &p in &pts[..pts.len() - 1] {
        if keep.last().is_none_or(|&k| dist(k, p) >= min_gap_m) {
            keep.push(p);
        }
    }
    if keep.len() > 1 && dist(*keep.last().unwrap(), end) < min_gap_m {
        keep.pop();
    }
    keep.push(end);
    keep
}

/// The carriageway's lanes, left to right, from the lane sections' drivable lanes.
fn lanes(net: &RoadNetwork, pieces: &[Piece], ends: &[Ends], line: &Polyline) -> Vec<Lane> {
    let own: Vec<usize> = (0..pieces.len()).filter(|&i| !pieces[i].junction).collect();
    let chain: HashSet<RoadId> = pieces
        .iter()
        .flat_map(|p| &p.lanes)
        .filter_map(|l| net.road_lane(l.id).map(|r| r.road))
        .collect();
    let off_chain = |ids: &[LaneId]| {
        ids.iter()
            .any(|&i| net.road_lane(i).is_some_and(|r| !chain.contains(&r.road)))
    };
    let most = own
        .iter()
        .map(|&i| pieces[i].lanes.len())
        .max()
        .unwrap_or(0);
    (0..most)
        .map(|k| {
            let on: Vec<bool> = own.iter().map(|&i| pieces[i].lanes.len() > k).collect();
            let mut widths: Vec<f32> = own
                .iter()
                .filter_map(|&i| pieces[i].lanes.get(k).map(|l| l.width))
                .collect();
            widths.sort_by(f32::total_cmp);
            let width_m = (widths[widths.len() / 2] as f64 * 1000.0).round() / 1000.0;
            let mut stretches = Vec::new();
            if !on.iter().all(|&o| o) {
                for (a, b) in runs(&on) {
                    let (first, last) = (pieces[own[a]].lanes[k], pieces[own[b]].lanes[k]);
                    let kind = if off_chain(&first.predecessors) {
                        "on_ramp"
                    } else if off_chain(&last.successors) {
                        "off_ramp"
                    } else {
                        "auxiliary"
                    };
                    stretches.push(Stretch {
                        from_s: line.project(ends[own[a]].0).s,
                        to_s: line.project(ends[own[b]].1).s,
                        kind: kind.into(),
                    });
                }
            }
            Lane { width_m, stretches }
        })
        .collect()
}

/// The (first, last) index of each run of `true`.
fn runs(on: &[bool]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = None;
    for (i, &o) in on.iter().chain([&false]).enumerate() {
        match (o, start) {
            (true, None) => start = Some(i),
            (false, Some(a)) => {
                out.push((a, i - 1));
                start = None;
            }
            _ => {}
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Road 1: 100 m east, then a left curve of radius 500 m for 200 m; its right side (along)
    /// has two lanes and a third from s = 100 m on (a second lane section), its left side two.
    /// Road 2 goes on 100 m straight from road 1's end, two lanes each side. A line of road 3
    /// lies apart from both.
    fn xodr(far: f64) -> String {
        let lane = |id: i32, w: f64, pred: Option<i32>, succ: Option<i32>| {
            let link = pred
                .map(|p| format!("<predecessor id=\"{p}\"/>"))
                .unwrap_or_default()
                + &succ
                    .map(|s| format!("<successor id=\"{s}\"/>"))
                    .unwrap_or_default();
            format!(
                "<lane id=\"{id}\" type=\"driving\"><link>{link}</link>\
                 <width sOffset=\"0\" a=\"{w}\" b=\"0\" c=\"0\" d=\"0\"/></lane>"
            )
        };
        let center = "<center><lane id=\"0\" type=\"none\"/></center>";
        let left = |p: Option<i32>, s: Option<i32>| {
            format!(
                "<left>{}{}</left>",
                lane(2, 3.5, p.map(|_| 2), s.map(|_| 2)),
                lane(1, 3.5, p.map(|_| 1), s.map(|_| 1))
            )
        };
        let road1 = format!(
            r#"<road id="1" length="300" junction="-1">
              <link><successor elementType="road" elementId="2" contactPoint="start"/></link>
              <planView>
                <geometry s="0" x="0" y="0" hdg="0" length="100"><line/></geometry>
                <geometry s="100" x="100" y="0" hdg="0" length="200"><arc curvature="0.002"/></geometry>
              </planView>
              <lanes>
                <laneSection s="0">{}{center}<right>{}{}</right></laneSection>
                <laneSection s="100">{}{center}<right>{}{}{}</right></laneSection>
              </lanes>
            </road>"#,
            left(None, Some(0)),
            lane(-1, 3.5, None, Some(-1)),
            lane(-2, 3.5, None, Some(-2)),
            left(Some(0), None),
            lane(-1, 3.5, Some(-1), Some(-1)),
            lane(-2, 3.5, Some(-2), Some(-2)),
            lane(-3, 3.6, None, None),
        );
        let (x, y, h) = (500.0 * 0.4f64.sin(), 500.0 - 500.0 * 0.4f64.cos(), 0.4);
        let road2 = format!(
            r#"<road id="2" length="100" junction="-1">
              <link><predecessor elementType="road" elementId="1" contactPoint="end"/></link>
              <planView><geometry s="0" x="{}" y="{y}" hdg="{h}" length="100"><line/></geometry></planView>
              <lanes><laneSection s="0">{}{center}<right>{}{}</right></laneSection></lanes>
            </road>"#,
            100.0 + x,
            left(Some(0), None),
            lane(-1, 3.5, Some(-1), None),
            lane(-2, 3.5, Some(-2), None),
        );
        let road3 = format!(
            r#"<road id="3" length="50" junction="-1">
              <planView><geometry s="0" x="{far}" y="-200" hdg="0" length="50"><line/></geometry></planView>
              <lanes><laneSection s="0">{center}<right>{}</right></laneSection></lanes>
            </road>"#,
            lane(-1, 3.5, None, None),
        );
        format!(
            r#"<?xml version="1.0"?><OpenDRIVE><header revMajor="1" revMinor="6"/>{road1}{road2}{road3}</OpenDRIVE>"#
        )
    }

    fn chains(list: &[(&str, &[&str])]) -> Vec<RoadChain> {
        list.iter()
            .map(|(n, r)| RoadChain {
                name: n.to_string(),
                roads: r.iter().map(|s| s.to_string()).collect(),
            })
            .collect()
    }

    fn read_str(text: &str, list: &[(&str, &[&str])]) -> Result<Vec<Carriageway>> {
        carriageways(&xodr::load_str(text).unwrap(), &chains(list))
    }

    #[test]
    fn both_sides_of_a_curved_road_become_two_carriageways() {
        let cws = read_str(
            &xodr(0.0),
            &[("east", &["-1", "-2"]), ("west", &["2", "1"])],
        )
        .unwrap();
        let (east, west) = (&cws[0], &cws[1]);
        let arc = 200.0;
        for cw in [east, west] {
            assert!(
                (cw.line.length() - (200.0 + arc)).abs() < 0.05,
                "{}",
                cw.line.length()
            );
        }
        // eastbound: the reference line is the road's; the third lane from the second section on
        let on = east.line.project((50.0, 0.0));
        assert!(on.d.abs() < 1e-3 && (on.s - 50.0).abs() < 1e-3, "{on:?}");
        let widths: Vec<f64> = east.lanes.iter().map(|l| l.width_m).collect();
        assert_eq!(widths, vec![3.5, 3.5, 3.6]);
        let third = &east.lanes[2].stretches;
        assert_eq!(third.len(), 1, "{third:?}");
        assert!((third[0].from_s - 100.0).abs() < 0.05 && (third[0].to_s - 300.0).abs() < 0.05);
        assert_eq!(third[0].kind, "auxiliary");
        // on the curve, 1 m right of the centre line is 1 m into the eastbound lanes (outside the
        // curve) and -1 m, beside the westbound ones, which run the other way
        let (c, r) = ((100.0, 500.0), 500.0);
        let a = 0.2f64;
        let p = (c.0 + (r + 1.0) * a.sin(), c.1 - (r + 1.0) * a.cos());
        let (pe, pw) = (east.line.project(p), west.line.project(p));
        assert!(
            (pe.d - 1.0).abs() < 0.01 && (pe.s - 200.0).abs() < 0.05,
            "{pe:?}"
        );
        assert!(
            (pw.d + 1.0).abs() < 0.01 && (pw.s - 200.0).abs() < 0.05,
            "{pw:?}"
        );
        assert!(west
            .lanes
            .iter()
            .all(|l| l.stretches.is_empty() && l.width_m == 3.5));
    }

    #[test]
    fn bad_chains_and_far_maps_are_refused_with_the_reason() {
        let text = xodr(0.0);
        for (list, why) in [
            (vec![("east", &["-9"][..])], "no road \"9\""),
            (vec![("east", &["-1", "-3"][..])], "does not lead into"),
            (
                vec![("east", &["-3"][..]), ("west", &["3"][..])],
                "no drivable lanes against",
            ),
            (
                vec![("east", &["-1", "-2"][..]), ("east", &["2", "1"][..])],
                "named twice",
            ),
            (
                vec![("a", &["-1", "-2"][..]), ("b", &["-1"][..])],
                "overlap",
            ),
        ] {
            let e = format!("{:#}", read_str(&text, &list).unwrap_err());
            assert!(e.contains(why), "{list:?}: {e}");
        }
        let e = format!(
            "{:#}",
            read_str(&xodr(40_000.0), &[("far", &["-3"])]).unwrap_err()
        );
        assert!(e.contains("from the map's origin"), "{e}");
    }
}
