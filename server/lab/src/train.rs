//! `scoopnet train`: a dynamics net from recordings (paper §5.2).
//!
//! Two phases, as in the paper: pre-training on the heuristic's predictions from recorded
//! states (the paper: 30k iterations), then training on the recorded transitions (100k), with
//! Adam at lr 5e-4. Episodes are split into train, validation and test sets; the validation
//! loss is logged beside the training loss in `losses.csv`. Checkpoints go to
//! `OUT/checkpoint` (the latest, with `progress.json`), `OUT/best` (the lowest validation
//! loss so far) and `OUT/final` (the best weights, or the last step's without `keep_best`);
//! with `patience`, training stops once the validation loss stops improving. Rerunning the
//! same command resumes from the latest checkpoint (with fresh Adam moments).
//!
//! **Selection by planning** ([`PlanningCheck`]): a net is used to plan, and a lower loss does
//! not always plan better. With `planning.episodes > 0`, each validation also plans a few short
//! episodes with the net as it stands (fresh simulated beds, random goals of the kinds
//! operators draw, from a seed no collection uses), and `best/` keeps the weights of the lowest
//! mean final region error with spill instead of the lowest loss; `losses.csv` logs both.
//! `patience` then stops training once neither has improved for that many validations.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context as _;
use scoopnet_models::nets::{
    Checkpoint, DynamicsTrainer, NetConfig, NetKind, Transition, ValueSample, ValueTrainer,
};
use scoopnet_models::nets::{Contrast, Norm};
use scoopnet_models::{Dynamics, Heuristic, Oracle};
use scoopnet_recording::Dataset;
use scoopnet_world::{ActionBounds, SimConfig, SimRng};
use serde::{Deserialize, Serialize};

/// `--config FILE` (TOML); every field has a default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub net: NetConfig,
    /// Adam steps on the heuristic's predictions (paper: 30,000).
    pub pretrain_steps: usize,
    /// Adam steps on the recorded transitions (paper: 100,000).
    pub train_steps: usize,
    pub batch: usize,
    pub learning_rate: f64,
    /// Where a cosine schedule takes the learning rate by the last training step (pre-training
    /// stays at `learning_rate`); none keeps it constant, as the paper does.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub final_learning_rate: Option<f64>,
    pub validation_fraction: f64,
    pub test_fraction: f64,
    /// Random actions the heuristic predicts per recorded state, for pre-training (at most
    /// as many as pre-training draws, `pretrain_steps × batch`, are made).
    pub pretrain_actions_per_state: usize,
    /// Steps between checkpoints and validation losses.
    pub checkpoint_every: usize,
    /// Validation samples scored at each checkpoint (a fixed, evenly spaced subset of the
    /// validation episodes' transitions; all of them when there are fewer).
    pub validation_samples: usize,
    /// Stop training after this many validations in a row without a new lowest validation
    /// loss (0: run every step). Pre-training never stops early.
    pub patience: usize,
    /// `final` holds the weights of the lowest validation loss seen while training on the
    /// recorded transitions (kept in `best/`), not the last step's.
    pub keep_best: bool,
    pub seed: u64,
    /// The seed of the train / validation / test split of episodes (default: `seed`), so that
    /// nets trained with different seeds share one split.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub split_seed: Option<u64>,
    /// Start from this checkpoint folder instead of freshly initialised weights (set
    /// `pretrain_steps = 0` to skip pre-training too).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init_from: Option<PathBuf>,
    /// Dynamics nets: from the state before each recorded training transition, the simulator
    /// also makes this many random actions (the oracle, [`scoopnet_models::Oracle`]), and
    /// training batches are groups of the recorded transition and its branches (so `batch`
    /// must be a multiple of `branch_actions + 1`). Only a simulated cell can branch: a real
    /// tray cannot be put back. 0: recorded transitions only, as the paper trains.
    pub branch_actions: usize,
    /// Where the branches' actions come from: `"uniform"` (within the action bounds, the
    /// default) or `"guided"`: what the planner's first CEM iteration proposes from that state
    /// toward a random goal of the kinds operators draw (three quarters from the transport
    /// plan, the rest uniform, as [`scoopnet_planner::CemConfig::default`] draws them), so the
    /// net learns the outcomes of the candidates it is asked to rank.
    pub branch_proposals: scoopnet_planner::Proposals,
    /// With guided branches or the score term, how many random goals
    /// ([`scoopnet_goals::random_goals`], from the training seed) the states draw theirs from.
    pub branch_goals: usize,
    /// With `branch_actions`, the weight of the within-state error term
    /// ([`scoopnet_models::nets::contrast_loss`]): the part of the error that changes the
    /// ranking of a state's candidates. 0: the paper's plain L2 on the grouped batches.
    pub contrast_weight: f64,
    /// With `branch_actions`, the weight of the score term
    /// ([`scoopnet_models::nets::score_loss`]): each candidate's error in the planner's own
    /// score of its next state toward its state's goal (the region error with the predicted
    /// spill), less the mean of its group's. 0 (the default): no such term.
    #[serde(default)]
    pub score_weight: f64,
    /// The per-cell error the dynamics nets are fitted with: `"l2"` (the paper's) or `"l1"`
    /// (the median rather than the mean of what may happen; the planner scores L1). Validation
    /// losses are L2 either way.
    pub norm: Norm,
    /// Dynamics nets: the weight of the error in each predicted map's total
    /// ([`scoopnet_models::nets::volume_loss`]). The planner scores a net's predicted drop in
    /// the tray's volume as spill, so a net that loses media where it moves beans is steered
    /// away from moving them. 0: the paper's loss.
    pub volume_weight: f64,
    /// Selection by planning (module docs); off by default.
    pub planning: PlanningCheck,
}

/// Short planning episodes that judge a net while it trains (module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlanningCheck {
    /// Episodes per check; 0 turns selection by planning off.
    pub episodes: usize,
    /// Actions per episode.
    pub actions: usize,
    /// CEM candidates per iteration (elites N / 8) and iterations; guided proposals.
    pub candidates: usize,
    pub iterations: usize,
    /// The seed of the check's beds and goals (the same at every check and for every net).
    pub seed: u64,
}

impl Default for PlanningCheck {
    fn default() -> Self {
        Self {
            episodes: 0,
            actions: 10,
            candidates: 64,
            iterations: 2,
            seed: 0x5E1E_C7E5,
        }
    }
}

impl PlanningCheck {
    pub fn enabled(&self) -> bool {
        self.episodes > 0 && self.actions > 0
    }

    /// The check's goals: random goals of the kinds operators draw.
    pub fn goals(&self, sim: &SimConfig) -> anyhow::Result<Vec<scoopnet_goals::ResolvedGoal>> {
        Ok(scoopnet_goals::random_goals(
            sim,
            &scoopnet_goals::GoalMix::default(),
            self.episodes,
            self.seed,
        )?
        .into_iter()
        .map(|g| g.goal)
        .collect())
    }

    /// The mean final region error with spill (mm) of `model` planning each of `goals` from a
    /// fresh bed of its own, on the true state.
    pub fn score(
        &self,
        sim: &SimConfig,
        goals: &[scoopnet_goals::ResolvedGoal],
        choice: scoopnet_planner::ModelChoice,
        model: &scoopnet_planner::LoadedModel,
    ) -> anyhow::Result<f64> {
        let cem = scoopnet_planner::CemConfig {
            candidates: self.candidates,
            elites: (self.candidates / 8).max(2),
            iterations: self.iterations,
            ..scoopnet_planner::CemConfig::default()
        };
        let mut total = 0.0;
        for (k, goal) in goals.iter().enumerate() {
            let request = crate::plan::PlanRequest {
                model: choice,
                weights: None,
                goal: goal.clone(),
                cem: cem.clone(),
                actions: self.actions,
                seed: self.seed.wrapping_add(k as u64),
                perceived: false,
                world: crate::worlds::WorldChoice::HeightField,
            };
            let mut world = request.fresh_world(sim);
            let report = crate::plan::run_with(sim, &request, model, world.as_mut(), |_, _, _| {})?;
            total += report.region_error_mm.last().copied().unwrap_or(f64::NAN);
        }
        Ok(total / goals.len().max(1) as f64)
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            net: NetConfig::cpu(),
            pretrain_steps: 1_000,
            train_steps: 4_000,
            batch: 16,
            learning_rate: 5e-4,
            final_learning_rate: None,
            validation_fraction: 0.1,
            test_fraction: 0.1,
            pretrain_actions_per_state: 8,
            checkpoint_every: 250,
            validation_samples: 256,
            patience: 0,
            keep_best: true,
            seed: 1,
            split_seed: None,
            init_from: None,
            branch_actions: 0,
            branch_proposals: scoopnet_planner::Proposals::Uniform,
            branch_goals: 32,
            contrast_weight: 0.0,
            score_weight: 0.0,
            norm: Norm::L2,
            volume_weight: 0.0,
            planning: PlanningCheck::default(),
        }
    }
}

impl TrainConfig {
    /// The seed of the episode split: `split_seed`, else `seed`.
    pub fn split_seed(&self) -> u64 {
        self.split_seed.unwrap_or(self.seed)
    }

    /// The learning rate of step `step` (0-based, pre-training first).
    pub fn learning_rate_at(&self, step: usize) -> f64 {
        let Some(end) = self.final_learning_rate else {
            return self.learning_rate;
        };
        if step < self.pretrain_steps || self.train_steps <= 1 {
            return self.learning_rate;
        }
        let t = (step - self.pretrain_steps) as f64 / (self.train_steps - 1) as f64;
        end + 0.5 * (self.learning_rate - end) * (1.0 + (std::f64::consts::PI * t.min(1.0)).cos())
    }
}

#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
struct Progress {
    /// Adam steps done, both phases counted (pre-training first).
    step: usize,
    /// The lowest validation loss while training on recorded transitions, and its step
    /// (its weights are in `best/`).
    #[serde(default)]
    best: Option<Best>,
    /// Validations since the best one.
    #[serde(default)]
    since_best: usize,
    /// The lowest validation loss while training, when `best` is chosen by planning.
    #[serde(default)]
    lowest_loss: Option<Best>,
    /// Training stopped here because the validation loss stopped improving.
    #[serde(default)]
    stopped_early: bool,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct Best {
    pub step: usize,
    pub validation_loss: f32,
    /// The planning check's score there (mm), when selecting by planning.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub planning_mm: Option<f64>,
}

impl Best {
    /// What selection compares: the planning score where there is one, else the loss.
    fn criterion(&self) -> f64 {
        self.planning_mm.unwrap_or(f64::from(self.validation_loss))
    }
}

/// Judges a learner by planning with it (mm, lower is better).
type Judge<'a, L> = &'a dyn Fn(&L) -> anyhow::Result<f64>;

#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    pub out: PathBuf,
    pub kind: NetKind,
    pub transitions: usize,
    pub episodes: (usize, usize, usize),
    /// Steps asked for (both phases).
    pub steps: usize,
    /// Steps run (fewer than `steps` when training stopped early).
    pub steps_run: usize,
    pub resumed_from: usize,
    /// The validation loss of the weights in `final` (the best one's when `keep_best`).
    pub final_validation_loss: Option<f32>,
    /// The weights `final` holds, when they are the best ones: the lowest validation loss,
    /// or with selection by planning the lowest planning score.
    pub best: Option<Best>,
    /// With selection by planning, where the lowest validation loss was.
    pub lowest_loss: Option<Best>,
    pub stopped_early: bool,
    pub seconds: f64,
}

fn owned(t: &scoopnet_recording::DatasetTransition) -> Option<Transition> {
    Some(Transition {
        before: t.before.clone(),
        action: t.action,
        after_scoop: t.after_scoop.clone()?,
        after: t.after.clone(),
        goal: None,
    })
}

/// `count` of the heuristic's transitions, each from a random recorded state, for
/// pre-training.
fn heuristic_transitions(
    sim: &SimConfig,
    states: &[&scoopnet_world::HeightMap],
    count: usize,
    rng: &mut SimRng,
) -> Vec<Transition> {
    let heuristic = Heuristic::new(sim);
    let bounds = ActionBounds::for_config(sim);
    let mut out = Vec::with_capacity(count);
    if states.is_empty() {
        return out;
    }
    for _ in 0..count {
        let state = states[rng.below(states.len())];
        let action = bounds.sample(rng);
        let p = heuristic
            .predict(state, std::slice::from_ref(&action))
            .pop()
            .expect("one prediction per action");
        out.push(Transition {
            before: state.clone(),
            action,
            after_scoop: p.after_scoop.unwrap_or_else(|| p.next.clone()),
            after: p.next,
            goal: None,
        });
    }
    out
}

/// Where [`branched_transitions`] draws each state's actions, and the goal each state's
/// group is scored against.
struct BranchSampler {
    proposals: Proposals,
    /// Random operator goals, one drawn per state: what guided branches aim at and what the
    /// score term scores toward (empty when neither needs them).
    goals: Vec<Arc<scoopnet_world::Goal>>,
}

enum Proposals {
    /// Uniformly within the action bounds.
    Uniform(ActionBounds),
    /// The planner's first-iteration proposals toward the state's goal.
    Guided {
        space: scoopnet_planner::ActionSpace,
        /// The share drawn from the transport plan (the rest uniform).
        guided_fraction: f64,
    },
}

impl BranchSampler {
    fn new(sim: &SimConfig, config: &TrainConfig) -> anyhow::Result<Self> {
        let guided = config.branch_proposals == scoopnet_planner::Proposals::Guided;
        let goals = if guided || config.score_weight > 0.0 {
            anyhow::ensure!(
                config.branch_goals > 0,
                "branch_goals must be at least 1 with guided branches or the score term"
            );
            scoopnet_goals::random_goals(
                sim,
                &scoopnet_goals::GoalMix::default(),
                config.branch_goals,
                config.seed ^ 0xB4A2_C460,
            )?
            .into_iter()
            .map(|g| Arc::new(g.goal.into_goal()))
            .collect()
        } else {
            Vec::new()
        };
        let proposals = if guided {
            Proposals::Guided {
                space: scoopnet_planner::ActionSpace::for_config(sim),
                guided_fraction: scoopnet_planner::CemConfig::default().guided_fraction,
            }
        } else {
            Proposals::Uniform(ActionBounds::for_config(sim))
        };
        Ok(Self { proposals, goals })
    }

    /// `count` actions from `state`, and the goal of its group (when there are goals).
    fn sample(
        &self,
        state: &scoopnet_world::HeightMap,
        count: usize,
        rng: &mut SimRng,
    ) -> (
        Vec<scoopnet_world::ScoopDump>,
        Option<Arc<scoopnet_world::Goal>>,
    ) {
        let goal =
            (!self.goals.is_empty()).then(|| self.goals[rng.below(self.goals.len())].clone());
        let actions = match &self.proposals {
            Proposals::Uniform(bounds) => (0..count).map(|_| bounds.sample(rng)).collect(),
            Proposals::Guided {
                space,
                guided_fraction,
            } => scoopnet_planner::proposals::propose(
                state,
                goal.as_deref().expect("guided branches have goals"),
                space,
                scoopnet_planner::Proposals::Guided,
                *guided_fraction,
                count,
                rng,
            ),
        };
        (actions, goal)
    }
}

/// Each of `recorded` followed by `branches` of the simulator's transitions from its state
/// under actions from `sampler`: groups of `branches + 1` consecutive transitions from one
/// state.
fn branched_transitions(
    sim: &SimConfig,
    recorded: Vec<Transition>,
    branches: usize,
    sampler: &BranchSampler,
    seed: u64,
) -> Vec<Transition> {
    let mut rng = SimRng::seed_from_u64(seed ^ 0xB7A9_C4ED);
    let mut out = Vec::with_capacity(recorded.len() * (branches + 1));
    for (k, mut t) in recorded.into_iter().enumerate() {
        let (actions, goal) = sampler.sample(&t.before, branches, &mut rng);
        let oracle = Oracle::new(sim.clone(), seed ^ (k as u64).wrapping_mul(0x9E37_79B9));
        let predicted = oracle.predict(&t.before, &actions);
        let before = t.before.clone();
        t.goal = goal.clone();
        out.push(t);
        for (action, p) in actions.into_iter().zip(predicted) {
            out.push(Transition {
                before: before.clone(),
                action,
                after_scoop: p.after_scoop.unwrap_or_else(|| p.next.clone()),
                after: p.next,
                goal: goal.clone(),
            });
        }
    }
    out
}

/// What the step loop needs of a trainer.
trait Learner {
    type Sample;
    fn set_learning_rate(&mut self, rate: f64);
    fn step(&mut self, batch: &[&Self::Sample]) -> f32;
    fn eval(&self, batch: &[&Self::Sample]) -> f32;
    fn checkpoint(&self) -> Checkpoint;
}

impl Learner for DynamicsTrainer {
    type Sample = Transition;
    fn set_learning_rate(&mut self, rate: f64) {
        self.learning_rate = rate;
    }
    fn step(&mut self, batch: &[&Transition]) -> f32 {
        DynamicsTrainer::step(self, batch)
    }
    fn eval(&self, batch: &[&Transition]) -> f32 {
        self.eval_loss(batch)
    }
    fn checkpoint(&self) -> Checkpoint {
        DynamicsTrainer::checkpoint(self)
    }
}

impl Learner for ValueTrainer {
    type Sample = ValueSample;
    fn set_learning_rate(&mut self, rate: f64) {
        self.learning_rate = rate;
    }
    fn step(&mut self, batch: &[&ValueSample]) -> f32 {
        ValueTrainer::step(self, batch)
    }
    fn eval(&self, batch: &[&ValueSample]) -> f32 {
        self.eval_loss(batch)
    }
    fn checkpoint(&self) -> Checkpoint {
        ValueTrainer::checkpoint(self)
    }
}

/// Trains `kind` on `recordings`, writing into `out`.
pub fn train(
    sim: &SimConfig,
    kind: NetKind,
    config: &TrainConfig,
    recordings: &[PathBuf],
    out: &Path,
    progress: impl FnMut(usize, usize, f32),
) -> anyhow::Result<TrainReport> {
    let started = std::time::Instant::now();
    let dataset = Dataset::load(recordings)?;
    let split = dataset.split(
        config.validation_fraction,
        config.test_fraction,
        config.split_seed(),
    );
    let transitions = |set: &[usize]| -> Vec<&scoopnet_recording::DatasetTransition> {
        set.iter()
            .flat_map(|&e| dataset.episodes[e].transitions.iter())
            .collect()
    };
    let (train_set, validation) = (transitions(&split.train), transitions(&split.validation));
    anyhow::ensure!(
        !train_set.is_empty(),
        "no transitions in the training episodes of {} recordings",
        recordings.len()
    );
    let mut rng = SimRng::seed_from_u64(config.seed ^ 0x7EA1);
    let states: Vec<_> = train_set.iter().map(|t| &t.before).collect();
    let pretrain_count = (states.len() * config.pretrain_actions_per_state)
        .min(config.pretrain_steps * config.batch);
    let pretrain = heuristic_transitions(sim, &states, pretrain_count, &mut rng);
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let (engine, engine_name) = scoopnet_models::nets::training_engine();
    let device = engine.device();
    tracing::info!(engine = engine_name, "training {kind:?}");
    let latest = out.join("checkpoint");
    let done: Option<Progress> = std::fs::read_to_string(latest.join("progress.json"))
        .ok()
        .map(|text| serde_json::from_str(&text))
        .transpose()
        .with_context(|| format!("reading {}", latest.join("progress.json").display()))?;
    let resume = |expected| -> anyhow::Result<Checkpoint> {
        Ok(Checkpoint::load(
            &latest,
            &device.clone().autodiff(),
            Some(expected),
        )?)
    };
    let resumed_from = done.as_ref().map_or(0, |p| p.step);
    let check_goals = if config.planning.enabled() {
        config.planning.goals(sim)?
    } else {
        Vec::new()
    };
    let state = done.clone().unwrap_or_default();
    let (n_train, outcome) = match kind {
        NetKind::Single | NetKind::ScoopDump => {
            let owned_set = |set: &[&scoopnet_recording::DatasetTransition]| -> Vec<Transition> {
                set.iter().filter_map(|t| owned(t)).collect()
            };
            let (train_set, validation) = (owned_set(&train_set), owned_set(&validation));
            anyhow::ensure!(
                !train_set.is_empty(),
                "the recordings have no after-scoop states"
            );
            let group = config.branch_actions + 1;
            anyhow::ensure!(
                config.volume_weight.is_finite() && config.volume_weight >= 0.0,
                "volume_weight must be a finite weight of at least 0, got {}",
                config.volume_weight
            );
            anyhow::ensure!(
                config.score_weight.is_finite() && config.score_weight >= 0.0,
                "score_weight must be a finite weight of at least 0, got {}",
                config.score_weight
            );
            anyhow::ensure!(
                config.score_weight == 0.0 || config.branch_actions > 0,
                "score_weight {} needs branch_actions: the score term compares a state's \
                 candidates, and a recorded state has only one",
                config.score_weight
            );
            anyhow::ensure!(
                config.batch.is_multiple_of(group),
                "batch {} is not a whole number of groups of {group} (branch_actions {} + the \
                 recorded transition)",
                config.batch,
                config.branch_actions
            );
            let train_set = if config.branch_actions > 0 {
                let sampler = BranchSampler::new(sim, config)?;
                let branched = branched_transitions(
                    sim,
                    train_set,
                    config.branch_actions,
                    &sampler,
                    config.seed,
                );
                tracing::info!(
                    transitions = branched.len(),
                    group,
                    "branched the recorded states in the simulator"
                );
                branched
            } else {
                train_set
            };
            let start_from = match (&done, &config.init_from) {
                (Some(_), _) => Some(resume(kind)?),
                (None, Some(dir)) => Some(
                    Checkpoint::load(dir, &device.clone().autodiff(), Some(kind))
                        .with_context(|| format!("init_from {}", dir.display()))?,
                ),
                (None, None) => None,
            };
            let mut trainer = match start_from {
                Some(checkpoint) => DynamicsTrainer::from_checkpoint(checkpoint, engine.clone())
                    .expect("a dynamics checkpoint"),
                None => DynamicsTrainer::new(kind, &config.net, engine.clone(), config.seed),
            };
            trainer.learning_rate = config.learning_rate;
            trainer.contrast = Contrast {
                group,
                weight: config.contrast_weight as f32,
                score_weight: config.score_weight as f32,
            };
            trainer.norm = config.norm;
            trainer.volume_weight = config.volume_weight as f32;
            let choice = match kind {
                NetKind::Single => scoopnet_planner::ModelChoice::Single,
                _ => scoopnet_planner::ModelChoice::ScoopDump,
            };
            let judge = |t: &DynamicsTrainer| {
                let model =
                    scoopnet_planner::LoadedModel::Dynamics(std::sync::Arc::new(t.dynamics()));
                config.planning.score(sim, &check_goals, choice, &model)
            };
            let v = run(
                &mut trainer,
                &pretrain,
                (&train_set, group),
                &validation,
                config,
                state.clone(),
                out,
                config
                    .planning
                    .enabled()
                    .then_some(&judge as Judge<'_, DynamicsTrainer>),
                progress,
            )?;
            (train_set.len(), v)
        }
        NetKind::Value => {
            anyhow::ensure!(
                config.branch_actions == 0,
                "branch_actions is for the dynamics nets (the value-net learns from goals)"
            );
            // The value-net learns toward each transition's own goal.
            let samples = |set: &[&scoopnet_recording::DatasetTransition]| -> Vec<ValueSample> {
                set.iter()
                    .filter_map(|t| {
                        let goal = t.goal.as_ref()?;
                        Some(ValueSample::new(&t.before, t.action, &t.after, goal))
                    })
                    .collect()
            };
            let (train_samples, validation) = (samples(&train_set), samples(&validation));
            anyhow::ensure!(
                !train_samples.is_empty(),
                "the recordings have no goals to score against"
            );
            let goals: Vec<_> = train_set.iter().filter_map(|t| t.goal.as_ref()).collect();
            let pre: Vec<ValueSample> = pretrain
                .iter()
                .enumerate()
                .map(|(k, t)| {
                    ValueSample::new(&t.before, t.action, &t.after, goals[k % goals.len()])
                })
                .collect();
            let first = &train_samples[0].before;
            let mut trainer = match done {
                Some(_) => ValueTrainer::from_checkpoint(resume(kind)?, engine.clone())
                    .expect("a value checkpoint"),
                None => ValueTrainer::new(
                    &config.net,
                    first.width(),
                    first.height(),
                    engine.clone(),
                    config.seed,
                ),
            };
            trainer.learning_rate = config.learning_rate;
            let judge = |t: &ValueTrainer| {
                let Checkpoint::Value {
                    net,
                    config: net_config,
                } = t.checkpoint()
                else {
                    unreachable!("a value trainer's checkpoint is a value-net")
                };
                let model = scoopnet_planner::LoadedModel::Value(std::sync::Arc::new(
                    scoopnet_models::nets::NetValue::new(
                        net,
                        &net_config,
                        scoopnet_models::nets::planning_engine(),
                    ),
                ));
                config.planning.score(
                    sim,
                    &check_goals,
                    scoopnet_planner::ModelChoice::Value,
                    &model,
                )
            };
            let v = run(
                &mut trainer,
                &pre,
                (&train_samples, 1),
                &validation,
                config,
                state.clone(),
                out,
                config
                    .planning
                    .enabled()
                    .then_some(&judge as Judge<'_, ValueTrainer>),
                progress,
            )?;
            (train_samples.len(), v)
        }
    };
    Ok(TrainReport {
        out: out.to_owned(),
        kind,
        transitions: n_train,
        episodes: (split.train.len(), split.validation.len(), split.test.len()),
        steps: config.pretrain_steps + config.train_steps,
        steps_run: outcome.steps_run,
        resumed_from,
        final_validation_loss: outcome.validation_loss,
        best: outcome.best,
        lowest_loss: outcome.lowest_loss,
        stopped_early: outcome.stopped_early,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// What the step loop ends with.
struct Outcome {
    validation_loss: Option<f32>,
    lowest_loss: Option<Best>,
    best: Option<Best>,
    stopped_early: bool,
    steps_run: usize,
}

/// Up to `n` evenly spaced samples: the same ones at every validation.
fn fixed_subset<T>(all: &[T], n: usize) -> Vec<&T> {
    if all.len() <= n {
        return all.iter().collect();
    }
    (0..n).map(|k| &all[k * all.len() / n]).collect()
}

/// The mean loss over `samples`, in chunks of 64 (one forward pass each).
fn validate<L: Learner>(learner: &L, samples: &[&L::Sample]) -> f32 {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for chunk in samples.chunks(64) {
        sum += f64::from(learner.eval(chunk)) * chunk.len() as f64;
        n += chunk.len();
    }
    (sum / n.max(1) as f64) as f32
}

/// The step loop: pre-training, then training, checkpointing and validating as it goes; the
/// best weights are kept in `best/` and training stops once `patience` validations in a row
/// bring no new best. `train` is the training samples and their group size: a training
/// batch is whole groups of that many consecutive samples (pre-training draws single ones).
#[allow(clippy::too_many_arguments)]
fn run<L: Learner>(
    learner: &mut L,
    pretrain: &[L::Sample],
    (train, group): (&[L::Sample], usize),
    validation: &[L::Sample],
    config: &TrainConfig,
    mut state: Progress,
    out: &Path,
    judge: Option<Judge<'_, L>>,
    mut progress: impl FnMut(usize, usize, f32),
) -> anyhow::Result<Outcome> {
    let latest = out.join("checkpoint");
    let best_dir = out.join("best");
    let csv_path = out.join("losses.csv");
    let resumed_from = state.step;
    let fresh = resumed_from == 0 || !csv_path.exists();
    let mut csv = std::fs::OpenOptions::new()
        .create(true)
        .append(!fresh)
        .write(true)
        .truncate(fresh)
        .open(&csv_path)
        .with_context(|| format!("opening {}", csv_path.display()))?;
    if fresh {
        writeln!(csv, "phase,step,train_loss,validation_loss,planning_mm")?;
    }
    let total = config.pretrain_steps + config.train_steps;
    let validation = fixed_subset(validation, config.validation_samples.max(1));
    let mut validation_loss = None;
    let start = if state.stopped_early {
        total
    } else {
        resumed_from
    };
    for step in start..total {
        let (phase, pool, group) = if step < config.pretrain_steps && !pretrain.is_empty() {
            ("pretrain", pretrain, 1)
        } else {
            ("train", train, group.max(1))
        };
        // Each step's batch comes from its own seed, so a resumed run draws what it would have.
        let mut batch_rng =
            SimRng::seed_from_u64(config.seed ^ (step as u64).wrapping_mul(0x9E37_79B9));
        let groups = pool.len() / group;
        let batch: Vec<&L::Sample> = (0..config.batch / group)
            .flat_map(|_| {
                let first = batch_rng.below(groups) * group;
                &pool[first..first + group]
            })
            .collect();
        learner.set_learning_rate(config.learning_rate_at(step));
        let loss = learner.step(&batch);
        state.step = step + 1;
        let mut last = state.step == total;
        let mut val = String::new();
        let mut planned = String::new();
        if state.step.is_multiple_of(config.checkpoint_every.max(1)) || last {
            if !validation.is_empty() {
                let l = validate(learner, &validation);
                validation_loss = Some(l);
                val = format!("{l}");
                if phase == "train" {
                    let planning_mm = judge.map(|judge| judge(learner)).transpose()?;
                    if let Some(p) = planning_mm {
                        planned = format!("{p}");
                    }
                    let here = Best {
                        step: state.step,
                        validation_loss: l,
                        planning_mm,
                    };
                    // With selection by planning, a new lowest loss still counts as progress
                    // for `patience`: the noisy check alone does not stop a net that is
                    // still learning.
                    let lower_loss = planning_mm.is_some()
                        && state.lowest_loss.is_none_or(|b| l < b.validation_loss);
                    if lower_loss {
                        state.lowest_loss = Some(here);
                    }
                    let better = state.best.is_none_or(|b| here.criterion() < b.criterion());
                    if better {
                        state.best = Some(here);
                        if config.keep_best {
                            learner.checkpoint().save(&best_dir)?;
                        }
                    }
                    if better || lower_loss {
                        state.since_best = 0;
                    } else {
                        state.since_best += 1;
                        if config.patience > 0 && state.since_best >= config.patience {
                            state.stopped_early = true;
                            last = true;
                        }
                    }
                }
            }
            learner.checkpoint().save(&latest)?;
            std::fs::write(latest.join("progress.json"), serde_json::to_string(&state)?)?;
        }
        writeln!(csv, "{phase},{},{loss},{val},{planned}", step + 1)?;
        progress(state.step, total, loss);
        if last {
            break;
        }
    }
    csv.flush()?;
    let final_dir = out.join("final");
    match state.best {
        Some(best) if config.keep_best => {
            // The best weights, not the last step's.
            Checkpoint::copy_dir(&best_dir, &final_dir)?;
            tracing::info!(
                step = best.step,
                validation_loss = best.validation_loss,
                planning_mm = best.planning_mm,
                stopped_early = state.stopped_early,
                "kept the best weights"
            );
            validation_loss = Some(best.validation_loss);
        }
        _ => learner.checkpoint().save(&final_dir)?,
    }
    Ok(Outcome {
        validation_loss,
        lowest_loss: state.lowest_loss,
        best: state.best.filter(|_| config.keep_best),
        stopped_early: state.stopped_early,
        steps_run: state.step,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use scoopnet_models::nets::TrainEngine;

    /// A learner whose validation losses are scripted; its checkpoints are a real (tiny) net
    /// whose weights change at every step, so `final` can be told from `best`.
    struct Scripted {
        trainer: DynamicsTrainer,
        validation: Vec<f32>,
        validations: std::cell::Cell<usize>,
        steps: usize,
        /// The training batches seen.
        batches: Vec<Vec<u32>>,
    }

    impl Scripted {
        /// A tiny single-net whose validations answer `validation` in turn.
        fn new(validation: Vec<f32>) -> Self {
            Self {
                trainer: DynamicsTrainer::new(NetKind::Single, &tiny(), TrainEngine::Fused, 0),
                validation,
                validations: 0.into(),
                steps: 0,
                batches: Vec::new(),
            }
        }
    }

    impl Learner for Scripted {
        type Sample = u32;
        fn set_learning_rate(&mut self, _: f64) {}
        fn step(&mut self, batch: &[&u32]) -> f32 {
            self.batches.push(batch.iter().map(|&&k| k).collect());
            self.steps += 1;
            self.trainer = DynamicsTrainer::new(
                NetKind::Single,
                &tiny(),
                TrainEngine::Fused,
                self.steps as u64,
            );
            0.0
        }
        fn eval(&self, _: &[&u32]) -> f32 {
            let k = self.validations.get();
            self.validations.set(k + 1);
            self.validation[k.min(self.validation.len() - 1)]
        }
        fn checkpoint(&self) -> Checkpoint {
            self.trainer.checkpoint()
        }
    }

    fn tiny() -> NetConfig {
        NetConfig {
            channels: 2,
            branch_depth: 1,
            trunk_depth: 1,
            pool: 2,
            subcells: false,
            coords: false,
        }
    }

    fn weights(dir: &Path) -> Vec<u8> {
        std::fs::read(dir.join("weights.bpk")).unwrap()
    }

    #[test]
    fn training_keeps_its_best_weights_and_stops_when_validation_stops_improving() {
        let out = std::env::temp_dir().join(format!("scoopnet-best-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        std::fs::create_dir_all(&out).unwrap();
        let config = TrainConfig {
            pretrain_steps: 2,
            train_steps: 20,
            checkpoint_every: 2,
            patience: 3,
            batch: 1,
            ..TrainConfig::default()
        };
        // Validations at steps 2 (pre-training), 4, 6, 8, 10, 12, 14, …: the best is at 6.
        let mut learner = Scripted::new(vec![0.1, 0.5, 0.3, 0.4, 0.35, 0.31, 0.2]);
        let samples = [1u32, 2, 3];
        let outcome = run(
            &mut learner,
            &samples,
            (&samples, 1),
            &samples,
            &config,
            Progress::default(),
            &out,
            None,
            |_, _, _| {},
        )
        .unwrap();
        assert_eq!(
            outcome.best,
            Some(Best {
                step: 6,
                validation_loss: 0.3,
                planning_mm: None,
            }),
            "pre-training's lower loss does not count"
        );
        assert!(outcome.stopped_early);
        assert_eq!(
            outcome.steps_run, 12,
            "three validations without a new best"
        );
        assert_eq!(outcome.validation_loss, Some(0.3));
        assert_eq!(weights(&out.join("final")), weights(&out.join("best")));
        assert_ne!(
            weights(&out.join("final")),
            weights(&out.join("checkpoint"))
        );
        let rows = std::fs::read_to_string(out.join("losses.csv")).unwrap();
        assert_eq!(rows.lines().count(), 1 + 12);

        // Rerun, it resumes as stopped: no more steps.
        let saved: Progress = serde_json::from_str(
            &std::fs::read_to_string(out.join("checkpoint/progress.json")).unwrap(),
        )
        .unwrap();
        let again = run(
            &mut learner,
            &samples,
            (&samples, 1),
            &samples,
            &config,
            saved,
            &out,
            None,
            |_, _, _| {},
        )
        .unwrap();
        assert_eq!((again.steps_run, learner.steps), (12, 12));
        assert_eq!(again.best, outcome.best);
        std::fs::remove_dir_all(&out).unwrap();
    }

    #[test]
    fn selection_by_planning_keeps_the_best_planner_not_the_lowest_loss() {
        let out = std::env::temp_dir().join(format!("scoopnet-plan-best-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        std::fs::create_dir_all(&out).unwrap();
        let config = TrainConfig {
            pretrain_steps: 0,
            train_steps: 12,
            checkpoint_every: 2,
            patience: 3,
            batch: 1,
            ..TrainConfig::default()
        };
        // Validations at steps 2, 4, …, 12: the loss is lowest at 10, planning best at 4.
        let mut learner = Scripted::new(vec![0.5, 0.4, 0.3, 0.25, 0.2, 0.3]);
        let scores = [3.0, 2.0, 2.5, 2.6, 2.4, 2.7];
        let checks = std::cell::Cell::new(0usize);
        let judge = |_: &Scripted| {
            let k = checks.get();
            checks.set(k + 1);
            Ok(scores[k])
        };
        let samples = [1u32, 2, 3];
        let outcome = run(
            &mut learner,
            &samples,
            (&samples, 1),
            &samples,
            &config,
            Progress::default(),
            &out,
            Some(&judge),
            |_, _, _| {},
        )
        .unwrap();
        let planned = Best {
            step: 4,
            validation_loss: 0.4,
            planning_mm: Some(2.0),
        };
        assert_eq!(outcome.best, Some(planned));
        assert_eq!(
            outcome.lowest_loss.map(|b| (b.step, b.validation_loss)),
            Some((10, 0.2))
        );
        // Patience counts checks with neither a better plan nor a lower loss: the loss fell
        // until step 10, so training ran to its end.
        assert!(!outcome.stopped_early);
        assert_eq!(outcome.steps_run, 12);
        assert_eq!(weights(&out.join("final")), weights(&out.join("best")));
        let csv = std::fs::read_to_string(out.join("losses.csv")).unwrap();
        let logged: Vec<f64> = csv
            .lines()
            .skip(1)
            .filter_map(|l| l.split(',').nth(4).filter(|p| !p.is_empty()))
            .map(|p| p.parse().unwrap())
            .collect();
        assert_eq!(logged, scores);
        std::fs::remove_dir_all(&out).unwrap();
    }

    #[test]
    fn grouped_training_batches_are_whole_groups_of_one_state() {
        let out = std::env::temp_dir().join(format!("scoopnet-groups-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        std::fs::create_dir_all(&out).unwrap();
        let config = TrainConfig {
            pretrain_steps: 3,
            train_steps: 40,
            checkpoint_every: 100,
            batch: 6,
            ..TrainConfig::default()
        };
        let mut learner = Scripted::new(vec![0.1]);
        let pretrain: Vec<u32> = (100..107).collect();
        let train: Vec<u32> = (0..12).collect(); // groups {0,1,2}, {3,4,5}, …
        run(
            &mut learner,
            &pretrain,
            (&train, 3),
            &[],
            &config,
            Progress::default(),
            &out,
            None,
            |_, _, _| {},
        )
        .unwrap();
        assert_eq!(learner.batches.len(), 43);
        for batch in &learner.batches[..3] {
            assert!(batch.iter().all(|k| pretrain.contains(k)), "{batch:?}");
        }
        let mut firsts = std::collections::BTreeSet::new();
        for batch in &learner.batches[3..] {
            assert_eq!(batch.len(), 6);
            for g in batch.chunks(3) {
                assert_eq!(g[0] % 3, 0, "{batch:?}");
                assert_eq!([g[1], g[2]], [g[0] + 1, g[0] + 2], "{batch:?}");
                firsts.insert(g[0]);
            }
        }
        assert_eq!(firsts.len(), 4, "every group is drawn: {firsts:?}");
        std::fs::remove_dir_all(&out).unwrap();
    }

    #[test]
    fn branches_share_the_recorded_state_and_follow_the_simulator() {
        let sim = SimConfig::default();
        let mut world = scoopnet_world::Simulator::new(sim.clone(), 3);
        let bounds = ActionBounds::for_config(&sim);
        let mut rng = SimRng::seed_from_u64(4);
        let recorded: Vec<Transition> = (0..2)
            .map(|_| {
                let before = world.height_map();
                let action = bounds.sample(&mut rng);
                let outcome = world.step(&action).unwrap();
                Transition {
                    before,
                    action,
                    after_scoop: outcome.after_scoop,
                    after: outcome.after,
                    goal: None,
                }
            })
            .collect();
        let uniform = BranchSampler {
            proposals: Proposals::Uniform(bounds),
            goals: Vec::new(),
        };
        let branched = branched_transitions(&sim, recorded.clone(), 3, &uniform, 9);
        assert_eq!(branched.len(), 8);
        assert_eq!(
            branched,
            branched_transitions(&sim, recorded.clone(), 3, &uniform, 9)
        );
        let mut moved = 0.0f64;
        for (group, t) in branched.chunks(4).zip(&recorded) {
            assert_eq!(&group[0], t, "the recorded transition leads its group");
            for b in &group[1..] {
                assert_eq!(b.before, t.before);
                assert_ne!(b.action, t.action);
                b.action.validate(&bounds).unwrap();
                // The branch's outcome is the simulator's from that state (up to its noise).
                let truth = Oracle::new(sim.clone(), 1).predict(&b.before, &[b.action]);
                let error = truth[0].next.mean_abs_diff_mm(&b.after);
                assert!(error < 1.0, "{error} mm");
                moved = moved.max(b.after.mean_abs_diff_mm(&b.before));
            }
        }
        assert!(moved > 1.0, "the branches move beans: {moved} mm");
        assert!(
            branched.iter().all(|t| t.goal.is_none()),
            "no goals asked for"
        );
        // With goals (the score term's), each group is scored toward one goal, its own.
        let goals: Vec<_> = [1, 2]
            .map(|k| {
                let map = scoopnet_world::Simulator::new(sim.clone(), k).height_map();
                let all = scoopnet_world::Region::all(map.width(), map.height());
                Arc::new(scoopnet_world::Goal::new(map, all))
            })
            .into();
        let with_goals = BranchSampler {
            proposals: Proposals::Uniform(bounds),
            goals: goals.clone(),
        };
        let scored = branched_transitions(&sim, recorded.clone(), 3, &with_goals, 9);
        for group in scored.chunks(4) {
            let goal = group[0].goal.as_ref().expect("a goal for every group");
            assert!(
                goals.iter().any(|g| Arc::ptr_eq(g, goal)),
                "one of the goals"
            );
            assert!(
                group
                    .iter()
                    .all(|t| t.goal.as_ref().is_some_and(|g| Arc::ptr_eq(g, goal)))
            );
        }
        assert_eq!(
            scored,
            branched_transitions(&sim, recorded.clone(), 3, &with_goals, 9),
            "seeded"
        );
    }

    #[test]
    fn guided_branches_are_the_planner_s_proposals_toward_a_goal() {
        let sim = SimConfig::default();
        let world = scoopnet_world::Simulator::new(sim.clone(), 3);
        let state = world.height_map();
        let goal = scoopnet_goals::pile_task_goal(&sim);
        let space = scoopnet_planner::ActionSpace::for_config(&sim);
        let guided = BranchSampler {
            proposals: Proposals::Guided {
                space: space.clone(),
                guided_fraction: scoopnet_planner::CemConfig::default().guided_fraction,
            },
            goals: vec![Arc::new(goal.clone())],
        };
        let uniform = BranchSampler {
            proposals: Proposals::Uniform(space.bounds),
            goals: Vec::new(),
        };
        let grid = scoopnet_world::TrayGrid::new(&sim.tray);
        let goal_half = (0..grid.nx)
            .find(|&i| goal.region.contains(i))
            .and_then(|i| grid.half_of_column(i))
            .expect("the pile is judged on a half");
        // The share of a sampler's dumps that land in the goal's half (the empty one).
        let into_region = |sampler: &BranchSampler| {
            let mut rng = SimRng::seed_from_u64(5);
            let (actions, _) = sampler.sample(&state, 400, &mut rng);
            let inside = actions
                .iter()
                .filter(|a| {
                    a.validate(&space.bounds).unwrap();
                    grid.half_of_x(a.dump_x_cm) == Some(goal_half)
                })
                .count();
            inside as f64 / actions.len() as f64
        };
        let (guided_share, uniform_share) = (into_region(&guided), into_region(&uniform));
        assert!(
            guided_share > 0.8 && guided_share > uniform_share + 0.2,
            "guided {guided_share}, uniform {uniform_share}"
        );
        // Seeded: the same seed, the same branches.
        let recorded = vec![Transition {
            before: state.clone(),
            action: uniform.sample(&state, 1, &mut SimRng::seed_from_u64(1)).0[0],
            after_scoop: state.clone(),
            after: state.clone(),
            goal: None,
        }];
        assert_eq!(
            branched_transitions(&sim, recorded.clone(), 3, &guided, 2),
            branched_transitions(&sim, recorded, 3, &guided, 2)
        );
    }

    #[test]
    fn the_training_norm_is_read_from_the_config_and_a_wrong_one_is_named() {
        let l1: TrainConfig = toml::from_str("norm = \"l1\"").unwrap();
        assert_eq!(l1.norm, Norm::L1);
        let default: TrainConfig = toml::from_str("train_steps = 3").unwrap();
        assert_eq!(default.norm, Norm::L2, "the paper's L2 unless asked");
        let err = toml::from_str::<TrainConfig>("norm = \"l3\"")
            .unwrap_err()
            .to_string();
        assert!(err.contains("l3") && err.contains("l1"), "{err}");
        let text = toml::to_string(&l1).unwrap();
        assert!(text.contains("norm = \"l1\""), "{text}");
    }

    #[test]
    fn the_learning_rate_anneals_over_training_only() {
        let config = TrainConfig {
            pretrain_steps: 10,
            train_steps: 101,
            learning_rate: 1e-3,
            final_learning_rate: Some(1e-4),
            ..TrainConfig::default()
        };
        assert_eq!(config.learning_rate_at(0), 1e-3);
        assert_eq!(config.learning_rate_at(9), 1e-3);
        assert!((config.learning_rate_at(10) - 1e-3).abs() < 1e-12);
        assert!(
            (config.learning_rate_at(60) - 5.5e-4).abs() < 1e-9,
            "half-way"
        );
        assert!((config.learning_rate_at(110) - 1e-4).abs() < 1e-12);
        let constant = TrainConfig {
            final_learning_rate: None,
            ..config
        };
        assert_eq!(constant.learning_rate_at(60), 1e-3);
    }
}
