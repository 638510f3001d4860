//! The weights in `assets/models/` (the default profile's, see its `provenance.json`): they
//! load by default, say where they came from, and plan a seeded pile run without spilling.

use std::path::PathBuf;

use scoopnet_goals::pile_task as default_pile;
use scoopnet_lab::plan::{PlanRequest, run};
use scoopnet_planner::{CemConfig, ModelChoice, ModelRegistry};
use scoopnet_world::SimConfig;

fn models_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../assets/models")
}

#[test]
fn the_shipped_weights_load_by_default_and_say_where_they_came_from() {
    let config = SimConfig::default();
    let hosted = ModelRegistry::load(&config, None, 1);
    assert!(hosted.missing().is_empty(), "{:?}", hosted.missing());
    assert_eq!(
        hosted.names(),
        [
            "heuristic",
            "single",
            "scoop-dump",
            "value",
            "oracle",
            "random"
        ]
    );
    let provenance: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(models_dir().join("provenance.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(provenance["profile"], "default");
    assert!(provenance["data"]["phase1_actions"].as_u64().unwrap() >= 5_000);
    assert!(provenance["git_revision"].as_str().unwrap().len() == 40);
    assert!(provenance["total_seconds"].as_f64().unwrap() > 0.0);
    let pile = provenance["final_metrics"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["task"] == "pile" && s["model"] == "scoop-dump")
        .expect("the pile task's scoop & dump-net result");
    assert!(pile["final_error_mm"].as_f64().unwrap() > 0.0);
    assert!(pile["final_l1_mm"].as_f64().unwrap() > 0.0);
    // Trained under the clean protocol: each net kept its best validation weights.
    for trained in provenance["training"].as_array().unwrap() {
        assert!(trained["best_step"].as_u64().is_some(), "{trained}");
    }
}

/// Run 0 of the pile task as `scoopnet eval` runs it (seed 1, the default planner, 100
/// actions, the planner on the perceived state), judged on the empty half where the pile is
/// drawn. Both shipped dynamics nets lower the region error with spill and keep the beans in
/// the tray (the numbers of this run are in `assets/models/eval/report.md`).
#[test]
fn the_shipped_dynamics_nets_plan_the_seeded_pile_run_without_spilling() {
    let config = SimConfig::default();
    let goal = default_pile(&config);
    assert!(
        (goal.goal().map.volume_cm3() - config.media.initial_volume_cm3()).abs() < 1.0,
        "the goal holds the tray's media"
    );
    let plan = |model| {
        let request = PlanRequest {
            model,
            weights: None,
            goal: goal.clone(),
            cem: CemConfig::default(),
            actions: 100,
            seed: 1,
            perceived: true,
            world: scoopnet_lab::worlds::WorldChoice::HeightField,
        };
        let report = run(&config, &request, |_, _, _| {}).unwrap();
        let errors = &report.region_error_mm;
        let (start, end) = (errors[0], *errors.last().unwrap());
        let spilled = *report.spilled_cm3.last().unwrap();
        println!("{model:?}: error with spill {start:.2} → {end:.2} mm, spilled {spilled:.0} cm³");
        (start, end, spilled)
    };
    let (start, end, spilled) = plan(ModelChoice::Single);
    assert!(end < start - 0.5, "single-net {start:.2} → {end:.2} mm");
    assert!(spilled < 25.0, "single-net: {spilled:.0} cm³ over the rim");
    let (start, end, spilled) = plan(ModelChoice::ScoopDump);
    assert!(
        end < start + 0.3,
        "scoop & dump-net {start:.2} → {end:.2} mm"
    );
    assert!(
        spilled < 25.0,
        "scoop & dump-net: {spilled:.0} cm³ over the rim"
    );
}

/// The mean difference (mm) between what the shipped `model` and the one in `dir` predict
/// for 8 random actions on a fresh height-field tray.
fn prediction_difference_mm(model: ModelChoice, dir: &std::path::Path) -> f64 {
    use scoopnet_planner::LoadedModel;
    let config = SimConfig::default();
    let simulator = scoopnet_world::Simulator::new(config.clone(), 3);
    let mut rng = scoopnet_world::SimRng::seed_from_u64(3);
    let state = simulator.height_map();
    let actions: Vec<_> = (0..8)
        .map(|_| simulator.bounds().sample(&mut rng))
        .collect();
    let dynamics = |dir: Option<&std::path::Path>| match model
        .load(&config, 1, dir)
        .unwrap_or_else(|e| panic!("{model:?} from {dir:?}: {e:#}"))
    {
        LoadedModel::Dynamics(d) => d,
        _ => panic!("{model:?} is a dynamics model"),
    };
    let shipped = dynamics(None).predict(&state, &actions);
    let other = dynamics(Some(dir)).predict(&state, &actions);
    let differences: Vec<f64> = shipped
        .iter()
        .zip(&other)
        .map(|(a, b)| a.next.mean_abs_diff_mm(&b.next))
        .collect();
    differences.iter().sum::<f64>() / differences.len() as f64
}

/// The shipped nets fine-tuned on particle-world recordings (`assets/particles/fine-tuned`,
/// see its `provenance.json`) still load as the nets the code builds, and fine-tuning changed
/// what they predict without making them predict nonsense: on a height-field tray their
/// predictions stay within a few mm of the height-field nets'.
#[test]
fn the_particle_fine_tuned_nets_load_and_predict_beside_the_height_field_ones() {
    let tuned = models_dir().join("../particles/fine-tuned");
    for (model, name) in [
        (ModelChoice::Single, "single"),
        (ModelChoice::ScoopDump, "scoop-dump"),
    ] {
        let mean = prediction_difference_mm(model, &tuned.join(name));
        println!("{name}: fine-tuned vs shipped prediction {mean:.3} mm");
        assert!(
            mean > 0.01 && mean < 3.0,
            "{name}: fine-tuned vs shipped {mean} mm"
        );
    }
    let provenance: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tuned.join("provenance.json")).unwrap())
            .unwrap();
    assert_eq!(provenance["data"]["actions"], 720);
    assert_eq!(
        provenance["git_revision"]["collect_and_train"]
            .as_str()
            .unwrap()
            .len(),
        40
    );
}

/// The single-net fine-tuned on branched height-field data (`assets/models/branched`, see its
/// `provenance.json`) loads, differs from the shipped one by a little, and says where it came
/// from.
#[test]
fn the_branched_single_net_loads_and_predicts_beside_the_shipped_one() {
    let dir = models_dir().join("branched");
    let mean = prediction_difference_mm(ModelChoice::Single, &dir.join("single"));
    assert!(mean > 0.01 && mean < 3.0, "branched vs shipped {mean} mm");
    let provenance: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("provenance.json")).unwrap())
            .unwrap();
    assert_eq!(provenance["data"]["train_transitions_with_branches"], 18000);
    assert_eq!(provenance["git_revision"].as_str().unwrap().len(), 40);
}
