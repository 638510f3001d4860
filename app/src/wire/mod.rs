//! Messages exchanged between the browser and the server.
//!
//! This module compiles for both wasm32 and the host and depends on nothing but serde, so the
//! browser and the server agree on every field by construction. Control and status messages are
//! JSON text frames; bulk grids (height-maps, depth previews) will travel as binary frames whose
//! layout is documented in `ARCHITECTURE.md`.

mod frame;

pub use frame::{FrameError, GRID_HEADER_BYTES, GridFrame, GridKind, GridValues, MAX_GRID_VALUES};
use serde::{Deserialize, Serialize};

/// Version of the websocket protocol. Bumped on any incompatible change to these types.
pub const WIRE_VERSION: u16 = 2;

/// The websocket endpoint's path on the server.
pub const WS_PATH: &str = "/ws";

/// Why a form login (`POST /api/login/form`, no script) failed: the `failed` value of the
/// `/login?failed=…` it redirects to, with what the login page says.
pub const LOGIN_FAILURES: [(&str, &str); 5] = [
    ("credentials", "Wrong username or password."),
    (
        "throttled",
        "Too many failed logins: wait a minute, then try again.",
    ),
    (
        "busy",
        "The server is checking too many logins at once: try again in a moment.",
    ),
    (
        "form",
        "The login form was incomplete: give a username and a password.",
    ),
    ("error", "The server could not check the login: try again."),
];

/// What the login page says after a failed form login (`/login?failed=REASON`).
pub fn login_failure_message(reason: &str) -> &'static str {
    LOGIN_FAILURES
        .iter()
        .find(|(r, _)| *r == reason)
        .map_or("The login failed: try again.", |(_, message)| message)
}

/// A message the server pushes to a browser over `/ws`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ServerMessage {
    /// Sent once per second on every socket, so the browser can tell that the link is alive.
    Heartbeat(Heartbeat),
    /// Sent first on every socket: who is logged in and how many cells there are.
    Hello(Hello),
    /// A subscribed cell's state changed (status, goal, run progress, last action).
    Cell(Box<CellInfo>),
    /// A message from the browser was refused; the socket stays open.
    Error { message: String },
}

/// The socket's greeting.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    pub user: String,
    pub role: Role,
    pub cells: Vec<u8>,
}

/// A message the browser sends over `/ws` (JSON text frames).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ClientMessage {
    /// Replaces the subscription: height-maps and state of `cells`, depth previews of `depth`
    /// (each must also be in `cells`). A new socket is subscribed to nothing.
    Subscribe {
        cells: Vec<u8>,
        #[serde(default)]
        depth: Vec<u8>,
    },
}

impl ClientMessage {
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("ClientMessage serialises")
    }

    pub fn from_json(text: &str) -> Result<Self, serde_json::Error> {
        serde_json::from_str(text)
    }
}

/// What an account may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// Sees everything, changes nothing.
    Viewer,
    /// Also sets goals, previews, executes, proposes, approves, pauses and aborts.
    Operator,
}

/// A cell's state machine, as the engine reports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum CellState {
    Idle,
    Previewing,
    Executing,
    Autonomous {
        done: u32,
        total: u32,
        paused: bool,
    },
    Collecting,
    Error {
        message: String,
    },
    /// The link to the cell's agent is down; it takes no work until it is back.
    Disconnected {
        message: String,
    },
}

impl CellState {
    pub fn label(&self) -> &'static str {
        match self {
            CellState::Idle => "idle",
            CellState::Previewing => "previewing",
            CellState::Executing => "executing",
            CellState::Autonomous { paused: true, .. } => "paused",
            CellState::Autonomous { .. } => "autonomous",
            CellState::Collecting => "collecting",
            CellState::Error { .. } => "error",
            CellState::Disconnected { .. } => "disconnected",
        }
    }
}

/// The 9 parameters of one scoop & dump (tray frame, cm and degrees).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Action {
    pub start_x_cm: f64,
    pub start_y_cm: f64,
    pub start_angle_deg: f64,
    pub end_x_cm: f64,
    pub end_y_cm: f64,
    pub end_angle_deg: f64,
    pub roll_deg: f64,
    pub dump_x_cm: f64,
    pub dump_y_cm: f64,
}

impl Action {
    /// The 9 parameters in the engine's order (`ScoopDump::to_array`).
    pub fn to_array(&self) -> [f64; 9] {
        [
            self.start_x_cm,
            self.start_y_cm,
            self.start_angle_deg,
            self.end_x_cm,
            self.end_y_cm,
            self.end_angle_deg,
            self.roll_deg,
            self.dump_x_cm,
            self.dump_y_cm,
        ]
    }

    pub fn from_array(v: [f64; 9]) -> Self {
        let [
            start_x_cm,
            start_y_cm,
            start_angle_deg,
            end_x_cm,
            end_y_cm,
            end_angle_deg,
            roll_deg,
            dump_x_cm,
            dump_y_cm,
        ] = v;
        Self {
            start_x_cm,
            start_y_cm,
            start_angle_deg,
            end_x_cm,
            end_y_cm,
            end_angle_deg,
            roll_deg,
            dump_x_cm,
            dump_y_cm,
        }
    }
}

/// One executed action and its errors to the goal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionInfo {
    pub index: u64,
    pub action: Action,
    pub model: String,
    /// The region error with spill before and after, mm: the L1 to the goal over its region
    /// plus the media the cell no longer sees, spread over the region.
    pub error_before_mm: Option<f64>,
    pub error_after_mm: Option<f64>,
    pub predicted_error_mm: Option<f64>,
    pub by: Option<String>,
}

/// Everything about a cell except its grids.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellInfo {
    pub cell: u8,
    /// `simulator (seed 3)` or `replay of FILE`.
    pub source: String,
    /// False for replays: they can be previewed, not acted on.
    pub can_act: bool,
    pub status: CellState,
    /// Bumped on every new goal (its grid follows as a binary goal frame).
    pub goal_seq: u64,
    /// Bumped on every action and new goal: previews made at an earlier version are stale.
    pub state_version: u64,
    /// The region error with spill of the live height-map to the goal, mm: mean |h − g| over
    /// the cells the goal is judged on, plus the media the cell no longer sees spread over them.
    pub error_mm: Option<f64>,
    pub actions: u64,
    pub last_action: Option<ActionInfo>,
    pub run: Option<RunInfo>,
    /// The file being recorded now.
    pub recording: Option<String>,
    /// Why the cell does not record (and so does not act): a full budget, a failed write.
    pub recording_stopped: Option<String>,
    pub restarts: u32,
    /// The search the cell's planner runs now (a preview or a run's next action).
    #[serde(default)]
    pub planning: Option<PlanningInfo>,
}

/// A search in progress on a cell's planner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanningInfo {
    pub model: String,
    /// A preview (someone waits for it), or a run's next action.
    pub preview: bool,
    /// Candidates scored so far, of `total` (candidates × iterations).
    pub evaluated: usize,
    pub total: usize,
    pub started_unix_ms: u64,
}

/// CEM settings (the planner's defaults when left out).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CemSettings {
    pub candidates: usize,
    pub elites: usize,
    pub iterations: usize,
    pub min_std_fraction: f64,
    /// Where the first iteration's candidates come from.
    pub proposals: Proposals,
    /// With guided proposals, the share drawn from the transport plan.
    pub guided_fraction: f64,
    pub lookahead: LookaheadSettings,
}

impl Default for CemSettings {
    fn default() -> Self {
        Self {
            candidates: 128,
            elites: 16,
            iterations: 3,
            min_std_fraction: 0.02,
            proposals: Proposals::Guided,
            guided_fraction: 0.75,
            lookahead: LookaheadSettings::default(),
        }
    }
}

impl CemSettings {
    /// The model evaluations a search with these settings asks for: N × I, and with a
    /// lookahead, each of the beam's deeper searches (what the server's budget counts).
    pub fn evaluations(&self) -> usize {
        let first = self.candidates.saturating_mul(self.iterations);
        let ahead = &self.lookahead;
        let mut deeper = 0usize;
        for _ in 1..ahead.depth.min(3) {
            deeper = ahead.beam.saturating_mul(
                ahead
                    .candidates
                    .saturating_mul(ahead.iterations)
                    .saturating_add(deeper)
                    .saturating_add(1),
            );
        }
        first.saturating_add(deeper)
    }
}

/// Where CEM's first iteration draws its candidates: `guided` (mostly from a transport plan
/// between the media's surplus and the goal's deficit) or `uniform` (the paper's).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Proposals {
    #[default]
    Guided,
    Uniform,
}

impl Proposals {
    pub const ALL: [Proposals; 2] = [Proposals::Guided, Proposals::Uniform];

    pub fn key(self) -> &'static str {
        match self {
            Proposals::Guided => "guided",
            Proposals::Uniform => "uniform",
        }
    }

    /// In words, for the CEM settings.
    pub fn label(self) -> &'static str {
        match self {
            Proposals::Guided => "toward the goal (guided)",
            Proposals::Uniform => "uniformly (the paper's)",
        }
    }
}

/// A short receding horizon (`depth` 1 is greedy, the default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LookaheadSettings {
    pub depth: usize,
    pub beam: usize,
    pub candidates: usize,
    pub iterations: usize,
}

impl Default for LookaheadSettings {
    fn default() -> Self {
        Self {
            depth: 1,
            beam: 3,
            candidates: 48,
            iterations: 2,
        }
    }
}

/// Where a run is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RunState {
    /// Waiting for an operator's approval.
    Proposed,
    /// Approved; its cell is about to start it.
    Approved,
    Running,
    Paused,
    Finished,
    Aborted,
    /// Withdrawn before it was approved: it never moved the arm.
    Withdrawn,
    /// The cell failed during the run.
    Failed,
}

impl RunState {
    pub fn is_over(self) -> bool {
        matches!(
            self,
            RunState::Finished | RunState::Aborted | RunState::Withdrawn | RunState::Failed
        )
    }
}

/// An autonomous run: what was proposed, who approved it, and how it went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    pub id: u64,
    pub cell: u8,
    /// What the run goes toward, in words (`pile at (12, 20) cm, ...`, `the cell's goal`).
    #[serde(default)]
    pub goal: String,
    pub model: String,
    pub actions: u32,
    pub cem: CemSettings,
    pub seed: u64,
    pub state: RunState,
    pub proposed_by: String,
    pub proposed_unix_ms: u64,
    pub approved_by: Option<String>,
    pub started_unix_ms: Option<u64>,
    pub ended_unix_ms: Option<u64>,
    pub done: u32,
    /// The region error with spill before the first action, mm.
    pub start_error_mm: Option<f64>,
    /// The region error with spill after each action, mm.
    pub errors_mm: Vec<f64>,
    /// Why it stopped, for aborted and failed runs.
    pub message: Option<String>,
    pub final_metrics: Option<FinalMetrics>,
    /// The comparison it is part of.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub comparison: Option<u64>,
}

impl RunInfo {
    /// The error before the first action (NaN when unknown), then after each action, mm:
    /// what the error charts draw.
    pub fn error_series(&self) -> Vec<f64> {
        std::iter::once(self.start_error_mm.unwrap_or(f64::NAN))
            .chain(self.errors_mm.iter().copied())
            .collect()
    }
}

/// How a finished (or aborted) run left the tray.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FinalMetrics {
    /// The region error with spill, mm (none for runs saved before it was recorded).
    pub error_mm: Option<f64>,
    /// The whole-tray error with spill, mm (none for runs saved before goals had regions).
    #[serde(default)]
    pub tray_error_mm: Option<f64>,
    /// The paper's plain tray L1, mm.
    pub l1_mm: f64,
    /// Mean height error where the goal has media, mm.
    pub in_goal_mm: Option<f64>,
    pub volume_moved_cm3: f64,
}

/// A grid in a JSON body: row-major, row 0 first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Grid {
    pub width: usize,
    pub height: usize,
    pub cell_cm: f32,
    pub heights_mm: Vec<f32>,
}

/// Where the media a goal's shape does not hold goes when the goal is set on a cell (the
/// `remainder` key beside a goal request), so that every cell goal holds the tray's media.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Remainder {
    /// Levelled over the half the media starts in.
    #[default]
    SourceHalf,
    /// Levelled over both halves.
    WholeTray,
    /// The shape alone, as in the paper (its error cannot reach 0).
    None,
}

/// A new goal for a cell: a grid, a Gaussian pile or a glyph (`"kind"` says which). Bodies
/// that set a cell's goal may add `"remainder"` ([`Remainder`], default `source_half`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum GoalRequest {
    Grid(Grid),
    Pile(PileGoal),
    Glyph(GlyphGoal),
}

/// The body that sets a cell's goal (`PUT /api/cells/N/goal`): a goal request, where the
/// media its shape does not hold goes, where it is judged, and whether the cell gets it as
/// drawn or as its holdable shape.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SetGoal {
    #[serde(flatten)]
    pub goal: GoalRequest,
    pub remainder: Remainder,
    pub region: RegionChoice,
    pub target: GoalTarget,
}

impl Remainder {
    pub const ALL: [Remainder; 3] = [Remainder::SourceHalf, Remainder::WholeTray, Remainder::None];

    /// The wire name (`source_half`, ...).
    pub fn key(self) -> &'static str {
        match self {
            Remainder::SourceHalf => "source_half",
            Remainder::WholeTray => "whole_tray",
            Remainder::None => "none",
        }
    }

    /// In words, for the designer.
    pub fn label(self) -> &'static str {
        match self {
            Remainder::SourceHalf => "levelled over the source half",
            Remainder::WholeTray => "levelled over both halves",
            Remainder::None => "left out (the paper's goal; its error cannot reach 0)",
        }
    }
}

/// A Gaussian pile of `volume_cm3` centred at (x, y), tray frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PileGoal {
    pub x_cm: f64,
    pub y_cm: f64,
    pub sigma_cm: f64,
    pub volume_cm3: f64,
}

/// Text in Libre Baskerville Bold, `size_cm` tall, centred at (x, y).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GlyphGoal {
    pub text: String,
    pub x_cm: f64,
    pub y_cm: f64,
    pub size_cm: f64,
    pub volume_cm3: f64,
}

fn default_top() -> usize {
    3
}

fn default_seed() -> u64 {
    1
}

/// Plan for a cell's current state and goal without acting.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PreviewRequest {
    pub model: String,
    #[serde(default)]
    pub cem: CemSettings,
    /// Candidates to return, best first (1–16). Default 3.
    #[serde(default = "default_top")]
    pub top: usize,
    #[serde(default = "default_seed")]
    pub seed: u64,
}

/// One model's view of a candidate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelPrediction {
    pub model: String,
    /// Predicted region error with spill, mm.
    pub error_mm: f64,
    pub grid: Grid,
}

/// A candidate action with every model's prediction side by side.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PreviewCandidate {
    pub action: Action,
    /// The planning model's score (predicted L1 for dynamics models, the value-net's value).
    pub score: Option<f64>,
    pub predictions: Vec<ModelPrediction>,
    /// The value-net's score (predicted change in error; lower is better), when loaded.
    pub value_score: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PreviewResponse {
    pub cell: u8,
    pub model: String,
    pub elapsed_ms: f64,
    /// The cell's state version the plan was made at (see [`CellInfo::state_version`]).
    pub state_version: u64,
    /// The region error with spill of the state planned from, mm.
    pub error_mm: f64,
    pub state: Grid,
    pub goal: Grid,
    /// Where the goal is judged.
    pub region: RegionMask,
    pub candidates: Vec<PreviewCandidate>,
    /// Models this server could not load (their predictions are absent).
    pub missing_models: Vec<String>,
}

/// Execute one action on a cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExecuteRequest {
    pub action: Action,
    /// The preview's `state_version` when the action is one of its candidates: refused (409,
    /// field `planned_for`) if the cell has acted or changed its goal since.
    #[serde(default)]
    pub planned_for: Option<u64>,
}

/// Propose an autonomous run; it starts when an operator approves it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunProposal {
    pub cell: u8,
    pub model: String,
    pub actions: u32,
    #[serde(default)]
    pub cem: CemSettings,
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// The goal to run toward (set on the cell when the run is approved); without one the
    /// run goes toward whatever goal the cell has then.
    #[serde(default)]
    pub goal: Option<GoalRequest>,
    /// Where the media `goal`'s shape does not hold goes.
    #[serde(default)]
    pub remainder: Remainder,
    /// Where `goal` is judged.
    #[serde(default)]
    pub region: RegionChoice,
    /// Whether the cell gets `goal` as drawn or as its holdable shape.
    #[serde(default)]
    pub target: GoalTarget,
    /// The saved goal's name, when `goal` is one (for the run history).
    #[serde(default)]
    pub goal_name: Option<String>,
}

/// `GET /api/runs/{id}/tray`: the tray a run left (its last perceived height-map) and the goal
/// it went toward, kept when it ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunTray {
    pub tray: Grid,
    pub goal: Grid,
}

/// One cell of a comparison and what it plans with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ComparisonArm {
    pub cell: u8,
    pub model: String,
    #[serde(default)]
    pub cem: CemSettings,
}

/// `POST /api/comparisons`: one goal sent to several cells at once, each planning with its own
/// model (or CEM settings); one run per cell, all approved in one step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ComparisonProposal {
    /// What to call it (default: made from the goal and the models).
    #[serde(default)]
    pub name: Option<String>,
    /// 2 to 16 cells, each at most once.
    pub arms: Vec<ComparisonArm>,
    /// Actions per run.
    pub actions: u32,
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// The goal every run goes toward (each cell gets it at approval).
    pub goal: GoalRequest,
    #[serde(default)]
    pub remainder: Remainder,
    #[serde(default)]
    pub region: RegionChoice,
    #[serde(default)]
    pub target: GoalTarget,
    /// The saved goal's name, when `goal` is one.
    #[serde(default)]
    pub goal_name: Option<String>,
}

/// A comparison and its runs (in its order), as `GET /api/comparisons/{id}` has it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ComparisonInfo {
    pub id: u64,
    pub name: String,
    /// What its runs go toward, in words.
    pub goal: String,
    pub proposed_by: String,
    pub proposed_unix_ms: u64,
    pub approved_by: Option<String>,
    pub runs: Vec<RunInfo>,
}

impl ComparisonInfo {
    /// Whether any of its runs may still act.
    pub fn is_live(&self) -> bool {
        self.runs.iter().any(|r| !r.state.is_over())
    }

    /// The error table (CSV): one row per action (0 = before the first), one column per run;
    /// an action a run has not reached is empty.
    pub fn errors_csv(&self) -> String {
        let mut csv = String::from("action");
        for run in &self.runs {
            csv.push_str(&format!(
                ",cell {} {} (run {}) mm",
                run.cell, run.model, run.id
            ));
        }
        csv.push('\n');
        let series: Vec<Vec<f64>> = self.runs.iter().map(RunInfo::error_series).collect();
        let rows = series.iter().map(Vec::len).max().unwrap_or(0);
        for action in 0..rows {
            csv.push_str(&action.to_string());
            for values in &series {
                csv.push(',');
                if let Some(v) = values.get(action).filter(|v| v.is_finite()) {
                    csv.push_str(&format!("{v:.3}"));
                }
            }
            csv.push('\n');
        }
        csv
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoginRequest {
    pub username: String,
    pub password: String,
}

/// The logged-in account.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Me {
    pub user: String,
    pub role: Role,
}

/// Every refused or failed request's body.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ApiError {
    pub error: String,
    /// The request field at fault (`goal.heights_mm`, `cem.candidates`, `origin`, ...).
    pub field: Option<String>,
}

/// `GET /api/recordings`: the files, newest first, and what they use of their budget.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordingsInfo {
    pub usage: RecordingsUsage,
    pub files: Vec<RecordingInfo>,
}

/// The recordings' disk as retention saw it at its last sweep.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RecordingsUsage {
    pub budget_bytes: u64,
    pub used_bytes: u64,
    /// Files holding actions or events: never deleted by retention.
    pub work_files: usize,
    /// Idle recordings (no actions, no events) are deleted after this long.
    pub idle_keep_hours: f64,
    /// Deleted by retention since the server started.
    pub deleted_files: u64,
    pub deleted_bytes: u64,
    /// Over budget with nothing idle left to delete: the cells neither record nor act.
    pub full: bool,
    /// A sweep that failed, and why.
    pub error: Option<String>,
}

/// One MCAP file on the server.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordingInfo {
    pub name: String,
    pub cell: Option<u8>,
    pub bytes: u64,
    pub modified_unix_ms: u64,
    /// Still being written (download gives what is closed so far).
    pub active: bool,
    /// From a finished file's summary (none while it is written, or for a damaged one): its
    /// first message's time, its span and how many actions it holds.
    #[serde(default)]
    pub start_unix_ms: Option<u64>,
    #[serde(default)]
    pub duration_s: Option<f64>,
    #[serde(default)]
    pub actions: Option<u64>,
}

/// The models this server hosts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelsInfo {
    /// Usable in previews and runs.
    pub loaded: Vec<String>,
    /// Nets whose weights did not load, with why.
    pub missing: Vec<MissingModel>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MissingModel {
    pub model: String,
    pub reason: String,
}

/// The server's liveness report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Heartbeat {
    /// Protocol version the server speaks ([`WIRE_VERSION`]).
    pub wire_version: u16,
    /// Wall-clock time on the server, milliseconds since the Unix epoch.
    pub server_time_ms: u64,
    /// Seconds since this server process started.
    pub uptime_s: f64,
    /// Random per-process identifier: it changes when the server restarts.
    pub boot_id: u64,
    /// Heartbeats sent on this socket so far, starting at 0.
    pub seq: u64,
}

impl ServerMessage {
    /// Serialises to the JSON text that goes in one websocket text frame.
    pub fn to_json(&self) -> String {
        // Serialising these plain structs cannot fail.
        serde_json::to_string(self).expect("ServerMessage serialises")
    }

    /// Parses one websocket text frame.
    pub fn from_json(text: &str) -> Result<Self, serde_json::Error> {
        serde_json::from_str(text)
    }
}

/// The state of the browser's link to the server, as the shell's indicator shows it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ConnectionState {
    /// The first connection attempt has not completed yet.
    Connecting,
    /// The socket is open and heartbeats arrive.
    Connected,
    /// The socket closed; the browser retries with exponential backoff.
    Reconnecting,
}

impl ConnectionState {
    /// The label shown in the shell and matched by the end-to-end tests.
    pub fn label(self) -> &'static str {
        match self {
            ConnectionState::Connecting => "connecting",
            ConnectionState::Connected => "connected",
            ConnectionState::Reconnecting => "reconnecting",
        }
    }
}

/// Delay before reconnect attempt `attempt` (0-based): 250 ms doubling up to 5 s.
pub fn reconnect_backoff_ms(attempt: u32) -> u32 {
    const FIRST_MS: u32 = 250;
    const MAX_MS: u32 = 5_000;
    FIRST_MS.saturating_mul(1u32 << attempt.min(16)).min(MAX_MS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heartbeat_round_trips_through_json() {
        let message = ServerMessage::Heartbeat(Heartbeat {
            wire_version: WIRE_VERSION,
            server_time_ms: 1_765_000_000_000,
            uptime_s: 12.5,
            boot_id: 42,
            seq: 7,
        });
        let text = message.to_json();
        assert!(text.contains(r#""type":"heartbeat""#), "{text}");
        assert_eq!(ServerMessage::from_json(&text).unwrap(), message);
    }

    #[test]
    fn unknown_message_type_is_an_error() {
        assert!(ServerMessage::from_json(r#"{"type":"nope"}"#).is_err());
    }

    #[test]
    fn backoff_doubles_then_caps() {
        assert_eq!(reconnect_backoff_ms(0), 250);
        assert_eq!(reconnect_backoff_ms(1), 500);
        assert_eq!(reconnect_backoff_ms(4), 4_000);
        assert_eq!(reconnect_backoff_ms(5), 5_000);
        assert_eq!(reconnect_backoff_ms(100), 5_000);
    }
}

/// The tray goals are drawn on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrayInfo {
    pub width: usize,
    pub height: usize,
    pub cell_cm: f32,
    /// Goals may not rise above the walls.
    pub wall_mm: f32,
    pub divider_x_cm: f64,
    /// The media in a tray, cm³ (a goal should hold about as much).
    pub media_volume_cm3: f64,
    /// Whether the media starts on the left of the divider (the source half), as the
    /// simulator's `media.initial_half` says.
    pub source_is_left: bool,
}

/// A goal saved on the server by name.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SavedGoal {
    pub name: String,
    pub volume_cm3: f64,
    pub max_mm: f32,
    pub modified_unix_ms: u64,
}

/// A set of the tray's cells (where a goal is judged, or where it stands too steep): runs of
/// cells that are in, row-major, each `[first cell, cells]`, in order. The engine's region has
/// the same JSON.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegionMask {
    pub width: usize,
    pub height: usize,
    pub runs: Vec<[usize; 2]>,
}

impl RegionMask {
    /// One flag per cell, row-major (cells past the grid in a malformed mask are dropped).
    pub fn cells(&self) -> Vec<bool> {
        let n = self.width.saturating_mul(self.height).min(MAX_GRID_VALUES);
        let mut cells = vec![false; n];
        for &[start, len] in &self.runs {
            let end = start.saturating_add(len).min(n);
            for c in cells.iter_mut().take(end).skip(start) {
                *c = true;
            }
        }
        cells
    }

    /// The mask of `cells` (row-major flags of a `width × height` grid).
    pub fn from_cells(width: usize, height: usize, cells: &[bool]) -> Self {
        let mut runs = Vec::new();
        let mut k = 0;
        while k < cells.len() {
            if cells[k] {
                let start = k;
                while k < cells.len() && cells[k] {
                    k += 1;
                }
                runs.push([start, k - start]);
            } else {
                k += 1;
            }
        }
        Self {
            width,
            height,
            runs,
        }
    }

    /// Cells in the mask.
    pub fn len(&self) -> usize {
        self.runs.iter().map(|r| r[1]).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Where a goal set on a cell is judged (the `region` key beside a goal request): `"auto"`
/// (the default: the half the shape is drawn in, the other half being its supply; the whole
/// tray for a shape across both halves), `"left_half"`, `"right_half"`, `"whole_tray"`, or
/// `{"cells": RegionMask}` for a drawn region.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RegionChoice {
    #[default]
    Auto,
    LeftHalf,
    RightHalf,
    WholeTray,
    Cells(RegionMask),
}

impl RegionChoice {
    /// The named choices, for the designer's menu.
    pub const NAMED: [RegionChoice; 4] = [
        RegionChoice::Auto,
        RegionChoice::LeftHalf,
        RegionChoice::RightHalf,
        RegionChoice::WholeTray,
    ];

    /// The wire name (`auto`, ...; `cells` for a mask).
    pub fn key(&self) -> &'static str {
        match self {
            RegionChoice::Auto => "auto",
            RegionChoice::LeftHalf => "left_half",
            RegionChoice::RightHalf => "right_half",
            RegionChoice::WholeTray => "whole_tray",
            RegionChoice::Cells(_) => "cells",
        }
    }

    /// In words, for the designer.
    pub fn label(&self) -> &'static str {
        match self {
            RegionChoice::Auto => "where the shape is (its half, or the whole tray)",
            RegionChoice::LeftHalf => "the left half",
            RegionChoice::RightHalf => "the right half",
            RegionChoice::WholeTray => "the whole tray",
            RegionChoice::Cells(_) => "drawn cells",
        }
    }
}

/// Which goal a cell is given (the `target` key beside a goal request): the shape as drawn
/// (the default), or its nearest holdable shape (no steeper than the media's angle of repose,
/// the same volume).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GoalTarget {
    #[default]
    Drawn,
    Holdable,
}

/// How a goal stands against the media's angle of repose, and the nearest shape it can hold.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Holdability {
    /// The steepest slope between neighbouring cells of one half, degrees.
    pub steepest_deg: f64,
    /// The media's angle of repose, degrees.
    pub repose_deg: f64,
    /// The cells at either end of a slope steeper than the angle.
    pub too_steep: RegionMask,
    /// The nearest shape the media can hold at the same volume (absent when the goal already
    /// can be held: it is its own).
    pub holdable: Option<Grid>,
    /// Mean |goal − holdable| over the region, mm: the floor of the goal's error.
    pub distance_mm: f64,
}

/// `GET /api/cells/N/goal`: the cell's goal, the region it is judged on, and how it stands.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellGoal {
    pub goal: Grid,
    pub region: RegionMask,
    /// The region in words (`the right half`).
    pub region_description: String,
    pub holdable: Holdability,
}

/// `POST /api/goals/holdable`'s answer: a goal request's shape, the region it would be judged
/// on, and its holdability.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HoldableGoal {
    pub shape: Grid,
    pub region: RegionMask,
    pub region_description: String,
    pub holdable: Holdability,
}
