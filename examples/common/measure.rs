#![allow(dead_code)] // each example uses what it needs
//! Reading a daemon from outside: its RSS from /proc, and quantiles of its Prometheus histograms
//! between two scrapes (shared by the soak and the client-costs examples); the benchmarks' median.

/// Median seconds of `f` over repeated runs (at least 5, about `budget` seconds in all; 500 runs
/// at most).
pub fn median(budget: f64, mut f: impl FnMut()) -> f64 {
    f(); // warm-up
    let mut times = Vec::new();
    let start = std::time::Instant::now();
    while times.len() < 5 || (start.elapsed().as_secs_f64() < budget && times.len() < 500) {
        let t = std::time::Instant::now();
        f();
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

/// Median seconds of `f` run `runs` times, each after `idle_s` of sleep: what a daemon's tick finds
/// after the 100 ms between ticks (caches and the core's state cold), where [`median`] runs back to
/// back.
pub fn median_after_idle(runs: usize, idle_s: f64, mut f: impl FnMut()) -> f64 {
    f(); // warm-up
    let mut times: Vec<f64> = (0..runs.max(1))
        .map(|_| {
            std::thread::sleep(std::time::Duration::from_secs_f64(idle_s));
            let t = std::time::Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

/// Median seconds of `f(0)` and of `f(1)`, run alternately (so that both see the same machine:
/// a drift or a neighbour's burst falls on both), about `budget` seconds in all.
pub fn median_pair(budget: f64, mut f: impl FnMut(usize)) -> (f64, f64) {
    f(0);
    f(1);
    let mut times = [Vec::new(), Vec::new()];
    let start = std::time::Instant::now();
    while times[1].len() < 5 || (start.elapsed().as_secs_f64() < budget && times[1].len() < 500) {
        for (which, v) in times.iter_mut().enumerate() {
            let t = std::time::Instant::now();
            f(which);
            v.push(t.elapsed().as_secs_f64());
        }
    }
    let [a, b] = times.map(|mut v| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    });
    (a, b)
}

/// Resident set size of `pid`, KiB (0 when it cannot be read).
pub fn rss_kib(pid: u32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse().ok())
        })
        .unwrap_or(0)
}

/// Cumulative buckets of a histogram: (upper bound, count).
pub fn buckets(text: &str, name: &str) -> Vec<(f64, f64)> {
    text.lines()
        .filter(|l| l.starts_with(&format!("{name}_bucket{{")))
        .filter_map(|l| {
            let le = l.split("le=\"").nth(1)?.split('"').next()?;
            let le = if le == "+Inf" {
                f64::INFINITY
            } else {
                le.parse().ok()?
            };
            Some((le, l.rsplit(' ').next()?.parse().ok()?))
        })
        .collect()
}

/// Quantile of the observations between two bucket snapshots (linear within a bucket).
pub fn quantile(now: &[(f64, f64)], before: &[(f64, f64)], q: f64) -> f64 {
    let d: Vec<(f64, f64)> = now
        .iter()
        .zip(before.iter().chain(std::iter::repeat(&(0.0, 0.0))))
        .map(|(a, b)| (a.0, a.1 - b.1))
        .collect();
    let total = d.last().map_or(0.0, |x| x.1);
    if total <= 0.0 {
        return f64::NAN;
    }
    let want = q * total;
    let mut prev = (0.0, 0.0);
    for &(le, c) in &d {
        if c >= want {
            if !le.is_finite() {
                return prev.0;
            }
            let frac = if c > prev.1 {
                (want - prev.1) / (c - prev.1)
            } else {
                1.0
            };
            return prev.0 + frac * (le - prev.0);
        }
        prev = (le, c);
    }
    prev.0
}

/// The value of a sample line (`name` or `name{labels}`), 0 when missing.
pub fn metric(text: &str, line: &str) -> f64 {
    text.lines()
        .find(|l| l.starts_with(line) && l[line.len()..].starts_with([' ', '{']))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0)
}
