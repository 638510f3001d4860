//! The supervisor owns a cell's thread: it runs a [`Worker`] and contains its failures. A
//! panic or an error marks the cell `error` (the message kept), fails its run, and finishes
//! its recording; only a restart or a shutdown leaves that state.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::Arc;
use std::sync::mpsc::Receiver;

use scoopnet_world::CellId;
use tokio::sync::watch;

use super::handle::Command;
use super::worker::{Exit, Worker};
use super::{CellSnapshot, CellSource, Control, LiveFrame, RuntimeOptions, Shared};
use crate::runs::RunOutcome;
use crate::status::CellStatus;

pub(super) struct Supervisor {
    pub(super) cell: CellId,
    pub(super) source: CellSource,
    pub(super) shared: Shared,
    pub(super) options: RuntimeOptions,
    pub(super) inbox: Receiver<Command>,
    pub(super) live: watch::Sender<Option<Arc<LiveFrame>>>,
    snapshot_tx: watch::Sender<Arc<CellSnapshot>>,
    /// What the cell publishes; the worker changes it and calls [`Supervisor::publish`].
    pub(super) snapshot: CellSnapshot,
}

pub(super) type Publications = (
    Supervisor,
    watch::Receiver<Option<Arc<LiveFrame>>>,
    watch::Receiver<Arc<CellSnapshot>>,
);

impl Supervisor {
    pub(super) fn new(
        cell: CellId,
        source: CellSource,
        shared: Shared,
        options: RuntimeOptions,
        inbox: Receiver<Command>,
    ) -> Publications {
        let (live, live_rx) = watch::channel(None);
        let snapshot = CellSnapshot {
            cell,
            source: source.label(),
            can_act: source.can_act(),
            status: CellStatus::Idle,
            goal_seq: 0,
            goal: None,
            error_mm: None,
            actions: 0,
            last_action: None,
            run: None,
            recording: None,
            restarts: 0,
        };
        let (snapshot_tx, snapshot_rx) = watch::channel(Arc::new(snapshot.clone()));
        let supervisor = Self {
            cell,
            source,
            shared,
            options,
            inbox,
            live,
            snapshot_tx,
            snapshot,
        };
        (supervisor, live_rx, snapshot_rx)
    }

    pub(super) fn publish(&self) {
        self.snapshot_tx
            .send_replace(Arc::new(self.snapshot.clone()));
    }

    pub(super) fn run(mut self) {
        let mut restart = 0u32;
        loop {
            let message = match Worker::start(&mut self, restart) {
                Ok(mut worker) => {
                    let outcome = catch_unwind(AssertUnwindSafe(|| worker.run()));
                    let exit = match outcome {
                        Ok(exit) => exit,
                        Err(payload) => Exit::Failed(format!(
                            "cell thread panicked: {}",
                            panic_message(payload.as_ref())
                        )),
                    };
                    match exit {
                        Exit::Shutdown => {
                            worker.finish(None);
                            return;
                        }
                        Exit::Failed(message) => {
                            worker.finish(Some(&message));
                            message
                        }
                    }
                }
                Err(message) => message,
            };
            tracing::error!(cell = %self.cell, "cell failed: {message}");
            self.snapshot.status = CellStatus::Error { message };
            self.fail_run();
            self.publish();
            // In the error state only a restart or a shutdown does anything.
            loop {
                match self.inbox.recv() {
                    Ok(Command::Control {
                        control: Control::Restart,
                        by,
                        reply,
                    }) => {
                        tracing::info!(target: "audit", cell = %self.cell, by, "cell restarted");
                        restart += 1;
                        self.snapshot.restarts = restart;
                        self.snapshot.status = CellStatus::Idle;
                        let _ = reply.send(Ok(()));
                        break;
                    }
                    Ok(Command::Shutdown) | Err(_) => return,
                    Ok(other) => other.refuse(&self.snapshot.status),
                }
            }
        }
    }

    /// A run that was live when the cell failed ends failed.
    fn fail_run(&mut self) {
        let Some(run) = self.snapshot.run.as_ref().filter(|r| r.state.is_live()) else {
            return;
        };
        let failed = RunOutcome::Failed {
            message: "the cell failed".into(),
        };
        match self.shared.runs.end(run.id, failed, None) {
            Ok(record) => self.snapshot.run = Some(record),
            Err(e) => tracing::error!(cell = %self.cell, "ending run {}: {e}", run.id),
        }
    }
}

pub(super) fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "panic".to_owned())
}
