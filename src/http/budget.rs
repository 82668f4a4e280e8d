//! Stream bytes per source: what the prediction streams of one source (a token's name; without
//! tokens the peer's IP) may be sent together, `server.stream_bytes_per_s_per_source`, in bursts of
//! two seconds.
//!
//! Sharing one serialization per format bounds the CPU of serializing, not of sending: 240 readers
//! of the full stream at 500 vehicles ask for 2.3 GB/s, which a small box cannot write. With a
//! bucket per source, a client whose source is in debt skips that tick (counted); every source has
//! its own bucket, so the honest reader's token keeps every tick however many clients another token
//! opens. A message is sent whenever the bucket is not in debt, and may take it below zero, so a
//! tick larger than the burst still goes out, just less often.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, MutexGuard};

use super::bucket::Bucket;

#[derive(Debug)]
struct Source {
    bucket: Bucket,
    clients: usize,
}

/// The buckets of the sources that have stream clients now.
pub struct StreamBudget {
    rate: f64,
    buckets: Mutex<HashMap<Arc<str>, Source>>,
}

/// One stream client's share of its source's bucket; the bucket goes with the last client.
pub struct BudgetLease {
    table: Arc<StreamBudget>,
    source: Arc<str>,
}

impl StreamBudget {
    pub fn new(bytes_per_s: f64) -> Arc<StreamBudget> {
        Arc::new(StreamBudget {
            rate: bytes_per_s,
            buckets: Mutex::new(HashMap::new()),
        })
    }

    fn buckets(&self) -> MutexGuard<'_, HashMap<Arc<str>, Source>> {
        self.buckets.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Counts a new stream client of `source`.
    pub fn join(self: &Arc<Self>, source: &str) -> BudgetLease {
        let key: Arc<str> = source.into();
        self.buckets()
            .entry(key.clone())
            .or_insert(Source {
                bucket: Bucket::full(self.rate, 2.0 * self.rate),
                clients: 0,
            })
            .clients += 1;
        BudgetLease {
            table: self.clone(),
            source: key,
        }
    }
}

impl BudgetLease {
    /// Whether the source is out of debt (refilled to now): check before building a message.
    pub fn admits(&self) -> bool {
        let mut b = self.table.buckets();
        b.get_mut(&self.source).is_some_and(|k| k.bucket.admits())
    }

    /// Pays for a message that went out (the bucket may go into debt).
    pub fn pay(&self, bytes: usize) {
        if let Some(k) = self.table.buckets().get_mut(&self.source) {
            k.bucket.pay(bytes as f64);
        }
    }

    /// [`Self::admits`] and, if so, [`Self::pay`].
    pub fn take(&self, bytes: usize) -> bool {
        let ok = self.admits();
        if ok {
            self.pay(bytes);
        }
        ok
    }
}

impl Drop for BudgetLease {
    fn drop(&mut self) {
        let mut b = self.table.buckets();
        if let Some(k) = b.get_mut(&self.source) {
            k.clients -= 1;
            if k.clients == 0 {
                b.remove(&self.source);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_source_in_debt_skips_and_another_source_does_not_notice() {
        let t = StreamBudget::new(1000.0);
        let (evil_a, evil_b, honest) = (t.join("evil"), t.join("evil"), t.join("tmc"));
        assert!(evil_a.take(1500), "within the 2 s burst");
        assert!(
            evil_b.take(1500),
            "the bucket was not in debt yet: it goes to -1000"
        );
        assert!(
            !evil_a.take(10) && !evil_b.take(10),
            "in debt: both clients skip"
        );
        assert!(honest.take(1900), "another source has its own bucket");
        std::thread::sleep(std::time::Duration::from_millis(1100));
        assert!(evil_a.take(10), "a second later the debt is paid");
        drop((evil_a, evil_b));
        assert_eq!(t.buckets().len(), 1, "the bucket went with its last client");
    }
}
