//! The server's cells: starting them, and turning what they publish into wire messages once
//! per change (not once per viewer).
//!
//! Per cell two tasks run on the async runtime: the *frame encoder* turns each live frame into
//! binary height-map and depth [`GridFrame`]s, and the *monitor* folds the cell's snapshot into
//! the run book and encodes its [`CellInfo`] message and goal frame. Both publish through
//! `watch`, so each viewer's socket just clones the newest bytes.

use std::sync::Arc;

use app::wire::{
    Action, ActionInfo, CellInfo, CellState, GridFrame, GridKind, GridValues, ServerMessage,
};
use axum::body::Bytes;
use scoopnet_cells::CellStatus;
use scoopnet_cells::runtime::{
    ActionSummary, CellHandle, CellSnapshot, CellSource, LiveFrame, ModelSet, RuntimeOptions,
};
use scoopnet_world::{HeightMap, ScoopDump};
use tokio::sync::watch;

use super::runs::RunBook;

/// A live frame, encoded.
pub struct EncodedFrame {
    pub seq: u64,
    pub height_map: Bytes,
    pub depth: Bytes,
}

/// A cell's state message and goal frame, encoded.
pub struct EncodedInfo {
    pub info: CellInfo,
    pub json: Bytes,
    pub goal_seq: u64,
    pub goal: Option<Bytes>,
    pub goal_map: Option<Arc<HeightMap>>,
}

/// One cell as the web layer sees it.
pub struct ServedCell {
    pub handle: Arc<CellHandle>,
    pub frames: watch::Receiver<Option<Arc<EncodedFrame>>>,
    pub info: watch::Receiver<Arc<EncodedInfo>>,
}

/// All cells, numbered from 1.
pub struct Fleet {
    pub cells: Vec<ServedCell>,
    pub models: Arc<ModelSet>,
    /// Nets that did not load, with why.
    pub missing: Vec<(String, String)>,
}

impl Fleet {
    /// Starts one cell per source; must be called inside the tokio runtime.
    pub fn start(
        sources: Vec<CellSource>,
        models: Arc<ModelSet>,
        missing: Vec<(String, String)>,
        options: &RuntimeOptions,
        runs: Arc<RunBook>,
    ) -> Self {
        let cells = sources
            .into_iter()
            .enumerate()
            .map(|(k, source)| {
                let cell = k as u32 + 1;
                let handle = Arc::new(CellHandle::spawn(
                    cell,
                    source,
                    models.clone(),
                    options.clone(),
                ));
                let frames = spawn_frame_encoder(cell as u8, handle.live());
                let info = spawn_monitor(handle.snapshot(), runs.clone());
                ServedCell {
                    handle,
                    frames,
                    info,
                }
            })
            .collect();
        Self {
            cells,
            models,
            missing,
        }
    }

    /// Cell `n` (from 1).
    pub fn cell(&self, n: u8) -> Option<&ServedCell> {
        self.cells.get(usize::from(n).checked_sub(1)?)
    }

    pub fn numbers(&self) -> Vec<u8> {
        (1..=self.cells.len() as u8).collect()
    }

    /// Stops every cell (runs aborted, recordings finished). Blocking.
    pub fn shutdown(&self) {
        std::thread::scope(|scope| {
            for cell in &self.cells {
                scope.spawn(|| cell.handle.shutdown());
            }
        });
    }
}

fn grid_frame(kind: GridKind, cell: u8, seq: u64, map: &HeightMap, captured_us: u64) -> Bytes {
    GridFrame {
        kind,
        cell,
        seq,
        width: map.width() as u16,
        height: map.height() as u16,
        cell_cm: map.cell_cm(),
        captured_us,
        values: GridValues::F32(map.heights_mm().to_vec()),
    }
    .encode()
    .into()
}

fn encode_live(cell: u8, frame: &LiveFrame) -> EncodedFrame {
    let depth = GridFrame {
        kind: GridKind::Depth,
        cell,
        seq: frame.seq,
        width: frame.depth.width as u16,
        height: frame.depth.height as u16,
        cell_cm: 0.0,
        captured_us: frame.captured_unix_us,
        values: GridValues::U16(frame.depth.mm.clone()),
    };
    EncodedFrame {
        seq: frame.seq,
        height_map: grid_frame(
            GridKind::HeightMap,
            cell,
            frame.seq,
            &frame.height_map,
            frame.captured_unix_us,
        ),
        depth: depth.encode().into(),
    }
}

fn spawn_frame_encoder(
    cell: u8,
    mut live: watch::Receiver<Option<Arc<LiveFrame>>>,
) -> watch::Receiver<Option<Arc<EncodedFrame>>> {
    let (tx, rx) = watch::channel(None);
    tokio::spawn(async move {
        while live.changed().await.is_ok() {
            let frame = live.borrow_and_update().clone();
            if let Some(frame) = frame {
                tx.send_replace(Some(Arc::new(encode_live(cell, &frame))));
            }
        }
    });
    rx
}

fn spawn_monitor(
    mut snapshot: watch::Receiver<Arc<CellSnapshot>>,
    runs: Arc<RunBook>,
) -> watch::Receiver<Arc<EncodedInfo>> {
    let first = snapshot.borrow_and_update().clone();
    let (tx, rx) = watch::channel(Arc::new(encode_info(&first, &runs, None)));
    tokio::spawn(async move {
        while snapshot.changed().await.is_ok() {
            let current = snapshot.borrow_and_update().clone();
            let previous = tx.borrow().clone();
            tx.send_replace(Arc::new(encode_info(&current, &runs, Some(&previous))));
        }
    });
    rx
}

fn encode_info(
    snapshot: &CellSnapshot,
    runs: &RunBook,
    previous: Option<&EncodedInfo>,
) -> EncodedInfo {
    let run = snapshot
        .run
        .as_ref()
        .and_then(|progress| runs.absorb(progress));
    let info = CellInfo {
        cell: snapshot.cell as u8,
        source: snapshot.source.clone(),
        can_act: snapshot.can_act,
        status: cell_state(&snapshot.status),
        goal_seq: snapshot.goal_seq,
        error_mm: snapshot.error_mm,
        actions: snapshot.actions,
        last_action: snapshot.last_action.as_ref().map(action_info),
        run,
        recording: snapshot
            .recording
            .as_ref()
            .and_then(|p| p.file_name())
            .map(|n| n.to_string_lossy().into_owned()),
        restarts: snapshot.restarts,
    };
    let json = Bytes::from(ServerMessage::Cell(Box::new(info.clone())).to_json());
    // The goal frame is encoded only when the goal changes.
    let (goal, goal_map) = match previous {
        Some(p) if p.goal_seq == snapshot.goal_seq => (p.goal.clone(), p.goal_map.clone()),
        _ => (
            snapshot
                .goal
                .as_ref()
                .map(|g| grid_frame(GridKind::Goal, snapshot.cell as u8, snapshot.goal_seq, g, 0)),
            snapshot.goal.clone(),
        ),
    };
    EncodedInfo {
        info,
        json,
        goal_seq: snapshot.goal_seq,
        goal,
        goal_map,
    }
}

pub fn cell_state(status: &CellStatus) -> CellState {
    match status {
        CellStatus::Idle => CellState::Idle,
        CellStatus::Previewing => CellState::Previewing,
        CellStatus::Executing => CellState::Executing,
        CellStatus::Autonomous {
            done,
            total,
            paused,
        } => CellState::Autonomous {
            done: *done,
            total: *total,
            paused: *paused,
        },
        CellStatus::Collecting => CellState::Collecting,
        CellStatus::Error { message } => CellState::Error {
            message: message.clone(),
        },
    }
}

/// The wire's action (the engine's parameters in the same order; `app` cannot see the engine).
pub fn wire_action(a: &ScoopDump) -> Action {
    Action::from_array(a.to_array())
}

pub fn engine_action(a: &Action) -> ScoopDump {
    ScoopDump::from_array(a.to_array())
}

pub fn action_info(summary: &ActionSummary) -> ActionInfo {
    ActionInfo {
        index: summary.index,
        action: wire_action(&summary.action),
        model: summary.model.clone(),
        error_before_mm: summary.error_before_mm,
        error_after_mm: summary.error_after_mm,
        predicted_error_mm: summary.predicted_error_mm,
        by: summary.by.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actions_cross_the_wire_field_for_field() {
        let engine = ScoopDump::from_array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]);
        let wire = wire_action(&engine);
        // Same names, same values: the JSON of both sides is identical.
        assert_eq!(
            serde_json::to_value(wire).unwrap(),
            serde_json::to_value(engine).unwrap()
        );
        assert_eq!(engine_action(&wire), engine);
    }
}
