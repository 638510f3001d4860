//! The worker without HTTP or threads of its own: a scripted cell and a manual clock, commands
//! in, frames, snapshots, run-book records and the cell's actions out.

use std::path::PathBuf;
use std::sync::mpsc::{self, Sender};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use scoopnet_planner::{CemConfig, ModelRegistry};
use scoopnet_recording::retention::RetentionPolicy;
use scoopnet_world::clock::ManualClock;
use scoopnet_world::{
    CameraCalibration, Cell, CellError, CellId, DepthFrame, Executed, ScoopDump, SimConfig,
    Simulator, TrayConfig,
};
use tokio::sync::{oneshot, watch};

use super::command::Command;
use super::context::CellContext;
use super::worker::Worker;
use super::*;
use crate::runs::{RunBook, RunPlan, RunState};
use crate::status::CellStatus;

/// A simulated tray that logs every action it is asked to execute.
struct ScriptedCell {
    sim: Simulator,
    executed: Arc<Mutex<Vec<ScoopDump>>>,
}

impl Cell for ScriptedCell {
    fn calibration(&self) -> CameraCalibration {
        self.sim.calibration()
    }

    fn tray_config(&self) -> TrayConfig {
        self.sim.tray_config()
    }

    fn execute(&mut self, action: &ScoopDump) -> Result<Executed, CellError> {
        self.executed.lock().unwrap().push(*action);
        self.sim.execute(action)
    }

    fn depth_frame(&mut self) -> Result<DepthFrame, CellError> {
        self.sim.depth_frame()
    }

    fn reset_episode(&mut self) -> Result<(), CellError> {
        self.sim.reset_episode()
    }
}

struct Rig {
    context: CellContext,
    _inbox: Sender<Command>,
    live: watch::Receiver<Option<Arc<LiveFrame>>>,
    snapshot: watch::Receiver<Arc<CellSnapshot>>,
    clock: ManualClock,
    executed: Arc<Mutex<Vec<ScoopDump>>>,
    runs: Arc<RunBook>,
    config: SimConfig,
    dir: PathBuf,
    disk: Arc<RecordingsDisk>,
}

fn rig(name: &str) -> Rig {
    rig_with(name, RetentionPolicy::default(), None)
}

/// A rig whose recordings follow `policy` and go to `recordings` (default: the rig's folder).
fn rig_with(name: &str, policy: RetentionPolicy, recordings: Option<PathBuf>) -> Rig {
    let dir = std::env::temp_dir().join(format!("scoopnet-worker-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let config = SimConfig::from_toml_file(
        &PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../../tests/fixtures/half-res-camera.toml"),
    )
    .unwrap();
    let executed = Arc::new(Mutex::new(Vec::new()));
    let (log, sim_config) = (executed.clone(), config.clone());
    let source = CellSource::Driver {
        label: "scripted".into(),
        config: Box::new(config.clone()),
        open: Arc::new(move || {
            Ok(Box::new(ScriptedCell {
                sim: Simulator::new(sim_config.clone(), 3),
                executed: log.clone(),
            }) as Box<dyn Cell>)
        }),
    };
    let runs = Arc::new(RunBook::open(&dir.join("runs")).unwrap());
    let disk = RecordingsDisk::new(recordings.unwrap_or_else(|| dir.clone()), policy);
    let shared = Shared {
        models: Arc::new(ModelRegistry::without_nets(&config, 1)),
        runs: runs.clone(),
        disk: disk.clone(),
        goals_dir: Some(dir.join("cells")),
    };
    let clock = ManualClock::at(1_765_584_000_000_000);
    let options = RuntimeOptions {
        frames_per_estimate: 1,
        clock: Arc::new(clock.clone()),
        ..RuntimeOptions::default()
    };
    let (inbox, commands) = mpsc::channel();
    let (context, live, snapshot) = CellContext::new(CellId(1), source, shared, options, commands);
    Rig {
        context,
        _inbox: inbox,
        live,
        snapshot,
        clock,
        executed,
        runs,
        config,
        dir,
        disk,
    }
}

/// Sends a command straight to the worker and takes its answer.
fn ask<T>(
    worker: &mut Worker<'_>,
    make: impl FnOnce(oneshot::Sender<Result<T, CommandError>>) -> Command,
) -> Result<T, CommandError> {
    let (reply, mut answer) = oneshot::channel();
    assert!(
        worker.handle(make(reply)).is_ok(),
        "the worker keeps running"
    );
    answer.try_recv().expect("answered at once")
}

fn set_pile_goal(worker: &mut Worker<'_>, config: &SimConfig) {
    let goal = scoopnet_goals::pile_task_goal(config);
    ask(worker, |reply| Command::SetGoal {
        goal,
        by: "ada".into(),
        reply,
    })
    .unwrap();
}

fn propose(runs: &RunBook, actions: u32) -> u64 {
    let plan = RunPlan {
        cell: CellId(1),
        goal_label: "the cell's goal".into(),
        goal: None,
        model: "heuristic".into(),
        actions,
        cem: CemConfig {
            candidates: 8,
            elites: 2,
            iterations: 1,
            ..CemConfig::default()
        },
        seed: 4,
    };
    runs.propose(plan, "ada").unwrap().id
}

/// Proposes, approves and starts a run of `actions` on the worker's cell.
fn start_run(worker: &mut Worker<'_>, runs: &RunBook, actions: u32) -> u64 {
    let id = propose(runs, actions);
    runs.approve(id, "bob").unwrap();
    ask(worker, |reply| Command::StartRun { id, reply }).unwrap();
    id
}

/// Asks for a preview without waiting for it; the answer comes on the receiver.
fn begin_preview(
    worker: &mut Worker<'_>,
    request: PreviewRequest,
) -> oneshot::Receiver<Result<PreviewResult, CommandError>> {
    let (reply, answer) = oneshot::channel();
    assert!(worker.handle(Command::Preview { request, reply }).is_ok());
    answer
}

/// One frame, then (if a plan was asked for) its answer, acted on.
fn step(worker: &mut Worker<'_>, clock: &ManualClock) {
    clock.advance(Duration::from_millis(34));
    assert!(worker.frame().is_ok());
    assert!(worker.poll_planner(Some(Duration::from_secs(30))).is_ok());
}

#[test]
fn frames_carry_the_manual_clocks_time_and_the_live_error_refreshes_on_its_schedule() {
    let mut rig = rig("frames");
    let (clock, config) = (rig.clock.clone(), rig.config.clone());
    let mut worker = Worker::start(&mut rig.context, 0).unwrap();
    assert!(worker.frame().is_ok());
    let first = rig.live.borrow().clone().expect("a frame");
    assert_eq!((first.seq, first.captured_unix_us), (1, clock.unix_us()));
    clock.advance(Duration::from_secs(1));
    assert!(worker.frame().is_ok());
    let second = rig.live.borrow().clone().unwrap();
    assert_eq!(second.seq, 2);
    assert_eq!(second.captured_unix_us - first.captured_unix_us, 1_000_000);

    set_pile_goal(&mut worker, &config);
    let goal = scoopnet_goals::pile_task_goal(&config);
    let live = rig.live.clone();
    let media = config.media.initial_volume_cm3();
    let live_error = || {
        let frame = live.borrow().clone().unwrap();
        scoopnet_planner::metrics::cell_error_mm(&frame.height_map, &goal, media)
    };
    // Nothing has left the untouched tray, and perception sees (almost) all of its media: the
    // spill estimate of the live error is within 1 % of the media.
    let seen = live.borrow().clone().unwrap().height_map.volume_cm3();
    let missing = scoopnet_planner::metrics::missing_media_cm3(
        &live.borrow().clone().unwrap().height_map,
        media,
    );
    assert!(missing < 0.01 * media, "sees {seen:.0} of {media:.0} cm³");
    // More than the refresh period since the worker started: this frame refreshes the error.
    assert!(worker.frame().is_ok());
    let refreshed = rig.snapshot.borrow().error_mm;
    assert_eq!(refreshed, Some(live_error()));
    // Within the period the next frame leaves it; past it, the next frame refreshes it again.
    clock.advance(Duration::from_millis(100));
    assert!(worker.frame().is_ok());
    assert_eq!(rig.snapshot.borrow().error_mm, refreshed);
    clock.advance(Duration::from_millis(500));
    assert!(worker.frame().is_ok());
    assert_eq!(rig.snapshot.borrow().error_mm, Some(live_error()));
    assert_eq!(rig.snapshot.borrow().goal_seq, 1);
    worker.finish(None);
    std::fs::remove_dir_all(&rig.dir).unwrap();
}

#[test]
fn an_approved_run_acts_once_per_planned_step_and_pausing_stops_it_between_frames() {
    let mut rig = rig("run");
    let (clock, config, runs) = (rig.clock.clone(), rig.config.clone(), rig.runs.clone());
    let mut worker = Worker::start(&mut rig.context, 0).unwrap();
    set_pile_goal(&mut worker, &config);
    let id = start_run(&mut worker, &runs, 3);
    assert_eq!(runs.get(id).unwrap().state, RunState::Running);
    step(&mut worker, &clock);
    assert_eq!(rig.executed.lock().unwrap().len(), 1);
    assert_eq!(runs.get(id).unwrap().done, 1);

    ask(&mut worker, |reply| Command::Control {
        control: Control::Pause,
        by: "ada".into(),
        reply,
    })
    .unwrap();
    assert_eq!(runs.get(id).unwrap().state, RunState::Paused);
    for _ in 0..20 {
        clock.advance(Duration::from_millis(34));
        assert!(worker.frame().is_ok());
        assert!(worker.poll_planner(Some(Duration::from_millis(5))).is_ok());
    }
    assert_eq!(
        rig.executed.lock().unwrap().len(),
        1,
        "no action while paused"
    );

    ask(&mut worker, |reply| Command::Control {
        control: Control::Resume,
        by: "ada".into(),
        reply,
    })
    .unwrap();
    step(&mut worker, &clock);
    step(&mut worker, &clock);
    let record = runs.get(id).unwrap();
    assert_eq!((record.state, record.done), (RunState::Finished, 3));
    assert_eq!(record.errors_mm.len(), 3);
    assert!(record.final_metrics.is_some());
    assert_eq!(rig.executed.lock().unwrap().len(), 3);
    let snapshot = rig.snapshot.borrow().clone();
    assert_eq!(snapshot.status, CellStatus::Idle);
    assert_eq!(
        snapshot.run.as_ref().map(|r| r.state),
        Some(RunState::Finished)
    );
    assert_eq!(snapshot.actions, 3);
    worker.finish(None);
    std::fs::remove_dir_all(&rig.dir).unwrap();
}

#[test]
fn a_run_stopped_before_it_started_is_refused_by_the_cell_and_never_acts() {
    let mut rig = rig("stopped");
    let (clock, config, runs) = (rig.clock.clone(), rig.config.clone(), rig.runs.clone());
    let mut worker = Worker::start(&mut rig.context, 0).unwrap();
    set_pile_goal(&mut worker, &config);
    let id = propose(&runs, 3);
    runs.approve(id, "bob").unwrap();
    runs.stop_unstarted(id, "ada").unwrap();
    let refused = ask(&mut worker, |reply| Command::StartRun { id, reply });
    assert!(matches!(refused, Err(CommandError::Run(_))), "{refused:?}");
    let withdrawn = propose(&runs, 3);
    runs.withdraw(withdrawn, "ada").unwrap();
    assert!(
        ask(&mut worker, |reply| Command::StartRun {
            id: withdrawn,
            reply
        })
        .is_err()
    );
    for _ in 0..10 {
        step(&mut worker, &clock);
    }
    assert!(rig.executed.lock().unwrap().is_empty());
    assert_eq!(rig.snapshot.borrow().status, CellStatus::Idle);
    assert_eq!(runs.get(id).unwrap().state, RunState::Aborted);
    worker.finish(None);
    std::fs::remove_dir_all(&rig.dir).unwrap();
}

#[test]
fn shutting_down_aborts_a_live_run_in_the_book() {
    let mut rig = rig("shutdown");
    let (clock, config, runs) = (rig.clock.clone(), rig.config.clone(), rig.runs.clone());
    let mut worker = Worker::start(&mut rig.context, 0).unwrap();
    set_pile_goal(&mut worker, &config);
    let id = start_run(&mut worker, &runs, 100);
    step(&mut worker, &clock);
    worker.finish(None);
    let record = runs.get(id).unwrap();
    assert_eq!(record.state, RunState::Aborted);
    assert!(record.message.unwrap().contains("server"));
    std::fs::remove_dir_all(&rig.dir).unwrap();
}

#[test]
fn depth_previews_subsample_to_the_width_limit() {
    let frame = DepthFrame {
        timestamp_ns: 0,
        width_px: 640,
        height_px: 480,
        depth_mm: (0..640 * 480).map(|k| (k % 640) as u16).collect(),
    };
    let preview = DepthPreview::of(&frame, 160);
    assert_eq!((preview.width, preview.height), (160, 120));
    assert_eq!(preview.mm.len(), 160 * 120);
    // Every 4th column of every 4th row.
    assert_eq!(&preview.mm[..3], &[0, 4, 8]);
    assert_eq!(preview.mm[160], 0);
    let odd = DepthFrame {
        width_px: 5,
        height_px: 3,
        depth_mm: vec![1; 15],
        ..frame
    };
    let small = DepthPreview::of(&odd, 2);
    assert_eq!((small.width, small.height), (2, 1));
}

#[test]
fn two_starts_in_one_second_never_write_over_each_others_recording() {
    let mut rig = rig("names");
    let mut paths = Vec::new();
    for _ in 0..3 {
        let mut worker = Worker::start(&mut rig.context, 0).unwrap();
        assert!(worker.frame().is_ok());
        worker.finish(None);
        paths.push(rig.snapshot.borrow().recording.clone().unwrap());
    }
    let names: Vec<_> = paths
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    let stem = format!("cell1-{}-0", rig.clock.unix_us() / 1_000_000);
    assert_eq!(
        names,
        [
            format!("{stem}.mcap"),
            format!("{stem}-2.mcap"),
            format!("{stem}-3.mcap")
        ]
    );
    for path in &paths {
        assert!(
            scoopnet_recording::inspect(path).unwrap().complete,
            "{}",
            path.display()
        );
    }
    std::fs::remove_dir_all(&rig.dir).unwrap();
}

/// A preview of hours (65,536 candidates × 100 iterations).
fn huge_preview() -> PreviewRequest {
    PreviewRequest {
        model: "heuristic".into(),
        cem: CemConfig {
            candidates: 65_536,
            elites: 16,
            iterations: 100,
            ..CemConfig::default()
        },
        top: 1,
        seed: 1,
    }
}

/// Regression: a dropped preview kept the shared planner busy (and the cell `previewing`) for
/// hours, and a shutdown waited for it.
#[test]
fn a_dropped_preview_stops_planning_and_a_shutdown_never_waits_for_a_search() {
    let mut rig = rig("cancel");
    let (clock, config) = (rig.clock.clone(), rig.config.clone());
    let mut worker = Worker::start(&mut rig.context, 0).unwrap();
    set_pile_goal(&mut worker, &config);
    let answer = begin_preview(&mut worker, huge_preview());
    assert_eq!(rig.snapshot.borrow().status, CellStatus::Previewing);
    // The search's progress is published while it runs.
    let planning = rig
        .snapshot
        .borrow()
        .planning
        .clone()
        .expect("a search is reported");
    assert_eq!(
        (planning.model.as_str(), planning.preview, planning.total),
        ("heuristic", true, 65_536 * 100)
    );
    let mut evaluated = 0;
    for _ in 0..200 {
        std::thread::sleep(Duration::from_millis(20));
        clock.advance(Duration::from_millis(250));
        assert!(worker.frame().is_ok());
        evaluated = rig.snapshot.borrow().planning.as_ref().unwrap().evaluated;
        if evaluated > 0 {
            break;
        }
    }
    assert!(
        evaluated > 0 && evaluated % scoopnet_planner::CANCEL_CHECK_CANDIDATES == 0,
        "progress in whole batches, got {evaluated}"
    );
    drop(answer);
    let started = std::time::Instant::now();
    step(&mut worker, &clock);
    assert!(
        started.elapsed() < Duration::from_secs(10),
        "the cancelled search took {:?}",
        started.elapsed()
    );
    assert_eq!(rig.snapshot.borrow().status, CellStatus::Idle);
    assert_eq!(
        rig.snapshot.borrow().planning,
        None,
        "no search is reported"
    );

    // A search still wanted when the server stops: the shutdown cancels it.
    let _answer = begin_preview(&mut worker, huge_preview());
    assert!(worker.frame().is_ok());
    let started = std::time::Instant::now();
    worker.finish(None);
    assert!(
        started.elapsed() < Duration::from_secs(5),
        "shutting down took {:?}",
        started.elapsed()
    );
    let recording = rig.snapshot.borrow().recording.clone().unwrap();
    assert!(scoopnet_recording::inspect(&recording).unwrap().complete);
    std::fs::remove_dir_all(&rig.dir).unwrap();
}

fn operator_action(config: &SimConfig) -> ScoopDump {
    let bounds = scoopnet_world::ActionBounds::for_config(config);
    bounds.sample(&mut scoopnet_world::SimRng::seed_from_u64(3))
}

fn execute(worker: &mut Worker<'_>, config: &SimConfig) -> Result<ActionSummary, CommandError> {
    execute_planned(worker, config, None)
}

fn execute_planned(
    worker: &mut Worker<'_>,
    config: &SimConfig,
    planned_for: Option<u64>,
) -> Result<ActionSummary, CommandError> {
    let action = operator_action(config);
    ask(worker, |reply| Command::Execute {
        action,
        by: "ada".into(),
        planned_for,
        reply,
    })
}

#[test]
fn a_candidate_planned_for_an_earlier_state_is_refused() {
    let mut rig = rig("stale");
    let config = rig.config.clone();
    let mut worker = Worker::start(&mut rig.context, 0).unwrap();
    set_pile_goal(&mut worker, &config);
    assert!(worker.frame().is_ok());
    let planned_at = rig.snapshot.borrow().state_version;
    assert_eq!(planned_at, 1, "the goal bumped it");
    let summary = execute_planned(&mut worker, &config, Some(planned_at)).unwrap();
    assert!(summary.error_after_mm.is_some());
    assert_eq!(rig.snapshot.borrow().state_version, 2);
    // The second click on the same plan: refused, nothing executed.
    let actions = rig.snapshot.borrow().actions;
    match execute_planned(&mut worker, &config, Some(planned_at)) {
        Err(CommandError::Stale {
            planned_for: 1,
            now: 2,
        }) => {}
        other => panic!("expected a stale refusal, got {other:?}"),
    }
    assert_eq!(rig.snapshot.borrow().actions, actions);
    // An action of the operator's own (no plan) still runs.
    assert!(execute(&mut worker, &config).is_ok());
    worker.finish(None);
    std::fs::remove_dir_all(&rig.dir).unwrap();
}

fn topics(path: &std::path::Path) -> Vec<String> {
    let summary = scoopnet_recording::inspect(path).unwrap();
    assert!(summary.complete, "{} is finished", path.display());
    summary.topics.into_iter().map(|t| t.topic).collect()
}

#[test]
fn recordings_rotate_by_the_policy_and_each_file_stands_on_its_own() {
    let policy = RetentionPolicy {
        rotate_minutes: 1.0,
        ..RetentionPolicy::default()
    };
    let mut rig = rig_with("rotate", policy, None);
    let (clock, config) = (rig.clock.clone(), rig.config.clone());
    let mut worker = Worker::start(&mut rig.context, 0).unwrap();
    set_pile_goal(&mut worker, &config);
    assert!(worker.frame().is_ok());
    let first = rig.snapshot.borrow().recording.clone().unwrap();
    clock.advance(Duration::from_secs(30));
    assert!(worker.frame().is_ok());
    assert_eq!(rig.snapshot.borrow().recording.as_ref(), Some(&first));
    clock.advance(Duration::from_secs(31));
    assert!(worker.frame().is_ok());
    let second = rig.snapshot.borrow().recording.clone().unwrap();
    assert_ne!(
        first, second,
        "a minute on, the cell records into a new file"
    );
    assert!(topics(&first).contains(&"/cell1/events".to_owned()));
    // The new file has what a reader needs without the old one: calibration and goal.
    execute(&mut worker, &config).unwrap();
    worker.finish(None);
    let topics = topics(&second);
    for topic in ["/cell1/camera_info", "/cell1/goal", "/cell1/action"] {
        assert!(topics.contains(&topic.to_owned()), "{topic} in {topics:?}");
    }
    std::fs::remove_dir_all(&rig.dir).unwrap();
}

#[test]
fn a_full_budget_stops_recording_and_acting_but_never_the_stream() {
    // A budget of 1 kB: the first sweep finds the open recording over it.
    let policy = RetentionPolicy {
        budget_gb: 1e-6,
        ..RetentionPolicy::default()
    };
    let mut rig = rig_with("full", policy, None);
    let (clock, config) = (rig.clock.clone(), rig.config.clone());
    let disk = rig.disk.clone();
    let mut worker = Worker::start(&mut rig.context, 0).unwrap();
    set_pile_goal(&mut worker, &config);
    let id = propose(&rig.runs, 3);
    rig.runs.approve(id, "bob").unwrap();
    ask(&mut worker, |reply| Command::StartRun { id, reply }).unwrap();
    let recording = rig.snapshot.borrow().recording.clone().unwrap();
    assert!(disk.sweep(std::time::SystemTime::now()).full);
    assert!(recording.exists(), "an open recording is never deleted");

    step(&mut worker, &clock);
    let snapshot = rig.snapshot.borrow().clone();
    let reason = snapshot
        .recording_stopped
        .clone()
        .expect("recording stopped");
    assert!(reason.contains("budget"), "{reason}");
    assert_eq!(snapshot.recording, None);
    assert_eq!(
        snapshot.status,
        CellStatus::Idle,
        "the live run was aborted"
    );
    assert!(matches!(rig.runs.get(id).unwrap().state, RunState::Aborted));
    let before = rig.live.borrow().as_ref().unwrap().seq;
    step(&mut worker, &clock);
    assert_eq!(
        rig.live.borrow().as_ref().unwrap().seq,
        before + 1,
        "the camera streams"
    );
    assert!(matches!(
        execute(&mut worker, &config),
        Err(CommandError::NotRecording(_))
    ));
    assert!(scoopnet_recording::inspect(&recording).unwrap().complete);

    // Space again (the file is deleted by hand): the cell records and acts again.
    std::fs::remove_file(&recording).unwrap();
    assert!(!disk.sweep(std::time::SystemTime::now()).full);
    clock.advance(Duration::from_secs(11));
    step(&mut worker, &clock);
    assert_eq!(rig.snapshot.borrow().recording_stopped, None);
    assert!(rig.snapshot.borrow().recording.is_some());
    execute(&mut worker, &config).unwrap();
    worker.finish(None);
    std::fs::remove_dir_all(&rig.dir).unwrap();
}

#[test]
fn a_cell_that_cannot_create_its_recording_streams_and_tries_again() {
    let blocked = std::env::temp_dir().join(format!("scoopnet-blocked-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&blocked);
    // A file where the recordings folder should be: no recording can be created in it.
    std::fs::write(&blocked, b"not a folder").unwrap();
    let mut rig = rig_with("blocked", RetentionPolicy::default(), Some(blocked.clone()));
    let (clock, config) = (rig.clock.clone(), rig.config.clone());
    let mut worker = Worker::start(&mut rig.context, 0).unwrap();
    set_pile_goal(&mut worker, &config);
    step(&mut worker, &clock);
    let reason = rig
        .snapshot
        .borrow()
        .recording_stopped
        .clone()
        .expect("stopped");
    assert!(
        reason.contains("scoopnet-blocked"),
        "names the path: {reason}"
    );
    assert!(rig.live.borrow().is_some(), "the camera streams");
    assert!(matches!(
        execute(&mut worker, &config),
        Err(CommandError::NotRecording(_))
    ));

    std::fs::remove_file(&blocked).unwrap();
    std::fs::create_dir(&blocked).unwrap();
    clock.advance(Duration::from_secs(11));
    step(&mut worker, &clock);
    assert_eq!(rig.snapshot.borrow().recording_stopped, None);
    execute(&mut worker, &config).unwrap();
    worker.finish(None);
    let recording = rig.snapshot.borrow().recording.clone().unwrap();
    assert!(topics(&recording).contains(&"/cell1/goal".to_owned()));
    assert!(topics(&recording).contains(&"/cell1/goal/region".to_owned()));
    std::fs::remove_dir_all(&blocked).unwrap();
    std::fs::remove_dir_all(&rig.dir).unwrap();
}

#[test]
fn a_cell_keeps_its_goal_across_a_server_restart_and_ignores_a_damaged_one() {
    let mut rig = rig("keep-goal");
    let config = rig.config.clone();
    let mut worker = Worker::start(&mut rig.context, 0).unwrap();
    set_pile_goal(&mut worker, &config);
    worker.finish(None);
    let kept = rig.dir.join("cells/cell1-goal.json");
    assert!(kept.exists(), "the goal is kept in {}", kept.display());
    // A new process: the cell's context starts without a goal and finds the kept one.
    rig.context.snapshot.goal = None;
    let mut worker = Worker::start(&mut rig.context, 0).unwrap();
    let restored = rig
        .snapshot
        .borrow()
        .goal
        .clone()
        .expect("the goal is back");
    let goal = scoopnet_goals::pile_task_goal(&config);
    assert!(restored.map.mean_abs_diff_mm(&goal.map) < 1e-6);
    // The region comes back with it: the pile's half, not the whole tray.
    assert_eq!(restored.region, goal.region);
    assert_eq!(rig.snapshot.borrow().goal_seq, 2);
    worker.finish(None);
    // A goal kept before goals had regions is judged over the whole tray, as it was.
    let legacy = scoopnet_goals::GoalGrid::from_map(&goal.map);
    std::fs::write(&kept, serde_json::to_vec(&legacy).unwrap()).unwrap();
    rig.context.snapshot.goal = None;
    let mut worker = Worker::start(&mut rig.context, 0).unwrap();
    let restored = rig.snapshot.borrow().goal.clone().expect("the legacy goal");
    let tray = scoopnet_world::TrayGrid::new(&config.tray);
    assert_eq!(restored.region, scoopnet_world::Region::floor(&tray));
    worker.finish(None);
    // A damaged file: the cell starts without a goal, and runs.
    std::fs::write(&kept, b"{\"width\": 3").unwrap();
    rig.context.snapshot.goal = None;
    let mut worker = Worker::start(&mut rig.context, 0).unwrap();
    assert!(rig.snapshot.borrow().goal.is_none());
    assert!(worker.frame().is_ok());
    worker.finish(None);
    std::fs::remove_dir_all(&rig.dir).unwrap();
}
