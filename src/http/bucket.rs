//! A token bucket: the one rate rule behind the update budget per source (`limits.updates_*`),
//! the control-frame budget per WebSocket and the stream bytes per source.

use std::time::Instant;

#[derive(Debug, Clone, Copy)]
pub struct Bucket {
    tokens: f64,
    /// When `tokens` was last refilled.
    pub at: Instant,
    rate: f64,
    burst: f64,
}

impl Bucket {
    /// A full bucket: `burst` tokens, refilled at `rate` per second.
    pub fn full(rate: f64, burst: f64) -> Bucket {
        Bucket {
            tokens: burst,
            at: Instant::now(),
            rate,
            burst,
        }
    }

    fn refill(&mut self) {
        let now = Instant::now();
        let add = now.duration_since(self.at).as_secs_f64() * self.rate;
        self.tokens = (self.tokens + add).min(self.burst);
        self.at = now;
    }

    /// Takes `n` tokens if there are that many.
    pub fn take(&mut self, n: f64) -> bool {
        self.refill();
        let ok = self.tokens >= n;
        if ok {
            self.tokens -= n;
        }
        ok
    }

    /// The tokens now (refilled; negative in debt).
    pub fn level(&mut self) -> f64 {
        self.refill();
        self.tokens
    }

    /// Whether the bucket is out of debt (see [`Bucket::pay`]).
    pub fn admits(&mut self) -> bool {
        self.refill();
        self.tokens >= 0.0
    }

    /// Takes `n` tokens even if that puts the bucket in debt.
    pub fn pay(&mut self, n: f64) {
        self.tokens -= n;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn takes_what_it_has_refills_at_its_rate_and_may_go_into_debt() {
        let mut b = Bucket::full(1000.0, 10.0);
        assert!(b.take(10.0));
        assert!(!b.take(5.0), "empty");
        std::thread::sleep(std::time::Duration::from_millis(20));
        assert!(
            b.take(5.0),
            "20 ms at 1000/s refilled it (to the burst of 10)"
        );
        b.pay(100.0);
        assert!(!b.admits(), "in debt");
    }
}
