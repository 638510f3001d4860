//! [`Latest`]: a latest-value slot. A cell publishes its newest height-map, status or depth
//! preview; any number of readers take the newest when they are ready. A slow reader skips
//! values, and the writer never waits for a reader.

use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

/// The newest value and how many have been published.
pub struct Latest<T> {
    slot: Mutex<(u64, Option<Arc<T>>)>,
    changed: Condvar,
}

impl<T> Default for Latest<T> {
    fn default() -> Self {
        Self {
            slot: Mutex::new((0, None)),
            changed: Condvar::new(),
        }
    }
}

impl<T> Latest<T> {
    pub fn new() -> Self {
        Self::default()
    }

    /// Replaces the value; returns its version (1 for the first).
    pub fn publish(&self, value: T) -> u64 {
        let mut slot = self.slot.lock().expect("latest slot");
        slot.0 += 1;
        slot.1 = Some(Arc::new(value));
        self.changed.notify_all();
        slot.0
    }

    /// The newest value and its version, if any was published.
    pub fn get(&self) -> Option<(u64, Arc<T>)> {
        let slot = self.slot.lock().expect("latest slot");
        slot.1.clone().map(|v| (slot.0, v))
    }

    /// Waits up to `timeout` for a version newer than `seen`; returns the newest then.
    pub fn wait_newer(&self, seen: u64, timeout: Duration) -> Option<(u64, Arc<T>)> {
        let slot = self.slot.lock().expect("latest slot");
        let (slot, _) = self
            .changed
            .wait_timeout_while(slot, timeout, |s| s.0 <= seen)
            .expect("latest slot");
        (slot.0 > seen).then(|| (slot.0, slot.1.clone().expect("published")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Instant;

    #[test]
    fn readers_get_the_newest_and_a_slow_reader_skips_values() {
        let latest = Latest::new();
        assert!(latest.get().is_none());
        assert!(latest.wait_newer(0, Duration::from_millis(5)).is_none());
        for v in 0..10 {
            latest.publish(v);
        }
        let (version, value) = latest.get().unwrap();
        assert_eq!((version, *value), (10, 9), "only the newest is kept");
        assert!(latest.wait_newer(10, Duration::from_millis(5)).is_none());
    }

    #[test]
    fn the_writer_never_waits_for_readers_and_waiting_readers_wake() {
        let latest = Arc::new(Latest::new());
        let reader = {
            let latest = latest.clone();
            std::thread::spawn(move || {
                let mut seen = 0;
                let mut got = Vec::new();
                while seen < 1_000 {
                    if let Some((v, value)) = latest.wait_newer(seen, Duration::from_secs(5)) {
                        seen = v;
                        got.push(*value);
                        // A slow viewer.
                        std::thread::sleep(Duration::from_millis(2));
                    }
                }
                got
            })
        };
        let started = Instant::now();
        for v in 1..=1_000u64 {
            latest.publish(v);
        }
        let publishing = started.elapsed();
        let got = reader.join().unwrap();
        assert!(publishing < Duration::from_millis(500), "{publishing:?}");
        assert_eq!(*got.last().unwrap(), 1_000);
        assert!(got.windows(2).all(|w| w[1] > w[0]), "in order");
        assert!(got.len() < 1_000, "the slow reader skipped values");
    }
}
