//! The site layer, between ingest and the scene: the site map, its frames, and map matching.
//!
//! Updates come in one of three frames ([`crate::ingest::Position`]): the road frame (`x`, `y`,
//! NGSIM's: already straightened), the site's local metric frame (`e`, `n`) or WGS84 (`lat`,
//! `lon`). This layer turns every one of them into the straightened frame of one carriageway —
//! `x` = offset from its left edge, `y` = arc length along it, its lane — which is exactly the
//! NGSIM frame the model was trained in, so the scene and the model never see a map. Each
//! carriageway is its own scene for the neighbour grid (no neighbours across the median). On the
//! way out, [`Site::world`] takes a predicted point back to the local frame and WGS84, with its
//! covariance rotated into that frame.
//!
//! A map is a GeoJSON file ([`map`]) or an OpenDRIVE file with the carriageways named in the
//! config ([`opendrive`]); both give the same [`Carriageway`]s under the same checks.
//!
//! Without a map (`site.map_file` empty) there is one carriageway, the road of `lanes.edges_m`, and
//! only road-frame updates are accepted. With a map, road-frame updates are on its first
//! carriageway, and must lie on it as a matched position must (else off the map, tracked but not
//! predicted).

pub mod frames;
pub mod line;
pub mod map;
pub mod matching;
pub mod opendrive;

use std::path::Path;

use anyhow::{bail, Context, Result};

use crate::config::{LaneConfig, Limits, SiteConfig};
use crate::ingest::{lane_from_x, Observed, Position, Reject, Update};
pub use frames::Frame;
pub use map::{Carriageway, MapFrame};
pub use matching::{unplaced, Matched};

/// A loaded site map, shared read-only by ingest and publication.
#[derive(Debug, Clone)]
pub struct Site {
    pub frame: Frame,
    pub carriageways: Vec<Carriageway>,
    pub max_offset_m: f64,
    pub max_heading_deviation_deg: f64,
}

/// A predicted point in the local frame (and WGS84 when georeferenced), its covariance rotated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorldPoint {
    pub e: f64,
    pub n: f64,
    pub sigma_e: f64,
    pub sigma_n: f64,
    pub rho: f64,
    pub lat_lon: Option<(f64, f64)>,
}

impl Site {
    /// The map of `cfg`, or None without one. Refused with the file, feature and reason.
    pub fn load(cfg: &SiteConfig) -> Result<Option<Site>> {
        if cfg.map_file.is_empty() {
            return Ok(None);
        }
        let path = Path::new(&cfg.map_file);
        if cfg.map_file.ends_with(".xodr") {
            let carriageways = opendrive::read(path, &cfg.carriageways)?;
            return Ok(Some(Site::of(carriageways, cfg)));
        }
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading site map {}", path.display()))?;
        Site::from_geojson(&text, &path.display().to_string(), cfg).map(Some)
    }

    pub fn from_geojson(text: &str, what: &str, cfg: &SiteConfig) -> Result<Site> {
        let map_frame = match cfg.map_frame.as_str() {
            "wgs84" => MapFrame::Wgs84,
            "local" => MapFrame::Local,
            f => bail!("site.map_frame {f:?}: \"wgs84\" (lon/lat, RFC 7946) or \"local\" (metres)"),
        };
        let carriageways = map::read(text, what, map_frame, &Frame::of(cfg))?;
        Ok(Site::of(carriageways, cfg))
    }

    fn of(carriageways: Vec<Carriageway>, cfg: &SiteConfig) -> Site {
        Site {
            frame: Frame::of(cfg),
            carriageways,
            max_offset_m: cfg.max_offset_m,
            max_heading_deviation_deg: cfg.max_heading_deviation_deg,
        }
    }

    /// The local position of an update's position (None: it is in the road frame).
    fn local(&self, pos: &Position) -> Result<Option<(f64, f64)>, Reject> {
        match *pos {
            Position::Road { .. } => Ok(None),
            Position::Local { e, n } => Ok(Some((e, n))),
            Position::Wgs84 { lat, lon } => self
                .frame
                .local_of_wgs84(lat, lon)
                .map(Some)
                .ok_or_else(|| {
                    Reject::new(
                    "no_georeference",
                    "lat/lon needs a georeferenced site (site.origin_lat_deg, site.origin_lon_deg)",
                )
                }),
        }
    }

    /// Where a predicted point in carriageway `cw`'s straightened frame is: local position, the
    /// covariance `(sigma_x, sigma_y, rho)` rotated from (across, along) into (e, n), and WGS84.
    pub fn world(&self, cw: u16, x: f64, y: f64, cov: (f64, f64, f64)) -> WorldPoint {
        let line = &self.carriageways[cw as usize].line;
        let ((e, n), (ux, uy)) = line.point_at(y, x);
        // local = R [x, y]: the across axis is the right normal (uy, -ux), the along axis (ux, uy)
        let (sx, sy, rho) = cov;
        let (cxx, cyy, cxy) = (sx * sx, sy * sy, rho * sx * sy);
        let (r1, r2) = ((uy, -ux), (ux, uy));
        let cee = r1.0 * r1.0 * cxx + 2.0 * r1.0 * r2.0 * cxy + r2.0 * r2.0 * cyy;
        let cnn = r1.1 * r1.1 * cxx + 2.0 * r1.1 * r2.1 * cxy + r2.1 * r2.1 * cyy;
        let cen = r1.0 * r1.1 * cxx + (r1.0 * r2.1 + r1.1 * r2.0) * cxy + r2.0 * r2.1 * cyy;
        let (se, sn) = (cee.max(0.0).sqrt(), cnn.max(0.0).sqrt());
        let rho = if se > 0.0 && sn > 0.0 {
            (cen / (se * sn)).clamp(-1.0, 1.0)
        } else {
            0.0
        };
        WorldPoint {
            e,
            n,
            sigma_e: se,
            sigma_n: sn,
            rho,
            lat_lon: self.frame.wgs84_of_local(e, n),
        }
    }
}

/// Checks one element of a road-frame feed and turns it into an `Update` without a site map
/// (lanes from `lanes`): what the tests and readers use; the daemon goes through
/// [`crate::ingest::observations`] and [`matched`].
pub fn validate(
    v: serde_json::Value,
    limits: &Limits,
    lanes: &LaneConfig,
) -> Result<Update, Reject> {
    place(crate::ingest::observe(v, limits)?, None, lanes, None)
}

/// The update of an observation in its carriageway's straightened frame ([`matched`], then
/// [`Observed::placed`]).
pub fn place(
    obs: Observed,
    site: Option<&Site>,
    lanes: &LaneConfig,
    prev: Option<u16>,
) -> Result<Update, Reject> {
    let m = matched(&obs, site, lanes, prev)?;
    Ok(obs.placed(m))
}

/// Where an observation is in its carriageway's straightened frame: matched on the map, or (road
/// frame) on the first carriageway, its lane from the lane edges when not given. `prev` is the
/// vehicle's carriageway so far.
pub fn matched(
    obs: &Observed,
    site: Option<&Site>,
    lanes: &LaneConfig,
    prev: Option<u16>,
) -> Result<Matched, Reject> {
    match (&obs.pos, site) {
        (&Position::Road { x, y, lane }, Some(site)) => {
            site.place_on_first(x, y, lane, obs.pos_sigma_m)
        }
        (&Position::Road { x, y, lane }, None) => Ok(Matched {
            carriageway: 0,
            s: y,
            d: x,
            lane: lane.unwrap_or_else(|| lane_from_x(x, &lanes.edges_m)),
        }),
        (_, None) => Err(Reject::new(
            "no_map",
            "e/n and lat/lon updates need a site map (site.map_file); without one, send x and y in the road frame",
        )),
        (pos, Some(site)) => {
            let p = site.local(pos)?.expect("not the road frame");
            site.locate_within(p, obs.heading, prev, obs.pos_sigma_m)
        }
    }
}

/// Where an observation refused for its heading lies on the carriageway that heading runs against
/// (within `site.max_heading_deviation_deg` of its opposite direction): a wrong-way driver's
/// place, for its alert. None for a heading across the road, or without a heading or a map.
pub fn against(obs: &Observed, site: Option<&Site>) -> Option<Matched> {
    let (site, heading) = (site?, obs.heading?);
    let p = site.local(&obs.pos).ok()??;
    site.against(p, heading, obs.pos_sigma_m)
}

impl Observed {
    /// The update of this observation at its matched place.
    pub fn placed(self, m: Matched) -> Update {
        Update {
            id: self.id,
            t: self.t,
            x: m.d,
            y: m.s,
            lane: m.lane,
            carriageway: m.carriageway,
            length: self.length,
            class: self.class,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn ok(v: serde_json::Value) -> Result<Update, Reject> {
        validate(v, &Limits::default(), &LaneConfig::default())
    }

    #[test]
    fn road_frame_updates_take_their_lane_or_the_lane_of_their_x() {
        let u = ok(json!({"id": 7, "t": 1.0, "x": 5.0, "y": 10.0})).unwrap();
        assert_eq!((u.id.as_str(), u.lane, u.carriageway), ("7", 2, 0));
        let u =
            ok(json!({"id": "car-1", "t": 1.0, "x": 0.5, "y": 10.0, "lane": 4, "class": "car"}))
                .unwrap();
        assert_eq!((u.id.as_str(), u.lane), ("car-1", 4));
        // without a map, only the road frame is placed
        let r = ok(json!({"id": 1, "t": 1.0, "e": 1.0, "n": 0.0})).unwrap_err();
        assert_eq!(r.label, "no_map");
    }
}
