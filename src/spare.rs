//! Buffers handed from one tick to the next.
//!
//! A tick allocates per vehicle: its model input (the ego's history, the slot mask and about nine
//! neighbour histories) and five trajectories (the network's, the three kinematic experts' and the
//! served one), all of the sizes the tick before dropped. glibc's malloc serves such a batch
//! slowly: after thousands of frees its bins are sorted again at the next allocations
//! (`unlink_chunk`, `malloc_consolidate` under the stages in the profiles of docs/benchmarks.md).
//! So the worker gives a learned tick's buffers back ([`Spare::give`]) and the next tick's stages
//! fill them again ([`Spare::draw`]). A spare holds one tick's buffers at most: what is given
//! replaces what was left.

use std::sync::Mutex;

use crate::kinematic::Pt;
use crate::sync::lock;

/// The buffers the last learned tick left (see the module doc). Shared by the stage that fills
/// them and the worker that gives them back (the model inputs': the scene on the ingest side).
#[derive(Debug)]
pub struct Spare<T>(Mutex<Vec<T>>);

impl<T> Default for Spare<T> {
    fn default() -> Self {
        Spare(Mutex::new(Vec::new()))
    }
}

impl<T> Spare<T> {
    /// Every spare buffer, for one stage to take from without locking again; what it does not
    /// take goes back with [`Spare::put_back`].
    pub fn draw(&self) -> Buffers<T> {
        Buffers(std::mem::take(&mut *lock(&self.0)))
    }

    /// Returns what a stage drew and did not take, unless a newer tick's buffers were given
    /// meanwhile (the worker gives while the scene draws): those are kept and these dropped, so
    /// the spare still holds one tick's.
    pub fn put_back(&self, b: Buffers<T>) {
        let mut s = lock(&self.0);
        if s.is_empty() {
            *s = b.0;
        }
    }

    /// A learned tick's buffers, in place of those left (dropped here, after the tick).
    pub fn give(&self, bufs: impl IntoIterator<Item = T>) {
        let given: Vec<T> = bufs.into_iter().collect();
        let old = std::mem::replace(&mut *lock(&self.0), given);
        drop(old);
    }

    /// Buffers held.
    pub fn len(&self) -> usize {
        lock(&self.0).len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Buffers drawn for one stage.
#[derive(Debug)]
pub struct Buffers<T>(Vec<T>);

impl<T> Default for Buffers<T> {
    fn default() -> Self {
        Buffers(Vec::new())
    }
}

impl<T> Buffers<T> {
    /// A spare buffer as the last tick left it (the caller clears it), if one is left.
    pub fn pop(&mut self) -> Option<T> {
        self.0.pop()
    }
}

impl Buffers<Vec<Pt>> {
    /// An empty trajectory: a spare one cleared, else a new one.
    pub fn take(&mut self) -> Vec<Pt> {
        match self.pop() {
            Some(mut v) => {
                v.clear();
                v
            }
            None => Vec::new(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tick_reuses_what_the_last_one_gave_and_the_spare_never_grows() {
        let s = Spare::default();
        let mut b = s.draw();
        let mut v = b.take();
        assert_eq!(v.capacity(), 0, "nothing given yet: a new buffer");
        v.extend(std::iter::repeat_n(Pt::default(), 25));
        let at = v.as_ptr();
        s.put_back(b);
        s.give([v]);
        assert_eq!(s.len(), 1);
        let mut b = s.draw();
        let w = b.take();
        assert!(w.is_empty(), "handed out cleared");
        assert_eq!(
            (w.as_ptr(), w.capacity() >= 25),
            (at, true),
            "the same allocation"
        );
        s.put_back(b);
        // what is given replaces what was left: one tick's buffers at most
        s.give((0..3).map(|_| Vec::with_capacity(25)));
        s.give((0..2).map(|_| Vec::with_capacity(25)));
        assert_eq!(s.len(), 2);
    }
}
