//! `scoopnet record`: record a simulated cell, inspect, export and recover recordings.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use scoopnet_cells::{RecordedCell, SessionOptions};
use scoopnet_models::{Dynamics, Heuristic};
use scoopnet_planner::metrics::cell_error_mm;
use scoopnet_planner::{ActionSpace, CemConfig, Scorer, plan};
use scoopnet_recording::{CellMessage, Recorder, RecorderOptions, RecordingReader};
use scoopnet_world::{CellId, HeightMap, SimConfig, SimRng, Simulator};
use serde::Serialize;

use scoopnet_goals::pile_task_goal as default_pile;

/// What `record sim` does.
#[derive(Debug, Clone)]
pub struct RecordSimSpec {
    pub actions: usize,
    pub seed: u64,
    pub out: PathBuf,
    /// Actions per episode; the tray is reset and a new episode starts after each.
    pub episode_actions: usize,
    pub session: SessionOptions,
    pub recorder: RecorderOptions,
    pub cem: CemConfig,
}

#[derive(Debug, Clone, Serialize)]
pub struct RecordSimReport {
    pub out: PathBuf,
    pub actions: usize,
    pub episodes: u32,
    /// The region error with spill to the pile after each action (as the cell sees it), mm.
    pub errors_mm: Vec<f64>,
    pub bytes: u64,
}

/// Runs one simulated cell (cell 1) on the paper's pile goal with CEM over the heuristic,
/// recording everything.
pub fn record_sim(
    config: &SimConfig,
    spec: &RecordSimSpec,
    mut progress: impl FnMut(usize),
) -> anyhow::Result<RecordSimReport> {
    let simulator = Simulator::new(config.clone(), spec.seed);
    let recorder = Recorder::create(&spec.out, CellId(1), &config.tray, spec.recorder.clone())?;
    let mut cell = RecordedCell::new(simulator, recorder, spec.session.clone())?;
    let heuristic = Heuristic::new(config);
    let space = ActionSpace::for_config(config);
    let goal = default_pile(config);
    let media_cm3 = config.media.initial_volume_cm3();
    let error = |state: &HeightMap| cell_error_mm(state, &goal, media_cm3);
    let mut rng = SimRng::seed_from_u64(spec.seed ^ 0xC0FFEE);
    let mut episode = 0;
    let mut state = cell.start_episode(episode, &goal, false)?;
    let mut errors_mm = vec![error(&state)];
    for k in 0..spec.actions {
        if k > 0 && k % spec.episode_actions.max(1) == 0 {
            cell.end_episode(format!("{} actions", spec.episode_actions))?;
            episode += 1;
            state = cell.start_episode(episode, &goal, true)?;
        }
        let error_before = error(&state);
        let planned = plan(
            &state,
            &goal,
            Scorer::Dynamics(&heuristic),
            &space,
            &spec.cem,
            &mut rng,
        )?;
        let predicted = heuristic.predict(&state, &[planned.action]).remove(0).next;
        let (_, next) = cell.act(
            &planned.action,
            heuristic.name(),
            Some(error_before),
            Some(planned.score_mm),
            &[("heuristic", &predicted)],
        )?;
        state = next;
        errors_mm.push(error(&state));
        progress(k + 1);
    }
    cell.end_episode(format!("{} actions", spec.actions))?;
    let (_, path) = cell.finish()?;
    let bytes = std::fs::metadata(&path)?.len();
    Ok(RecordSimReport {
        out: path,
        actions: spec.actions,
        episodes: episode + 1,
        errors_mm,
        bytes,
    })
}

/// `record export`: height-maps as 16-bit PNG (mm) in time order, actions as CSV.
#[derive(Debug, Clone, Serialize)]
pub struct ExportReport {
    pub height_maps: usize,
    pub actions: usize,
    pub dir: PathBuf,
}

pub fn export(input: &Path, dir: &Path) -> anyhow::Result<ExportReport> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut reader = RecordingReader::open(input)?;
    let csv_path = dir.join("actions.csv");
    let mut csv = std::io::BufWriter::new(
        std::fs::File::create(&csv_path)
            .with_context(|| format!("creating {}", csv_path.display()))?,
    );
    writeln!(
        csv,
        "log_time_ns,cell,episode,index,model,{},error_before_mm,predicted_error_mm",
        scoopnet_world::PARAMETER_NAMES.join(",")
    )?;
    let (mut maps, mut actions) = (0, 0);
    for raw in &mut reader {
        let raw = raw?;
        if !matches!(
            raw.topic(),
            Some((
                _,
                scoopnet_recording::Topic::HeightMap | scoopnet_recording::Topic::Action
            ))
        ) {
            continue;
        }
        match raw.decode(input)? {
            (_, CellMessage::HeightMap(map)) => {
                let path = dir.join(format!("heightmap-{maps:04}.png"));
                scoopnet_goals::files::save_height_map_mm(&map, &path)?;
                maps += 1;
            }
            (cell, CellMessage::Action(a)) => {
                let p = a.action.to_array();
                let opt = |v: Option<f64>| v.map(|v| format!("{v:.4}")).unwrap_or_default();
                writeln!(
                    csv,
                    "{},{cell},{},{},{},{},{},{}",
                    raw.log_time_ns,
                    a.episode,
                    a.index,
                    a.model,
                    p.map(|v| format!("{v:.4}")).join(","),
                    opt(a.error_before_mm),
                    opt(a.predicted_error_mm)
                )?;
                actions += 1;
            }
            _ => {}
        }
    }
    csv.flush()?;
    Ok(ExportReport {
        height_maps: maps,
        actions,
        dir: dir.to_owned(),
    })
}
