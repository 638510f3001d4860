//! The planner thread of a cell: CEM jobs from the worker, answered with the best candidates
//! and every model's view of them. It finishes its current job before it sees a closed
//! channel, so a shutdown waits for at most one CEM.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, Sender};
use std::time::Instant;

use scoopnet_planner::metrics::cell_error_mm;
use scoopnet_planner::{ActionSpace, CemConfig, ModelRegistry, RANDOM, plan_cancellable};
use scoopnet_world::{Goal, HeightMap, ScoopDump, SimRng};

use super::context::panic_message;
use super::{CommandError, PreviewCandidate, PreviewResult};

/// A job for the planner thread.
pub(super) struct Job {
    pub(super) id: u64,
    /// The cell's state version when the job was made.
    pub(super) state_version: u64,
    pub(super) state: Arc<HeightMap>,
    pub(super) goal: Arc<Goal>,
    pub(super) model: String,
    pub(super) cem: CemConfig,
    pub(super) top: usize,
    pub(super) seed: u64,
    /// Previews want every model's prediction of every candidate.
    pub(super) preview: bool,
    /// Set by the worker when nobody waits for the answer any more (the HTTP request went
    /// away, the run was aborted, the server is stopping): the search stops within one batch.
    pub(super) cancel: Arc<AtomicBool>,
    /// Candidates scored so far, set by the planner between batches (the worker publishes it).
    pub(super) progress: Arc<AtomicUsize>,
}

impl Job {
    /// The candidates the search scores in all.
    pub(super) fn total(&self) -> usize {
        if self.model == RANDOM {
            0
        } else {
            self.cem.evaluations()
        }
    }
}

pub(super) struct JobResult {
    pub(super) id: u64,
    pub(super) outcome: Result<PreviewResult, CommandError>,
}

/// The planner thread's loop: until the worker drops its job sender.
pub(super) fn run_planner(
    models: Arc<ModelRegistry>,
    space: ActionSpace,
    media_cm3: f64,
    jobs: Receiver<Job>,
    results: Sender<JobResult>,
) {
    for job in jobs {
        let id = job.id;
        let outcome = catch_unwind(AssertUnwindSafe(|| {
            plan_job(&models, &space, media_cm3, job)
        }))
        .unwrap_or_else(|payload| {
            Err(CommandError::Failed(format!(
                "planning panicked: {}",
                panic_message(payload.as_ref())
            )))
        });
        if results.send(JobResult { id, outcome }).is_err() {
            return;
        }
    }
}

fn plan_job(
    models: &ModelRegistry,
    space: &ActionSpace,
    media_cm3: f64,
    job: Job,
) -> Result<PreviewResult, CommandError> {
    let started = Instant::now();
    let mut rng = SimRng::seed_from_u64(job.seed);
    let (state, goal) = (job.state.as_ref(), job.goal.as_ref());
    let top: Vec<(ScoopDump, f64)> = if job.model == RANDOM {
        (0..job.top.max(1))
            .map(|_| (space.bounds.sample(&mut rng), f64::NAN))
            .collect()
    } else {
        let scorer = models
            .scorer(&job.model)
            .ok_or_else(|| CommandError::UnknownModel(job.model.clone()))?;
        let watch = |evaluated| {
            job.progress.store(evaluated, Ordering::Relaxed);
            job.cancel.load(Ordering::Relaxed)
        };
        plan_cancellable(
            state, goal, scorer, space, &job.cem, &mut rng, job.top, &watch,
        )?
        .ok_or(CommandError::Cancelled)?
        .top
    };
    let actions: Vec<ScoopDump> = top.iter().map(|(a, _)| *a).collect();
    let mut candidates: Vec<PreviewCandidate> = top
        .iter()
        .map(|&(action, score)| PreviewCandidate {
            action,
            score,
            predictions: Vec::new(),
            value_score: None,
        })
        .collect();
    // A run step wants only the choosing model's prediction (to record and report).
    for model in models.dynamics() {
        if !job.preview && model.name() != job.model {
            continue;
        }
        for (candidate, prediction) in candidates.iter_mut().zip(model.predict(state, &actions)) {
            let error = cell_error_mm(&prediction.next, goal, media_cm3);
            candidate
                .predictions
                .push((model.name().to_owned(), prediction.next, error));
        }
    }
    if job.preview
        && let Some(value) = models.value()
    {
        for (candidate, score) in candidates
            .iter_mut()
            .zip(value.score(state, &goal.map, &actions))
        {
            candidate.value_score = Some(f64::from(score));
        }
    }
    Ok(PreviewResult {
        state_version: job.state_version,
        model: job.model.clone(),
        state: state.clone(),
        goal: goal.clone(),
        error_mm: cell_error_mm(state, goal, media_cm3),
        candidates,
        elapsed_ms: started.elapsed().as_secs_f64() * 1e3,
    })
}
