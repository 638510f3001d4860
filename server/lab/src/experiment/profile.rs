//! Experiment profiles: how much data, training and evaluation one `scoopnet experiment`
//! does. `quick` proves the loop end to end in minutes (the tests run it), `default` is the
//! CPU run whose weights ship in `assets/models/`, `paper` is the paper's sizes for a GPU.

use scoopnet_models::nets::NetConfig;
use scoopnet_planner::CemConfig;
use serde::{Deserialize, Serialize};

use super::eval::EvalSpec;
use crate::train::{PlanningCheck, TrainConfig};
use scoopnet_goals::GoalMix;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ProfileName {
    /// The whole loop in a few minutes (tiny data, short training): proves the plumbing.
    Quick,
    /// The CPU run whose weights ship: about 16,800 actions, under 3 hours on 2 cores.
    Default,
    /// The paper's sizes: 10,000 + 5,000 actions, 30k + 100k iterations, full-size nets.
    Paper,
}

/// Everything an experiment does, by stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Profile {
    pub name: ProfileName,
    /// Simulated cells collecting in parallel (paper: 7).
    pub cells: u32,
    /// Phase 1 (CEM over the heuristic): groups of two episodes per cell.
    pub phase1_groups: u32,
    /// Phase 2 (CEM over the phase-1 scoop & dump-net): groups per cell.
    pub phase2_groups: u32,
    /// Scoop & dumps per episode (paper: 75).
    pub actions_per_episode: u32,
    /// CEM during phase-1 collection (the paper's uniform proposals: [`CemConfig::paper`]).
    pub collect_cem: CemConfig,
    /// CEM during phase 2: the planner the nets will serve (guided proposals, the default)
    /// or the paper's.
    #[serde(default = "CemConfig::paper")]
    pub phase2_cem: CemConfig,
    /// Phase 2's goals: random goals of the kinds operators draw, from this mix; none keeps
    /// the paper's piles.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub phase2_goals: Option<GoalMix>,
    /// Share of random actions in each phase (0 is the paper's pure policy).
    pub phase1_explore: f64,
    pub phase2_explore: f64,
    /// Live depth frames recorded per action during collection (0 keeps only the frames of
    /// each state estimate, which is all training needs).
    pub live_frames: usize,
    /// The phase-1 scoop & dump-net (it drives phase 2).
    pub phase1_train: TrainConfig,
    /// The final nets, trained on both phases. The scoop & dump-net continues from its
    /// phase-1 weights (no second pre-training).
    pub final_scoop_dump_steps: usize,
    pub final_train: TrainConfig,
    pub eval: EvalSpec,
    /// Training seeds of the dynamics nets (the first is the experiment's; the others are the
    /// seed study, `experiment::seeds`, run after the evaluation and the shipping).
    #[serde(default = "one_seed")]
    pub train_seeds: u32,
}

fn one_seed() -> u32 {
    1
}

impl Profile {
    pub fn get(name: ProfileName) -> Self {
        match name {
            ProfileName::Quick => Self::quick(),
            ProfileName::Default => Self::default_cpu(),
            ProfileName::Paper => Self::paper(),
        }
    }

    fn quick() -> Self {
        // Every stage once, as briefly as still exercises it (the CLI test runs it in a debug
        // build): small batches, a few checkpoints' worth of steps.
        let train = TrainConfig {
            pretrain_steps: 20,
            train_steps: 40,
            checkpoint_every: 20,
            batch: 8,
            planning: PlanningCheck {
                episodes: 1,
                actions: 2,
                candidates: 8,
                iterations: 1,
                ..PlanningCheck::default()
            },
            ..TrainConfig::default()
        };
        // The final single- and value-nets get the scoop & dump-net's whole budget.
        let final_train = TrainConfig {
            train_steps: 60,
            ..train.clone()
        };
        Self {
            name: ProfileName::Quick,
            cells: 7,
            phase1_groups: 1,
            phase2_groups: 1,
            actions_per_episode: 8,
            collect_cem: CemConfig {
                iterations: 2,
                candidates: 24,
                elites: 3,
                ..CemConfig::paper()
            },
            phase2_cem: CemConfig {
                iterations: 2,
                candidates: 24,
                elites: 3,
                ..CemConfig::default()
            },
            phase2_goals: Some(GoalMix::default()),
            phase1_explore: 0.25,
            phase2_explore: 0.1,
            live_frames: 0,
            phase1_train: train,
            final_scoop_dump_steps: 20,
            final_train,
            train_seeds: 2,
            eval: EvalSpec {
                runs: 1,
                actions: 5,
                cem: CemConfig {
                    iterations: 2,
                    ..CemConfig::with_candidates(24)
                },
                multistep_steps: 10,
                multistep_starts: 12,
                emd_every: 5,
                ..EvalSpec::default()
            },
        }
    }

    fn default_cpu() -> Self {
        // Collection over the heuristic is cheap (about 70 actions a second on 7 cells), so
        // phase 1 collects 15,750 actions; training on them is what costs. Every net keeps
        // its lowest validation loss, stops after 3,000 steps without a new one, and anneals
        // its learning rate (cosine, 5e-4 to 5e-5) over its training steps.
        // Each validation also plans 6 short episodes toward random operator goals, and the
        // weights that plan best are kept (selection by planning).
        let train = TrainConfig {
            pretrain_steps: 1_000,
            train_steps: 8_000,
            checkpoint_every: 500,
            patience: 6,
            final_learning_rate: Some(5e-5),
            planning: PlanningCheck {
                episodes: 6,
                ..PlanningCheck::default()
            },
            ..TrainConfig::default()
        };
        Self {
            name: ProfileName::Default,
            cells: 7,
            phase1_groups: 15,
            // Phase 2 plans as a server does (guided proposals, goal regions) toward goals of
            // the kinds operators draw: 3,150 actions.
            phase2_groups: 3,
            actions_per_episode: 75,
            collect_cem: CemConfig::paper(),
            phase2_cem: CemConfig::default(),
            phase2_goals: Some(GoalMix::default()),
            phase1_explore: 0.25,
            phase2_explore: 0.1,
            live_frames: 0,
            phase1_train: TrainConfig {
                train_steps: 5_000,
                ..train.clone()
            },
            // 1,000 + 5,000 + 3,000 steps for the scoop & dump-net, 1,000 + 8,000 for the
            // others: the same budget.
            final_scoop_dump_steps: 3_000,
            final_train: train,
            eval: EvalSpec::default(),
            train_seeds: 3,
        }
    }

    fn paper() -> Self {
        // The paper's 130k iterations for every net: the scoop & dump-net's split over its
        // phase-1 training and its fine-tuning on both phases.
        let train = TrainConfig {
            net: NetConfig::paper(),
            pretrain_steps: 30_000,
            train_steps: 100_000,
            checkpoint_every: 2_000,
            ..TrainConfig::default()
        };
        let phase1_train = TrainConfig {
            train_steps: 70_000,
            ..train.clone()
        };
        Self {
            name: ProfileName::Paper,
            cells: 7,
            // 7 cells × 10 groups × 2 × 75 = 10,500 and 7 × 5 × 2 × 75 = 5,250 actions.
            phase1_groups: 10,
            phase2_groups: 5,
            actions_per_episode: 75,
            collect_cem: CemConfig::paper(),
            phase2_cem: CemConfig::paper(),
            phase2_goals: None,
            phase1_explore: 0.0,
            phase2_explore: 0.0,
            live_frames: 30,
            phase1_train,
            final_scoop_dump_steps: 30_000,
            final_train: train,
            train_seeds: 3,
            eval: EvalSpec {
                multistep_starts: 1_000,
                ..EvalSpec::default()
            },
        }
    }

    /// Training steps each final net gets in all, pre-training included: the scoop & dump-net
    /// (its phase-1 training and its fine-tuning), the single-net and the value-net. Equal
    /// in every shipped profile, so that no net wins by training longer.
    pub fn step_budgets(&self) -> [(&'static str, usize); 3] {
        let phase1 = self.phase1_train.pretrain_steps + self.phase1_train.train_steps;
        let others = self.final_train.pretrain_steps + self.final_train.train_steps;
        [
            ("scoop-dump", phase1 + self.final_scoop_dump_steps),
            ("single", others),
            ("value", others),
        ]
    }

    /// Actions collected in phase 1 and phase 2.
    pub fn actions(&self) -> (u64, u64) {
        let per_group = 2 * u64::from(self.cells) * u64::from(self.actions_per_episode);
        (
            per_group * u64::from(self.phase1_groups),
            per_group * u64::from(self.phase2_groups),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn profiles_grow_from_quick_to_paper_and_the_paper_matches_its_sizes() {
        let [q, d, p] =
            [ProfileName::Quick, ProfileName::Default, ProfileName::Paper].map(Profile::get);
        assert!(q.actions().0 < d.actions().0);
        assert!(
            d.step_budgets()[0].1 < p.step_budgets()[0].1,
            "the paper trains longest"
        );
        assert_eq!(p.actions(), (10_500, 5_250));
        assert_eq!(p.phase1_train.pretrain_steps, 30_000);
        assert_eq!(
            p.step_budgets()[0].1,
            130_000,
            "the paper's 130k iterations"
        );
        assert_eq!(p.phase1_train.net, NetConfig::paper());
        assert_eq!(
            (d.eval.runs, d.eval.actions),
            (5, 100),
            "the paper's 100 actions, 5 runs for a standard error"
        );
        assert!(d.eval.perceived, "the planner sees what a cell sees");
        assert!(
            d.train_seeds >= 3 && p.train_seeds >= 3,
            "three training seeds"
        );
        for profile in [q, d, p] {
            let budgets = profile.step_budgets();
            assert!(
                budgets.iter().all(|b| b.1 == budgets[0].1),
                "{:?}: unequal training budgets {budgets:?}",
                profile.name
            );
            profile.collect_cem.validate().unwrap();
            profile.phase2_cem.validate().unwrap();
            profile.eval.cem.validate().unwrap();
        }
    }
}
