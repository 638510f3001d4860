//! The model registry: which models exist ([`ModelChoice`]), how each is built or loaded from
//! its weights ([`ModelChoice::load`]), and the set a server or an evaluation plans with
//! ([`ModelRegistry`]). The one place that knows model names.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context as _;
use scoopnet_models::nets::{Checkpoint, NetDynamics, NetKind, NetValue, planning_engine};
use scoopnet_models::{BatchedDynamics, Dynamics, Heuristic, Oracle, Value};
use scoopnet_world::{Goal, HeightMap, ScoopDump, SimConfig, SimRng};
use serde::{Deserialize, Serialize};

use crate::cem::{CemConfig, Scorer, plan};
use crate::proposals::ActionSpace;

/// Which model scores the candidates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum ModelChoice {
    /// The paper's hand-coded baseline (§4.3).
    Heuristic,
    /// The simulator itself: the upper bound.
    Oracle,
    /// The single-net (needs `--weights`).
    Single,
    /// The scoop & dump-net (needs `--weights`).
    ScoopDump,
    /// The value-net (needs `--weights`).
    Value,
    /// No model: uniformly random actions (the floor in the paper's comparisons).
    Random,
}

/// The name of the policy that needs no model.
pub const RANDOM: &str = "random";

/// A model ready to score candidates (or none, for random actions).
#[derive(Clone)]
pub enum LoadedModel {
    Dynamics(Arc<dyn Dynamics>),
    Value(Arc<dyn Value>),
    Random,
}

impl LoadedModel {
    /// What CEM scores with; `None` for the random policy.
    pub fn scorer(&self) -> Option<Scorer<'_>> {
        match self {
            LoadedModel::Dynamics(model) => Some(Scorer::Dynamics(model.as_ref())),
            LoadedModel::Value(model) => Some(Scorer::Value(model.as_ref())),
            LoadedModel::Random => None,
        }
    }

    /// The policy's next action: CEM over the model, or a uniformly random one.
    pub fn next_action(
        &self,
        state: &HeightMap,
        goal: &Goal,
        space: &ActionSpace,
        cem: &CemConfig,
        rng: &mut SimRng,
    ) -> anyhow::Result<ScoopDump> {
        Ok(match self.scorer() {
            Some(scorer) => plan(state, goal, scorer, space, cem, rng)?.action,
            None => space.bounds.sample(rng),
        })
    }
}

/// CPU cores available to this process (2 when unknown).
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(2, |n| n.get())
}

/// Where the shipped weights live: `$SCOOPNET_MODELS`, else `assets/models` in the working
/// directory, else the source tree's `assets/models`.
pub fn shipped_models_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("SCOOPNET_MODELS") {
        return PathBuf::from(dir);
    }
    let local = PathBuf::from("assets/models");
    if local.is_dir() {
        return local;
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/models")
}

impl ModelChoice {
    /// Every model, in the order reports and the server list them.
    pub const ALL: [ModelChoice; 6] = [
        ModelChoice::Heuristic,
        ModelChoice::Single,
        ModelChoice::ScoopDump,
        ModelChoice::Value,
        ModelChoice::Oracle,
        ModelChoice::Random,
    ];

    /// The name used on the command line, in files, in reports and on the wire.
    pub fn name(self) -> &'static str {
        match self {
            ModelChoice::Heuristic => "heuristic",
            ModelChoice::Oracle => "oracle",
            ModelChoice::Single => "single",
            ModelChoice::ScoopDump => "scoop-dump",
            ModelChoice::Value => "value",
            ModelChoice::Random => RANDOM,
        }
    }

    /// The model a name means.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }

    /// Whether this is a trained net (and needs weights).
    pub fn is_net(self) -> bool {
        matches!(
            self,
            ModelChoice::Single | ModelChoice::ScoopDump | ModelChoice::Value
        )
    }

    /// `copies` independent copies of a dynamics model (a net serves one batch at a time, so
    /// parallel cells want one per core).
    pub fn load_dynamics_copies(
        self,
        config: &SimConfig,
        seed: u64,
        weights: Option<&Path>,
        copies: usize,
    ) -> anyhow::Result<Vec<Arc<dyn Dynamics>>> {
        (0..copies.max(1))
            .map(|_| match self.load(config, seed, weights)? {
                LoadedModel::Dynamics(model) => Ok(model),
                _ => anyhow::bail!(
                    "--model {}: a dynamics model is needed (heuristic, oracle, single or scoop-dump)",
                    self.name()
                ),
            })
            .collect()
    }

    /// The weights a net loads when none are given: `shipped_models_dir()/<name>`.
    pub fn shipped_weights(self) -> Option<PathBuf> {
        self.is_net()
            .then(|| shipped_models_dir().join(self.name()))
    }

    /// Builds the model; the nets load their checkpoint from `weights` (default: the
    /// shipped weights) onto the flex CPU backend.
    pub fn load(
        self,
        config: &SimConfig,
        seed: u64,
        weights: Option<&Path>,
    ) -> anyhow::Result<LoadedModel> {
        let net_kind = match self {
            ModelChoice::Heuristic => {
                return Ok(LoadedModel::Dynamics(Arc::new(Heuristic::new(config))));
            }
            ModelChoice::Oracle => {
                return Ok(LoadedModel::Dynamics(Arc::new(Oracle::new(
                    config.clone(),
                    seed ^ 0x0AC1E,
                ))));
            }
            ModelChoice::Random => return Ok(LoadedModel::Random),
            ModelChoice::Single => NetKind::Single,
            ModelChoice::ScoopDump => NetKind::ScoopDump,
            ModelChoice::Value => NetKind::Value,
        };
        let shipped = self.shipped_weights().expect("a net");
        let weights = weights.unwrap_or(&shipped);
        if let Some(members) = ensemble_members(weights)? {
            return self.load_ensemble(config, seed, weights, &members);
        }
        let device = scoopnet_models::nets::planning_device();
        let checkpoint = Checkpoint::load(weights, &device, Some(net_kind)).with_context(|| {
            format!(
                "--model {}: loading weights from {} (pass --weights DIR, a checkpoint folder with config.json and weights.bpk)",
                self.name(),
                weights.display()
            )
        })?;
        Ok(match checkpoint {
            Checkpoint::Single { net, config } => LoadedModel::Dynamics(Arc::new(
                NetDynamics::single(net, &config, planning_engine()),
            )),
            Checkpoint::ScoopDump { net, config } => LoadedModel::Dynamics(Arc::new(
                NetDynamics::scoop_dump(net, &config, planning_engine()),
            )),
            Checkpoint::Value { net, config } => {
                LoadedModel::Value(Arc::new(NetValue::new(net, &config, planning_engine())))
            }
        })
    }

    /// A dynamics net's ensemble: each member folder loaded, planned as their mean
    /// prediction ([`scoopnet_models::Ensemble`]).
    fn load_ensemble(
        self,
        config: &SimConfig,
        seed: u64,
        dir: &Path,
        members: &[PathBuf],
    ) -> anyhow::Result<LoadedModel> {
        anyhow::ensure!(
            matches!(self, ModelChoice::Single | ModelChoice::ScoopDump),
            "--model {}: {} is an ensemble (a folder of checkpoint folders), which only the \
             dynamics nets (single, scoop-dump) can be",
            self.name(),
            dir.display()
        );
        // A bad ensemble.toml fails before any member loads.
        let settings = EnsembleSettings::load(dir)?;
        let nets = members
            .iter()
            .map(|member| match self.load(config, seed, Some(member))? {
                LoadedModel::Dynamics(net) => Ok(net),
                _ => unreachable!("a dynamics net loads as dynamics"),
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let ensemble = scoopnet_models::Ensemble::new(nets)
            .expect("at least one member")
            .scored_by(settings.score);
        Ok(LoadedModel::Dynamics(Arc::new(ensemble)))
    }
}

/// An ensemble folder's optional `ensemble.toml`: how the planner scores its candidates.
///
/// ```toml
/// score = "worst"  # each candidate's worst member; "mean" (the default): the mean prediction
/// ```
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnsembleSettings {
    pub score: scoopnet_models::EnsembleScore,
}

impl EnsembleSettings {
    pub const FILE: &str = "ensemble.toml";

    /// `dir`'s settings (the defaults without the file), a bad file named in the error.
    pub fn load(dir: &Path) -> anyhow::Result<Self> {
        let path = dir.join(Self::FILE);
        if !path.exists() {
            return Ok(Self::default());
        }
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("{}", path.display()))
    }
}

/// The most members an ensemble loads: each is a net in memory and a forward pass per
/// candidate, so a folder of hundreds of checkpoints is refused rather than planned with.
pub const MAX_ENSEMBLE_MEMBERS: usize = 16;

/// The member folders of an ensemble's weights: a folder with no `config.json` of its own
/// whose subfolders (in name order) each hold one; `None` for a plain checkpoint folder (or
/// one that is neither, which then fails to load as a checkpoint, naming what is missing).
fn ensemble_members(dir: &Path) -> anyhow::Result<Option<Vec<PathBuf>>> {
    if dir.join("config.json").exists() || !dir.is_dir() {
        return Ok(None);
    }
    let mut members = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let path = entry?.path();
        if path.join("config.json").is_file() {
            members.push(path);
        }
    }
    anyhow::ensure!(
        members.len() <= MAX_ENSEMBLE_MEMBERS,
        "{} holds {} checkpoint folders: an ensemble has at most {MAX_ENSEMBLE_MEMBERS} members",
        dir.display(),
        members.len()
    );
    members.sort();
    Ok((!members.is_empty()).then_some(members))
}

/// The models a server hosts or an evaluation compares: the heuristic and the oracle always,
/// the nets when their weights load, and the random policy. Shared by every cell.
#[derive(Clone)]
pub struct ModelRegistry {
    models: Vec<(ModelChoice, LoadedModel)>,
    /// Nets whose weights did not load, and why.
    missing: Vec<(ModelChoice, String)>,
}

impl ModelRegistry {
    /// Loads every model; nets from `weights` (a folder with single/, scoop-dump/, value/),
    /// by default the shipped weights. A net that does not load is listed in
    /// [`ModelRegistry::missing`].
    pub fn load(config: &SimConfig, weights: Option<&Path>, seed: u64) -> Self {
        let mut registry = Self {
            models: Vec::new(),
            missing: Vec::new(),
        };
        for model in ModelChoice::ALL {
            let dir = weights.map(|w| w.join(model.name()));
            match model.load(config, seed, dir.as_deref()) {
                Ok(loaded) => registry.models.push((model, loaded)),
                Err(e) => registry.missing.push((model, format!("{e:#}"))),
            }
        }
        registry
    }

    /// The heuristic, the oracle (seeded with `seed`) and the random policy: what a server
    /// has without any weights.
    pub fn without_nets(config: &SimConfig, seed: u64) -> Self {
        let models = [
            ModelChoice::Heuristic,
            ModelChoice::Oracle,
            ModelChoice::Random,
        ]
        .into_iter()
        .map(|m| (m, m.load(config, seed, None).expect("needs no weights")))
        .collect();
        Self {
            models,
            missing: Vec::new(),
        }
    }

    /// Each net behind a [`BatchedDynamics`] for `cells` cells, so that concurrent CEM
    /// requests from several cells share batches.
    pub fn batched(mut self, cells: usize) -> Self {
        for (choice, model) in &mut self.models {
            if let LoadedModel::Dynamics(m) = model
                && choice.is_net()
            {
                *m = Arc::new(BatchedDynamics::new(m.clone(), cells.max(1)));
            }
        }
        self
    }

    /// The model `choice`, if it is loaded.
    pub fn get(&self, choice: ModelChoice) -> Option<&LoadedModel> {
        self.models
            .iter()
            .find(|(m, _)| *m == choice)
            .map(|(_, l)| l)
    }

    /// The model called `name`, if it is loaded.
    pub fn by_name(&self, name: &str) -> Option<&LoadedModel> {
        self.get(ModelChoice::from_name(name)?)
    }

    /// What CEM scores with for model `name` (`None` for random or an unknown name).
    pub fn scorer(&self, name: &str) -> Option<Scorer<'_>> {
        self.by_name(name)?.scorer()
    }

    /// Whether `name` names a loaded model (or the random policy).
    pub fn knows(&self, name: &str) -> bool {
        self.by_name(name).is_some()
    }

    /// Every loaded model's name, in [`ModelChoice::ALL`]'s order.
    pub fn names(&self) -> Vec<String> {
        self.models
            .iter()
            .map(|(m, _)| m.name().to_owned())
            .collect()
    }

    /// The loaded dynamics models.
    pub fn dynamics(&self) -> impl Iterator<Item = &dyn Dynamics> {
        self.models.iter().filter_map(|(_, m)| match m {
            LoadedModel::Dynamics(d) => Some(d.as_ref()),
            _ => None,
        })
    }

    /// The value-net, if its weights loaded.
    pub fn value(&self) -> Option<&dyn Value> {
        self.models.iter().find_map(|(_, m)| match m {
            LoadedModel::Value(v) => Some(v.as_ref()),
            _ => None,
        })
    }

    /// Nets that did not load, and why.
    pub fn missing(&self) -> &[(ModelChoice, String)] {
        &self.missing
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_a_registry_without_nets_knows_what_it_has() {
        for model in ModelChoice::ALL {
            assert_eq!(ModelChoice::from_name(model.name()), Some(model));
        }
        assert_eq!(ModelChoice::from_name("scoop_dump"), None);
        let config = SimConfig::default();
        let registry = ModelRegistry::without_nets(&config, 1);
        assert_eq!(registry.names(), ["heuristic", "oracle", "random"]);
        assert!(registry.knows("random") && registry.knows("oracle"));
        assert!(!registry.knows("value") && !registry.knows("bogus"));
        assert!(registry.scorer("random").is_none());
        assert!(registry.scorer("heuristic").is_some());
        assert_eq!(registry.dynamics().count(), 2);
        assert!(registry.value().is_none());
        let missing = ModelRegistry::load(&config, Some(Path::new("/nonexistent")), 1);
        assert_eq!(missing.missing().len(), 3, "three nets, no weights");
        assert_eq!(missing.names(), ["heuristic", "oracle", "random"]);
    }

    /// A folder of checkpoint folders plans as the mean of its members; anything else in it
    /// is ignored, and a value-net cannot be one.
    #[test]
    fn a_folder_of_checkpoints_loads_as_their_ensemble() {
        use scoopnet_models::nets::{NetConfig, ScoopDumpNet, planning_device, seeded};
        let dir = std::env::temp_dir().join(format!("scoopnet-ensemble-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let device = planning_device();
        let config = NetConfig {
            channels: 4,
            branch_depth: 1,
            trunk_depth: 1,
            ..NetConfig::cpu()
        };
        for (k, name) in ["b", "a"].iter().enumerate() {
            let net = seeded(&device, 40 + k as u64, || {
                ScoopDumpNet::new(&config, &device)
            });
            Checkpoint::ScoopDump {
                config: config.clone(),
                net,
            }
            .save(&dir.join(name))
            .unwrap();
        }
        std::fs::write(dir.join("notes.txt"), "not a member").unwrap();
        assert_eq!(
            ensemble_members(&dir).unwrap().unwrap(),
            [dir.join("a"), dir.join("b")]
        );
        assert_eq!(ensemble_members(&dir.join("a")).unwrap(), None);
        let sim = SimConfig::default();
        let load = |weights: &Path| match ModelChoice::ScoopDump.load(&sim, 1, Some(weights)) {
            Ok(LoadedModel::Dynamics(model)) => model,
            _ => panic!("a dynamics model from {}", weights.display()),
        };
        let (ensemble, a, b) = (load(&dir), load(&dir.join("a")), load(&dir.join("b")));
        assert_eq!(ensemble.name(), "scoop-dump");
        let state = scoopnet_world::Simulator::new(sim.clone(), 3).height_map();
        let action =
            scoopnet_world::ActionBounds::for_config(&sim).sample(&mut SimRng::seed_from_u64(5));
        let [e, a, b] = [&ensemble, &a, &b].map(|m| m.predict(&state, &[action]).remove(0));
        assert!(
            a.next.mean_abs_diff_mm(&b.next) > 0.01,
            "two different nets"
        );
        let mut mean = a.next.clone();
        for (m, v) in mean.heights_mm_mut().iter_mut().zip(b.next.heights_mm()) {
            *m = (*m + v) / 2.0;
        }
        assert!(e.next.mean_abs_diff_mm(&mean) < 1e-4);
        assert_eq!(ensemble.views(), 1);
        // `ensemble.toml` plans it by its worst member: each member is a view.
        std::fs::write(dir.join(EnsembleSettings::FILE), "score = \"worst\"\n").unwrap();
        let worst = load(&dir);
        assert_eq!(worst.views(), 2);
        assert_eq!(
            worst.predict_views(&state, &[action]),
            [&a, &b].map(|p| vec![p.clone()])
        );
        std::fs::write(dir.join(EnsembleSettings::FILE), "score = \"median\"\n").unwrap();
        let err = format!(
            "{:#}",
            ModelChoice::ScoopDump
                .load(&sim, 1, Some(&dir))
                .err()
                .expect("a bad ensemble.toml")
        );
        assert!(
            err.contains("ensemble.toml") && err.contains("median"),
            "{err}"
        );
        std::fs::remove_file(dir.join(EnsembleSettings::FILE)).unwrap();
        let err = ModelChoice::Value
            .load(&sim, 1, Some(&dir))
            .err()
            .expect("no value ensembles")
            .to_string();
        assert!(err.contains("ensemble"), "{err}");
        // Too many members: refused, naming the folder and the limit.
        for k in 0..=MAX_ENSEMBLE_MEMBERS {
            let member = dir.join(format!("many/m{k:02}"));
            std::fs::create_dir_all(&member).unwrap();
            std::fs::write(member.join("config.json"), "{}").unwrap();
        }
        let err = ModelChoice::ScoopDump
            .load(&sim, 1, Some(&dir.join("many")))
            .err()
            .expect("too many members")
            .to_string();
        assert!(err.contains("many") && err.contains("at most 16"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
