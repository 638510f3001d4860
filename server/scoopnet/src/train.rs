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
    Checkpoint, DynamicsTrainer, NetConfig, NetKind, Transition, cpu_device,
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
    let bounds = ActionBounds::for_tray(&sim.tray);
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

/// Trains `kind` (single or scoop-dump) on `recordings`, writing into `out`.
pub fn train(
    sim: &SimConfig,
    kind: NetKind,
    config: &TrainConfig,
    recordings: &[PathBuf],
    out: &Path,
    mut progress: impl FnMut(usize, usize, f32),
) -> anyhow::Result<TrainReport> {
    anyhow::ensure!(
        kind != NetKind::Value,
        "training the value-net is not implemented yet (single and scoop-dump are)"
    );
    let started = std::time::Instant::now();
    let dataset = Dataset::load(recordings)?;
    let split = dataset.split(
        config.validation_fraction,
        config.test_fraction,
        config.seed,
    );
    let pick = |set: &[usize]| -> Vec<Transition> {
        set.iter()
            .flat_map(|&e| dataset.episodes[e].transitions.iter().filter_map(owned))
            .collect()
    };
    let (train_set, validation) = (pick(&split.train), pick(&split.validation));
    anyhow::ensure!(
        !train_set.is_empty(),
        "no complete transitions in the training episodes of {} recordings",
        recordings.len()
    );
    let mut rng = SimRng::seed_from_u64(config.seed ^ 0x7EA1);
    let states: Vec<_> = split
        .train
        .iter()
        .flat_map(|&e| dataset.episodes[e].transitions.iter().map(|t| &t.before))
        .collect();
    let pretrain = heuristic_transitions(sim, &states, config.pretrain_actions_per_state, &mut rng);

    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let device = cpu_device();
    let latest = out.join("checkpoint");
    let progress_path = latest.join("progress.json");
    let (mut trainer, resumed_from) = match std::fs::read_to_string(&progress_path) {
        Ok(text) => {
            let done: Progress = serde_json::from_str(&text)
                .with_context(|| format!("reading {}", progress_path.display()))?;
            let checkpoint = Checkpoint::load(&latest, &device.clone().autodiff(), Some(kind))?;
            let trainer = DynamicsTrainer::from_checkpoint(checkpoint, &device)
                .expect("a dynamics checkpoint");
            (trainer, done.step)
        }
        Err(_) => (
            DynamicsTrainer::new(kind, &config.net, &device, config.seed),
            0,
        ),
    };
    trainer.learning_rate = config.learning_rate;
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
    // Each step's batch comes from its own seed, so a resumed run draws what it would have.
    let mut validation_loss = None;
    for step in resumed_from..total {
        let (phase, pool) = if step < config.pretrain_steps {
            ("pretrain", &pretrain)
        } else {
            ("train", &train_set)
        };
        let mut batch_rng =
            SimRng::seed_from_u64(config.seed ^ (step as u64).wrapping_mul(0x9E37_79B9));
        let batch: Vec<&Transition> = (0..config.batch)
            .map(|_| &pool[batch_rng.below(pool.len())])
            .collect();
        let loss = trainer.step(&batch);
        let last = step + 1 == total;
        let checkpoint_now = (step + 1) % config.checkpoint_every.max(1) == 0 || last;
        let mut val = String::new();
        if checkpoint_now {
            if !validation.is_empty() {
                let v: Vec<&Transition> = validation.iter().take(64).collect();
                let l = trainer.eval_loss(&v);
                validation_loss = Some(l);
                val = format!("{l}");
            }
            trainer.checkpoint().save(&latest)?;
            std::fs::write(
                &progress_path,
                serde_json::to_string(&Progress { step: step + 1 })?,
            )?;
        }
        writeln!(csv, "{phase},{},{loss},{val}", step + 1)?;
        progress(step + 1, total, loss);
    }
    csv.flush()?;
    trainer.checkpoint().save(&out.join("final"))?;
    Ok(TrainReport {
        out: out.to_owned(),
        kind,
        transitions: train_set.len(),
        episodes: (split.train.len(), split.validation.len(), split.test.len()),
        steps: total,
        resumed_from,
        final_validation_loss: validation_loss,
        seconds: started.elapsed().as_secs_f64(),
    })
}
