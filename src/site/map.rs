//! The site map: each carriageway (one direction of travel) as a reference line — its **left edge**,
//! drawn in the direction of travel — and its lanes, left to right, as widths; a ramp or auxiliary
//! lane is a lane of its carriageway that exists only between two arc lengths.
//!
//! A map is a GeoJSON FeatureCollection (drawn in QGIS or geojson.io), one LineString feature a
//! carriageway:
//!
//! ```json
//! {"type": "Feature",
//!  "properties": {"carriageway": "eastbound",
//!                 "lanes": [{"width_m": 3.66}, {"width_m": 3.66},
//!                           {"width_m": 3.66, "stretches": [
//!                               {"from_s": 120, "to_s": 480, "kind": "on_ramp"}]}]},
//!  "geometry": {"type": "LineString", "coordinates": [[e, n], ...]}}
//! ```
//!
//! Coordinates are lon/lat (RFC 7946) or metres in the site's local frame (`site.map_frame`). A map
//! that would make matching ambiguous is refused at start with the file, the feature and the
//! reason: a reference line that crosses itself, a carriageway whose right edge folds over itself
//! (a curve tighter than its width) or whose area overlaps another carriageway's.

use anyhow::{bail, ensure, Context, Result};
use geo::line_intersection::LineIntersection;
use geo::sweep::Cross;
use geo::{Coord, Intersections, Intersects, Line, LineString, Polygon};
use serde::Deserialize;

use super::frames::Frame;
use super::line::Polyline;

/// Bounds on what a map file may hold (a map is trusted config, but a typo must not hang the start).
pub const MAX_CARRIAGEWAYS: usize = 64;
pub const MAX_LANES: usize = 16;
pub const MAX_VERTICES: usize = 20_000;

/// One lane: its width and, for a ramp or auxiliary lane, the stretches where it exists (none
/// listed: the whole carriageway).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Lane {
    pub width_m: f64,
    #[serde(default)]
    pub stretches: Vec<Stretch>,
}

/// Where a lane exists, from arc length `from_s` to `to_s` (an on-ramp's acceleration lane, an
/// off-ramp's deceleration lane).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Stretch {
    pub from_s: f64,
    pub to_s: f64,
    #[serde(default)]
    pub kind: String,
}

impl Lane {
    /// Whether the lane exists at arc length `s`.
    pub fn exists_at(&self, s: f64) -> bool {
        self.stretches.is_empty() || self.stretches.iter().any(|r| r.from_s <= s && s <= r.to_s)
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Properties {
    carriageway: String,
    lanes: Vec<Lane>,
}

/// One direction of travel: its reference line (the left edge) and lanes.
#[derive(Debug, Clone)]
pub struct Carriageway {
    pub name: String,
    pub line: Polyline,
    pub lanes: Vec<Lane>,
    /// Lane edges from the left edge: `edges[0] = 0`, `edges[k]` the right edge of lane `k`.
    pub edges: Vec<f64>,
}

impl Carriageway {
    pub fn width(&self) -> f64 {
        *self.edges.last().expect("at least one lane")
    }
}

/// The map's coordinates: lon/lat or the local frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MapFrame {
    Wgs84,
    Local,
}

/// Reads and checks a GeoJSON map; `what` names the file in every error.
pub fn read(
    text: &str,
    what: &str,
    map_frame: MapFrame,
    frame: &Frame,
) -> Result<Vec<Carriageway>> {
    let gj: geojson::GeoJson = text
        .parse()
        .with_context(|| format!("{what}: not GeoJSON"))?;
    let geojson::GeoJson::FeatureCollection(fc) = gj else {
        bail!("{what}: a site map is a FeatureCollection, one LineString feature a carriageway");
    };
    ensure!(!fc.features.is_empty(), "{what}: no carriageway");
    ensure!(
        fc.features.len() <= MAX_CARRIAGEWAYS,
        "{what}: {} features, at most {MAX_CARRIAGEWAYS} carriageways",
        fc.features.len()
    );
    let mut out: Vec<Carriageway> = Vec::new();
    for (i, f) in fc.features.iter().enumerate() {
        let cw =
            carriageway(f, map_frame, frame).with_context(|| format!("{what}: feature {i}"))?;
        out.push(cw);
        // bounded as the features come: a huge map stops before all of it is checked
        let vertices: usize = out.iter().map(|c| c.line.points().len()).sum();
        ensure!(
            vertices <= MAX_VERTICES,
            "{what}: more than {MAX_VERTICES} vertices in all"
        );
    }
    check_all(&out).with_context(|| what.to_string())?;
    Ok(out)
}

/// The checks across a map's carriageways: the vertex bound, unique names, no overlaps.
pub fn check_all(cws: &[Carriageway]) -> Result<()> {
    let vertices: usize = cws.iter().map(|c| c.line.points().len()).sum();
    ensure!(
        vertices <= MAX_VERTICES,
        "more than {MAX_VERTICES} vertices in all"
    );
    for (i, cw) in cws.iter().enumerate() {
        if cws[..i].iter().any(|c| c.name == cw.name) {
            bail!("carriageway {:?} is named twice", cw.name);
        }
    }
    check_overlaps(cws).context("lanes overlap")
}

fn carriageway(f: &geojson::Feature, map_frame: MapFrame, frame: &Frame) -> Result<Carriageway> {
    let props = f.properties.clone().context("no properties")?;
    let p: Properties = serde_json::from_value(serde_json::Value::Object(props)).context(
        "properties must be {\"carriageway\": name, \"lanes\": [{\"width_m\": ..}, ..]}",
    )?;
    let name = p.carriageway;
    ensure!(
        (1..=64).contains(&name.len()),
        "carriageway name must be 1..=64 characters"
    );
    let geom = f.geometry.as_ref().context("no geometry")?;
    let geojson::GeometryValue::LineString { coordinates } = &geom.value else {
        bail!("carriageway {name:?}: the geometry must be a LineString (its left edge, in the direction of travel)");
    };
    let mut pts = Vec::with_capacity(coordinates.len());
    for c in coordinates {
        let c = c.as_slice();
        ensure!(
            c.len() >= 2,
            "carriageway {name:?}: a position needs two numbers"
        );
        pts.push(
            to_local(c[0], c[1], map_frame, frame)
                .with_context(|| format!("carriageway {name:?}"))?,
        );
    }
    let line = Polyline::new(pts).with_context(|| format!("carriageway {name:?}"))?;
    Carriageway::checked(name, line, p.lanes)
}

impl Carriageway {
    /// A carriageway of reference line `line` and `lanes`, refused where matching on it would be
    /// ambiguous: a line that crosses itself, or an outline that folds (every map format's rule).
    pub fn checked(name: String, line: Polyline, lanes: Vec<Lane>) -> Result<Carriageway> {
        let edges = lane_edges(&lanes).with_context(|| format!("carriageway {name:?}"))?;
        let cw = Carriageway {
            name,
            line,
            lanes,
            edges,
        };
        simple(&cw.line.points(), "its reference line")
            .with_context(|| format!("carriageway {:?}", cw.name))?;
        let mut ring = outline(&cw);
        ring.push(ring[0]);
        simple(
            &ring,
            "its outline (a curve tighter than the carriageway is wide folds it)",
        )
        .with_context(|| format!("carriageway {:?}", cw.name))?;
        Ok(cw)
    }
}

fn to_local(a: f64, b: f64, map_frame: MapFrame, frame: &Frame) -> Result<(f64, f64)> {
    ensure!(a.is_finite() && b.is_finite(), "a coordinate is not finite");
    match map_frame {
        MapFrame::Local => {
            // the bound of local positions in updates: squared distances stay far from overflow
            let max = crate::ingest::LOCAL_MAX_M;
            ensure!(
                a.abs() <= max && b.abs() <= max,
                "[{a}, {b}] is outside the local frame's ±{max} m"
            );
            Ok((a, b))
        }
        MapFrame::Wgs84 => {
            ensure!(
                (-180.0..=180.0).contains(&a) && (-90.0..=90.0).contains(&b),
                "[{a}, {b}] is not [lon, lat]"
            );
            frame
                .local_of_wgs84(b, a)
                .context("a lon/lat map needs site.origin_lat_deg and site.origin_lon_deg")
        }
    }
}

fn lane_edges(lanes: &[Lane]) -> Result<Vec<f64>> {
    ensure!(
        (1..=MAX_LANES).contains(&lanes.len()),
        "1..={MAX_LANES} lanes"
    );
    let mut edges = vec![0.0];
    for (k, l) in lanes.iter().enumerate() {
        ensure!(
            l.width_m.is_finite() && (0.5..=10.0).contains(&l.width_m),
            "lane {}: width_m must be within 0.5..=10 m",
            k + 1
        );
        ensure!(
            l.stretches.len() <= 16,
            "lane {}: at most 16 stretches",
            k + 1
        );
        for r in &l.stretches {
            ensure!(
                r.from_s.is_finite() && r.to_s.is_finite() && r.from_s < r.to_s,
                "lane {}: a stretch's from_s must be below its to_s",
                k + 1
            );
            ensure!(
                r.kind.len() <= 32,
                "lane {}: kind longer than 32 characters",
                k + 1
            );
        }
        edges.push(edges[k] + l.width_m);
    }
    Ok(edges)
}

/// A segment of a line, numbered so that neighbours along the line can be told apart.
#[derive(Clone, Copy)]
struct Seg {
    line: Line<f64>,
    k: usize,
}

impl Cross for Seg {
    type Scalar = f64;
    fn line(&self) -> Line<f64> {
        self.line
    }
}

fn segs(pts: &[(f64, f64)]) -> Vec<Seg> {
    pts.windows(2)
        .enumerate()
        .map(|(k, w)| Seg {
            line: Line::new(Coord::from(w[0]), Coord::from(w[1])),
            k,
        })
        .collect()
}

/// No two segments of the line meet except consecutive ones at their shared vertex.
fn simple(pts: &[(f64, f64)], what: &str) -> Result<()> {
    let last = pts.len().saturating_sub(2);
    let closed = pts.len() > 3 && pts.first() == pts.last();
    for (a, b, x) in Intersections::from_iter(segs(pts)) {
        let (i, j) = (a.k.min(b.k), a.k.max(b.k));
        let adjacent = j - i == 1 || (closed && i == 0 && j == last);
        if adjacent && matches!(x, LineIntersection::SinglePoint { .. }) {
            continue;
        }
        let at = match x {
            LineIntersection::SinglePoint { intersection, .. } => intersection,
            LineIntersection::Collinear { intersection } => intersection.start,
        };
        bail!(
            "{what} crosses itself at ({:.2}, {:.2}) (segments {} and {})",
            at.x,
            at.y,
            a.k,
            b.k
        );
    }
    Ok(())
}

/// The outline of a carriageway: its left edge out, its right edge back.
fn outline(cw: &Carriageway) -> Vec<(f64, f64)> {
    let mut ring: Vec<(f64, f64)> = cw.line.points();
    ring.extend(cw.line.offset(cw.width()).into_iter().rev());
    ring
}

/// The carriageway's area, 1 cm inside its edges: two directions that share a centre line (an
/// OpenDRIVE road's two sides) touch without overlapping, to within a float's rounding.
fn area(cw: &Carriageway) -> Polygon<f64> {
    let inset = OVERLAP_TOLERANCE_M.min(cw.width() / 4.0);
    let mut ring: Vec<(f64, f64)> = cw.line.offset(inset);
    ring.extend(cw.line.offset(cw.width() - inset).into_iter().rev());
    Polygon::new(LineString::from(ring), vec![])
}

/// Carriageways may overlap by this much (their edges' rounding).
pub const OVERLAP_TOLERANCE_M: f64 = 0.01;

fn check_overlaps(cws: &[Carriageway]) -> Result<()> {
    let areas: Vec<Polygon<f64>> = cws.iter().map(area).collect();
    for i in 0..cws.len() {
        for j in i + 1..cws.len() {
            if areas[i].intersects(&areas[j]) {
                bail!(
                    "carriageways {:?} and {:?} overlap (a ramp that runs beside a carriageway is a lane of it)",
                    cws[i].name,
                    cws[j].name
                );
            }
        }
    }
    Ok(())
}
