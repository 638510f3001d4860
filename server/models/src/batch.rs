//! Sharing one model between cells: [`BatchedDynamics`] merges the CEM requests that
//! several threads make at about the same time into one [`Dynamics::predict_many`] call.
//!
//! The first caller to find the model idle becomes the *leader*: it waits up to `linger`
//! for more requests (or until `max_requests` are queued), takes every queued request, runs
//! them as one batch and hands each caller its own results. Callers that arrive while a
//! batch runs queue up for the next one. No thread is spawned and no request waits longer
//! than one batch plus `linger`.

use std::collections::HashMap;
use std::sync::{Condvar, Mutex};
use std::time::Duration;

use scoopnet_world::{HeightMap, ScoopDump};

use crate::{Dynamics, Prediction};

struct Request {
    id: u64,
    state: HeightMap,
    actions: Vec<ScoopDump>,
}

#[derive(Default)]
struct Queue {
    pending: Vec<Request>,
    done: HashMap<u64, Vec<Prediction>>,
    busy: bool,
    next_id: u64,
    stats: BatchStats,
}

/// How the batches went.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BatchStats {
    /// Calls of the inner model.
    pub batches: u64,
    /// Requests served.
    pub requests: u64,
    /// The most requests merged into one batch.
    pub largest: usize,
}

/// A [`Dynamics`] shared by several threads, whose concurrent requests share batches.
pub struct BatchedDynamics<M> {
    inner: M,
    queue: Mutex<Queue>,
    wake: Condvar,
    /// How long a leader waits for more requests before running its batch.
    pub linger: Duration,
    /// A batch runs as soon as this many requests are queued.
    pub max_requests: usize,
}

impl<M: Dynamics> BatchedDynamics<M> {
    /// `max_requests`: typically the number of cells sharing the model.
    pub fn new(inner: M, max_requests: usize) -> Self {
        Self {
            inner,
            queue: Mutex::new(Queue::default()),
            wake: Condvar::new(),
            linger: Duration::from_millis(2),
            max_requests: max_requests.max(1),
        }
    }

    pub fn stats(&self) -> BatchStats {
        self.queue.lock().expect("batch queue").stats
    }

    pub fn inner(&self) -> &M {
        &self.inner
    }
}

impl<M: Dynamics> Dynamics for BatchedDynamics<M> {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn predict(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Prediction> {
        let mut queue = self.queue.lock().expect("batch queue");
        let id = queue.next_id;
        queue.next_id += 1;
        queue.pending.push(Request {
            id,
            state: state.clone(),
            actions: actions.to_vec(),
        });
        if queue.pending.len() >= self.max_requests {
            self.wake.notify_all();
        }
        loop {
            if let Some(result) = queue.done.remove(&id) {
                return result;
            }
            if queue.busy {
                queue = self.wake.wait(queue).expect("batch queue");
                continue;
            }
            // Lead the next batch: gather for a moment, then run everything queued.
            queue.busy = true;
            if queue.pending.len() < self.max_requests {
                queue = self
                    .wake
                    .wait_timeout_while(queue, self.linger, |q| q.pending.len() < self.max_requests)
                    .expect("batch queue")
                    .0;
            }
            let batch = std::mem::take(&mut queue.pending);
            drop(queue);
            let requests: Vec<(&HeightMap, &[ScoopDump])> = batch
                .iter()
                .map(|r| (&r.state, r.actions.as_slice()))
                .collect();
            // A panicking model must not leave the queue busy forever.
            let results = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                self.inner.predict_many(&requests)
            }));
            queue = self.queue.lock().expect("batch queue");
            queue.busy = false;
            let results = match results {
                Ok(results) => results,
                Err(panic) => {
                    self.wake.notify_all();
                    drop(queue);
                    std::panic::resume_unwind(panic);
                }
            };
            queue.stats.batches += 1;
            queue.stats.requests += batch.len() as u64;
            queue.stats.largest = queue.stats.largest.max(batch.len());
            for (request, result) in batch.iter().zip(results) {
                queue.done.insert(request.id, result);
            }
            self.wake.notify_all();
        }
    }

    fn views(&self) -> usize {
        self.inner.views()
    }

    /// A model of one view goes through the shared batches; one of several views (an
    /// ensemble planned pessimistically) is asked directly.
    fn predict_views(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Vec<Prediction>> {
        if self.inner.views() == 1 {
            vec![self.predict(state, actions)]
        } else {
            self.inner.predict_views(state, actions)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Heuristic;
    use scoopnet_world::{ActionBounds, SimConfig, SimRng, Simulator};
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// The heuristic, counting how many requests each call carried.
    struct Counting {
        inner: Heuristic,
        calls: AtomicUsize,
    }

    impl Dynamics for Counting {
        fn name(&self) -> &str {
            "counting"
        }
        fn predict(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Prediction> {
            self.inner.predict(state, actions)
        }
        fn predict_many(&self, requests: &[(&HeightMap, &[ScoopDump])]) -> Vec<Vec<Prediction>> {
            self.calls.fetch_add(1, Ordering::Relaxed);
            requests
                .iter()
                .map(|(s, a)| self.inner.predict(s, a))
                .collect()
        }
    }

    #[test]
    fn concurrent_requests_share_batches_and_each_gets_its_own_answer() {
        let config = SimConfig::default();
        let bounds = ActionBounds::for_config(&config);
        let heuristic = Heuristic::new(&config);
        let threads = 7;
        let mut batched = BatchedDynamics::new(
            Counting {
                inner: heuristic.clone(),
                calls: AtomicUsize::new(0),
            },
            threads,
        );
        // No timing: a batch runs when all seven requests are queued (the linger only bounds
        // a broken test). Each thread waits for its answer before its next request, so the
        // rounds go in lockstep: one batch of seven per round.
        batched.linger = Duration::from_secs(60);
        let rounds = 4;
        std::thread::scope(|scope| {
            for t in 0..threads {
                let (batched, heuristic, bounds, config) = (&batched, &heuristic, &bounds, &config);
                scope.spawn(move || {
                    let state = Simulator::new(config.clone(), t as u64).height_map();
                    let mut rng = SimRng::seed_from_u64(100 + t as u64);
                    for _ in 0..rounds {
                        let actions: Vec<_> = (0..5).map(|_| bounds.sample(&mut rng)).collect();
                        let got = batched.predict(&state, &actions);
                        assert_eq!(got, heuristic.predict(&state, &actions));
                    }
                });
            }
        });
        let stats = batched.stats();
        assert_eq!(stats.requests, (threads * rounds) as u64);
        assert_eq!(
            stats.batches as usize,
            batched.inner().calls.load(Ordering::Relaxed)
        );
        assert_eq!(
            (stats.batches, stats.largest),
            (rounds as u64, threads),
            "requests were merged: {stats:?}"
        );
    }
}
