//! `scoopnet train`: a dynamics net from recordings (paper §5.2).
//!
//! Two phases, as in the paper: pre-training on the heuristic's predictions from recorded
//! states (the paper: 30k iterations), then training on the recorded transitions (100k), with
//! Adam at lr 5e-4. Episodes are split into train, validation and test sets; the validation
//! loss is logged beside the training loss in `losses.csv`. Checkpoints go to
//! `OUT/checkpoint` (the latest, with `progress.json`) and `OUT/final`; rerunning the same
//! command resumes from the latest checkpoint (with fresh Adam moments).

use std::io::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use scoopnet_models::nets::{
    Checkpoint, DynamicsTrainer, NetConfig, NetKind, Transition, ValueSample, ValueTrainer,
};
use scoopnet_models::{Dynamics, Heuristic};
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
    pub validation_fraction: f64,
    pub test_fraction: f64,
    /// Random actions the heuristic predicts per recorded state, for pre-training.
    pub pretrain_actions_per_state: usize,
    /// Steps between checkpoints and validation losses.
    pub checkpoint_every: usize,
    pub seed: u64,
    /// Start from this checkpoint folder instead of freshly initialised weights (set
    /// `pretrain_steps = 0` to skip pre-training too).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init_from: Option<PathBuf>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            net: NetConfig::cpu(),
            pretrain_steps: 1_000,
            train_steps: 4_000,
            batch: 16,
            learning_rate: 5e-4,
            validation_fraction: 0.1,
            test_fraction: 0.1,
            pretrain_actions_per_state: 8,
            checkpoint_every: 250,
            seed: 1,
            init_from: None,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
struct Progress {
    /// Adam steps done, both phases counted (pre-training first).
    step: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    pub out: PathBuf,
    pub kind: NetKind,
    pub transitions: usize,
    pub episodes: (usize, usize, usize),
    pub steps: usize,
    pub resumed_from: usize,
    pub final_validation_loss: Option<f32>,
    pub seconds: f64,
}

fn owned(t: &scoopnet_recording::DatasetTransition) -> Option<Transition> {
    Some(Transition {
        before: t.before.clone(),
        action: t.action,
        after_scoop: t.after_scoop.clone()?,
        after: t.after.clone(),
    })
}

/// The heuristic's transitions from every recorded state, for pre-training.
fn heuristic_transitions(
    sim: &SimConfig,
    states: &[&scoopnet_world::HeightMap],
    per_state: usize,
    rng: &mut SimRng,
) -> Vec<Transition> {
    let heuristic = Heuristic::new(sim);
    let bounds = ActionBounds::for_config(sim);
    let mut out = Vec::new();
    for state in states {
        let actions: Vec<_> = (0..per_state).map(|_| bounds.sample(rng)).collect();
        for (action, p) in actions.iter().zip(heuristic.predict(state, &actions)) {
            out.push(Transition {
                before: (*state).clone(),
                action: *action,
                after_scoop: p.after_scoop.unwrap_or_else(|| p.next.clone()),
                after: p.next,
            });
        }
    }
    out
}

/// What the step loop needs of a trainer.
trait Learner {
    type Sample;
    fn step(&mut self, batch: &[&Self::Sample]) -> f32;
    fn eval(&self, batch: &[&Self::Sample]) -> f32;
    fn checkpoint(&self) -> Checkpoint;
}

impl Learner for DynamicsTrainer {
    type Sample = Transition;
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
        config.seed,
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
    let pretrain = heuristic_transitions(sim, &states, config.pretrain_actions_per_state, &mut rng);
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let (device, device_name) = scoopnet_models::nets::training_device();
    tracing::info!(device = device_name, "training {kind:?}");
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
    let (n_train, validation_loss) = match kind {
        NetKind::Single | NetKind::ScoopDump => {
            let owned_set = |set: &[&scoopnet_recording::DatasetTransition]| -> Vec<Transition> {
                set.iter().filter_map(|t| owned(t)).collect()
            };
            let (train_set, validation) = (owned_set(&train_set), owned_set(&validation));
            anyhow::ensure!(
                !train_set.is_empty(),
                "the recordings have no after-scoop states"
            );
            let start_from = match (&done, &config.init_from) {
                (Some(_), _) => Some(resume(kind)?),
                (None, Some(dir)) => Some(
                    Checkpoint::load(dir, &device.clone().autodiff(), Some(kind))
                        .with_context(|| format!("init_from {}", dir.display()))?,
                ),
                (None, None) => None,
            };
            let mut trainer = match start_from {
                Some(checkpoint) => DynamicsTrainer::from_checkpoint(checkpoint, &device)
                    .expect("a dynamics checkpoint"),
                None => DynamicsTrainer::new(kind, &config.net, &device, config.seed),
            };
            trainer.learning_rate = config.learning_rate;
            let v = run(
                &mut trainer,
                &pretrain,
                &train_set,
                &validation,
                config,
                resumed_from,
                out,
                progress,
            )?;
            (train_set.len(), v)
        }
        NetKind::Value => {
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
                Some(_) => ValueTrainer::from_checkpoint(resume(kind)?, &device)
                    .expect("a value checkpoint"),
                None => ValueTrainer::new(
                    &config.net,
                    first.width(),
                    first.height(),
                    &device,
                    config.seed,
                ),
            };
            trainer.learning_rate = config.learning_rate;
            let v = run(
                &mut trainer,
                &pre,
                &train_samples,
                &validation,
                config,
                resumed_from,
                out,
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
        resumed_from,
        final_validation_loss: validation_loss,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// The step loop: pre-training, then training, checkpointing and validating as it goes.
#[allow(clippy::too_many_arguments)]
fn run<L: Learner>(
    learner: &mut L,
    pretrain: &[L::Sample],
    train: &[L::Sample],
    validation: &[L::Sample],
    config: &TrainConfig,
    resumed_from: usize,
    out: &Path,
    mut progress: impl FnMut(usize, usize, f32),
) -> anyhow::Result<Option<f32>> {
    let latest = out.join("checkpoint");
    let csv_path = out.join("losses.csv");
    let fresh = resumed_from == 0 || !csv_path.exists();
    let mut csv = std::fs::OpenOptions::new()
        .create(true)
        .append(!fresh)
        .write(true)
        .truncate(fresh)
        .open(&csv_path)
        .with_context(|| format!("opening {}", csv_path.display()))?;
    if fresh {
        writeln!(csv, "phase,step,train_loss,validation_loss")?;
    }
    let total = config.pretrain_steps + config.train_steps;
    let mut validation_loss = None;
    for step in resumed_from..total {
        let (phase, pool) = if step < config.pretrain_steps && !pretrain.is_empty() {
            ("pretrain", pretrain)
        } else {
            ("train", train)
        };
        // Each step's batch comes from its own seed, so a resumed run draws what it would have.
        let mut batch_rng =
            SimRng::seed_from_u64(config.seed ^ (step as u64).wrapping_mul(0x9E37_79B9));
        let batch: Vec<&L::Sample> = (0..config.batch)
            .map(|_| &pool[batch_rng.below(pool.len())])
            .collect();
        let loss = learner.step(&batch);
        let last = step + 1 == total;
        let mut val = String::new();
        if (step + 1) % config.checkpoint_every.max(1) == 0 || last {
            if !validation.is_empty() {
                let v: Vec<&L::Sample> = validation.iter().take(64).collect();
                let l = learner.eval(&v);
                validation_loss = Some(l);
                val = format!("{l}");
            }
            learner.checkpoint().save(&latest)?;
            std::fs::write(
                latest.join("progress.json"),
                serde_json::to_string(&Progress { step: step + 1 })?,
            )?;
        }
        writeln!(csv, "{phase},{},{loss},{val}", step + 1)?;
        progress(step + 1, total, loss);
    }
    csv.flush()?;
    learner.checkpoint().save(&out.join("final"))?;
    Ok(validation_loss)
}
