//! What a reader receives of a tick: serialized once per *format*, cut per client by *selection*.
//!
//! A stream filter has two halves. The **format** (`horizons`, `decimals`) changes every number's
//! text, so it needs its own serialization: each vehicle's prediction is serialized once per tick and
//! format into one shared buffer ([`Fragments`]) by the first reader that asks for it (the
//! inference worker publishes the tick unserialized: serialization is off the tick's path). At most
//! `server.max_stream_formats` formats besides the full one are served at once ([`Formats`]). The **selection** (`ids`, `y_min`/`y_max`,
//! `predictions_only`) only picks fragments: a client's message is a list of slices of the shared
//! buffer ([`Published::view`]), copied once into the socket's frames. So 250 clients with 250
//! distinct `y_min` cost 250 concatenations, not 250 serializations of every vehicle, and no client
//! holds a private copy of the tick.
//!
//! `StreamFilter::apply` is the same view built with serde from a filtered `TickResult`: the
//! reference the fragments are tested against, byte for byte.

use std::borrow::Cow;
use std::collections::{HashMap, HashSet};
use std::ops::Range;
use std::sync::{Arc, Mutex, OnceLock};

use bytes::Bytes;
use serde::{Deserialize, Serialize};

use crate::api::{MapPoint, Prediction, TickResult};

/// How the numbers of a prediction are written: which horizon steps, how many decimals.
#[derive(Debug, Clone, Default, PartialEq, Eq, Hash)]
pub struct Format {
    /// Steps kept (0-based, sorted, unique); None: all.
    pub horizons: Option<Vec<usize>>,
    pub decimals: Option<u32>,
}

impl Format {
    /// Every step at full precision: what unfiltered streams and `GET /v1/predictions` serve.
    pub fn is_full(&self) -> bool {
        self.horizons.is_none() && self.decimals.is_none()
    }

    fn round(&self, x: f64) -> f64 {
        self.decimals.map_or(x, |d| round_to(x, d as i32))
    }

    /// Degrees keep five more decimals than metres (1e-5 degree is about a metre).
    fn map_point(&self, m: MapPoint) -> MapPoint {
        let deg = |x: f64| self.decimals.map_or(x, |d| round_to(x, d as i32 + 5));
        MapPoint {
            e: self.round(m.e),
            n: self.round(m.n),
            sigma_e: self.round(m.sigma_e),
            sigma_n: self.round(m.sigma_n),
            rho: self.round(m.rho),
            lat: m.lat.map(deg),
            lon: m.lon.map(deg),
        }
    }

    /// A prediction in this format (the one place the rounding rule lives); the full format
    /// borrows it as it is.
    pub fn prediction<'a>(&self, p: &'a Prediction) -> Cow<'a, Prediction> {
        if self.is_full() {
            return Cow::Borrowed(p);
        }
        let pts = match &self.horizons {
            Some(h) => h.iter().filter_map(|&k| p.points.get(k).cloned()).collect(),
            None => p.points.clone(),
        };
        Cow::Owned(Prediction {
            id: p.id.clone(),
            t0: p.t0,
            x0: self.round(p.x0),
            y0: self.round(p.y0),
            carriageway: p.carriageway.clone(),
            map0: p.map0.map(|m| self.map_point(m)),
            points: pts
                .into_iter()
                .map(|mut q| {
                    q.x = self.round(q.x);
                    q.y = self.round(q.y);
                    q.sigma_x = self.round(q.sigma_x);
                    q.sigma_y = self.round(q.sigma_y);
                    q.rho = self.round(q.rho);
                    q.t = (q.t * 1e6).round() / 1e6;
                    q.map = q.map.map(|m| self.map_point(m));
                    q
                })
                .collect(),
            model: p.model.clone(),
            expert: p.expert.clone(),
            coasted_s: p.coasted_s,
        })
    }
}

/// `x` rounded to `decimals` decimal places: the one rounding rule of published numbers (stream
/// formats here, the site map's millimetres in [`crate::pipeline`]).
pub fn round_to(x: f64, decimals: i32) -> f64 {
    // the usual precisions from a table: this runs for every field of every published point
    const SCALES: [f64; 11] = [1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10];
    let s = match usize::try_from(decimals) {
        Ok(d) if d < SCALES.len() => SCALES[d],
        _ => 10f64.powi(decimals),
    };
    (x * s).round() / s
}

/// One tick in one format: every prediction and every not-predicted entry serialized into one
/// buffer, and where each one lies in it.
#[derive(Debug)]
pub struct Fragments {
    buf: Bytes,
    predictions: Vec<Range<usize>>,
    not_predicted: Vec<Range<usize>>,
    /// `{"tick":..,"t0":..,"model":..,"tracked":..,"predictions":[`
    head: Bytes,
    /// The tick's alerts as one JSON array (the same in every format and selection).
    alerts: Bytes,
}

#[derive(Serialize)]
struct Head<'a> {
    tick: i64,
    t0: f64,
    model: &'a str,
    tracked: usize,
}

fn push_json<T: Serialize>(buf: &mut Vec<u8>, v: &T) -> Range<usize> {
    let a = buf.len();
    serde_json::to_writer(&mut *buf, v).expect("serializable");
    a..buf.len()
}

impl Fragments {
    pub fn build(t: &TickResult, f: &Format) -> Fragments {
        let mut buf = Vec::with_capacity(t.predictions.len() * 256);
        let predictions = t
            .predictions
            .iter()
            .map(|p| push_json(&mut buf, &*f.prediction(p)))
            .collect();
        let not_predicted = t
            .not_predicted
            .iter()
            .map(|n| push_json(&mut buf, n))
            .collect();
        let mut head = serde_json::to_vec(&Head {
            tick: t.tick,
            t0: t.t0,
            model: &t.model,
            tracked: t.tracked,
        })
        .expect("serializable");
        head.pop(); // the closing brace
        head.extend_from_slice(b",\"predictions\":[");
        Fragments {
            buf: buf.into(),
            predictions,
            not_predicted,
            head: head.into(),
            alerts: serde_json::to_vec(&t.alerts).expect("serializable").into(),
        }
    }

    /// The message of the chosen entries, as slices (no copy of the shared buffer), with the
    /// tick's alerts or an empty list.
    fn assemble(
        &self,
        preds: impl Iterator<Item = usize>,
        nots: impl Iterator<Item = usize>,
        alerts: bool,
    ) -> Vec<Bytes> {
        let mut out = vec![self.head.clone()];
        self.list(&mut out, &self.predictions, preds);
        out.push(Bytes::from_static(b"],\"not_predicted\":["));
        self.list(&mut out, &self.not_predicted, nots);
        out.push(Bytes::from_static(b"],\"alerts\":"));
        out.push(match alerts {
            true => self.alerts.clone(),
            false => Bytes::from_static(b"[]"),
        });
        out.push(Bytes::from_static(b"}"));
        out
    }

    fn list(
        &self,
        out: &mut Vec<Bytes>,
        ranges: &[Range<usize>],
        chosen: impl Iterator<Item = usize>,
    ) {
        for (n, i) in chosen.enumerate() {
            if n > 0 {
                out.push(Bytes::from_static(b","));
            }
            out.push(self.buf.slice(ranges[i].clone()));
        }
    }
}

/// A format's fragments, built by the first client that needs them.
type Lazy = Arc<OnceLock<Arc<Fragments>>>;

/// One tick as readers get it: the full text (shared by `GET /v1/predictions` and unfiltered
/// streams) and the fragments of each format asked for. Nothing is serialized when the tick is
/// published: the first reader of a format builds it (so the tick's duration holds no JSON, and a
/// tick nobody reads costs none).
#[derive(Debug)]
pub struct Published {
    pub tick: Arc<TickResult>,
    text: OnceLock<Bytes>,
    full: OnceLock<Arc<Fragments>>,
    /// Other formats, built on first use; as many as [`Formats`] lets clients hold.
    others: Mutex<Vec<(Format, Lazy)>>,
    /// Observes the full text's size once, when it is built.
    sizes: Option<prometheus::Histogram>,
}

impl Published {
    pub fn new(tick: Arc<TickResult>) -> Published {
        Published {
            tick,
            text: OnceLock::new(),
            full: OnceLock::new(),
            others: Mutex::new(Vec::new()),
            sizes: None,
        }
    }

    /// The same, observing the full text's size in `sizes` when a reader first builds it.
    pub fn measured(tick: Arc<TickResult>, sizes: prometheus::Histogram) -> Published {
        Published {
            sizes: Some(sizes),
            ..Published::new(tick)
        }
    }

    /// The full text: every prediction, not-predicted entry and alert, at full precision.
    pub fn text(&self) -> &Bytes {
        self.text.get_or_init(|| {
            let t = &self.tick;
            let text: Bytes = self
                .full()
                .assemble(0..t.predictions.len(), 0..t.not_predicted.len(), true)
                .concat()
                .into();
            if let Some(h) = &self.sizes {
                h.observe(text.len() as f64);
            }
            text
        })
    }

    fn full(&self) -> &Arc<Fragments> {
        self.full
            .get_or_init(|| Arc::new(Fragments::build(&self.tick, &Format::default())))
    }

    fn fragments(&self, f: &Format) -> Arc<Fragments> {
        if f.is_full() {
            return self.full().clone();
        }
        let cell = {
            let mut o = crate::sync::lock(&self.others);
            match o.iter().find(|(k, _)| k == f) {
                Some((_, c)) => c.clone(),
                None => {
                    let c = Arc::new(OnceLock::new());
                    o.push((f.clone(), c.clone()));
                    c
                }
            }
        };
        // built outside the lock: clients of other formats do not wait for this one
        cell.get_or_init(|| Arc::new(Fragments::build(&self.tick, f)))
            .clone()
    }

    /// The message of the predictions `keep` selects, in the full format and without the
    /// not-predicted entries and alerts (the MQTT publisher's per-carriageway messages: alerts
    /// have their own topic).
    pub fn subset(&self, keep: impl Fn(&Prediction) -> bool) -> Vec<Bytes> {
        let t = &self.tick;
        let preds = t.predictions.iter().enumerate();
        let preds = preds.filter(|(_, p)| keep(p)).map(|(i, _)| i);
        self.full().assemble(preds, std::iter::empty(), false)
    }

    /// A client's message: the parts to send, in order.
    pub fn view(&self, filter: &StreamFilter) -> Vec<Bytes> {
        if filter.is_identity() {
            return vec![self.text().clone()];
        }
        let fr = self.fragments(&filter.format);
        let t = &self.tick;
        let preds = t
            .predictions
            .iter()
            .enumerate()
            .filter(|(_, p)| filter.keeps(&p.id) && filter.keeps_y(p.y0))
            .map(|(i, _)| i);
        let nots = t
            .not_predicted
            .iter()
            .enumerate()
            .filter(|(_, n)| !filter.predictions_only && filter.keeps(&n.id))
            .map(|(i, _)| i);
        fr.assemble(preds, nots, true)
    }
}

/// The formats clients hold now (one count per format), capped at `server.max_stream_formats`.
pub struct Formats {
    max: usize,
    held: Mutex<HashMap<Format, usize>>,
}

/// A client's claim on its format; given back when dropped.
pub struct FormatLease {
    table: Arc<Formats>,
    format: Option<Format>,
}

impl Formats {
    pub fn new(max: usize) -> Arc<Formats> {
        Arc::new(Formats {
            max,
            held: Mutex::new(HashMap::new()),
        })
    }

    /// A lease on `f`; None when it would be one format too many (the full format always fits).
    pub fn lease(self: &Arc<Self>, f: &Format) -> Option<FormatLease> {
        if f.is_full() {
            return Some(FormatLease {
                table: self.clone(),
                format: None,
            });
        }
        let mut h = crate::sync::lock(&self.held);
        if !h.contains_key(f) && h.len() >= self.max {
            return None;
        }
        *h.entry(f.clone()).or_insert(0) += 1;
        Some(FormatLease {
            table: self.clone(),
            format: Some(f.clone()),
        })
    }
}

impl Drop for FormatLease {
    fn drop(&mut self) {
        let Some(f) = self.format.take() else { return };
        let mut h = crate::sync::lock(&self.table.held);
        if let Some(n) = h.get_mut(&f) {
            *n -= 1;
            if *n == 0 {
                h.remove(&f);
            }
        }
    }
}

/// What a stream client asked for (query string); every part optional.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamQuery {
    /// Vehicle ids, comma-separated.
    pub ids: Option<String>,
    /// Along-road range of the vehicle's position at t0, metres.
    pub y_min: Option<f64>,
    pub y_max: Option<f64>,
    /// Horizon steps to keep (1..=25, comma-separated; 5,10,15,20,25 = the 1..5 s points).
    pub horizons: Option<String>,
    /// Decimal places of every number (0..=6).
    pub decimals: Option<u32>,
    /// Leave out the vehicles that were not predicted.
    pub predictions_only: Option<bool>,
    /// The WebSocket token (read by the auth layer).
    pub access_token: Option<String>,
}

/// A parsed subscription: a selection and a format.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StreamFilter {
    ids: Option<HashSet<String>>,
    y: Option<(f64, f64)>,
    pub format: Format,
    predictions_only: bool,
}

fn parse_ids(s: &str) -> Result<HashSet<String>, String> {
    let set: HashSet<String> = s
        .split(',')
        .map(str::trim)
        .filter(|x| !x.is_empty())
        .map(String::from)
        .collect();
    if set.len() > 10_000 {
        return Err("at most 10000 ids".into());
    }
    Ok(set)
}

fn parse_horizons(s: &str, fut_len: usize) -> Result<Vec<usize>, String> {
    let mut v = Vec::new();
    for p in s.split(',').map(str::trim).filter(|x| !x.is_empty()) {
        let k: usize = p
            .parse()
            .map_err(|_| format!("horizon {p:?} is not a step"))?;
        if !(1..=fut_len).contains(&k) {
            return Err(format!("horizons are steps 1..={fut_len}"));
        }
        v.push(k - 1);
    }
    v.sort_unstable();
    v.dedup();
    Ok(v)
}

impl StreamFilter {
    pub fn parse(q: &StreamQuery, fut_len: usize) -> Result<StreamFilter, String> {
        let ids = q.ids.as_deref().map(parse_ids).transpose()?;
        if q.y_min.is_some_and(f64::is_nan) || q.y_max.is_some_and(f64::is_nan) {
            return Err("y_min and y_max must be numbers (metres)".into());
        }
        let y = match (q.y_min, q.y_max) {
            (None, None) => None,
            (a, b) => {
                let (a, b) = (a.unwrap_or(f64::NEG_INFINITY), b.unwrap_or(f64::INFINITY));
                if a > b {
                    return Err("y_min must not exceed y_max".into());
                }
                Some((a, b))
            }
        };
        let horizons = q
            .horizons
            .as_deref()
            .map(|s| parse_horizons(s, fut_len))
            .transpose()?;
        if q.decimals.is_some_and(|d| d > 6) {
            return Err("decimals must be 0..=6".into());
        }
        Ok(StreamFilter {
            ids,
            y,
            format: Format {
                horizons,
                decimals: q.decimals,
            },
            predictions_only: q.predictions_only.unwrap_or(false),
        })
    }

    pub fn is_identity(&self) -> bool {
        *self == StreamFilter::default()
    }

    fn keeps(&self, id: &str) -> bool {
        self.ids.as_ref().is_none_or(|s| s.contains(id))
    }

    fn keeps_y(&self, y0: f64) -> bool {
        self.y.is_none_or(|(a, b)| y0 >= a && y0 <= b)
    }

    /// The client's view of a tick, built with serde (the reference for [`Published::view`]).
    pub fn apply(&self, t: &TickResult) -> TickResult {
        TickResult {
            tick: t.tick,
            t0: t.t0,
            model: t.model.clone(),
            tracked: t.tracked,
            predictions: t
                .predictions
                .iter()
                .filter(|p| self.keeps(&p.id) && self.keeps_y(p.y0))
                .map(|p| self.format.prediction(p).into_owned())
                .collect(),
            not_predicted: if self.predictions_only {
                Vec::new()
            } else {
                t.not_predicted
                    .iter()
                    .filter(|n| self.keeps(&n.id))
                    .cloned()
                    .collect()
            },
            alerts: t.alerts.clone(),
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::api::{NotPredicted, Point};

    pub(crate) fn tick(n: usize) -> TickResult {
        TickResult {
            tick: 42,
            t0: 8.4,
            model: "deeptrack-test".into(),
            tracked: n + 2,
            predictions: (0..n)
                .map(|i| Prediction {
                    id: format!("src/{i}"),
                    t0: 8.4,
                    x0: 1.0 + i as f64 / 3.0,
                    y0: 10.0 * i as f64 + 0.123456789,
                    carriageway: None,
                    map0: None,
                    points: (1..=25)
                        .map(|k| Point {
                            t: 8.4 + 0.2 * k as f64,
                            x: 1.0 + i as f64 / 7.0,
                            y: 10.0 * i as f64 + k as f64 / 3.0,
                            sigma_x: 0.1 * k as f64 / 3.0,
                            sigma_y: 0.2 * k as f64 / 7.0,
                            rho: 0.01 * i as f64 / 3.0,
                            map: None,
                        })
                        .collect(),
                    model: if i % 3 == 0 {
                        "cv".into()
                    } else {
                        "network".into()
                    },
                    expert: None,
                    coasted_s: if i % 4 == 1 { 0.4 } else { 0.0 },
                })
                .collect(),
            not_predicted: vec![
                NotPredicted {
                    id: "src/a".into(),
                    reason: "short_history".into(),
                },
                NotPredicted {
                    id: "src/3".into(),
                    reason: "stale".into(),
                },
            ],
            alerts: vec![crate::api::Alert {
                id: "conflict-7".into(),
                kind: crate::api::AlertKind::Conflict,
                state: crate::api::AlertState::Raised,
                severity: crate::api::Severity::Warning,
                probability: 0.625,
                time_to_event_s: 2.4,
                vehicles: vec!["src/0".into(), "src/1".into()],
                zone: None,
                x: 1.5,
                y: 60.25,
                carriageway: None,
                raised_t: 8.4,
            }],
        }
    }

    fn q(s: &str) -> StreamQuery {
        serde_json::from_str(s).unwrap()
    }

    #[test]
    fn the_full_text_is_serde_of_the_tick() {
        for n in [0, 1, 7] {
            let t = tick(n);
            let p = Published::new(Arc::new(t.clone()));
            assert_eq!(p.text(), &serde_json::to_vec(&t).unwrap());
        }
    }

    #[test]
    fn the_text_is_built_once_by_its_first_reader() {
        let h = prometheus::Histogram::with_opts(prometheus::HistogramOpts::new("b", "b")).unwrap();
        let p = Published::measured(Arc::new(tick(3)), h.clone());
        assert_eq!(h.get_sample_count(), 0, "publishing serializes nothing");
        let first = p.text().clone();
        assert_eq!(
            p.text().as_ptr(),
            first.as_ptr(),
            "the second reader shares the text"
        );
        assert_eq!(h.get_sample_count(), 1);
        assert_eq!(h.get_sample_sum(), first.len() as f64);
    }

    #[test]
    fn every_view_is_the_serde_of_the_filtered_tick() {
        let t = tick(9);
        let p = Published::new(Arc::new(t.clone()));
        for s in [
            "{}",
            r#"{"ids": "src/1,src/3,nobody"}"#,
            r#"{"ids": ""}"#,
            r#"{"y_min": 15.0}"#,
            r#"{"y_min": 15.0, "y_max": 40.0}"#,
            r#"{"y_max": -1.0}"#,
            r#"{"horizons": "25,5,5,10"}"#,
            r#"{"decimals": 2}"#,
            r#"{"decimals": 0, "horizons": "1", "predictions_only": true}"#,
            r#"{"ids": "src/3,src/a", "predictions_only": true}"#,
            r#"{"ids": "src/3,src/a", "decimals": 3, "y_min": 0.0}"#,
        ] {
            let f = StreamFilter::parse(&q(s), 25).unwrap();
            let got: Vec<u8> = p.view(&f).concat();
            let want = serde_json::to_vec(&f.apply(&t)).unwrap();
            assert_eq!(
                String::from_utf8(got).unwrap(),
                String::from_utf8(want).unwrap(),
                "{s}"
            );
        }
    }

    #[test]
    fn the_filter_cuts_what_it_says() {
        let t = tick(9);
        let cut = |s: &str| StreamFilter::parse(&q(s), 25).unwrap().apply(&t);
        let ids: Vec<_> = cut(r#"{"ids": "src/1,src/3,nobody"}"#)
            .predictions
            .into_iter()
            .map(|p| p.id)
            .collect();
        assert_eq!(ids, ["src/1", "src/3"]);
        let ys: Vec<f64> = cut(r#"{"y_min": 15.0, "y_max": 40.0}"#)
            .predictions
            .iter()
            .map(|p| p.y0)
            .collect();
        assert!(
            ys.len() == 2 && ys.iter().all(|y| (15.0..=40.0).contains(y)),
            "{ys:?}"
        );
        let h = cut(r#"{"horizons": "25,5"}"#);
        assert_eq!(h.predictions[2].points.len(), 2);
        assert!(
            (h.predictions[2].points[0].t - 9.4).abs() < 1e-9,
            "step 5 = 1 s ahead"
        );
        assert!(
            (h.predictions[2].points[1].t - 13.4).abs() < 1e-9,
            "step 25 = 5 s ahead"
        );
        let d = cut(r#"{"decimals": 2}"#);
        assert_eq!(d.predictions[1].y0, 10.12);
        assert_eq!(d.predictions[1].points[0].sigma_y, 0.03);
        assert!(cut(r#"{"predictions_only": true}"#)
            .not_predicted
            .is_empty());
        assert_eq!(cut(r#"{"ids": "src/a"}"#).not_predicted.len(), 1);
    }

    #[test]
    fn bad_filters_are_refused_with_their_reason() {
        for (s, why) in [
            (r#"{"y_min": 5.0, "y_max": 1.0}"#, "must not exceed"),
            (r#"{"horizons": "0"}"#, "1..=25"),
            (r#"{"horizons": "x"}"#, "not a step"),
            (r#"{"decimals": 7}"#, "0..=6"),
        ] {
            let e = StreamFilter::parse(&q(s), 25).unwrap_err();
            assert!(e.contains(why), "{s}: {e}");
        }
        let nan = StreamQuery {
            y_min: Some(f64::NAN),
            ..Default::default()
        };
        let e = StreamFilter::parse(&nan, 25).unwrap_err();
        assert!(e.contains("must be numbers"), "{e}");
    }

    #[test]
    fn formats_are_capped_but_the_full_one_is_free() {
        let t = Formats::new(2);
        let f = |d| Format {
            horizons: None,
            decimals: Some(d),
        };
        let a = t.lease(&f(1)).unwrap();
        let _a2 = t.lease(&f(1)).expect("a held format is shared");
        let _b = t.lease(&f(2)).unwrap();
        assert!(t.lease(&f(3)).is_none(), "a third format is one too many");
        assert!(t.lease(&Format::default()).is_some());
        drop(a);
        assert!(
            t.lease(&f(3)).is_none(),
            "format 1 is still held by the second client"
        );
        drop(_a2);
        assert!(t.lease(&f(3)).is_some());
    }
}
