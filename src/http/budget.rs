//! What the prediction streams may be sent, and who is served first when that is not enough.
//!
//! Sharing one serialization per format bounds the CPU of serializing, not of sending: 240 readers
//! of the full stream at 500 vehicles ask for 2.3 GB/s, which a small box cannot write. So the
//! streams have two budgets, token buckets of bytes: all streams together
//! (`server.stream_bytes_per_s`, bursts of one second) and the streams of one source (a token's
//! name; without tokens the peer's IP: `server.stream_bytes_per_s_per_source`, bursts of two).
//!
//! Once per tick, at the first client that asks, the budget decides who gets that tick, in an
//! order of priority: first every source's oldest stream (oldest source first), then every
//! source's second oldest, and so on. Each admission reserves what that client's last message cost
//! (a new client: the full tick) from both its buckets, at once, so a burst of ticks cannot
//! admit twice on the same bytes. A client is admitted when its cost fits in both buckets; the
//! first in the order (and a source's first) needs only that its bucket is out of debt, so that a
//! tick larger than the burst still goes out, just less often, and never because a younger client
//! spent the bucket. A client not admitted skips that tick before anything is built for it
//! (counted). This is
//! admission control, as for calls on a telephone trunk: the streams already served keep being
//! served however many clients arrive after them, a newcomer gets what is left, and a token's
//! second stream never goes before another token's first. So the tracker's reader, connected
//! first or holding its own token, keeps every tick while a flood of readers shares the rest, and
//! the daemon writes at most `stream_bytes_per_s` whatever the number of readers.
//!
//! When the message is built, [`BudgetLease::pay`] settles the reservation with what actually went
//! out; a reservation of a tick the client never sent (it lagged, or was closed) is given back.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::{Arc, Mutex, MutexGuard};

use super::bucket::Bucket;

/// Ticks a client's admissions are remembered for (bits of a `u64`).
const REMEMBERED: i64 = 64;

#[derive(Debug)]
struct Source {
    bucket: Bucket,
    clients: usize,
}

#[derive(Debug)]
struct Client {
    source: Arc<str>,
    /// Bytes of its last message (None: nothing sent yet).
    last: Option<usize>,
    /// Bit k: admitted to tick `Table::tick - k`.
    admitted: u64,
    /// (tick, bytes) reserved for ticks it was admitted to and has not paid yet, oldest first.
    reserved: VecDeque<(i64, f64)>,
}

#[derive(Debug)]
struct Table {
    all: Bucket,
    sources: HashMap<Arc<str>, Source>,
    /// By arrival: the key is a sequence number, so iteration is oldest first.
    clients: BTreeMap<u64, Client>,
    next: u64,
    /// The newest tick decided.
    tick: Option<i64>,
}

/// The budgets and the clients that share them.
pub struct StreamBudget {
    per_source: f64,
    table: Mutex<Table>,
}

/// One stream client's place in the budget; it leaves with the lease (and its source's bucket
/// with the source's last client).
pub struct BudgetLease {
    budget: Arc<StreamBudget>,
    id: u64,
}

impl StreamBudget {
    pub fn new(bytes_per_s: f64, per_source: f64) -> Arc<StreamBudget> {
        Arc::new(StreamBudget {
            per_source,
            table: Mutex::new(Table {
                all: Bucket::full(bytes_per_s, bytes_per_s),
                sources: HashMap::new(),
                clients: BTreeMap::new(),
                next: 0,
                tick: None,
            }),
        })
    }

    fn table(&self) -> MutexGuard<'_, Table> {
        crate::sync::lock(&self.table)
    }

    /// Counts a new stream client of `source`, the youngest.
    pub fn join(self: &Arc<Self>, source: &str) -> BudgetLease {
        let mut t = self.table();
        let key: Arc<str> = source.into();
        let rate = self.per_source;
        t.sources
            .entry(key.clone())
            .or_insert(Source {
                bucket: Bucket::full(rate, 2.0 * rate),
                clients: 0,
            })
            .clients += 1;
        let id = t.next;
        t.next += 1;
        t.clients.insert(
            id,
            Client {
                source: key,
                last: None,
                admitted: 0,
                reserved: VecDeque::new(),
            },
        );
        BudgetLease {
            budget: self.clone(),
            id,
        }
    }
}

impl Table {
    /// Decides who gets `tick`, whose full message is `full` bytes (see the module's doc).
    fn decide(&mut self, tick: i64, full: usize) {
        let shift = match self.tick {
            Some(t) if tick > t && tick - t < REMEMBERED => (tick - t) as u32,
            Some(_) => {
                // ticks started over: what was reserved for the old numbers goes back
                let ids: Vec<u64> = self.clients.keys().copied().collect();
                for id in ids {
                    self.settle(id, i64::MAX, None);
                }
                REMEMBERED as u32
            }
            None => REMEMBERED as u32,
        };
        self.tick = Some(tick);
        let mut rank: HashMap<Arc<str>, u32> = HashMap::new();
        let mut order: Vec<(u32, u64)> = Vec::with_capacity(self.clients.len());
        for (&id, c) in &self.clients {
            let r = rank.entry(c.source.clone()).or_default();
            order.push((*r, id));
            *r += 1;
        }
        order.sort_unstable();
        let mut first_of = rank; // sources whose first client has not been decided yet
        for (n, (_, id)) in order.into_iter().enumerate() {
            let c = self.clients.get_mut(&id).expect("ordered from the clients");
            c.admitted = c.admitted.checked_shl(shift).unwrap_or(0);
            let s = self
                .sources
                .get_mut(&c.source)
                .expect("a client's source is kept");
            let cost = c.last.unwrap_or(full) as f64;
            let first = first_of.remove(&c.source).is_some();
            let fits = |b: &mut Bucket, first: bool| {
                let level = b.level();
                level >= cost || (first && level >= 0.0)
            };
            if fits(&mut self.all, n == 0) && fits(&mut s.bucket, first) {
                self.all.pay(cost);
                s.bucket.pay(cost);
                c.admitted |= 1;
                c.reserved.push_back((tick, cost));
                if c.reserved.len() > REMEMBERED as usize {
                    c.reserved.pop_front();
                }
            }
        }
    }

    /// Settles `id`'s reservations up to `tick`: `sent` bytes for `tick`, nothing for older ones.
    fn settle(&mut self, id: u64, tick: i64, sent: Option<usize>) {
        let Some(c) = self.clients.get_mut(&id) else {
            return;
        };
        let mut owed = 0.0;
        while let Some(&(t, r)) = c.reserved.front() {
            if t > tick {
                break;
            }
            c.reserved.pop_front();
            owed -= r;
        }
        if let Some(b) = sent {
            c.last = Some(b);
            owed += b as f64;
        }
        let source = c.source.clone();
        self.all.pay(owed);
        if let Some(s) = self.sources.get_mut(&source) {
            s.bucket.pay(owed);
        }
    }
}

impl BudgetLease {
    /// Whether this client gets `tick` (its full message `full` bytes); the first client to ask
    /// about a tick decides it for all.
    pub fn admits(&self, tick: i64, full: usize) -> bool {
        let mut t = self.budget.table();
        let newer = t.tick.is_none_or(|d| tick > d || tick <= d - REMEMBERED);
        if newer {
            t.decide(tick, full);
        }
        let age = t.tick.map_or(REMEMBERED, |d| d - tick);
        (0..REMEMBERED).contains(&age)
            && t.clients
                .get(&self.id)
                .is_some_and(|c| c.admitted >> age & 1 == 1)
    }

    /// Pays for the message of `tick` that went out, `bytes` long, settling its reservation.
    pub fn pay(&self, tick: i64, bytes: usize) {
        self.budget.table().settle(self.id, tick, Some(bytes));
    }
}

impl Drop for BudgetLease {
    fn drop(&mut self) {
        let mut t = self.budget.table();
        t.settle(self.id, i64::MAX, None); // what it reserved and never sent goes back
        let Some(c) = t.clients.remove(&self.id) else {
            return;
        };
        if let Some(s) = t.sources.get_mut(&c.source) {
            s.clients -= 1;
            if s.clients == 0 {
                t.sources.remove(&c.source);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Who gets `tick`: each client asks, and the admitted ones pay `bytes`.
    fn serve(clients: &[&BudgetLease], tick: i64, bytes: usize) -> Vec<bool> {
        clients
            .iter()
            .map(|c| {
                let ok = c.admits(tick, bytes);
                if ok {
                    c.pay(tick, bytes);
                }
                ok
            })
            .collect()
    }

    #[test]
    fn the_oldest_stream_keeps_every_tick_and_newcomers_share_what_is_left() {
        // 10 kB/s for all, 6 kB/s a source: ticks of 1 kB at 5 a second are 5 kB/s a client
        let b = StreamBudget::new(10_000.0, 6_000.0);
        let honest = b.join("local");
        let evil: Vec<_> = (0..20).map(|_| b.join("local")).collect();
        let mut all: Vec<&BudgetLease> = evil.iter().collect();
        all.push(&honest); // the youngest asks first: order of asking does not matter
        let (mut honest_ticks, mut others) = (0, 0);
        for tick in 0..25 {
            let got = serve(&all, tick, 1000);
            honest_ticks += got[20] as usize;
            others += got[..20].iter().filter(|&&g| g).count();
            std::thread::sleep(std::time::Duration::from_millis(200));
        }
        assert_eq!(honest_ticks, 25, "the oldest stream got every tick");
        // 5 s at 6 kB/s plus a burst of 12 kB: about 42 kB for the source, 25 of them honest
        assert!(
            (5..=25).contains(&others),
            "the 20 newcomers shared what was left: {others} messages"
        );
    }

    #[test]
    fn a_tokens_first_stream_goes_before_another_tokens_second() {
        // room for three messages of 1000 (3000, 2000, 1000, 0: a fourth does not fit)
        let b = StreamBudget::new(3000.0, 1e9);
        let evil: Vec<_> = (0..10).map(|_| b.join("evil")).collect();
        let tmc = b.join("tmc"); // arrives last, but is its token's first stream
        let mut all: Vec<&BudgetLease> = evil.iter().collect();
        all.push(&tmc);
        let got = serve(&all, 7, 1000);
        assert!(got[10], "the tmc token's only stream is served");
        assert!(got[0] && got[1], "evil's two oldest too");
        assert_eq!(got.iter().filter(|&&g| g).count(), 3, "{got:?}");
        assert!(
            !serve(&all, 6, 1000).iter().any(|&g| g),
            "a tick older than the one decided was decided already (nobody asked: nobody got it)"
        );
    }

    #[test]
    fn younger_clients_must_fit_and_reservations_are_settled() {
        let b = StreamBudget::new(1e9, 1000.0);
        let (x, y) = (b.join("a"), b.join("a"));
        assert_eq!(
            serve(&[&x, &y], 1, 1500),
            [true, false],
            "the oldest goes while out of debt (2000 -> 500); the younger must fit in what is left"
        );
        assert_eq!(
            serve(&[&x, &y], 2, 10),
            [true, false],
            "x reserved its last 1500 at once (500 -> -1000): nothing for y, though x then sent 10"
        );
        assert_eq!(serve(&[&x, &y], 3, 10), [true, true], "settled: 490 left");
        drop((x, y));
        let t = b.table();
        assert!(t.sources.is_empty() && t.clients.is_empty());
    }

    #[test]
    fn what_was_reserved_and_never_sent_goes_back() {
        let b = StreamBudget::new(1e9, 1.0); // a source may owe, but hardly refills
        let (x, y) = (b.join("a"), b.join("a"));
        assert!(
            x.admits(1, 1000) && !y.admits(1, 1000),
            "x reserved 1000 of 2"
        );
        drop(x); // closed before sending
        assert!(y.admits(2, 1000), "x's reservation went back");
        assert!(!y.admits(0, 1000), "tick 0 was never decided: nobody asked");
        assert!(
            y.admits(-100, 1000),
            "ticks that start over are decided anew, what was reserved for the old ones given back"
        );
    }
}
