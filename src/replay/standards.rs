//! What form a replay's messages take: the ingest JSON, or the recording re-encoded as the object
//! lists roadside units send, SAE J3224 SDSM (JSON) or ETSI CPM (UPER, binary WebSocket
//! messages), through the daemon's own site map. So an operator can check, on their own
//! recording, that a tracker speaking a standard gets the predictions the road frame gets.
//!
//! Each frame becomes one message of the frame's send time: each row's world position (a road-
//! frame row is placed on the map's first carriageway, a site-frame row is already in the local
//! frame) turned into WGS84, then into east/north offsets from the message's reference position
//! (the frame's centroid, rounded to the standards' 1e-7 degree), with the row's own time, and
//! its heading and speed as a velocity where the recording has them. Ids must fit the standards'
//! 16-bit object ids; the daemon names them `source:id`, which [`Sender::id_prefix`] undoes.

use std::sync::Arc;

use anyhow::{bail, ensure, Context, Result};
use tokio_tungstenite::tungstenite::Message;

use super::plan::Frame as Batch;
use crate::ingest::{cpm, sdsm, WireId, WireUpdate};
use crate::site::{Frame, Site};

/// The SDSM `source_id` and the CPM `stationId` a replay sends as.
const SDSM_SOURCE: &str = "replay";
const CPM_STATION: u32 = 1;

/// The form of a replay's messages.
#[derive(Debug, Clone, Default)]
pub enum Sender {
    #[default]
    Json,
    Sdsm(Arc<Site>),
    Cpm(Arc<Site>),
}

impl Sender {
    /// `json`, or `sdsm` / `cpm` through the site map of the daemon's config (`site`).
    pub fn new(form: &str, site: Option<Site>) -> Result<Sender> {
        let geo = |site: Option<Site>| -> Result<Arc<Site>> {
            let s = site.with_context(|| {
                format!("--send {form} needs the daemon's site map: --site-config CONFIG.toml")
            })?;
            ensure!(
                s.frame.wgs84_of_local(0.0, 0.0).is_some(),
                "--send {form}: the site map is not georeferenced (site.origin)"
            );
            Ok(Arc::new(s))
        };
        Ok(match form {
            "json" => Sender::Json,
            "sdsm" => Sender::Sdsm(geo(site)?),
            "cpm" => Sender::Cpm(geo(site)?),
            _ => bail!("--send {form:?}: json, sdsm or cpm"),
        })
    }

    pub fn name(&self) -> &'static str {
        match self {
            Sender::Json => "json",
            Sender::Sdsm(_) => "sdsm",
            Sender::Cpm(_) => "cpm",
        }
    }

    /// The earliest time (Unix s) the form can carry: a CPM's ITS clock starts in 2004 (a day
    /// after its epoch leaves room for the messages' own offsets).
    pub fn earliest_s(&self) -> f64 {
        match self {
            Sender::Cpm(_) => (cpm::ITS_EPOCH_UNIX_S + 86_400) as f64,
            _ => 0.0,
        }
    }

    /// What the daemon puts before a recording's id.
    pub fn id_prefix(&self) -> Option<String> {
        match self {
            Sender::Json => None,
            Sender::Sdsm(_) => Some(format!("{SDSM_SOURCE}:")),
            Sender::Cpm(_) => Some(format!("{CPM_STATION}:")),
        }
    }

    /// One frame as a WebSocket message of this form.
    pub fn message(&self, f: &Batch) -> Result<Message> {
        Ok(match self {
            Sender::Json => Message::Text(f.text()?.into()),
            Sender::Sdsm(site) => {
                let (ref_pos, objects) = objects(site, &f.updates)?;
                let v = sdsm::encode(SDSM_SOURCE, f.at, ref_pos, &objects)?;
                Message::Text(v.to_string().into())
            }
            Sender::Cpm(site) => {
                let (ref_pos, objects) = objects(site, &f.updates)?;
                Message::Binary(cpm::encode(CPM_STATION, f.at, ref_pos, &objects)?.into())
            }
        })
    }
}

/// A frame's rows as objects east/north of their centroid, and that reference position.
fn objects(site: &Site, updates: &[WireUpdate]) -> Result<((f64, f64), Vec<cpm::Object>)> {
    let lat_lons = updates
        .iter()
        .map(|u| {
            let (e, n) = world(site, u)?;
            site.frame
                .wgs84_of_local(e, n)
                .context("the site map is not georeferenced")
        })
        .collect::<Result<Vec<(f64, f64)>>>()?;
    let n = lat_lons.len().max(1) as f64;
    let round = |d: f64| (d * 1e7).round() / 1e7;
    let ref_pos = (
        round(lat_lons.iter().map(|p| p.0).sum::<f64>() / n),
        round(lat_lons.iter().map(|p| p.1).sum::<f64>() / n),
    );
    let at_ref = Frame::new(Some(ref_pos), 0.0);
    let objects = updates
        .iter()
        .zip(lat_lons)
        .map(|(u, (lat, lon))| {
            let (east, north) = at_ref.local_of_wgs84(lat, lon).expect("georeferenced");
            Ok(cpm::Object {
                id: object_id(&u.id)?,
                t: u.t,
                east,
                north,
                velocity: velocity(u),
            })
        })
        .collect::<Result<_>>()?;
    Ok((ref_pos, objects))
}

/// A row's position in the site's local frame.
fn world(site: &Site, u: &WireUpdate) -> Result<(f64, f64)> {
    match (u.e, u.n, u.x, u.y) {
        (Some(e), Some(n), _, _) => Ok((e, n)),
        (_, _, Some(x), Some(y)) => {
            let w = site.world(0, x, y, (0.0, 0.0, 0.0));
            Ok((w.e, w.n))
        }
        _ => bail!("a replayed row without a position"),
    }
}

fn object_id(id: &WireId) -> Result<u16> {
    match id {
        WireId::Int(i) => u16::try_from(*i).with_context(|| {
            format!("vehicle id {i} does not fit the 16-bit object id of an SDSM or CPM")
        }),
        WireId::Str(s) => bail!("vehicle id {s:?} is not a 16-bit object id"),
    }
}

/// East/north velocity (m/s) of a heading (degrees clockwise from north) and speed.
fn velocity(u: &WireUpdate) -> Option<(f64, f64)> {
    let (h, v) = (u.heading?.to_radians(), u.speed?);
    Some((v * h.sin(), v * h.cos()))
}
