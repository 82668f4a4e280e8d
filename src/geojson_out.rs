//! The latest tick as GeoJSON for GIS clients (`GET /v1/predictions?format=geojson`): one Feature a
//! predicted vehicle, its LineString from the position at `t0` through every predicted point in
//! lon/lat (RFC 7946), and the per-point times, site-frame positions and Gaussians as properties
//! (`points`, in the LineString's order after the first coordinate).
//!
//! Only a georeferenced site map has lon/lat to give; elsewhere the route refuses the format.
//! Built once per tick, on the first request for it (the worker does not pay for a format nobody
//! reads).

use geojson::{Feature, FeatureCollection, Geometry, JsonObject};
use serde_json::json;

use crate::api::{Prediction, TickResult};

/// The tick's predictions as a FeatureCollection; None when they carry no lon/lat.
pub fn collection(t: &TickResult) -> Option<FeatureCollection> {
    let features = t
        .predictions
        .iter()
        .map(feature)
        .collect::<Option<Vec<Feature>>>()?;
    let mut foreign = JsonObject::new();
    foreign.insert("tick".into(), json!(t.tick));
    foreign.insert("t0".into(), json!(t.t0));
    foreign.insert("model".into(), json!(t.model));
    Some(FeatureCollection {
        bbox: None,
        features,
        foreign_members: Some(foreign),
    })
}

fn feature(p: &Prediction) -> Option<Feature> {
    let m0 = p.map0?;
    let mut line = vec![[m0.lon?, m0.lat?]];
    let mut points = Vec::with_capacity(p.points.len());
    for q in &p.points {
        let m = q.map?;
        line.push([m.lon?, m.lat?]);
        points.push(json!({
            "t": q.t, "e": m.e, "n": m.n,
            "sigma_e": m.sigma_e, "sigma_n": m.sigma_n, "rho": m.rho,
        }));
    }
    let mut props = JsonObject::new();
    props.insert("id".into(), json!(p.id));
    props.insert("t0".into(), json!(p.t0));
    props.insert("model".into(), json!(p.model));
    props.insert("carriageway".into(), json!(p.carriageway));
    props.insert("e0".into(), json!(m0.e));
    props.insert("n0".into(), json!(m0.n));
    if p.coasted_s > 0.0 {
        props.insert("coasted_s".into(), json!(p.coasted_s));
    }
    props.insert("points".into(), serde_json::Value::Array(points));
    Some(Feature {
        bbox: None,
        geometry: Some(Geometry::new_line_string(line)),
        id: Some(geojson::feature::Id::String(p.id.clone())),
        properties: Some(props),
        foreign_members: None,
    })
}
