//! The commands a cell's thread takes, each with the oneshot its answer goes back on.

use tokio::sync::oneshot;

use scoopnet_world::{Goal, ScoopDump};

use super::{ActionSummary, CommandError, Control, PreviewRequest, PreviewResult};
use crate::status::{CellStatus, TransitionError};

pub(super) type Reply<T> = oneshot::Sender<Result<T, CommandError>>;

/// What the cell thread is asked to do.
pub(super) enum Command {
    SetGoal {
        goal: Goal,
        by: String,
        reply: Reply<()>,
    },
    Preview {
        request: PreviewRequest,
        reply: Reply<PreviewResult>,
    },
    Execute {
        action: ScoopDump,
        by: String,
        /// The preview's state version, when the action is one of its candidates.
        planned_for: Option<u64>,
        reply: Reply<ActionSummary>,
    },
    /// Start approved run `id` of the run book.
    StartRun {
        id: u64,
        reply: Reply<()>,
    },
    Control {
        control: Control,
        by: String,
        reply: Reply<()>,
    },
    InjectPanic,
    Shutdown,
}

impl Command {
    /// Answers a command that cannot run in the error state.
    pub(super) fn refuse(self, status: &CellStatus) {
        let refused = |event: &str| {
            CommandError::Transition(TransitionError {
                state: status.name(),
                event: event.to_owned(),
            })
        };
        match self {
            Command::SetGoal { reply, .. }
            | Command::StartRun { reply, .. }
            | Command::Control { reply, .. } => {
                let _ = reply.send(Err(refused("do that")));
            }
            Command::Preview { reply, .. } => {
                let _ = reply.send(Err(refused("preview")));
            }
            Command::Execute { reply, .. } => {
                let _ = reply.send(Err(refused("execute")));
            }
            Command::InjectPanic | Command::Shutdown => {}
        }
    }
}
