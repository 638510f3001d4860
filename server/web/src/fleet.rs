//! The server's cells: starting them, and turning what they publish into wire messages once
//! per change (not once per viewer).
//!
//! Per cell two tasks run on the async runtime: the *frame encoder* turns each live frame into
//! binary height-map and depth [`GridFrame`]s, and the *monitor* encodes the cell's snapshot as
//! its [`CellInfo`] message and goal frame. Both only read and encode (runs are written by
//! their cell, through the run book) and publish through `watch`, so each viewer's socket just
//! clones the newest bytes.

use std::sync::Arc;

use app::wire::{CellInfo, GridFrame, GridKind, GridValues, Holdability, ServerMessage};
use axum::body::Bytes;
use scoopnet_cells::runtime::{
    CellHandle, CellSnapshot, CellSource, LiveFrame, RuntimeOptions, Shared,
};
use scoopnet_world::{CellId, Goal, HeightMap};
use tokio::sync::watch;

use crate::convert::{cell_info, wire_cell};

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
    /// The goal's region as a [`GridKind::Region`] frame.
    pub region: Option<Bytes>,
    pub goal_map: Option<Arc<Goal>>,
}

/// One cell as the web layer sees it.
pub struct ServedCell {
    pub handle: Arc<CellHandle>,
    pub frames: watch::Receiver<Option<Arc<EncodedFrame>>>,
    pub info: watch::Receiver<Arc<EncodedInfo>>,
    /// How the cell's current goal stands against the angle of repose, once worked out.
    pub holdable: HoldableCache,
}

/// The holdability of one goal of a cell (by its `goal_seq`): worked out on the first ask,
/// kept until the goal changes. One entry: a new goal replaces the old.
#[derive(Default)]
pub struct HoldableCache(std::sync::Mutex<Option<(u64, Holdability)>>);

impl HoldableCache {
    /// The holdability of goal `goal_seq`, if it was worked out.
    pub fn cached(&self, goal_seq: u64) -> Option<Holdability> {
        let kept = self.0.lock().expect("holdable cache lock");
        kept.as_ref()
            .filter(|(seq, _)| *seq == goal_seq)
            .map(|(_, held)| held.clone())
    }

    pub fn keep(&self, goal_seq: u64, held: Holdability) {
        *self.0.lock().expect("holdable cache lock") = Some((goal_seq, held));
    }
}

/// All cells, numbered from 1, and what they share (the models, the run book).
pub struct Fleet {
    pub cells: Vec<ServedCell>,
    pub shared: Shared,
}

impl Fleet {
    /// Starts one cell per source (at most 255); must be called inside the tokio runtime.
    pub fn start(sources: Vec<CellSource>, shared: Shared, options: &RuntimeOptions) -> Self {
        let cells = sources
            .into_iter()
            .enumerate()
            .map_while(|(k, source)| {
                let cell = CellId::nth(k)?;
                let handle = Arc::new(CellHandle::spawn(
                    cell,
                    source,
                    shared.clone(),
                    options.clone(),
                ));
                let frames = spawn_frame_encoder(cell, handle.live());
                let info = spawn_monitor(handle.snapshot());
                Some(ServedCell {
                    handle,
                    frames,
                    info,
                    holdable: HoldableCache::default(),
                })
            })
            .collect();
        Self { cells, shared }
    }

    /// Cell `cell`, if this server runs it.
    pub fn cell(&self, cell: CellId) -> Option<&ServedCell> {
        self.cells.get(cell.index()?)
    }

    pub fn numbers(&self) -> Vec<u8> {
        self.cells
            .iter()
            .map(|c| wire_cell(c.handle.cell()))
            .collect()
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

fn grid_frame(kind: GridKind, cell: CellId, seq: u64, map: &HeightMap, captured_us: u64) -> Bytes {
    GridFrame {
        kind,
        cell: wire_cell(cell),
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

fn encode_live(cell: CellId, frame: &LiveFrame) -> EncodedFrame {
    let depth = GridFrame {
        kind: GridKind::Depth,
        cell: wire_cell(cell),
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
    cell: CellId,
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
) -> watch::Receiver<Arc<EncodedInfo>> {
    let first = snapshot.borrow_and_update().clone();
    let (tx, rx) = watch::channel(Arc::new(encode_info(&first, None)));
    tokio::spawn(async move {
        while snapshot.changed().await.is_ok() {
            let current = snapshot.borrow_and_update().clone();
            let previous = tx.borrow().clone();
            tx.send_replace(Arc::new(encode_info(&current, Some(&previous))));
        }
    });
    rx
}

/// Encodes a snapshot (a pure function: the run book is the cell's to write, not ours).
fn encode_info(snapshot: &CellSnapshot, previous: Option<&EncodedInfo>) -> EncodedInfo {
    let info = cell_info(snapshot);
    let json = Bytes::from(ServerMessage::Cell(Box::new(info.clone())).to_json());
    // The goal's frames are encoded only when the goal changes.
    let (goal, region, goal_map) = match previous {
        Some(p) if p.goal_seq == snapshot.goal_seq => {
            (p.goal.clone(), p.region.clone(), p.goal_map.clone())
        }
        _ => {
            let (cell, seq) = (snapshot.cell, snapshot.goal_seq);
            let goal = snapshot.goal.as_ref();
            (
                goal.map(|g| grid_frame(GridKind::Goal, cell, seq, &g.map, 0)),
                goal.map(|g| {
                    let region =
                        scoopnet_recording::messages::region_grid(&g.region, g.map.cell_cm());
                    grid_frame(GridKind::Region, cell, seq, &region, 0)
                }),
                snapshot.goal.clone(),
            )
        }
    };
    EncodedInfo {
        info,
        json,
        goal_seq: snapshot.goal_seq,
        goal,
        region,
        goal_map,
    }
}
