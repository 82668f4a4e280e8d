//! WebSocket slots: who may hold how many open sockets.
//!
//! Three rules, checked together under one lock when a client upgrades:
//! - at most `server.max_ws_clients` sockets in all;
//! - the last `server.ws_reserved_ingest` of them (at most half) only for `ingest` upgrades, so
//!   readers, however many, cannot lock the road's tracker out;
//! - at most `server.ws_per_source` for one source: a token's name, or without tokens the peer's IP
//!   address (every loopback client is one peer: the reserve, not this cap, protects the tracker).
//!
//! The counts live here and nowhere else; a [`Slot`] gives its place back when dropped.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use crate::config::ServerConfig;
use crate::metrics::Metrics;

/// Why an upgrade gets no slot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Full {
    /// Every slot is taken (or, for a reader, every slot but the reserve).
    Total,
    /// The source holds its `ws_per_source`.
    Source,
}

impl Full {
    pub fn code(self) -> &'static str {
        match self {
            Full::Total => "too_many_ws_clients",
            Full::Source => "too_many_ws_per_source",
        }
    }
}

#[derive(Default)]
struct Counts {
    used: usize,
    by_source: HashMap<Arc<str>, usize>,
}

/// The slot table.
pub struct WsSlots {
    max: usize,
    reserved_ingest: usize,
    per_source: usize,
    counts: Mutex<Counts>,
    metrics: Option<Arc<Metrics>>,
}

/// One held socket place.
pub struct Slot {
    table: Arc<WsSlots>,
    source: Arc<str>,
}

impl WsSlots {
    pub fn new(cfg: &ServerConfig, metrics: Option<Arc<Metrics>>) -> Arc<WsSlots> {
        Arc::new(WsSlots {
            max: cfg.max_ws_clients,
            reserved_ingest: cfg.ws_reserved_ingest.min(cfg.max_ws_clients / 2),
            per_source: cfg.ws_per_source,
            counts: Mutex::new(Counts::default()),
            metrics,
        })
    }

    fn counts(&self) -> std::sync::MutexGuard<'_, Counts> {
        crate::sync::lock(&self.counts)
    }

    /// A slot for `source`; `ingest` upgrades may use the reserve.
    pub fn acquire(self: &Arc<Self>, source: &str, ingest: bool) -> Result<Slot, Full> {
        let mut c = self.counts();
        let cap = if ingest {
            self.max
        } else {
            self.max - self.reserved_ingest
        };
        if c.used >= cap {
            return Err(Full::Total);
        }
        let key: Arc<str> = source.into();
        let held = c.by_source.get(&key).copied().unwrap_or(0);
        if held >= self.per_source {
            return Err(Full::Source);
        }
        c.used += 1;
        c.by_source.insert(key.clone(), held + 1);
        if let Some(m) = &self.metrics {
            m.ws_clients.inc();
        }
        Ok(Slot {
            table: self.clone(),
            source: key,
        })
    }

    /// Sockets held now (all sources).
    pub fn used(&self) -> usize {
        self.counts().used
    }
}

impl std::ops::Drop for Slot {
    fn drop(&mut self) {
        let mut c = self.table.counts();
        c.used = c.used.saturating_sub(1);
        if let Some(n) = c.by_source.get_mut(&self.source) {
            *n -= 1;
            if *n == 0 {
                c.by_source.remove(&self.source);
            }
        }
        if let Some(m) = &self.table.metrics {
            m.ws_clients.dec();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(max: usize, reserve: usize, per_source: usize) -> Arc<WsSlots> {
        let cfg = ServerConfig {
            max_ws_clients: max,
            ws_reserved_ingest: reserve,
            ws_per_source: per_source,
            ..ServerConfig::default()
        };
        WsSlots::new(&cfg, None)
    }

    #[test]
    fn readers_cannot_take_the_ingest_reserve() {
        let t = table(4, 1, 10);
        let readers: Vec<_> = (0..3)
            .map(|i| t.acquire(&format!("r{i}"), false).unwrap())
            .collect();
        assert_eq!(t.acquire("r9", false).err(), Some(Full::Total));
        let tracker = t.acquire("radar", true).expect("the reserve is for ingest");
        assert_eq!(t.acquire("radar2", true).err(), Some(Full::Total));
        drop(readers);
        drop(tracker);
        assert_eq!(t.used(), 0);
    }

    #[test]
    fn one_source_holds_at_most_its_share_and_gets_it_back() {
        let t = table(100, 0, 2);
        let a = t.acquire("evil", false).unwrap();
        let _b = t.acquire("evil", false).unwrap();
        assert_eq!(t.acquire("evil", false).err(), Some(Full::Source));
        assert!(
            t.acquire("honest", false).is_ok(),
            "another source is not affected"
        );
        drop(a);
        assert!(
            t.acquire("evil", false).is_ok(),
            "a dropped slot is given back"
        );
    }
}
