//! Feeding the scene: an ingest call (validate and apply a batch, take the ticks it makes due),
//! the wall-clock fallback while no update comes, and the hand-off of tick jobs to the inference
//! worker, in the order their inputs were taken. HTTP and WebSocket ingest ([`crate::http`]) and
//! the quiet-clock task call it; none of it is transport.
//!
//! The scene lives behind a `std::sync::Mutex` held only for the synchronous part of a call; the
//! `seq` lock (async) is held from taking the ticks to handing them over, so jobs leave in order.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::mpsc;

use crate::api::IngestResponse;
use crate::config::Config;
use crate::ingest::{self, Message, Rejected};
use crate::ingest::{Observed, Position};
use crate::metrics::Metrics;
use crate::publish::Health;
use crate::scene::{Applied, Call, Counters, Scene, Source, TickJob};
use crate::site::{self, Site};
use crate::sync::lock;

pub struct Feed {
    pub scene: Arc<Mutex<Scene>>,
    /// Serializes ingest calls so that tick jobs leave in the order their inputs were taken.
    seq: tokio::sync::Mutex<()>,
    jobs: mpsc::Sender<TickJob>,
    metrics: Arc<Metrics>,
    health: Arc<Health>,
    cfg: Config,
    site: Option<Arc<Site>>,
}

impl Feed {
    pub fn new(
        cfg: &Config,
        scene: Scene,
        jobs: mpsc::Sender<TickJob>,
        metrics: Arc<Metrics>,
        health: Arc<Health>,
        site: Option<Arc<Site>>,
    ) -> Feed {
        Feed {
            site,
            scene: Arc::new(Mutex::new(scene)),
            seq: tokio::sync::Mutex::new(()),
            jobs,
            metrics,
            health,
            cfg: cfg.clone(),
        }
    }

    /// The site map the updates are matched on (None: the road frame).
    pub fn site(&self) -> Option<&Arc<Site>> {
        self.site.as_ref()
    }

    /// Applies a batch of `src`, its messages checked already ([`ingest::message`]: no scene is
    /// needed for that, so it runs before the lock), then hands the due tick jobs to the inference
    /// worker (waiting for room: a replay at full speed is slowed down rather than losing ticks).
    pub async fn ingest(&self, src: Source<'_>, messages: Vec<Message>) -> IngestResponse {
        let arrival = Instant::now();
        let _order = self.seq.lock().await;
        let mut resp = IngestResponse::default();
        let jobs = {
            let mut sc = lock(&self.scene);
            let mut call = sc.begin(arrival);
            for (index, m) in messages.into_iter().enumerate() {
                if let Some(sent) = m.sent {
                    self.note_sender_clock(sent);
                }
                for o in m.updates {
                    let r =
                        o.and_then(|o| self.admit(&mut sc, &mut call, src, o, index, &mut resp));
                    self.answer(&mut resp, index, r);
                }
            }
            // ticks are taken once the whole batch is in: a batch may hold several vehicles'
            // histories in any order, and every vehicle it covers must be in the ticks it makes due
            sc.finish(call);
            self.take_due(&mut sc)
        };
        let accepted = self.metrics.track_updates.with_label_values(&["accepted"]);
        // an unplaced update is counted under its reason
        accepted.inc_by((resp.accepted - resp.unplaced.len()) as u64);
        if let Some(first) = resp.rejected.first() {
            tracing::debug!(accepted = resp.accepted, rejected = resp.rejected.len(),
                first = %first.reason, "updates rejected");
        }
        self.send(jobs).await;
        resp
    }

    /// Places one observation on the map and applies it. A vehicle the map cannot place (off every
    /// carriageway, heading against the road) is tracked without a prediction and answered in
    /// `unplaced`; that is not a refusal.
    fn admit(
        &self,
        sc: &mut Scene,
        call: &mut Call,
        src: Source,
        o: Observed,
        index: usize,
        resp: &mut IngestResponse,
    ) -> Result<Applied, ingest::Reject> {
        // the vehicle's carriageway so far matters only to matching on a map: no second key
        // lookup per road-frame update
        let on_map = self.site.is_some() && !matches!(o.pos, Position::Road { .. });
        let prev = on_map.then(|| sc.carriageway_of(src, &o.id)).flatten();
        let m = match site::matched(&o, self.site.as_deref(), &self.cfg.lanes, prev) {
            Ok(m) => m,
            Err(rej) => {
                let Some(why) = site::unplaced(&rej) else {
                    return Err(rej);
                };
                let against = (why == crate::grid::Skip::ImplausibleHeading)
                    .then(|| site::against(&o, self.site.as_deref()))
                    .flatten();
                sc.note_unplaced(call, src, &o.id, o.t, why, against);
                self.note_refused(&mut resp.unplaced, index, rej);
                return Ok(Applied::default());
            }
        };
        sc.apply(call, &o.placed(m), src)
    }

    /// A standard message's time stamp against this machine's clock.
    fn note_sender_clock(&self, sent_unix_s: f64) {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        self.metrics.sender_clock_offset.set(now - sent_unix_s);
    }

    /// Counts one update's outcome and adds it to the answer (`index`: its body element).
    fn answer(&self, resp: &mut IngestResponse, index: usize, r: Result<Applied, ingest::Reject>) {
        match r {
            Ok(a) => {
                resp.accepted += 1;
                self.count_applied(&a);
            }
            Err(rej) => self.note_refused(&mut resp.rejected, index, rej),
        }
    }

    /// Counts an update's reason and lists it in the answer (refused, or unplaced).
    fn note_refused(&self, list: &mut Vec<Rejected>, index: usize, rej: ingest::Reject) {
        let m = &self.metrics.track_updates;
        m.with_label_values(&[rej.label]).inc();
        list.push(Rejected {
            index,
            code: rej.label.into(),
            reason: rej.reason,
        });
    }

    fn count_applied(&self, a: &Applied) {
        let m = &self.metrics;
        if a.evicted_cap > 0 {
            let cap = m.evictions.with_label_values(&["cap"]);
            cap.inc_by(a.evicted_cap as u64);
        }
        if a.restarted {
            m.track_restarts.inc();
        }
        if let Some(k) = a.restitched {
            m.restitches.with_label_values(&[k]).inc();
        }
        if a.late {
            m.late_samples.inc();
        }
    }

    /// The jobs of the ticks now due, and the scene's counters since the last call.
    fn take_due(&self, sc: &mut Scene) -> Vec<TickJob> {
        let jobs = sc.due_ticks();
        let c: Counters = sc.take_counters();
        let m = &self.metrics;
        m.evictions
            .with_label_values(&["stale"])
            .inc_by(c.evicted_stale);
        m.evictions
            .with_label_values(&["reanchor"])
            .inc_by(c.evicted_reanchor);
        m.ticks_skipped.inc_by(c.ticks_skipped);
        m.clock_reanchors.inc_by(c.reanchors);
        m.tracked_vehicles.set(sc.len() as i64);
        jobs
    }

    async fn send(&self, jobs: Vec<TickJob>) {
        for j in jobs {
            if self.jobs.send(j).await.is_err() {
                tracing::error!("inference worker is gone");
                self.health.set_dead();
                return;
            }
        }
    }

    /// The wall-clock fallback: while no update arrives, the scene clock follows the wall clock,
    /// one timer period at a time (a stalled process resumes where it stopped, it does not jump).
    pub async fn quiet_clock(self: Arc<Self>) {
        let period = Duration::from_millis(100);
        let quiet = Duration::from_secs_f64(self.cfg.scene.quiet_fallback_s);
        let mut timer = tokio::time::interval(period);
        timer.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut last = Instant::now();
        loop {
            timer.tick().await;
            let now = Instant::now();
            let step = now.duration_since(last).min(period * 2).as_secs_f64();
            last = now;
            let _order = self.seq.lock().await;
            let jobs = {
                let mut sc = lock(&self.scene);
                if sc.clock().is_some() && sc.last_update_wall.elapsed() >= quiet {
                    sc.advance_quiet(step);
                    self.take_due(&mut sc)
                } else {
                    Vec::new()
                }
            };
            self.send(jobs).await;
        }
    }
}
