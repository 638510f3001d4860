//! Time: wall-clock Unix times in one place, and a [`Clock`] that tests can drive by hand.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// Microseconds since the Unix epoch of `time` (0 before the epoch).
pub fn unix_us_of(time: SystemTime) -> u64 {
    time.duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}

/// Microseconds since the Unix epoch, now.
pub fn unix_us() -> u64 {
    unix_us_of(SystemTime::now())
}

/// Milliseconds since the Unix epoch, now.
pub fn unix_ms() -> u64 {
    unix_us() / 1000
}

/// Milliseconds since the Unix epoch of `time` (a file's modification time, say).
pub fn unix_ms_of(time: SystemTime) -> u64 {
    unix_us_of(time) / 1000
}

/// Where a runtime reads the time. [`SystemClock`] in service; [`ManualClock`] in tests,
/// which moves only when told to.
pub trait Clock: Send + Sync {
    /// A monotonic instant (frame pacing, refresh intervals).
    fn now(&self) -> Instant;
    /// Wall-clock µs since the Unix epoch (capture times, run start and end).
    fn unix_us(&self) -> u64;
}

/// The real clock.
#[derive(Debug, Clone, Copy, Default)]
pub struct SystemClock;

impl Clock for SystemClock {
    fn now(&self) -> Instant {
        Instant::now()
    }

    fn unix_us(&self) -> u64 {
        unix_us()
    }
}

/// A clock that stands still until [`ManualClock::advance`]; clones share the time.
#[derive(Debug, Clone)]
pub struct ManualClock {
    origin: Instant,
    origin_unix_us: u64,
    elapsed_us: Arc<AtomicU64>,
}

impl ManualClock {
    /// A clock at `unix_us` µs since the epoch.
    pub fn at(unix_us: u64) -> Self {
        Self {
            origin: Instant::now(),
            origin_unix_us: unix_us,
            elapsed_us: Arc::new(AtomicU64::new(0)),
        }
    }

    /// Moves the time forward.
    pub fn advance(&self, by: Duration) {
        self.elapsed_us
            .fetch_add(by.as_micros() as u64, Ordering::SeqCst);
    }

    fn elapsed(&self) -> Duration {
        Duration::from_micros(self.elapsed_us.load(Ordering::SeqCst))
    }
}

impl Clock for ManualClock {
    fn now(&self) -> Instant {
        self.origin + self.elapsed()
    }

    fn unix_us(&self) -> u64 {
        self.origin_unix_us + self.elapsed().as_micros() as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_manual_clock_moves_only_when_advanced_and_clones_share_it() {
        let clock = ManualClock::at(1_000_000);
        let (t0, u0) = (clock.now(), clock.unix_us());
        let other = clock.clone();
        assert_eq!(clock.now(), t0);
        other.advance(Duration::from_millis(250));
        assert_eq!(clock.now() - t0, Duration::from_millis(250));
        assert_eq!(clock.unix_us() - u0, 250_000);
        assert!(
            unix_ms() > 1_700_000_000_000,
            "the system clock is past 2023"
        );
    }
}
