//! A cell's state machine: what it is doing, and which requests it accepts in each state.
//!
//! ```text
//!            preview          done
//!   Idle ─────────────► Previewing ─────► Idle
//!   Idle ── execute ──► Executing ──────► Idle
//!   Idle ── approved ─► Autonomous ⇄ Paused ── finished/aborted ──► Idle
//!   Idle ── collect ──► Collecting ─────► Idle
//!   any ─── failure ──► Error ── restart ──► Idle
//! ```
//!
//! A cell whose link drops is `Disconnected` (set by the runtime, not by an event here): it
//! takes no work until the link is back, when it returns to where it was, a run paused.

use serde::{Deserialize, Serialize};

/// What a cell is doing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum CellStatus {
    Idle,
    /// Planning candidates for an operator to look at.
    Previewing,
    /// Running one chosen action.
    Executing,
    /// An approved run: `done` of `total` actions.
    Autonomous {
        done: u32,
        total: u32,
        paused: bool,
    },
    Collecting,
    /// Failed; the recording up to the failure is kept. An operator may restart the cell.
    Error {
        message: String,
    },
    /// The link to the cell (an agent on another machine) is down: it takes no work until it
    /// is back. `message` says what was lost (an action in flight is reported here).
    Disconnected {
        message: String,
    },
}

/// What happens to a cell.
#[derive(Debug, Clone, PartialEq)]
pub enum CellEventKind {
    Preview,
    Execute,
    /// An operator approved a run of `total` actions.
    StartRun {
        total: u32,
    },
    ActionDone,
    Pause,
    Resume,
    Abort,
    Collect,
    /// The current preview, action, run or collection finished.
    Finished,
    Failed(String),
    Restart,
}

/// A request the cell's state does not allow, and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("cell is {state}: cannot {event}")]
pub struct TransitionError {
    pub state: &'static str,
    pub event: String,
}

impl CellStatus {
    /// The state's name, as logs and the UI show it.
    pub fn name(&self) -> &'static str {
        match self {
            CellStatus::Idle => "idle",
            CellStatus::Previewing => "previewing",
            CellStatus::Executing => "executing",
            CellStatus::Autonomous { paused: true, .. } => "paused",
            CellStatus::Autonomous { .. } => "autonomous",
            CellStatus::Collecting => "collecting",
            CellStatus::Error { .. } => "error",
            CellStatus::Disconnected { .. } => "disconnected",
        }
    }

    /// The state after `event`, or why the event is refused in this state.
    pub fn next(&self, event: &CellEventKind) -> Result<CellStatus, TransitionError> {
        use CellEventKind as E;
        use CellStatus as S;
        let refuse = || TransitionError {
            state: self.name(),
            event: format!("{event:?}").to_lowercase(),
        };
        Ok(match (self, event) {
            // A failure ends anything; a restart only leaves the error state.
            (S::Error { .. }, E::Restart) => S::Idle,
            (S::Error { .. } | S::Disconnected { .. }, _) => return Err(refuse()),
            (_, E::Failed(message)) => S::Error {
                message: message.clone(),
            },
            (S::Idle, E::Preview) => S::Previewing,
            (S::Idle, E::Execute) => S::Executing,
            (S::Idle, E::StartRun { total }) if *total > 0 => S::Autonomous {
                done: 0,
                total: *total,
                paused: false,
            },
            (S::Idle, E::Collect) => S::Collecting,
            (S::Previewing | S::Executing | S::Collecting, E::Finished) => S::Idle,
            (
                S::Autonomous {
                    done,
                    total,
                    paused: false,
                },
                E::ActionDone,
            ) => {
                if done + 1 >= *total {
                    S::Idle
                } else {
                    S::Autonomous {
                        done: done + 1,
                        total: *total,
                        paused: false,
                    }
                }
            }
            (S::Autonomous { done, total, .. }, E::Pause) => S::Autonomous {
                done: *done,
                total: *total,
                paused: true,
            },
            (
                S::Autonomous {
                    done,
                    total,
                    paused: true,
                },
                E::Resume,
            ) => S::Autonomous {
                done: *done,
                total: *total,
                paused: false,
            },
            (S::Autonomous { .. } | S::Collecting, E::Abort) => S::Idle,
            (S::Autonomous { .. }, E::Finished) => S::Idle,
            _ => return Err(refuse()),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use CellEventKind as E;

    fn run(events: &[E]) -> Result<CellStatus, TransitionError> {
        events
            .iter()
            .try_fold(CellStatus::Idle, |state, event| state.next(event))
    }

    #[test]
    fn a_run_counts_its_actions_pauses_resumes_and_ends_idle() {
        let state = run(&[E::StartRun { total: 3 }, E::ActionDone, E::Pause]).unwrap();
        assert_eq!(
            state,
            CellStatus::Autonomous {
                done: 1,
                total: 3,
                paused: true
            }
        );
        assert_eq!(state.name(), "paused");
        let e = state.next(&E::ActionDone).unwrap_err();
        assert_eq!(e.to_string(), "cell is paused: cannot actiondone");
        let state = state.next(&E::Resume).unwrap();
        let state = state
            .next(&E::ActionDone)
            .unwrap()
            .next(&E::ActionDone)
            .unwrap();
        assert_eq!(state, CellStatus::Idle);
        assert_eq!(
            run(&[E::StartRun { total: 5 }, E::Abort]),
            Ok(CellStatus::Idle)
        );
    }

    #[test]
    fn busy_cells_refuse_new_work_and_failures_need_a_restart() {
        assert!(run(&[E::Execute, E::Preview]).is_err());
        assert!(run(&[E::Preview, E::StartRun { total: 2 }]).is_err());
        assert!(run(&[E::StartRun { total: 0 }]).is_err(), "an empty run");
        let failed = run(&[E::Collect, E::Failed("panic: boom".into())]).unwrap();
        assert_eq!(failed.name(), "error");
        for event in [E::Preview, E::Execute, E::Finished, E::Resume] {
            assert!(failed.next(&event).is_err(), "{event:?}");
        }
        assert_eq!(failed.next(&E::Restart), Ok(CellStatus::Idle));
        assert!(CellStatus::Idle.next(&E::Restart).is_err());
        let json = serde_json::to_string(&failed).unwrap();
        assert_eq!(json, r#"{"state":"error","message":"panic: boom"}"#);
    }
}
