//! Wire ↔ engine: every conversion between `app::wire` (what browsers see; `app` cannot see
//! the engine) and the engine's types, in one place. The two sides keep separate types on
//! purpose; the tests below pin them field for field, and the wire's defaults to the
//! engine's.

use app::wire;
use scoopnet_cells::runtime::{ActionSummary, CellSnapshot};
use scoopnet_cells::{CellStatus, RunRecord, RunState};
use scoopnet_goals::{
    GlyphSpec, GoalError, GoalGrid, Holdable, LIBRE_BASKERVILLE_BOLD, PileSpec, RegionChoice,
    Remainder, SavedGoal, glyph_goal, holdable, pile_goal, shape_goal,
};
use scoopnet_planner::{CemConfig, Lookahead, Proposals};
use scoopnet_world::{CellId, Goal, Half, HeightMap, Region, ScoopDump, SimConfig};

/// The wire's cell number.
pub fn wire_cell(cell: CellId) -> u8 {
    cell.0
}

/// The engine's cell id for a wire cell number.
pub fn cell_id(cell: u8) -> CellId {
    CellId(cell)
}

pub fn grid(map: &HeightMap) -> wire::Grid {
    wire::Grid {
        width: map.width(),
        height: map.height(),
        cell_cm: map.cell_cm(),
        heights_mm: map.heights_mm().to_vec(),
    }
}

pub fn goal_grid(grid: wire::Grid) -> GoalGrid {
    let wire::Grid {
        width,
        height,
        cell_cm,
        heights_mm,
    } = grid;
    GoalGrid {
        width,
        height,
        cell_cm,
        heights_mm,
        region: None,
    }
}

pub fn wire_grid(grid: GoalGrid) -> wire::Grid {
    let GoalGrid {
        width,
        height,
        cell_cm,
        heights_mm,
        region: _,
    } = grid;
    wire::Grid {
        width,
        height,
        cell_cm,
        heights_mm,
    }
}

/// The wire's action (the engine's parameters in the same order).
pub fn wire_action(a: &ScoopDump) -> wire::Action {
    wire::Action::from_array(a.to_array())
}

pub fn engine_action(a: &wire::Action) -> ScoopDump {
    ScoopDump::from_array(a.to_array())
}

/// The planner's settings from the wire's.
pub fn cem_config(cem: &wire::CemSettings) -> CemConfig {
    let ahead = &cem.lookahead;
    CemConfig {
        candidates: cem.candidates,
        elites: cem.elites,
        iterations: cem.iterations,
        min_std_fraction: cem.min_std_fraction,
        proposals: match cem.proposals {
            wire::Proposals::Guided => Proposals::Guided,
            wire::Proposals::Uniform => Proposals::Uniform,
        },
        guided_fraction: cem.guided_fraction,
        lookahead: Lookahead {
            depth: ahead.depth,
            beam: ahead.beam,
            candidates: ahead.candidates,
            iterations: ahead.iterations,
        },
    }
}

pub fn cem_settings(cem: &CemConfig) -> wire::CemSettings {
    let ahead = &cem.lookahead;
    wire::CemSettings {
        candidates: cem.candidates,
        elites: cem.elites,
        iterations: cem.iterations,
        min_std_fraction: cem.min_std_fraction,
        proposals: match cem.proposals {
            Proposals::Guided => wire::Proposals::Guided,
            Proposals::Uniform => wire::Proposals::Uniform,
        },
        guided_fraction: cem.guided_fraction,
        lookahead: wire::LookaheadSettings {
            depth: ahead.depth,
            beam: ahead.beam,
            candidates: ahead.candidates,
            iterations: ahead.iterations,
        },
    }
}

/// A region on the wire (the same runs).
pub fn region_mask(region: &Region) -> wire::RegionMask {
    wire::RegionMask::from_cells(region.width(), region.height(), region.cells())
}

/// The engine's region choice for the wire's; a drawn mask is checked (runs in order,
/// inside its grid).
pub fn region_choice(choice: wire::RegionChoice) -> Result<RegionChoice, GoalError> {
    Ok(match choice {
        wire::RegionChoice::Auto => RegionChoice::Auto,
        wire::RegionChoice::LeftHalf => RegionChoice::Half(Half::Left),
        wire::RegionChoice::RightHalf => RegionChoice::Half(Half::Right),
        wire::RegionChoice::WholeTray => RegionChoice::WholeTray,
        wire::RegionChoice::Cells(mask) => RegionChoice::Cells(
            Region::from_runs(mask.width, mask.height, &mask.runs).map_err(|e| GoalError {
                field: "region",
                reason: e.0,
            })?,
        ),
    })
}

/// How a goal stands against the angle of repose, for the wire.
pub fn holdability(held: &Holdable) -> wire::Holdability {
    wire::Holdability {
        steepest_deg: held.drawn.steepest_deg,
        repose_deg: held.repose_deg,
        too_steep: region_mask(&held.drawn.too_steep),
        holdable: (!held.unchanged()).then(|| grid(&held.goal.map)),
        distance_mm: held.distance_mm,
    }
}

pub fn cell_state(status: &CellStatus) -> wire::CellState {
    match status {
        CellStatus::Idle => wire::CellState::Idle,
        CellStatus::Previewing => wire::CellState::Previewing,
        CellStatus::Executing => wire::CellState::Executing,
        CellStatus::Autonomous {
            done,
            total,
            paused,
        } => wire::CellState::Autonomous {
            done: *done,
            total: *total,
            paused: *paused,
        },
        CellStatus::Collecting => wire::CellState::Collecting,
        CellStatus::Error { message } => wire::CellState::Error {
            message: message.clone(),
        },
        CellStatus::Disconnected { message } => wire::CellState::Disconnected {
            message: message.clone(),
        },
    }
}

pub fn action_info(summary: &ActionSummary) -> wire::ActionInfo {
    wire::ActionInfo {
        index: summary.index,
        action: wire_action(&summary.action),
        model: summary.model.clone(),
        error_before_mm: summary.error_before_mm,
        error_after_mm: summary.error_after_mm,
        predicted_error_mm: summary.predicted_error_mm,
        by: summary.by.clone(),
    }
}

pub fn run_state(state: RunState) -> wire::RunState {
    match state {
        RunState::Proposed => wire::RunState::Proposed,
        RunState::Approved => wire::RunState::Approved,
        RunState::Running => wire::RunState::Running,
        RunState::Paused => wire::RunState::Paused,
        RunState::Finished => wire::RunState::Finished,
        RunState::Aborted => wire::RunState::Aborted,
        RunState::Withdrawn => wire::RunState::Withdrawn,
        RunState::Failed => wire::RunState::Failed,
    }
}

pub fn run_info(run: &RunRecord) -> wire::RunInfo {
    wire::RunInfo {
        id: run.id,
        cell: wire_cell(run.cell),
        goal: run.goal.clone(),
        model: run.model.clone(),
        actions: run.actions,
        cem: cem_settings(&run.cem),
        seed: run.seed,
        state: run_state(run.state),
        proposed_by: run.proposed_by.clone(),
        proposed_unix_ms: run.proposed_unix_ms,
        approved_by: run.approved_by.clone(),
        started_unix_ms: run.started_unix_ms,
        ended_unix_ms: run.ended_unix_ms,
        done: run.done,
        start_error_mm: run.start_error_mm,
        errors_mm: run.errors_mm.clone(),
        message: run.message.clone(),
        final_metrics: run.final_metrics.as_ref().map(|m| wire::FinalMetrics {
            error_mm: m.error_mm,
            tray_error_mm: m.tray_error_mm,
            l1_mm: m.l1_mm,
            in_goal_mm: m.in_goal_mm,
            volume_moved_cm3: m.volume_moved_cm3,
        }),
        comparison: run.comparison,
    }
}

/// A comparison and its runs, for the wire.
pub fn comparison_info(
    comparison: &scoopnet_cells::Comparison,
    runs: &[RunRecord],
) -> wire::ComparisonInfo {
    wire::ComparisonInfo {
        id: comparison.id,
        name: comparison.name.clone(),
        goal: comparison.goal.clone(),
        proposed_by: comparison.proposed_by.clone(),
        proposed_unix_ms: comparison.proposed_unix_ms,
        approved_by: comparison.approved_by.clone(),
        runs: runs.iter().map(run_info).collect(),
    }
}

pub fn recordings_usage(
    usage: &scoopnet_cells::DiskUsage,
    policy: &scoopnet_recording::retention::RetentionPolicy,
) -> wire::RecordingsUsage {
    wire::RecordingsUsage {
        budget_bytes: usage.budget_bytes,
        used_bytes: usage.used_bytes,
        work_files: usage.work_files,
        idle_keep_hours: policy.idle_keep_hours,
        deleted_files: usage.deleted_files,
        deleted_bytes: usage.deleted_bytes,
        full: usage.full,
        error: usage.error.clone(),
    }
}

pub fn cell_info(snapshot: &CellSnapshot) -> wire::CellInfo {
    wire::CellInfo {
        cell: wire_cell(snapshot.cell),
        source: snapshot.source.clone(),
        can_act: snapshot.can_act,
        status: cell_state(&snapshot.status),
        goal_seq: snapshot.goal_seq,
        state_version: snapshot.state_version,
        error_mm: snapshot.error_mm,
        actions: snapshot.actions,
        last_action: snapshot.last_action.as_ref().map(action_info),
        run: snapshot.run.as_ref().map(run_info),
        recording: snapshot
            .recording
            .as_ref()
            .and_then(|p| p.file_name())
            .map(|n| n.to_string_lossy().into_owned()),
        recording_stopped: snapshot.recording_stopped.clone(),
        restarts: snapshot.restarts,
        planning: snapshot.planning.as_ref().map(|p| wire::PlanningInfo {
            model: p.model.clone(),
            preview: p.preview,
            evaluated: p.evaluated,
            total: p.total,
            started_unix_ms: p.started_unix_ms,
        }),
    }
}

pub fn saved_goal(goal: SavedGoal) -> wire::SavedGoal {
    wire::SavedGoal {
        name: goal.name,
        volume_cm3: goal.volume_cm3,
        max_mm: goal.max_mm,
        modified_unix_ms: goal.modified_unix_ms,
    }
}

pub fn remainder(rule: wire::Remainder) -> Remainder {
    match rule {
        wire::Remainder::SourceHalf => Remainder::SourceHalf,
        wire::Remainder::WholeTray => Remainder::WholeTray,
        wire::Remainder::None => Remainder::None,
    }
}

/// Where a goal set on a cell comes from: the request and the keys beside it.
#[derive(Debug, Clone, PartialEq)]
pub struct CellGoalRequest {
    pub goal: wire::GoalRequest,
    pub remainder: wire::Remainder,
    pub region: wire::RegionChoice,
    pub target: wire::GoalTarget,
}

/// The goal a cell is given for a request: its shape ([`goal_map`]) completed by the
/// remainder rule (so that it holds the tray's media), judged on its region, as drawn or as
/// its holdable shape.
pub fn cell_goal(request: CellGoalRequest, config: &SimConfig) -> Result<Goal, GoalError> {
    let shape = goal_map(request.goal, config)?;
    let region = region_choice(request.region)?;
    let drawn = shape_goal(config, &shape, remainder(request.remainder), &region)?;
    Ok(match request.target {
        wire::GoalTarget::Drawn => drawn,
        wire::GoalTarget::Holdable => holdable(config, &drawn).goal,
    })
}

/// The goal shape a request describes, checked against the tray (what the designer adds to
/// its canvas; [`cell_goal`] completes it for a cell).
pub fn goal_map(request: wire::GoalRequest, config: &SimConfig) -> Result<HeightMap, GoalError> {
    match request {
        wire::GoalRequest::Grid(grid) => goal_grid(grid).into_map(config),
        wire::GoalRequest::Pile(wire::PileGoal {
            x_cm,
            y_cm,
            sigma_cm,
            volume_cm3,
        }) => {
            let pile = PileSpec {
                x_cm,
                y_cm,
                sigma_cm,
                volume_cm3,
            };
            pile.validate(config)?;
            Ok(pile_goal(config, &pile))
        }
        wire::GoalRequest::Glyph(wire::GlyphGoal {
            text,
            x_cm,
            y_cm,
            size_cm,
            volume_cm3,
        }) => {
            let spec = GlyphSpec {
                text,
                x_cm,
                y_cm,
                size_cm,
                volume_cm3,
            };
            glyph_goal(config, &spec, LIBRE_BASKERVILLE_BOLD)
        }
    }
}

/// How a goal request reads in the run history.
pub fn describe_goal(goal: Option<&wire::GoalRequest>, rule: wire::Remainder) -> String {
    let shape = match goal {
        None => return "the cell's goal".to_owned(),
        Some(wire::GoalRequest::Pile(p)) => format!(
            "pile at ({:.0}, {:.0}) cm, σ {:.1} cm, {:.0} cm³",
            p.x_cm, p.y_cm, p.sigma_cm, p.volume_cm3
        ),
        Some(wire::GoalRequest::Glyph(g)) => format!(
            "{:?} at ({:.0}, {:.0}) cm, {:.0} cm tall, {:.0} cm³",
            g.text, g.x_cm, g.y_cm, g.size_cm, g.volume_cm3
        ),
        Some(wire::GoalRequest::Grid(g)) => format!("a drawn goal of {:.0} cm³", g.volume_cm3()),
    };
    match remainder(rule) {
        Remainder::None => shape,
        rule => format!("{shape}, {}", rule.describe().trim_start_matches("the ")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use scoopnet_cells::runs::FinalMetrics;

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

    #[test]
    fn the_wire_defaults_are_the_engine_defaults() {
        assert_eq!(
            cem_config(&wire::CemSettings::default()),
            CemConfig::default()
        );
        // Both serialise alike, so stored runs and wire runs read each other.
        assert_eq!(
            serde_json::to_value(wire::CemSettings::default()).unwrap(),
            serde_json::to_value(CemConfig::default()).unwrap()
        );
        let odd = CemConfig {
            candidates: 7,
            elites: 3,
            iterations: 2,
            min_std_fraction: 0.5,
            proposals: Proposals::Uniform,
            guided_fraction: 0.5,
            lookahead: Lookahead {
                depth: 2,
                beam: 3,
                candidates: 10,
                iterations: 1,
            },
        };
        assert_eq!(cem_settings(&odd).evaluations(), odd.evaluations());
        assert_eq!(cem_config(&cem_settings(&odd)), odd);
    }

    #[test]
    fn grids_round_trip_and_goal_requests_become_validated_maps() {
        let config = SimConfig::default();
        let pile = scoopnet_goals::pile_task_goal(&config).map;
        let wire = grid(&pile);
        assert_eq!(goal_grid(wire.clone()), GoalGrid::from_map(&pile));
        assert_eq!(wire_grid(goal_grid(wire.clone())), wire);
        assert_eq!(
            goal_map(wire::GoalRequest::Grid(wire), &config).unwrap(),
            pile
        );
        let too_much = wire::GoalRequest::Pile(wire::PileGoal {
            x_cm: 48.0,
            y_cm: 24.0,
            sigma_cm: 6.0,
            volume_cm3: 1e9,
        });
        assert!(
            goal_map(too_much, &config)
                .unwrap_err()
                .field
                .contains("volume")
        );
    }

    #[test]
    fn runs_cross_the_wire_with_every_state_and_field() {
        let record = RunRecord {
            id: 4,
            cell: CellId(3),
            goal: "the cell's goal".into(),
            model: "heuristic".into(),
            actions: 9,
            cem: CemConfig::default(),
            seed: 5,
            state: RunState::Withdrawn,
            proposed_by: "ada".into(),
            proposed_unix_ms: 1,
            approved_by: Some("bob".into()),
            started_unix_ms: Some(2),
            ended_unix_ms: Some(3),
            done: 1,
            start_error_mm: Some(9.5),
            errors_mm: vec![9.0],
            message: Some("withdrawn before approval (ada)".into()),
            final_metrics: Some(FinalMetrics {
                error_mm: Some(1.5),
                tray_error_mm: Some(2.5),
                l1_mm: 1.0,
                in_goal_mm: Some(2.0),
                volume_moved_cm3: 3.0,
            }),
            comparison: Some(2),
        };
        // The stored record and the wire message are the same JSON.
        assert_eq!(
            serde_json::to_value(run_info(&record)).unwrap(),
            serde_json::to_value(&record).unwrap()
        );
        for state in [
            RunState::Proposed,
            RunState::Approved,
            RunState::Running,
            RunState::Paused,
            RunState::Finished,
            RunState::Aborted,
            RunState::Withdrawn,
            RunState::Failed,
        ] {
            assert_eq!(run_state(state).is_over(), state.is_over(), "{state:?}");
            assert_eq!(
                serde_json::to_value(run_state(state)).unwrap(),
                serde_json::to_value(state).unwrap()
            );
        }
    }
}
