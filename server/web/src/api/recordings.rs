//! Recordings: the list, streamed downloads, and a recording's state estimates for replay.

use std::path::Path as FsPath;

use app::wire::{GridKind, RecordingInfo, RecordingsInfo};
use axum::Json;
use axum::body::Body as HttpBody;
use axum::body::Bytes;
use axum::extract::State;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use scoopnet_cells::runtime::recordings_in;
use scoopnet_perception::Perceiver;
use scoopnet_recording::{Pacing, RecordingError, RecordingReader, ReplayCell};
use scoopnet_world::clock::unix_ms_of;
use scoopnet_world::{CellId, HeightMap};

use super::ApiResult;
use crate::WebState;
use crate::auth::Viewer;
use crate::error::{ApiFailure, ApiPath};

fn recording_cell(name: &str) -> Option<u8> {
    name.strip_prefix("cell")?
        .split(|c: char| !c.is_ascii_digit())
        .next()?
        .parse()
        .ok()
}

pub async fn recordings(_: Viewer, State(state): State<WebState>) -> ApiResult<RecordingsInfo> {
    let dir = state.recordings_dir();
    // The disk's own list of open files (the fleet's copy of each cell follows a moment later).
    let disk = state.fleet.shared.disk.clone();
    // Reading each finished file's summary is file work: off the async threads.
    let mut out: Vec<RecordingInfo> = tokio::task::spawn_blocking(move || {
        let files = recordings_in(&dir)
            .map_err(|e| ApiFailure::internal(format!("listing {}: {e}", dir.display())))?;
        Ok::<_, ApiFailure>(
            files
                .iter()
                .filter_map(|path| {
                    let meta = std::fs::metadata(path).ok()?;
                    let name = path.file_name()?.to_string_lossy().into_owned();
                    let active = disk.is_open(path);
                    let summary = if active {
                        None
                    } else {
                        scoopnet_recording::retention::summary(path).ok().flatten()
                    };
                    Some(RecordingInfo {
                        cell: recording_cell(&name),
                        bytes: meta.len(),
                        modified_unix_ms: meta.modified().map_or(0, unix_ms_of),
                        active,
                        start_unix_ms: summary.map(|s| s.start_ns / 1_000_000),
                        duration_s: summary
                            .map(|s| s.end_ns.saturating_sub(s.start_ns) as f64 / 1e9),
                        actions: summary.map(|s| s.actions),
                        name,
                    })
                })
                .collect(),
        )
    })
    .await
    .map_err(|e| ApiFailure::internal(e.to_string()))??;
    // Newest first, by when the recording started (a file being written: by now).
    let started = |r: &RecordingInfo| r.start_unix_ms.unwrap_or(r.modified_unix_ms);
    out.sort_by(|a, b| started(b).cmp(&started(a)).then(a.name.cmp(&b.name)));
    let disk = &state.fleet.shared.disk;
    Ok(Json(RecordingsInfo {
        usage: crate::convert::recordings_usage(&disk.usage(), disk.policy()),
        files: out,
    }))
}

/// The file of recording `name`: a 422 for a name that is not a plain `*.mcap` file name, a
/// 404 for one that is not there.
fn recording_path(state: &WebState, name: &str) -> Result<std::path::PathBuf, ApiFailure> {
    let Some(path) = state.fleet.shared.disk.file_of(name) else {
        return Err(ApiFailure::invalid(
            "name",
            format!("{name:?} is not a recording name"),
        ));
    };
    if !path.is_file() {
        return Err(ApiFailure::not_found(
            "name",
            format!("no recording {name}"),
        ));
    }
    Ok(path)
}

pub async fn download(
    _: Viewer,
    State(state): State<WebState>,
    ApiPath(name): ApiPath<String>,
) -> Result<Response, ApiFailure> {
    let path = recording_path(&state, &name)?;
    let file = tokio::fs::File::open(&path)
        .await
        .map_err(|_| ApiFailure::not_found("name", format!("no recording {name}")))?;
    let length = file.metadata().await.map(|m| m.len()).unwrap_or(0);
    let stream = tokio_util::io::ReaderStream::new(file);
    let mut response = HttpBody::from_stream(stream).into_response();
    let headers = response.headers_mut();
    headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/octet-stream"),
    );
    headers.insert(header::CONTENT_LENGTH, HeaderValue::from(length));
    if let Ok(value) = HeaderValue::from_str(&format!("attachment; filename=\"{name}\"")) {
        headers.insert(header::CONTENT_DISPOSITION, value);
    }
    Ok(response)
}

/// `GET /api/recordings/NAME/heightmaps`: the recording's state estimates, as binary
/// height-map grid frames one after another (seq = index, capture time = log time), for the
/// replay scrubber, with its goals as goal frames where they were set. Streamed as they are read (a few frames in memory, not the whole
/// recording), at most [`REPLAY_STREAMS`] at once (503 beyond).
pub async fn recording_heightmaps(
    viewer: Viewer,
    state: State<WebState>,
    name: ApiPath<String>,
) -> Result<Response, ApiFailure> {
    replay_stream(viewer, state, name, Replayed::Estimates).await
}

/// `GET /api/recordings/NAME/perceived`: as `heightmaps`, for a recording that holds no state
/// estimates (its cell never acted or previewed): each recorded depth frame perceived into a
/// height-map, as a live tile shows it.
pub async fn recording_perceived(
    viewer: Viewer,
    state: State<WebState>,
    name: ApiPath<String>,
) -> Result<Response, ApiFailure> {
    replay_stream(viewer, state, name, Replayed::PerceivedDepth).await
}

/// What a replay stream sends.
#[derive(Debug, Clone, Copy)]
enum Replayed {
    /// The recorded state estimates (`/cellN/heightmap`).
    Estimates,
    /// The recorded depth frames, each perceived into a height-map here.
    PerceivedDepth,
}

async fn replay_stream(
    _: Viewer,
    State(state): State<WebState>,
    ApiPath(name): ApiPath<String>,
    replayed: Replayed,
) -> Result<Response, ApiFailure> {
    let path = recording_path(&state, &name)?;
    let permit = state
        .replay_streams
        .clone()
        .try_acquire_owned()
        .map_err(|_| {
            ApiFailure::new(
                StatusCode::SERVICE_UNAVAILABLE,
                Some("name"),
                format!("{REPLAY_STREAMS} replays are being read already; try again shortly"),
            )
        })?;
    let unreadable = |e: RecordingError| {
        ApiFailure::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            Some("name"),
            e.to_string(),
        )
    };
    let (frames, receiver) = tokio::sync::mpsc::channel::<Bytes>(REPLAY_FRAMES_IN_FLIGHT);
    let send = move |frame| send_or_give_up(&frames, frame, REPLAY_STALL);
    // Open it first, so that a file that is no recording is a 422, not a broken stream.
    match replayed {
        Replayed::Estimates => {
            let reader = tokio::task::spawn_blocking(move || RecordingReader::open(&path))
                .await
                .map_err(|e| ApiFailure::internal(e.to_string()))?
                .map_err(unreadable)?;
            tokio::task::spawn_blocking(move || {
                let _permit = permit;
                heightmap_frames(reader, send);
            });
        }
        Replayed::PerceivedDepth => {
            let replay = tokio::task::spawn_blocking(move || {
                ReplayCell::open(&path, None, Pacing::AsFastAsPossible)
            })
            .await
            .map_err(|e| ApiFailure::internal(e.to_string()))?
            .map_err(unreadable)?;
            tokio::task::spawn_blocking(move || {
                let _permit = permit;
                perceived_frames(replay, send);
            });
        }
    }
    let stream = futures_util::stream::unfold(receiver, |mut receiver| async move {
        let frame = receiver.recv().await?;
        Some((Ok::<Bytes, std::io::Error>(frame), receiver))
    });
    let mut response = HttpBody::from_stream(stream).into_response();
    response.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/octet-stream"),
    );
    Ok(response)
}

/// The most state estimates one replay request returns.
pub const MAX_REPLAY_FRAMES: usize = 20_000;
/// Replay streams read at once.
pub const REPLAY_STREAMS: usize = 2;
/// Frames read ahead of a replay stream's client.
const REPLAY_FRAMES_IN_FLIGHT: usize = 8;
/// A client that takes no frame for this long loses its replay stream, and its slot goes to
/// the next (a client that never reads cannot hold one of the [`REPLAY_STREAMS`]).
pub const REPLAY_STALL: std::time::Duration = std::time::Duration::from_secs(10);

/// Hands `frame` to the stream; `false` once the client went away or took nothing for
/// `stall` (the reading thread then stops, releasing its slot).
fn send_or_give_up(
    frames: &tokio::sync::mpsc::Sender<Bytes>,
    mut frame: Bytes,
    stall: std::time::Duration,
) -> bool {
    use tokio::sync::mpsc::error::TrySendError;
    let since = std::time::Instant::now();
    loop {
        match frames.try_send(frame) {
            Ok(()) => return true,
            Err(TrySendError::Closed(_)) => return false,
            Err(TrySendError::Full(back)) => {
                if since.elapsed() >= stall {
                    tracing::info!("a replay's client took no frame for {stall:?}: stream ended");
                    return false;
                }
                frame = back;
                std::thread::sleep(std::time::Duration::from_millis(10));
            }
        }
    }
}

/// Sends each state estimate of `reader` as an encoded grid frame to `send` until it says
/// stop (the client went away) or [`MAX_REPLAY_FRAMES`] went out.
fn heightmap_frames(mut reader: RecordingReader, mut send: impl FnMut(Bytes) -> bool) {
    use scoopnet_recording::{CellMessage, Topic};
    let (mut seq, mut goals) = (0u64, 0u64);
    let mut goal_cell_cm = 1.0f32;
    // A recording still being written ends in an unfinished chunk: stop there.
    while let Some(Ok(raw)) = reader.next() {
        let frame = match raw.topic() {
            Some((_, Topic::HeightMap)) => match raw.decode(reader.path()) {
                Ok((cell, CellMessage::HeightMap(map))) => {
                    seq += 1;
                    replay_frame(
                        GridKind::HeightMap,
                        cell,
                        seq - 1,
                        map,
                        raw.log_time_ns / 1000,
                    )
                }
                _ => continue,
            },
            // Goals and their regions go along (as few as were set), for the scrubber's
            // contours and veil.
            Some((_, Topic::Goal)) if goals < MAX_REPLAY_FRAMES as u64 => {
                match raw.decode(reader.path()) {
                    Ok((cell, CellMessage::Goal(map))) => {
                        goals += 1;
                        goal_cell_cm = map.cell_cm();
                        replay_frame(GridKind::Goal, cell, goals - 1, map, raw.log_time_ns / 1000)
                    }
                    _ => continue,
                }
            }
            Some((_, Topic::GoalRegion)) if goals > 0 && goals < MAX_REPLAY_FRAMES as u64 => {
                match raw.decode(reader.path()) {
                    Ok((cell, CellMessage::GoalRegion(region))) => {
                        let grid = scoopnet_recording::messages::region_grid(&region, goal_cell_cm);
                        let at_us = raw.log_time_ns / 1000;
                        replay_frame(GridKind::Region, cell, goals - 1, grid, at_us)
                    }
                    _ => continue,
                }
            }
            _ => continue,
        };
        if !send(frame) || seq as usize >= MAX_REPLAY_FRAMES {
            return;
        }
    }
}

/// Perceives each depth frame of `replay` into a height-map and sends it to `send`, until it
/// says stop, the frames end (or an unfinished chunk), or [`MAX_REPLAY_FRAMES`] went out.
fn perceived_frames(mut replay: ReplayCell, mut send: impl FnMut(Bytes) -> bool) {
    use scoopnet_world::Cell;
    let mut perceiver = Perceiver::new(&replay.calibration(), &replay.tray_config());
    for seq in 0..MAX_REPLAY_FRAMES as u64 {
        let Ok(frame) = replay.depth_frame() else {
            return;
        };
        let Ok(perceived) = perceiver.perceive(std::slice::from_ref(&frame)) else {
            continue;
        };
        let at_us = frame.timestamp_ns / 1000;
        let map = perceived.height_map;
        if !send(replay_frame(
            GridKind::HeightMap,
            replay.cell(),
            seq,
            map,
            at_us,
        )) {
            return;
        }
    }
}

/// One height-map (or goal) of a replay as the scrubber reads it.
fn replay_frame(kind: GridKind, cell: CellId, seq: u64, map: HeightMap, captured_us: u64) -> Bytes {
    let frame = app::wire::GridFrame {
        kind,
        cell: crate::convert::wire_cell(cell),
        seq,
        width: map.width() as u16,
        height: map.height() as u16,
        cell_cm: map.cell_cm(),
        captured_us,
        values: app::wire::GridValues::F32(map.into_vec()),
    };
    Bytes::from(frame.encode())
}

impl WebState {
    /// The recordings folder, as the cells' disk has it.
    pub fn recordings_dir(&self) -> std::path::PathBuf {
        self.fleet.shared.disk.dir().to_owned()
    }
}

pub fn recordings_dir(data_dir: &FsPath) -> std::path::PathBuf {
    data_dir.join("recordings")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_replay_client_that_takes_nothing_loses_its_stream_after_the_stall() {
        let (frames, mut receiver) = tokio::sync::mpsc::channel::<Bytes>(1);
        let stall = std::time::Duration::from_millis(150);
        assert!(send_or_give_up(&frames, Bytes::from_static(b"a"), stall));
        let started = std::time::Instant::now();
        assert!(
            !send_or_give_up(&frames, Bytes::from_static(b"b"), stall),
            "nobody reads: given up"
        );
        assert!(started.elapsed() >= stall);
        // A reader that takes frames keeps its stream.
        assert_eq!(receiver.try_recv().unwrap(), Bytes::from_static(b"a"));
        assert!(send_or_give_up(&frames, Bytes::from_static(b"c"), stall));
        drop(receiver);
        assert!(
            !send_or_give_up(&frames, Bytes::from_static(b"d"), stall),
            "gone: stop at once"
        );
    }

    #[test]
    fn recording_names_are_plain_mcap_files() {
        use scoopnet_cells::disk::is_recording_name;
        assert!(is_recording_name("cell3-1765584000-0.mcap"));
        assert!(!is_recording_name("../users.toml"));
        assert!(!is_recording_name("..mcap"));
        assert!(!is_recording_name("a/b.mcap"));
        assert!(!is_recording_name("cell1.txt"));
        assert_eq!(recording_cell("cell12-1-0.mcap"), Some(12));
        assert_eq!(recording_cell("other.mcap"), None);
    }
}
