//! Poison-tolerant locks: the one rule for every `std::sync` lock of the daemon.
//!
//! A thread that panics while holding a lock poisons it, and `lock().unwrap()` would then panic on
//! every later request: one bug in one handler would take every route that shares the lock down
//! with it. Every section the daemon guards leaves its data consistent at each step (counters,
//! tables, the latest tick), so the data behind a poisoned lock is still the best there is: take
//! it and go on.

use std::sync::{Mutex, MutexGuard, RwLock, RwLockReadGuard, RwLockWriteGuard};

pub fn lock<T: ?Sized>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

pub fn read<T: ?Sized>(l: &RwLock<T>) -> RwLockReadGuard<'_, T> {
    l.read().unwrap_or_else(|p| p.into_inner())
}

pub fn write<T: ?Sized>(l: &RwLock<T>) -> RwLockWriteGuard<'_, T> {
    l.write().unwrap_or_else(|p| p.into_inner())
}

/// Test support: poisons `m` by panicking on another thread while it is held.
#[cfg(test)]
pub fn poison<T: Send>(m: &Mutex<T>) {
    std::thread::scope(|s| {
        let _ = s
            .spawn(|| {
                let _g = m.lock();
                panic!("poisoning the lock on purpose");
            })
            .join();
    });
    assert!(m.is_poisoned());
}

/// Test support: the same for a `RwLock` (held for writing).
#[cfg(test)]
pub fn poison_rw<T: Send + Sync>(l: &RwLock<T>) {
    std::thread::scope(|s| {
        let _ = s
            .spawn(|| {
                let _g = l.write();
                panic!("poisoning the lock on purpose");
            })
            .join();
    });
    assert!(l.is_poisoned());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_poisoned_lock_still_hands_out_its_data() {
        let m = Mutex::new(7);
        poison(&m);
        *lock(&m) += 1;
        assert_eq!(*lock(&m), 8);
        let l = RwLock::new(vec![1]);
        poison_rw(&l);
        write(&l).push(2);
        assert_eq!(*read(&l), vec![1, 2]);
    }
}
