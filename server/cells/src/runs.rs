//! Autonomous runs and their one owner, the [`RunBook`].
//!
//! A run is a state machine:
//!
//! ```text
//!   Proposed ──approve──► Approved ──start──► Running ⇄ Paused ──► Finished | Failed | Aborted
//!      │                     │
//!      └──withdraw──► Withdrawn   └──abort──► Aborted (never started)
//! ```
//!
//! Every transition happens under the book's one lock and is written to
//! `dir/<id>.json` (atomically) before the lock is released, so two requests racing on one run
//! see one order: approve and withdraw of a proposed run cannot both succeed, and a run that
//! was withdrawn or aborted before it started can never be started ([`RunBook::start`] is the
//! only way into `Running`, and the cell calls it before its first action).
//!
//! A *comparison* is runs proposed together: one goal on several cells, each planning with
//! its own model, approved in one step ([`RunBook::propose_comparison`],
//! [`RunBook::approve_comparison`]); its record (`dir/comparisons/<id>.json`) names its runs,
//! and each run names its comparison.
//!
//! The cell that runs a run reports its progress here ([`RunBook::progress`],
//! [`RunBook::end`]); the web layer only reads, and maps each [`RunRecord`] to its wire type.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use scoopnet_goals::GoalGrid;
use scoopnet_planner::CemConfig;
use scoopnet_world::CellId;
use scoopnet_world::clock::unix_ms;
use scoopnet_world::files::{Access, write_atomic};
use serde::{Deserialize, Serialize};

/// Where a run is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RunState {
    /// Waiting for an operator's approval.
    Proposed,
    /// Approved; the cell has not started it yet.
    Approved,
    Running,
    Paused,
    Finished,
    /// Stopped by an operator (or by the server shutting down).
    Aborted,
    /// Withdrawn before it was approved.
    Withdrawn,
    /// The cell failed during the run, or the server stopped during it.
    Failed,
}

impl RunState {
    pub fn is_over(self) -> bool {
        matches!(
            self,
            RunState::Finished | RunState::Aborted | RunState::Withdrawn | RunState::Failed
        )
    }

    /// Approved, running or paused: the cell owns what happens next.
    pub fn is_live(self) -> bool {
        matches!(
            self,
            RunState::Approved | RunState::Running | RunState::Paused
        )
    }

    pub fn name(self) -> &'static str {
        match self {
            RunState::Proposed => "proposed",
            RunState::Approved => "approved",
            RunState::Running => "running",
            RunState::Paused => "paused",
            RunState::Finished => "finished",
            RunState::Aborted => "aborted",
            RunState::Withdrawn => "withdrawn",
            RunState::Failed => "failed",
        }
    }
}

/// How a finished (or aborted) run left the tray.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FinalMetrics {
    /// The region error with spill of the state the run left, mm
    /// ([`scoopnet_planner::metrics::cell_error_mm`]; none in runs saved before it existed;
    /// the whole tray's in runs saved before goals had regions).
    #[serde(default)]
    pub error_mm: Option<f64>,
    /// The whole-tray error with spill, mm (none in runs saved before goals had regions).
    #[serde(default)]
    pub tray_error_mm: Option<f64>,
    /// The paper's plain tray L1, mm.
    pub l1_mm: f64,
    /// Mean height error where the goal has media, mm (none for an empty goal).
    pub in_goal_mm: Option<f64>,
    pub volume_moved_cm3: f64,
}

/// What an operator proposes.
#[derive(Debug, Clone)]
pub struct RunPlan {
    pub cell: CellId,
    /// What the run goes toward, in words.
    pub goal_label: String,
    /// The goal to set on the cell at approval (`None`: the cell's goal then).
    pub goal: Option<GoalGrid>,
    pub model: String,
    pub actions: u32,
    pub cem: CemConfig,
    pub seed: u64,
}

/// One run, as stored in `<id>.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    pub id: u64,
    pub cell: CellId,
    /// What the run goes toward, in words (`pile at (12, 20) cm, ...`, `the cell's goal`).
    #[serde(default)]
    pub goal: String,
    pub model: String,
    pub actions: u32,
    pub cem: CemConfig,
    pub seed: u64,
    pub state: RunState,
    pub proposed_by: String,
    pub proposed_unix_ms: u64,
    pub approved_by: Option<String>,
    pub started_unix_ms: Option<u64>,
    pub ended_unix_ms: Option<u64>,
    pub done: u32,
    /// The region error with spill before the first action, mm.
    pub start_error_mm: Option<f64>,
    /// The region error with spill after each action, mm.
    pub errors_mm: Vec<f64>,
    /// Why it stopped, for aborted, withdrawn and failed runs.
    pub message: Option<String>,
    pub final_metrics: Option<FinalMetrics>,
    /// The comparison this run is part of.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub comparison: Option<u64>,
}

/// The tray a run left (its last perceived height-map) and the goal it went toward.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FinalTray {
    pub tray: GoalGrid,
    pub goal: GoalGrid,
}

/// The most runs one comparison may hold (a server has at most 16 cells).
pub const MAX_COMPARISON_RUNS: usize = 16;

/// Runs proposed together (one goal, several cells and models), as stored in
/// `comparisons/<id>.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    pub id: u64,
    /// The operator's name for it (or one made from its goal).
    pub name: String,
    /// What its runs go toward, in words.
    pub goal: String,
    /// Its runs, in the order they were proposed (the view's order).
    pub runs: Vec<u64>,
    pub proposed_by: String,
    pub proposed_unix_ms: u64,
    /// Who approved its runs (in one step).
    pub approved_by: Option<String>,
}

/// How a live run ended.
#[derive(Debug, Clone, PartialEq)]
pub enum RunOutcome {
    Finished,
    Aborted { by: String, reason: String },
    Failed { message: String },
}

/// A transition the run's state does not allow, or no such run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RunError {
    #[error("no run {0}")]
    NotFound(u64),
    #[error("run {id} is {state}: cannot {action}", state = .state.name())]
    Refused {
        id: u64,
        state: RunState,
        action: &'static str,
    },
    #[error("saving run {id}: {reason}")]
    Storage { id: u64, reason: String },
    #[error("no comparison {0}")]
    NoComparison(u64),
    /// A comparison that cannot be proposed as asked (its runs, its cells).
    #[error("comparison {id}: {reason}")]
    Comparison { id: u64, reason: String },
    #[error("saving comparison {id}: {reason}")]
    ComparisonStorage { id: u64, reason: String },
}

/// The runs of a server: proposals, live runs and the history, kept in memory and on disk.
pub struct RunBook {
    dir: PathBuf,
    runs: Mutex<Runs>,
}

/// The runs, and those whose end could not be saved yet (a full disk): their files are
/// rewritten by the next transition that saves.
#[derive(Default)]
struct Runs {
    all: BTreeMap<u64, RunRecord>,
    unsaved: std::collections::BTreeSet<u64>,
    comparisons: BTreeMap<u64, Comparison>,
}

impl std::ops::Deref for Runs {
    type Target = BTreeMap<u64, RunRecord>;
    fn deref(&self) -> &Self::Target {
        &self.all
    }
}

impl std::ops::DerefMut for Runs {
    fn deref_mut(&mut self) -> &mut Self::Target {
        &mut self.all
    }
}

/// Whether a transition waits for its file ([`RunBook::transition`]).
#[derive(Debug, Clone, Copy)]
enum Save {
    /// Nothing changes unless the file is written (a start, an approval).
    First,
    /// The change happened in the cell already (an action done, a pause, an end): it is kept
    /// in memory now and written as soon as a save works.
    OrLater,
}

/// Where the comparisons are kept, inside the run book's folder.
const COMPARISONS_DIR: &str = "comparisons";

/// The comparisons in `dir` (none if it does not exist); unreadable files are skipped.
fn read_comparisons(dir: &Path) -> std::io::Result<BTreeMap<u64, Comparison>> {
    let mut comparisons = BTreeMap::new();
    let entries = match std::fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(comparisons),
        Err(e) => return Err(e),
    };
    for entry in entries {
        let path = entry?.path();
        if path.extension().is_none_or(|e| e != "json") {
            continue;
        }
        let parsed = std::fs::read_to_string(&path)
            .map_err(|e| e.to_string())
            .and_then(|text| serde_json::from_str::<Comparison>(&text).map_err(|e| e.to_string()));
        match parsed {
            Ok(comparison) => {
                comparisons.insert(comparison.id, comparison);
            }
            Err(e) => tracing::warn!(file = %path.display(), "skipping a comparison file: {e}"),
        }
    }
    Ok(comparisons)
}

impl RunBook {
    /// Loads the history in `dir` (created if missing). Runs that were live when the server
    /// stopped are marked failed.
    pub fn open(dir: &Path) -> std::io::Result<Self> {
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
                .map_err(|e| e.to_string())
                .and_then(|text| {
                    serde_json::from_str::<RunRecord>(&text).map_err(|e| e.to_string())
                });
            match parsed {
                Ok(mut run) => {
                    if run.state.is_live() {
                        run.state = RunState::Failed;
                        run.message = Some("the server stopped during the run".into());
                    }
                    runs.insert(run.id, run);
                }
                Err(e) => tracing::warn!(file = %path.display(), "skipping a run file: {e}"),
            }
        }
        let comparisons = read_comparisons(&dir.join(COMPARISONS_DIR))?;
        Ok(Self {
            dir: dir.to_owned(),
            runs: Mutex::new(Runs {
                all: runs,
                unsaved: Default::default(),
                comparisons,
            }),
        })
    }

    fn save(&self, run: &RunRecord) -> Result<(), RunError> {
        let path = self.dir.join(format!("{}.json", run.id));
        let bytes = serde_json::to_vec_pretty(run).expect("a run serialises");
        write_atomic(&path, &bytes, Access::Default).map_err(|e| RunError::Storage {
            id: run.id,
            reason: format!("{}: {e}", path.display()),
        })
    }

    /// Records a proposal (and the goal it runs toward, if one was given); it waits for an
    /// approval.
    pub fn propose(&self, plan: RunPlan, by: &str) -> Result<RunRecord, RunError> {
        let mut runs = self.runs.lock().expect("run book");
        let id = runs.keys().next_back().map_or(1, |last| last + 1);
        if let Some(goal) = &plan.goal {
            self.write_goal(id, goal)?;
        }
        let run = Self::proposed(id, plan, by);
        self.save(&run)?;
        runs.insert(id, run.clone());
        self.save_unsaved(&mut runs);
        Ok(run)
    }

    fn write_goal(&self, id: u64, goal: &GoalGrid) -> Result<(), RunError> {
        let path = self.dir.join(format!("{id}.goal.json"));
        let bytes = serde_json::to_vec(goal).expect("a grid serialises");
        write_atomic(&path, &bytes, Access::Default).map_err(|e| RunError::Storage {
            id,
            reason: format!("{}: {e}", path.display()),
        })
    }

    fn proposed(id: u64, plan: RunPlan, by: &str) -> RunRecord {
        RunRecord {
            id,
            cell: plan.cell,
            goal: plan.goal_label,
            model: plan.model,
            actions: plan.actions,
            cem: plan.cem,
            seed: plan.seed,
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
            comparison: None,
        }
    }

    /// Records a comparison: one proposed run per plan (at most [`MAX_COMPARISON_RUNS`],
    /// each on a different cell), all or none. The runs wait for one approval,
    /// [`RunBook::approve_comparison`].
    pub fn propose_comparison(
        &self,
        name: String,
        goal_label: String,
        plans: Vec<RunPlan>,
        by: &str,
    ) -> Result<(Comparison, Vec<RunRecord>), RunError> {
        let mut runs = self.runs.lock().expect("run book");
        let id = runs
            .comparisons
            .keys()
            .next_back()
            .map_or(1, |last| last + 1);
        let refuse = |reason: String| RunError::Comparison { id, reason };
        if !(2..=MAX_COMPARISON_RUNS).contains(&plans.len()) {
            return Err(refuse(format!(
                "a comparison has 2 to {MAX_COMPARISON_RUNS} runs, got {}",
                plans.len()
            )));
        }
        let mut cells: Vec<CellId> = plans.iter().map(|p| p.cell).collect();
        cells.sort();
        if let Some(twice) = cells.windows(2).find(|w| w[0] == w[1]) {
            return Err(refuse(format!("cell {} is in it twice", twice[0])));
        }
        let first = runs.keys().next_back().map_or(1, |last| last + 1);
        let mut made = Vec::with_capacity(plans.len());
        let mut written = Vec::new();
        let result = (|| {
            for (k, plan) in plans.into_iter().enumerate() {
                let run_id = first + k as u64;
                if let Some(goal) = &plan.goal {
                    written.push(self.dir.join(format!("{run_id}.goal.json")));
                    self.write_goal(run_id, goal)?;
                }
                let mut run = Self::proposed(run_id, plan, by);
                run.comparison = Some(id);
                written.push(self.dir.join(format!("{run_id}.json")));
                self.save(&run)?;
                made.push(run);
            }
            let comparison = Comparison {
                id,
                name,
                goal: goal_label,
                runs: made.iter().map(|r| r.id).collect(),
                proposed_by: by.to_owned(),
                proposed_unix_ms: unix_ms(),
                approved_by: None,
            };
            self.save_comparison(&comparison)?;
            Ok(comparison)
        })();
        match result {
            Ok(comparison) => {
                for run in &made {
                    runs.insert(run.id, run.clone());
                }
                runs.comparisons.insert(id, comparison.clone());
                self.save_unsaved(&mut runs);
                Ok((comparison, made))
            }
            Err(e) => {
                // None of it: a comparison is proposed whole or not at all.
                for path in written {
                    let _ = std::fs::remove_file(path);
                }
                Err(e)
            }
        }
    }

    fn save_comparison(&self, comparison: &Comparison) -> Result<(), RunError> {
        let dir = self.dir.join(COMPARISONS_DIR);
        let storage = |e: std::io::Error| RunError::ComparisonStorage {
            id: comparison.id,
            reason: format!("{}: {e}", dir.display()),
        };
        std::fs::create_dir_all(&dir).map_err(storage)?;
        let bytes = serde_json::to_vec_pretty(comparison).expect("a comparison serialises");
        write_atomic(
            &dir.join(format!("{}.json", comparison.id)),
            &bytes,
            Access::Default,
        )
        .map_err(storage)
    }

    /// Approves every proposed run of comparison `id` in one step, under one lock: a run that
    /// was withdrawn meanwhile stays withdrawn. Returns the runs it approved (their cells start
    /// them next); none when none was still proposed.
    pub fn approve_comparison(&self, id: u64, by: &str) -> Result<Vec<RunRecord>, RunError> {
        let mut book = self.runs.lock().expect("run book");
        let mut comparison = book
            .comparisons
            .get(&id)
            .cloned()
            .ok_or(RunError::NoComparison(id))?;
        let mut approved = Vec::new();
        for run_id in &comparison.runs {
            let Some(run) = book.all.get(run_id) else {
                continue;
            };
            if run.state != RunState::Proposed {
                continue;
            }
            let mut changed = run.clone();
            changed.state = RunState::Approved;
            changed.approved_by = Some(by.to_owned());
            if let Err(e) = self.save(&changed) {
                // Those approved so far stay approved (their files say so); the rest wait.
                tracing::error!(
                    comparison = id,
                    run = run_id,
                    "approving a compared run: {e}"
                );
                break;
            }
            book.all.insert(*run_id, changed.clone());
            approved.push(changed);
        }
        if !approved.is_empty() {
            comparison.approved_by = Some(by.to_owned());
            if let Err(e) = self.save_comparison(&comparison) {
                tracing::error!(comparison = id, "saving who approved it: {e}");
            }
            book.comparisons.insert(id, comparison);
        }
        Ok(approved)
    }

    /// Newest first.
    pub fn comparisons(&self) -> Vec<Comparison> {
        let book = self.runs.lock().expect("run book");
        book.comparisons.values().rev().cloned().collect()
    }

    /// Comparison `id` and its runs (in its order).
    pub fn comparison(&self, id: u64) -> Option<(Comparison, Vec<RunRecord>)> {
        let book = self.runs.lock().expect("run book");
        let comparison = book.comparisons.get(&id)?.clone();
        let runs = comparison
            .runs
            .iter()
            .filter_map(|r| book.all.get(r).cloned())
            .collect();
        Some((comparison, runs))
    }

    /// The goal run `id` was proposed with, if any.
    pub fn goal_of(&self, id: u64) -> Option<GoalGrid> {
        let bytes = std::fs::read(self.dir.join(format!("{id}.goal.json"))).ok()?;
        serde_json::from_slice(&bytes).ok()
    }

    /// Keeps the tray a live run left and the goal it went toward (`<id>.final.json`), so that
    /// the run, and a comparison it is part of, still show them once the cell has moved on.
    /// Called by the run's cell before [`RunBook::end`]; refused for a run that is not live.
    pub fn keep_final_tray(&self, id: u64, tray: &FinalTray) -> Result<(), RunError> {
        let runs = self.runs.lock().expect("run book");
        let run = runs.get(&id).ok_or(RunError::NotFound(id))?;
        if !run.state.is_live() {
            return Err(RunError::Refused {
                id,
                state: run.state,
                action: "keep its final tray",
            });
        }
        let path = self.dir.join(format!("{id}.final.json"));
        let bytes = serde_json::to_vec(tray).expect("grids serialise");
        write_atomic(&path, &bytes, Access::Default).map_err(|e| RunError::Storage {
            id,
            reason: format!("{}: {e}", path.display()),
        })
    }

    /// The tray run `id` left and its goal, if it ended and they were kept.
    pub fn final_tray(&self, id: u64) -> Option<FinalTray> {
        let bytes = std::fs::read(self.dir.join(format!("{id}.final.json"))).ok()?;
        serde_json::from_slice(&bytes).ok()
    }

    pub fn get(&self, id: u64) -> Option<RunRecord> {
        self.runs.lock().expect("run book").get(&id).cloned()
    }

    /// Newest first.
    pub fn list(&self) -> Vec<RunRecord> {
        let runs = self.runs.lock().expect("run book");
        runs.values().rev().cloned().collect()
    }

    /// One transition: `change` runs under the lock only if the run's state is one of `from`,
    /// and the changed run is saved before the lock is released. A failed save leaves the run
    /// as it was, except for an ending ([`Save::OrLater`]): a run that has stopped acting is
    /// over whether or not its file could be written, so it ends in memory at once (nothing
    /// can leave it live and unabortable) and its file is written by the next save that
    /// works; until then the run book's files say it was live, which a restart reads as
    /// failed.
    fn transition(
        &self,
        id: u64,
        from: &[RunState],
        action: &'static str,
        save: Save,
        change: impl FnOnce(&mut RunRecord),
    ) -> Result<RunRecord, RunError> {
        let mut runs = self.runs.lock().expect("run book");
        let run = runs.get_mut(&id).ok_or(RunError::NotFound(id))?;
        if !from.contains(&run.state) {
            return Err(RunError::Refused {
                id,
                state: run.state,
                action,
            });
        }
        let mut changed = run.clone();
        change(&mut changed);
        match (self.save(&changed), save) {
            (Ok(()), _) => {
                *run = changed.clone();
                runs.unsaved.remove(&id);
            }
            (Err(e), Save::OrLater) => {
                tracing::error!(
                    run = id,
                    "the run ended, and saving it failed (retried with the next save): {e}"
                );
                *run = changed.clone();
                runs.unsaved.insert(id);
                return Ok(changed);
            }
            (Err(e), Save::First) => return Err(e),
        }
        self.save_unsaved(&mut runs);
        Ok(changed)
    }

    /// After a save that worked (the disk has room again): the runs whose changes could not be
    /// saved are written now.
    fn save_unsaved(&self, runs: &mut Runs) {
        let pending: Vec<u64> = runs.unsaved.iter().copied().collect();
        for other in pending {
            if let Some(record) = runs.all.get(&other)
                && self.save(record).is_ok()
            {
                runs.unsaved.remove(&other);
            }
        }
    }

    /// Approves a proposed run. Exactly one of a racing approval and withdrawal succeeds.
    pub fn approve(&self, id: u64, by: &str) -> Result<RunRecord, RunError> {
        self.transition(
            id,
            &[RunState::Proposed],
            "approve it",
            Save::First,
            |run| {
                run.state = RunState::Approved;
                run.approved_by = Some(by.to_owned());
            },
        )
    }

    /// Takes back an approval that could not be carried out (the cell refused the goal or the
    /// run): the run awaits approval again, as if never approved.
    pub fn unapprove(&self, id: u64) -> Result<RunRecord, RunError> {
        self.transition(
            id,
            &[RunState::Approved],
            "take back its approval",
            Save::First,
            |run| {
                run.state = RunState::Proposed;
                run.approved_by = None;
            },
        )
    }

    /// Withdraws a proposed run. Exactly one of a racing approval and withdrawal succeeds.
    pub fn withdraw(&self, id: u64, by: &str) -> Result<RunRecord, RunError> {
        self.transition(
            id,
            &[RunState::Proposed],
            "withdraw it",
            Save::OrLater,
            |run| {
                run.ended_unix_ms = Some(unix_ms());
                run.state = RunState::Withdrawn;
                run.message = Some(format!("withdrawn before approval ({by})"));
            },
        )
    }

    /// Stops a run its cell has not started: a proposed one is withdrawn, an approved one
    /// aborted (it will never start). A running or paused run is refused: its cell must
    /// abort it.
    pub fn stop_unstarted(&self, id: u64, by: &str) -> Result<RunRecord, RunError> {
        self.transition(
            id,
            &[RunState::Proposed, RunState::Approved],
            "stop it before it starts",
            Save::OrLater,
            |run| {
                run.ended_unix_ms = Some(unix_ms());
                if run.state == RunState::Proposed {
                    run.state = RunState::Withdrawn;
                    run.message = Some(format!("withdrawn before approval ({by})"));
                } else {
                    run.state = RunState::Aborted;
                    run.message = Some(format!("aborted before it started ({by})"));
                }
            },
        )
    }

    /// The cell starts an approved run: the only way into `Running`. Refused once the run
    /// was withdrawn or aborted, so such a run never issues an action.
    pub fn start(&self, id: u64, start_error_mm: f64) -> Result<RunRecord, RunError> {
        self.transition(id, &[RunState::Approved], "start it", Save::First, |run| {
            run.state = RunState::Running;
            run.started_unix_ms = Some(unix_ms());
            run.start_error_mm = Some(start_error_mm);
        })
    }

    /// One action of a running run is done; `error_mm` is the error with spill after it.
    pub fn progress(&self, id: u64, error_mm: f64) -> Result<RunRecord, RunError> {
        self.transition(
            id,
            &[RunState::Running],
            "record an action",
            Save::OrLater,
            |run| {
                run.done += 1;
                run.errors_mm.push(error_mm);
            },
        )
    }

    /// Pauses (`true`) or resumes (`false`) a live run.
    pub fn set_paused(&self, id: u64, paused: bool) -> Result<RunRecord, RunError> {
        let (from, action) = if paused {
            (RunState::Running, "pause it")
        } else {
            (RunState::Paused, "resume it")
        };
        self.transition(id, &[from], action, Save::OrLater, |run| {
            run.state = if paused {
                RunState::Paused
            } else {
                RunState::Running
            };
        })
    }

    /// A live run ended, with the metrics of the state it left (if known).
    pub fn end(
        &self,
        id: u64,
        outcome: RunOutcome,
        metrics: Option<FinalMetrics>,
    ) -> Result<RunRecord, RunError> {
        self.transition(
            id,
            &[RunState::Approved, RunState::Running, RunState::Paused],
            "end it",
            Save::OrLater,
            |run| {
                run.ended_unix_ms = Some(unix_ms());
                run.final_metrics = metrics;
                match outcome {
                    RunOutcome::Finished => run.state = RunState::Finished,
                    RunOutcome::Aborted { by, reason } => {
                        run.state = RunState::Aborted;
                        run.message = Some(format!("{reason} ({by})"));
                    }
                    RunOutcome::Failed { message } => {
                        run.state = RunState::Failed;
                        run.message = Some(message);
                    }
                }
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan() -> RunPlan {
        RunPlan {
            cell: CellId(2),
            goal_label: "the cell's goal".into(),
            goal: None,
            model: "heuristic".into(),
            actions: 5,
            cem: CemConfig::default(),
            seed: 3,
        }
    }

    fn temp_book(name: &str) -> (PathBuf, RunBook) {
        let dir =
            std::env::temp_dir().join(format!("scoopnet-runbook-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let book = RunBook::open(&dir).unwrap();
        (dir, book)
    }

    #[test]
    fn proposals_get_increasing_ids_and_survive_a_reopen_as_failed_if_live() {
        let (dir, book) = temp_book("reopen");
        let first = book.propose(plan(), "ada").unwrap();
        let goal = GoalGrid {
            width: 4,
            height: 3,
            cell_cm: 1.0,
            heights_mm: vec![0.0; 12],
            region: None,
        };
        let second = book
            .propose(
                RunPlan {
                    goal: Some(goal.clone()),
                    ..plan()
                },
                "ada",
            )
            .unwrap();
        assert_eq!(book.goal_of(2), Some(goal));
        assert_eq!(book.goal_of(1), None);
        assert_eq!(first.goal, "the cell's goal");
        assert_eq!((first.id, second.id), (1, 2));
        book.approve(1, "bob").unwrap();
        book.start(1, 9.0).unwrap();
        book.end(1, RunOutcome::Finished, None).unwrap();
        book.approve(2, "bob").unwrap();
        book.start(2, 9.0).unwrap();
        let reopened = RunBook::open(&dir).unwrap();
        let runs = reopened.list();
        assert_eq!(runs.len(), 2);
        assert_eq!(runs[0].id, 2, "newest first");
        assert_eq!(runs[0].state, RunState::Failed);
        assert_eq!(runs[0].approved_by.as_deref(), Some("bob"));
        assert_eq!(runs[1].state, RunState::Finished);
        assert_eq!(reopened.propose(plan(), "ada").unwrap().id, 3);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_run_whose_end_cannot_be_saved_still_ends_and_its_file_follows_when_a_save_works() {
        let (dir, book) = temp_book("unsaved");
        let id = book.propose(plan(), "ada").unwrap().id;
        book.approve(id, "bob").unwrap();
        book.start(id, 9.0).unwrap();
        // The run's file cannot be replaced (a directory in its place stands for a full or
        // failing disk; permissions would not stop root).
        let file = dir.join(format!("{id}.json"));
        std::fs::remove_file(&file).unwrap();
        std::fs::create_dir_all(file.join("blocker")).unwrap();
        assert!(
            matches!(book.progress(id, 5.0), Ok(run) if run.done == 1),
            "an action done is kept"
        );
        let ended = book
            .end(
                id,
                RunOutcome::Aborted {
                    by: "bob".into(),
                    reason: "aborted".into(),
                },
                None,
            )
            .unwrap();
        assert_eq!(ended.state, RunState::Aborted);
        assert_eq!(
            book.get(id).unwrap().state,
            RunState::Aborted,
            "ended in memory"
        );
        let other = book.propose(plan(), "ada").unwrap().id;
        book.approve(other, "bob").unwrap();
        std::fs::remove_dir_all(&file).unwrap();
        // The next save that works writes the ended run's file too.
        book.start(other, 9.0).unwrap();
        let saved: RunRecord = serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
        assert_eq!((saved.state, saved.done), (RunState::Aborted, 1));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_withdrawn_or_aborted_run_can_never_start_and_each_transition_is_checked() {
        let (dir, book) = temp_book("machine");
        let id = book.propose(plan(), "ada").unwrap().id;
        assert_eq!(book.withdraw(id, "ada").unwrap().state, RunState::Withdrawn);
        assert!(matches!(
            book.approve(id, "bob"),
            Err(RunError::Refused {
                state: RunState::Withdrawn,
                ..
            })
        ));
        assert!(book.start(id, 1.0).is_err());

        let id = book.propose(plan(), "ada").unwrap().id;
        book.approve(id, "bob").unwrap();
        assert!(
            book.withdraw(id, "ada").is_err(),
            "approved: no longer withdrawable"
        );
        let aborted = book.stop_unstarted(id, "ada").unwrap();
        assert_eq!(aborted.state, RunState::Aborted);
        assert!(book.start(id, 1.0).is_err(), "aborted before it started");

        let id = book.propose(plan(), "ada").unwrap().id;
        book.approve(id, "bob").unwrap();
        book.start(id, 10.0).unwrap();
        assert!(
            book.stop_unstarted(id, "ada").is_err(),
            "a running run is the cell's to abort"
        );
        book.progress(id, 9.0).unwrap();
        book.set_paused(id, true).unwrap();
        assert!(book.progress(id, 8.0).is_err(), "no actions while paused");
        assert!(book.set_paused(id, true).is_err());
        book.set_paused(id, false).unwrap();
        let ended = book
            .end(
                id,
                RunOutcome::Aborted {
                    by: "ada".into(),
                    reason: "aborted by an operator".into(),
                },
                None,
            )
            .unwrap();
        assert_eq!((ended.state, ended.done), (RunState::Aborted, 1));
        assert!(
            book.end(id, RunOutcome::Finished, None).is_err(),
            "ends once"
        );
        assert_eq!(book.approve(99, "bob"), Err(RunError::NotFound(99)));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn racing_approvals_and_withdrawals_have_exactly_one_winner() {
        let (dir, book) = temp_book("race");
        for _ in 0..50 {
            let id = book.propose(plan(), "ada").unwrap().id;
            let (approved, withdrawn) = std::thread::scope(|scope| {
                let a = scope.spawn(|| book.approve(id, "bob").is_ok());
                let w = scope.spawn(|| book.withdraw(id, "ada").is_ok());
                (a.join().unwrap(), w.join().unwrap())
            });
            assert!(approved != withdrawn, "exactly one wins");
            assert_eq!(book.start(id, 1.0).is_ok(), approved);
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_comparison_is_proposed_whole_approved_in_one_step_and_reopens() {
        let (dir, book) = temp_book("comparison");
        let lone = book.propose(plan(), "ada").unwrap();
        let arms = |cells: &[u8]| -> Vec<RunPlan> {
            cells
                .iter()
                .zip(["heuristic", "single", "scoop-dump"])
                .map(|(&cell, model)| RunPlan {
                    cell: CellId(cell),
                    model: model.into(),
                    ..plan()
                })
                .collect()
        };
        // One cell twice, or a single run: refused, and nothing is recorded.
        for bad in [arms(&[5, 5]), arms(&[5])] {
            let err = book
                .propose_comparison("c".into(), "g".into(), bad, "ada")
                .unwrap_err();
            assert!(matches!(err, RunError::Comparison { .. }), "{err}");
        }
        assert_eq!(book.list().len(), 1);
        let (comparison, runs) = book
            .propose_comparison("pile".into(), "a pile".into(), arms(&[5, 6, 7]), "ada")
            .unwrap();
        assert_eq!(comparison.id, 1);
        let ids: Vec<u64> = runs.iter().map(|r| r.id).collect();
        assert_eq!(ids, [lone.id + 1, lone.id + 2, lone.id + 3]);
        assert_eq!(comparison.runs, ids);
        assert!(runs.iter().all(|r| r.comparison == Some(1)));
        assert!(runs.iter().all(|r| r.state == RunState::Proposed));
        // A run withdrawn before the approval stays withdrawn; the others are approved at once.
        book.withdraw(ids[1], "bob").unwrap();
        let approved = book.approve_comparison(1, "bob").unwrap();
        assert_eq!(
            approved.iter().map(|r| r.id).collect::<Vec<_>>(),
            [ids[0], ids[2]]
        );
        assert!(book.approve_comparison(1, "bob").unwrap().is_empty());
        assert!(matches!(
            book.approve_comparison(9, "bob"),
            Err(RunError::NoComparison(9))
        ));
        book.start(ids[0], 4.0).unwrap();
        book.progress(ids[0], 3.5).unwrap();
        // Reopened: the comparison, who approved it, and its runs' progress are all there.
        drop(book);
        let book = RunBook::open(&dir).unwrap();
        let (reopened, runs) = book.comparison(1).unwrap();
        assert_eq!(reopened.approved_by.as_deref(), Some("bob"));
        assert_eq!(reopened.runs, ids);
        assert_eq!(
            runs.iter().map(|r| r.state).collect::<Vec<_>>(),
            [RunState::Failed, RunState::Withdrawn, RunState::Failed]
        );
        assert_eq!(runs[0].errors_mm, [3.5]);
        assert_eq!(book.comparisons().len(), 1);
        // The next comparison takes the next ids.
        let (second, runs) = book
            .propose_comparison("again".into(), "g".into(), arms(&[1, 2]), "ada")
            .unwrap();
        assert_eq!(second.id, 2);
        assert_eq!(runs[0].id, ids[2] + 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
