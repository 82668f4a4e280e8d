// `!(a > b)` is used on purpose: it is also true when a value is NaN, which must fail validation.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

//! deeptrack: 5 s trajectory predictions for every vehicle on a highway section.
//!
//! Data flow: [`ingest`] (validate updates) → [`site`] (map matching: every input frame to the
//! straightened frame of a carriageway) → [`scene`] (tracks, clock, tracker faults) → [`grid`]
//! (13x3 neighbour grid, model inputs) → [`model`] (tract) → [`kinematic`] baselines and
//! [`plausible`] clamps → [`quality`] (live scoring, fallback) → [`publish`] (latest tick, stream) →
//! [`view`] (what each reader gets: one serialization per format, slices per client).
//! [`scene`] holds the tracks and the sensor-time clock; [`http`], [`metrics`] and [`config`] sit beside;
//! [`server`] wires them up; [`replay`] streams a [`recording`] through a running daemon and scores it.

pub mod alerts;
pub mod api;
pub mod config;
pub mod feed;
pub mod geojson_out;
pub mod grid;
pub mod http;
pub mod ingest;
pub mod inventory;
pub mod kinematic;
pub mod metrics;
pub mod model;
pub mod mqtt;
pub mod pipeline;
pub mod plausible;
pub mod publish;
pub mod quality;
pub mod recording;
pub mod replay;
pub mod scene;
pub mod server;
pub mod site;
pub mod spare;
pub mod sync;
pub mod synth;
pub mod tracks;
pub mod view;
