//! Per-vehicle ring buffers of raw samples and their resampling onto the model's time grid.
//!
//! Resampling is linear interpolation between the two samples around a grid time, exactly as the
//! Python dataset builder (`training/deeptrack_train/data.py::resample`) does it: a track covers grid
//! time `g * dt` when `ceil((t_first - eps) / dt) <= g <= floor((t_last + eps) / dt)`, and the lane at a
//! time is the lane of the latest sample at or before it.

use std::collections::VecDeque;

/// One raw observation (its carriageway's straightened frame, metres, front bumper).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub lane: i32,
    /// The carriageway whose frame `x`, `y` are in (0 without a site map).
    pub carriageway: u16,
}

/// A vehicle's recent samples, oldest first, strictly increasing in time.
#[derive(Debug, Clone)]
pub struct Track {
    samples: VecDeque<Sample>,
    cap: usize,
}

/// Why a sample was not added to a track.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PushError {
    /// Its time is not after the track's latest sample.
    NotNewer,
}

impl Track {
    pub fn new(cap: usize) -> Track {
        Track {
            samples: VecDeque::with_capacity(cap.min(64)),
            cap: cap.max(2),
        }
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    pub fn first(&self) -> Option<&Sample> {
        self.samples.front()
    }

    pub fn last(&self) -> Option<&Sample> {
        self.samples.back()
    }

    pub fn samples(&self) -> impl DoubleEndedIterator<Item = &Sample> {
        self.samples.iter()
    }

    /// Appends a sample; `keep_s` seconds before it are kept (plus the one sample just older, which
    /// brackets the oldest time still needed). A sample not newer than the latest is refused and the
    /// buffer is left untouched.
    pub fn push(&mut self, s: Sample, keep_s: f64) -> Result<(), PushError> {
        if let Some(last) = self.samples.back() {
            if !(s.t > last.t) {
                return Err(PushError::NotNewer);
            }
        }
        self.samples.push_back(s);
        let horizon = s.t - keep_s;
        while self.samples.len() > 2 && self.samples[1].t <= horizon {
            self.samples.pop_front();
        }
        while self.samples.len() > self.cap {
            self.samples.pop_front();
        }
        Ok(())
    }

    /// Drops every sample (a vehicle that reappears after a long gap starts afresh).
    pub fn clear(&mut self) {
        self.samples.clear();
    }

    /// First and last grid index covered, if any.
    pub fn grid_span(&self, dt: f64, eps: f64) -> Option<(i64, i64)> {
        let (a, b) = (self.samples.front()?, self.samples.back()?);
        let ga = ((a.t - eps) / dt).ceil() as i64;
        let gb = ((b.t + eps) / dt).floor() as i64;
        (gb >= ga).then_some((ga, gb))
    }

    /// Position at time `tq` by linear interpolation (clamped at the ends like `numpy.interp`). A
    /// sample within `eps` of `tq` is returned exactly, so that the result does not depend on how the
    /// sensor clock is offset (a tick time and a sample time that should coincide may differ by an ulp).
    pub fn position_at(&self, tq: f64, eps: f64) -> Option<(f64, f64)> {
        self.position_after(|| self.partition(tq), tq, eps)
    }

    /// Positions at the rising times `tqs`, each exactly as [`Track::position_at`] gives it, with
    /// one search for the first time and a walk on from there: a vehicle's resampled history is
    /// 16 such times every tick, and searching each took a third or more of the resampling.
    pub fn positions_at<'a, I>(
        &'a self,
        tqs: I,
        eps: f64,
    ) -> impl Iterator<Item = Option<(f64, f64)>> + 'a
    where
        I: IntoIterator<Item = f64>,
        I::IntoIter: 'a,
    {
        let mut k: Option<usize> = None;
        tqs.into_iter().map(move |tq| {
            let n = self.samples.len();
            let mut at = k.unwrap_or_else(|| self.partition(tq));
            while at < n && self.samples[at].t <= tq {
                at += 1;
            }
            debug_assert_eq!(at, self.partition(tq), "times must rise");
            k = Some(at);
            self.position_after(|| at, tq, eps)
        })
    }

    /// [`Track::position_at`] with `partition`: the number of samples at or before `tq`, asked
    /// for only when `tq` lies between two samples.
    fn position_after(
        &self,
        partition: impl FnOnce() -> usize,
        tq: f64,
        eps: f64,
    ) -> Option<(f64, f64)> {
        let first = self.samples.front()?;
        let last = self.samples.back()?;
        if tq <= first.t + eps {
            return Some((first.x, first.y));
        }
        if tq >= last.t - eps {
            return Some((last.x, last.y));
        }
        // the last sample with t <= tq, and the next one
        let j = partition() - 1;
        let (a, b) = (&self.samples[j], &self.samples[j + 1]);
        if tq - a.t <= eps {
            return Some((a.x, a.y));
        }
        if b.t - tq <= eps {
            return Some((b.x, b.y));
        }
        let w = tq - a.t;
        let sx = (b.x - a.x) / (b.t - a.t);
        let sy = (b.y - a.y) / (b.t - a.t);
        Some((sx * w + a.x, sy * w + a.y))
    }

    /// Lane of the latest sample at or before `tq + eps` (the first sample's lane before that).
    pub fn lane_at(&self, tq: f64, eps: f64) -> Option<i32> {
        if self.samples.is_empty() {
            return None;
        }
        let k = self.partition(tq + eps);
        Some(self.samples[k.saturating_sub(1)].lane)
    }

    /// Number of samples with t <= tq.
    fn partition(&self, tq: f64) -> usize {
        self.samples.partition_point(|s| s.t <= tq)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(t: f64, y: f64) -> Sample {
        Sample {
            t,
            x: 1.0,
            y,
            lane: 2,
            carriageway: 0,
        }
    }

    #[test]
    fn interpolates_linearly_and_clamps() {
        let mut tr = Track::new(16);
        tr.push(s(0.0, 0.0), 10.0).unwrap();
        tr.push(s(0.5, 10.0), 10.0).unwrap();
        tr.push(s(1.0, 30.0), 10.0).unwrap();
        assert_eq!(tr.position_at(0.25, 1e-6).unwrap().1, 5.0);
        assert!((tr.position_at(0.75, 1e-6).unwrap().1 - 20.0).abs() < 1e-12);
        assert_eq!(tr.position_at(0.5, 1e-6).unwrap().1, 10.0);
        assert_eq!(tr.position_at(-1.0, 1e-6).unwrap().1, 0.0);
        assert_eq!(tr.position_at(2.0, 1e-6).unwrap().1, 30.0);
        // a time an ulp away from a sample gives the sample itself
        assert_eq!(tr.position_at(0.5 + 1e-12, 1e-6).unwrap().1, 10.0);
        assert_eq!(tr.position_at(0.5 - 1e-12, 1e-6).unwrap().1, 10.0);
    }

    #[test]
    fn the_walk_gives_what_each_search_gives() {
        let mut tr = Track::new(64);
        for k in 0..40 {
            // uneven steps, as a tracker's are
            let t = 0.1 * k as f64 + 0.013 * ((k * 7) % 5) as f64;
            tr.push(s(t, (t * 3.1).sin() * 20.0 + 5.0 * t), 10.0)
                .unwrap();
        }
        // rising times from before the first sample to after the last, some an ulp from samples
        let mut times: Vec<f64> = (-5..50).map(|k| 0.09 * k as f64).collect();
        times.extend(tr.samples().map(|x| x.t + 1e-12));
        times.sort_by(f64::total_cmp);
        let walked: Vec<_> = tr.positions_at(times.iter().copied(), 1e-6).collect();
        let searched: Vec<_> = times.iter().map(|&t| tr.position_at(t, 1e-6)).collect();
        assert_eq!(walked.len(), times.len());
        assert_eq!(walked, searched);
        assert!(Track::new(4)
            .positions_at([0.0, 1.0], 1e-6)
            .all(|p| p.is_none()));
    }

    #[test]
    fn refuses_old_samples_without_touching_the_buffer() {
        let mut tr = Track::new(16);
        tr.push(s(1.0, 0.0), 10.0).unwrap();
        tr.push(s(2.0, 5.0), 10.0).unwrap();
        assert_eq!(tr.push(s(2.0, 99.0), 10.0), Err(PushError::NotNewer));
        assert_eq!(tr.push(s(1.5, 99.0), 10.0), Err(PushError::NotNewer));
        assert_eq!(tr.len(), 2);
        assert_eq!(tr.last().unwrap().y, 5.0);
    }

    #[test]
    fn keeps_a_little_more_than_the_window_and_respects_the_cap() {
        let mut tr = Track::new(1000);
        for k in 0..100 {
            tr.push(s(k as f64 * 0.1, k as f64), 3.0).unwrap();
        }
        // latest 9.9: keeps samples >= 6.9 plus the one before
        let first = tr.first().unwrap().t;
        assert!(first <= 6.9 + 1e-9 && first > 6.7, "first {first}");
        let mut small = Track::new(5);
        for k in 0..20 {
            small.push(s(k as f64, 0.0), 100.0).unwrap();
        }
        assert_eq!(small.len(), 5);
    }

    #[test]
    fn grid_span_uses_the_tolerance() {
        let mut tr = Track::new(16);
        tr.push(s(0.2000000001, 0.0), 10.0).unwrap();
        tr.push(s(1.0, 0.0), 10.0).unwrap();
        assert_eq!(tr.grid_span(0.2, 1e-6), Some((1, 5)));
        let mut tr = Track::new(16);
        tr.push(s(0.25, 0.0), 10.0).unwrap();
        tr.push(s(0.35, 0.0), 10.0).unwrap();
        assert_eq!(tr.grid_span(0.2, 1e-6), None);
    }

    #[test]
    fn lane_is_the_latest_at_or_before() {
        let mut tr = Track::new(16);
        tr.push(
            Sample {
                t: 0.0,
                x: 0.0,
                y: 0.0,
                lane: 1,
                carriageway: 0,
            },
            10.0,
        )
        .unwrap();
        tr.push(
            Sample {
                t: 0.3,
                x: 0.0,
                y: 0.0,
                lane: 2,
                carriageway: 0,
            },
            10.0,
        )
        .unwrap();
        assert_eq!(tr.lane_at(0.2, 1e-6), Some(1));
        assert_eq!(tr.lane_at(0.3, 1e-6), Some(2));
        assert_eq!(tr.lane_at(-5.0, 1e-6), Some(1));
    }
}
