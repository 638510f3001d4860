//! [`CellHandle`]: starts a cell's thread and talks to it. Every request is a `Command` on the
//! cell's channel, answered on a oneshot; nothing outside the thread changes a cell.

use std::sync::Arc;
use std::sync::mpsc::{self, Sender};
use std::thread::JoinHandle;

use scoopnet_world::{CellId, Goal, ScoopDump};
use tokio::sync::{oneshot, watch};

use super::command::{Command, Reply};
use super::context::CellContext;
use super::supervisor::Supervisor;
use super::{
    ActionSummary, CellSnapshot, CellSource, CommandError, Control, LiveFrame, PreviewRequest,
    PreviewResult, RuntimeOptions, Shared,
};

/// A handle on one running cell. Dropping it does not stop the cell; [`CellHandle::shutdown`]
/// does.
pub struct CellHandle {
    cell: CellId,
    source: CellSource,
    commands: Sender<Command>,
    live: watch::Receiver<Option<Arc<LiveFrame>>>,
    snapshot: watch::Receiver<Arc<CellSnapshot>>,
    thread: std::sync::Mutex<Option<JoinHandle<()>>>,
}

impl CellHandle {
    /// Starts cell `cell` from `source`, planning with the shared models and carrying out runs
    /// of the shared run book.
    pub fn spawn(
        cell: CellId,
        source: CellSource,
        shared: Shared,
        options: RuntimeOptions,
    ) -> Self {
        let (commands, inbox) = mpsc::channel();
        let (context, live, snapshot) =
            CellContext::new(cell, source.clone(), shared, options, inbox);
        let supervisor = Supervisor::new(context);
        let thread = std::thread::Builder::new()
            .name(format!("cell{cell}"))
            .spawn(move || supervisor.run())
            .expect("spawning a cell thread");
        Self {
            cell,
            source,
            commands,
            live,
            snapshot,
            thread: std::sync::Mutex::new(Some(thread)),
        }
    }

    pub fn cell(&self) -> CellId {
        self.cell
    }

    pub fn source(&self) -> &CellSource {
        &self.source
    }

    /// The live stream: the newest frame (none before the first).
    pub fn live(&self) -> watch::Receiver<Option<Arc<LiveFrame>>> {
        self.live.clone()
    }

    /// The cell's state, goal, run and last action.
    pub fn snapshot(&self) -> watch::Receiver<Arc<CellSnapshot>> {
        self.snapshot.clone()
    }

    async fn ask<T>(&self, make: impl FnOnce(Reply<T>) -> Command) -> Result<T, CommandError> {
        let (reply, answer) = oneshot::channel();
        self.commands
            .send(make(reply))
            .map_err(|_| CommandError::Gone)?;
        answer.await.map_err(|_| CommandError::Gone)?
    }

    /// Sets the goal (validated against the cell's tray).
    pub async fn set_goal(&self, goal: Goal, by: &str) -> Result<(), CommandError> {
        let by = by.to_owned();
        self.ask(|reply| Command::SetGoal { goal, by, reply }).await
    }

    /// Plans from a fresh state estimate without acting.
    pub async fn preview(&self, request: PreviewRequest) -> Result<PreviewResult, CommandError> {
        self.ask(|reply| Command::Preview { request, reply }).await
    }

    /// Executes one action (validated against the tray's bounds). With `planned_for` (a
    /// preview's [`PreviewResult::state_version`]) it is refused as
    /// [`CommandError::Stale`] when the cell has acted or changed its goal since.
    pub async fn execute(
        &self,
        action: ScoopDump,
        by: &str,
        planned_for: Option<u64>,
    ) -> Result<ActionSummary, CommandError> {
        let by = by.to_owned();
        self.ask(|reply| Command::Execute {
            action,
            by,
            planned_for,
            reply,
        })
        .await
    }

    /// Starts run `id`, which must be approved in the run book; refused (and never started)
    /// if it was withdrawn or aborted meanwhile.
    pub async fn start_run(&self, id: u64) -> Result<(), CommandError> {
        self.ask(|reply| Command::StartRun { id, reply }).await
    }

    /// Pauses, resumes or aborts the run, or restarts a failed cell (which opens the source
    /// again into a new recording); `by` is audited. The run book has the change when this
    /// returns.
    pub async fn control(&self, control: Control, by: &str) -> Result<(), CommandError> {
        let by = by.to_owned();
        self.ask(|reply| Command::Control { control, by, reply })
            .await
    }

    /// Makes the cell thread panic (fault-injection tests of the supervisor).
    pub fn inject_panic(&self) {
        let _ = self.commands.send(Command::InjectPanic);
    }

    /// Stops the cell: aborts its run, finishes its recording, and joins its thread.
    /// Blocking; call from a blocking context.
    pub fn shutdown(&self) {
        let _ = self.commands.send(Command::Shutdown);
        let thread = self.thread.lock().expect("cell thread handle").take();
        if let Some(thread) = thread {
            let _ = thread.join();
        }
    }
}
