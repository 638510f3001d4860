//! The supervisor owns a cell's thread: it runs a [`Worker`] and contains its failures. A
//! panic or an error marks the cell `error` (the message kept), fails its run, and finishes
//! its recording; only a restart or a shutdown leaves that state.

use std::panic::{AssertUnwindSafe, catch_unwind};

use super::Control;
use super::command::Command;
use super::context::{CellContext, panic_message};
use super::worker::{Exit, Worker};
use crate::runs::RunOutcome;
use crate::status::CellStatus;

pub(super) struct Supervisor {
    context: CellContext,
}

impl Supervisor {
    pub(super) fn new(context: CellContext) -> Self {
        Self { context }
    }

    pub(super) fn run(mut self) {
        let mut restart = 0u32;
        loop {
            let message = match Worker::start(&mut self.context, restart) {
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
            tracing::error!(cell = %self.context.cell, "cell failed: {message}");
            self.context.snapshot.status = CellStatus::Error { message };
            self.fail_run();
            self.context.publish();
            // In the error state only a restart or a shutdown does anything.
            loop {
                match self.context.inbox.recv() {
                    Ok(Command::Control {
                        control: Control::Restart,
                        by,
                        reply,
                    }) => {
                        tracing::info!(target: "audit", cell = %self.context.cell, by, "cell restarted");
                        restart += 1;
                        self.context.snapshot.restarts = restart;
                        self.context.snapshot.status = CellStatus::Idle;
                        let _ = reply.send(Ok(()));
                        break;
                    }
                    Ok(Command::Shutdown) | Err(_) => return,
                    Ok(other) => other.refuse(&self.context.snapshot.status),
                }
            }
        }
    }

    /// A run that was live when the cell failed ends failed.
    fn fail_run(&mut self) {
        let Some(run) = self
            .context
            .snapshot
            .run
            .as_ref()
            .filter(|r| r.state.is_live())
        else {
            return;
        };
        let failed = RunOutcome::Failed {
            message: "the cell failed".into(),
        };
        match self.context.shared.runs.end(run.id, failed, None) {
            Ok(record) => self.context.snapshot.run = Some(record),
            Err(e) => tracing::error!(cell = %self.context.cell, "ending run {}: {e}", run.id),
        }
    }
}
