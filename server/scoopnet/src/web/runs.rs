//! The run book: proposed, running and finished autonomous runs, kept in memory and written to
//! `data_dir/runs/<id>.json` whenever one changes state, so the history outlives a restart.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{SystemTime, UNIX_EPOCH};

use app::wire::{CemSettings, FinalMetrics, RunInfo, RunProposal, RunState};
use scoopnet_cells::runtime::{RunOutcome, RunProgress};
use scoopnet_planner::metrics::{in_goal_error_mm, volume_moved_cm3};

pub fn unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

pub struct RunBook {
    dir: PathBuf,
    runs: Mutex<BTreeMap<u64, RunInfo>>,
}

/// How a goal request reads in the run history.
pub fn describe_goal(goal: Option<&app::wire::GoalRequest>) -> String {
    use app::wire::GoalRequest;
    match goal {
        None => "the cell's goal".to_owned(),
        Some(GoalRequest::Pile(p)) => format!(
            "pile at ({:.0}, {:.0}) cm, σ {:.1} cm, {:.0} cm³",
            p.x_cm, p.y_cm, p.sigma_cm, p.volume_cm3
        ),
        Some(GoalRequest::Glyph(g)) => format!(
            "{:?} at ({:.0}, {:.0}) cm, {:.0} cm tall, {:.0} cm³",
            g.text, g.x_cm, g.y_cm, g.size_cm, g.volume_cm3
        ),
        Some(GoalRequest::Grid(g)) => format!("a drawn goal of {:.0} cm³", g.volume_cm3()),
    }
}

impl RunBook {
    /// Loads the history in `dir`. Runs that were live when the server stopped are marked
    /// failed.
    pub fn open(dir: &Path) -> anyhow::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let mut runs = BTreeMap::new();
        for entry in std::fs::read_dir(dir)? {
            let path = entry?.path();
            // `<id>.json` is a run; `<id>.goal.json` the goal it was proposed with.
            let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
            if path.extension().is_none_or(|e| e != "json") || stem.contains('.') {
                continue;
            }
            let parsed = std::fs::read_to_string(&path)
                .map_err(anyhow::Error::from)
                .and_then(|text| Ok(serde_json::from_str::<RunInfo>(&text)?));
            match parsed {
                Ok(mut run) => {
                    if !run.state.is_over() {
                        run.state = RunState::Failed;
                        run.message = Some("the server stopped during the run".into());
                    }
                    runs.insert(run.id, run);
                }
                Err(e) => tracing::warn!(file = %path.display(), "skipping a run file: {e:#}"),
            }
        }
        Ok(Self {
            dir: dir.to_owned(),
            runs: Mutex::new(runs),
        })
    }

    fn save(&self, run: &RunInfo) {
        let path = self.dir.join(format!("{}.json", run.id));
        let tmp = path.with_extension("json.tmp");
        let result = std::fs::write(&tmp, serde_json::to_vec_pretty(run).expect("serialises"))
            .and_then(|()| std::fs::rename(&tmp, &path));
        if let Err(e) = result {
            tracing::error!(file = %path.display(), "saving run {}: {e}", run.id);
        }
    }

    /// Records a proposal (with the goal grid it runs toward, if one was given); it waits for
    /// an approval.
    pub fn propose(
        &self,
        proposal: &RunProposal,
        by: &str,
        goal: Option<&app::wire::Grid>,
    ) -> RunInfo {
        let mut runs = self.runs.lock().expect("run book");
        let id = runs.keys().next_back().map_or(1, |last| last + 1);
        if let Some(goal) = goal {
            let path = self.dir.join(format!("{id}.goal.json"));
            if let Err(e) =
                std::fs::write(&path, serde_json::to_vec(goal).expect("a grid serialises"))
            {
                tracing::error!(file = %path.display(), "saving run {id}'s goal: {e}");
            }
        }
        let run = RunInfo {
            id,
            cell: proposal.cell,
            goal: describe_goal(proposal.goal.as_ref()),
            model: proposal.model.clone(),
            actions: proposal.actions,
            cem: proposal.cem.clone(),
            seed: proposal.seed,
            state: RunState::Proposed,
            proposed_by: by.to_owned(),
            proposed_unix_ms: unix_ms(),
            approved_by: None,
            started_unix_ms: None,
            ended_unix_ms: None,
            done: 0,
            start_error_mm: None,
            errors_mm: Vec::new(),
            message: None,
            final_metrics: None,
        };
        runs.insert(id, run.clone());
        self.save(&run);
        run
    }

    /// The goal run `id` was proposed with, if any.
    pub fn goal_of(&self, id: u64) -> Option<app::wire::Grid> {
        let bytes = std::fs::read(self.dir.join(format!("{id}.goal.json"))).ok()?;
        serde_json::from_slice(&bytes).ok()
    }

    pub fn get(&self, id: u64) -> Option<RunInfo> {
        self.runs.lock().expect("run book").get(&id).cloned()
    }

    /// Newest first.
    pub fn list(&self) -> Vec<RunInfo> {
        self.runs
            .lock()
            .expect("run book")
            .values()
            .rev()
            .cloned()
            .collect()
    }

    /// Changes one run and saves it; `None` if there is no such run.
    pub fn update(&self, id: u64, change: impl FnOnce(&mut RunInfo)) -> Option<RunInfo> {
        let mut runs = self.runs.lock().expect("run book");
        let run = runs.get_mut(&id)?;
        let before = run.state;
        change(run);
        let run = run.clone();
        drop(runs);
        if run.state != before || run.state.is_over() {
            self.save(&run);
        }
        Some(run)
    }

    /// Folds a cell's live progress into its run; saves on every state change.
    pub fn absorb(&self, progress: &RunProgress) -> Option<RunInfo> {
        let id = progress.spec.id;
        let already_over = self.get(id)?.state.is_over() && self.get(id)?.final_metrics.is_some();
        if already_over {
            return self.get(id);
        }
        self.update(id, |run| {
            run.done = progress.done;
            run.start_error_mm = Some(progress.start_error_mm);
            run.errors_mm = progress.errors_mm.clone();
            run.started_unix_ms = Some(progress.started_unix_ms);
            run.ended_unix_ms = progress.ended_unix_ms;
            run.state = match &progress.outcome {
                None if progress.paused => RunState::Paused,
                None => RunState::Running,
                Some(RunOutcome::Finished) => RunState::Finished,
                Some(RunOutcome::Aborted { by, reason }) => {
                    run.message = Some(format!("{reason} ({by})"));
                    RunState::Aborted
                }
                Some(RunOutcome::Failed { message }) => {
                    run.message = Some(message.clone());
                    RunState::Failed
                }
            };
            if progress.outcome.is_some()
                && let (Some(state), Some(goal), Some(start)) =
                    (&progress.final_state, &progress.goal, &progress.start_state)
            {
                run.final_metrics = Some(FinalMetrics {
                    l1_mm: state.mean_abs_diff_mm(goal),
                    in_goal_mm: in_goal_error_mm(state, goal),
                    volume_moved_cm3: volume_moved_cm3(start, state),
                });
            }
        })
    }
}

/// The planner's settings from the wire's.
pub fn cem_config(cem: &CemSettings) -> scoopnet_planner::CemConfig {
    scoopnet_planner::CemConfig {
        candidates: cem.candidates,
        elites: cem.elites,
        iterations: cem.iterations,
        min_std_fraction: cem.min_std_fraction,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn proposal() -> RunProposal {
        RunProposal {
            cell: 2,
            model: "heuristic".into(),
            actions: 5,
            cem: CemSettings::default(),
            seed: 3,
            goal: None,
        }
    }

    #[test]
    fn proposals_get_increasing_ids_and_survive_a_reopen_as_failed_if_live() {
        let dir = std::env::temp_dir().join(format!("scoopnet-runbook-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let book = RunBook::open(&dir).unwrap();
        let first = book.propose(&proposal(), "ada", None);
        let goal = app::wire::Grid::zeros(4, 3, 1.0);
        let second = book.propose(&proposal(), "ada", Some(&goal));
        assert_eq!(book.goal_of(2), Some(goal));
        assert_eq!(book.goal_of(1), None);
        assert_eq!(first.goal, "the cell's goal");
        assert_eq!((first.id, second.id), (1, 2));
        book.update(1, |run| {
            run.state = RunState::Finished;
        });
        book.update(2, |run| {
            run.state = RunState::Running;
            run.approved_by = Some("bob".into());
        });
        let reopened = RunBook::open(&dir).unwrap();
        let runs = reopened.list();
        assert_eq!(runs.len(), 2);
        assert_eq!(runs[0].id, 2, "newest first");
        assert_eq!(runs[0].state, RunState::Failed);
        assert_eq!(runs[0].approved_by.as_deref(), Some("bob"));
        assert_eq!(runs[1].state, RunState::Finished);
        assert_eq!(reopened.propose(&proposal(), "ada", None).id, 3);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
