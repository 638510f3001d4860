//! What a cell's thread works with and publishes: its number and source, the shared models
//! and run book, its options, its command inbox, and its live and snapshot publications.

use std::sync::Arc;
use std::sync::mpsc::Receiver;

use scoopnet_world::CellId;
use tokio::sync::watch;

use super::command::Command;
use super::{CellSnapshot, CellSource, LiveFrame, RuntimeOptions, Shared};
use crate::status::CellStatus;

pub(super) struct CellContext {
    pub(super) cell: CellId,
    pub(super) source: CellSource,
    pub(super) shared: Shared,
    pub(super) options: RuntimeOptions,
    pub(super) inbox: Receiver<Command>,
    pub(super) live: watch::Sender<Option<Arc<LiveFrame>>>,
    snapshot_tx: watch::Sender<Arc<CellSnapshot>>,
    /// What the cell publishes; the worker changes it and calls [`CellContext::publish`].
    pub(super) snapshot: CellSnapshot,
}

pub(super) type Publications = (
    CellContext,
    watch::Receiver<Option<Arc<LiveFrame>>>,
    watch::Receiver<Arc<CellSnapshot>>,
);

impl CellContext {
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
            state_version: 0,
            actions: 0,
            last_action: None,
            run: None,
            recording: None,
            recording_stopped: None,
            restarts: 0,
            planning: None,
        };
        let (snapshot_tx, snapshot_rx) = watch::channel(Arc::new(snapshot.clone()));
        let context = Self {
            cell,
            source,
            shared,
            options,
            inbox,
            live,
            snapshot_tx,
            snapshot,
        };
        (context, live_rx, snapshot_rx)
    }

    pub(super) fn publish(&self) {
        self.snapshot_tx
            .send_replace(Arc::new(self.snapshot.clone()));
    }
}

/// The message of a caught panic.
pub(super) fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "panic".to_owned())
}
