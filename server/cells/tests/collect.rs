//! Collection on parallel simulated cells: the files it writes, and resuming after an
//! interruption without duplicating or losing episodes.

use std::path::PathBuf;

use scoopnet_cells::collect::episode_path;
use scoopnet_cells::{CollectGoals, CollectSpec, SessionOptions, collect};
use scoopnet_models::Heuristic;
use scoopnet_planner::CemConfig;
use scoopnet_recording::{Dataset, inspect};
use scoopnet_world::{CellId, SimConfig};

fn spec(out: PathBuf) -> CollectSpec {
    CollectSpec {
        cells: 2,
        groups_per_cell: 1,
        actions_per_episode: 2,
        seed: 11,
        out_dir: out,
        cem: CemConfig {
            candidates: 16,
            elites: 4,
            iterations: 1,
            ..CemConfig::default()
        },
        explore: 0.5,
        session: SessionOptions {
            live_frames_per_action: 0,
            ..SessionOptions::default()
        },
        recorder: Default::default(),
        goals: CollectGoals::PaperPiles,
    }
}

#[test]
fn collection_writes_one_file_per_episode_and_resumes_exactly() {
    let out = std::env::temp_dir().join(format!("scoopnet-collect-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let config = SimConfig::default();
    let heuristic = Heuristic::new(&config);
    let spec = spec(out.clone());

    let first = collect(&config, &spec, &[&heuristic], &|_| {}).unwrap();
    assert_eq!((first.episodes_recorded, first.episodes_kept), (4, 0));
    assert_eq!(first.actions, 8);
    for cell in 1..=2 {
        for episode in 0..2 {
            let path = episode_path(&out, CellId(cell), episode);
            let summary = inspect(&path).unwrap();
            assert!(summary.complete, "{}", path.display());
            assert_eq!(summary.episodes.len(), 1);
            assert_eq!(summary.episodes[0].actions, 2);
        }
    }
    let dataset = Dataset::load(&first.files).unwrap();
    assert_eq!((dataset.episodes.len(), dataset.len()), (4, 8));
    // The two episodes of a group have their goals on opposite halves.
    let goals: Vec<_> = dataset.episodes[..2]
        .iter()
        .map(|e| e.transitions[0].goal.clone().unwrap())
        .collect();
    let left = |g: &scoopnet_world::HeightMap| (0..32).map(|i| g.get(i, 24)).sum::<f32>();
    assert!((left(&goals[0]) > 0.0) != (left(&goals[1]) > 0.0));

    // An interruption: cell 2's second episode never finished, and a partial file is left.
    let lost = episode_path(&out, CellId(2), 1);
    let before = std::fs::read(&lost).unwrap();
    std::fs::remove_file(&lost).unwrap();
    let mut partial = lost.as_os_str().to_owned();
    partial.push(".partial");
    std::fs::write(&partial, b"half a recording").unwrap();

    let second = collect(&config, &spec, &[&heuristic], &|_| {}).unwrap();
    assert_eq!((second.episodes_recorded, second.episodes_kept), (2, 2));
    assert_eq!(second.files, first.files);
    assert!(!PathBuf::from(&partial).exists());
    // The group was redone from its seed: the same bytes as the first time.
    assert_eq!(std::fs::read(&lost).unwrap(), before);
}

#[test]
fn operator_goals_are_judged_on_their_regions_and_every_planned_action_names_its_sampler() {
    let out = std::env::temp_dir().join(format!("scoopnet-collect-op-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let config = SimConfig::default();
    let heuristic = Heuristic::new(&config);
    let spec = CollectSpec {
        groups_per_cell: 2,
        actions_per_episode: 3,
        explore: 0.3,
        goals: CollectGoals::Operator(Default::default()),
        ..spec(out.clone())
    };
    let report = collect(&config, &spec, &[&heuristic], &|_| {}).unwrap();
    assert_eq!(report.actions, 2 * 2 * 2 * 3);
    assert_eq!(report.proposers.values().sum::<u64>(), report.actions);
    assert!(
        report.proposers.contains_key("random"),
        "{:?}",
        report.proposers
    );
    assert!(
        report.proposers.keys().any(|k| k != "random"),
        "{:?}",
        report.proposers
    );
    // Each episode has a goal of its own that holds the tray's media.
    let dataset = Dataset::load(&report.files).unwrap();
    let goals: Vec<_> = dataset
        .episodes
        .iter()
        .map(|e| e.transitions[0].goal.clone().unwrap())
        .collect();
    assert_eq!(goals.len(), 8);
    for g in &goals {
        let media = config.media.initial_volume_cm3();
        assert!(
            (g.volume_cm3() - media).abs() < 0.02 * media,
            "{}",
            g.volume_cm3()
        );
    }
    assert!(goals.windows(2).any(|w| w[0] != w[1]));
    // The recorded actions carry their proposer.
    let mut proposers = std::collections::BTreeMap::<String, u64>::new();
    for file in &report.files {
        for message in scoopnet_recording::RecordingReader::open(file).unwrap() {
            let message = message.unwrap();
            if let (_, scoopnet_recording::CellMessage::Action(action)) =
                message.decode(file).unwrap()
            {
                *proposers
                    .entry(action.proposer.unwrap_or_else(|| "random".into()))
                    .or_default() += 1;
            }
        }
    }
    assert_eq!(proposers, report.proposers);
    let _ = std::fs::remove_dir_all(&out);
}
