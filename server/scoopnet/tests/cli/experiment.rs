//! `scoopnet experiment --profile quick`: the whole loop through the binary, and the weights
//! it ships loading back into `plan` and `eval`.

use std::path::Path;
use std::process::Command;

fn scoopnet(args: &[&str]) -> std::process::Output {
    let output = Command::new(env!("CARGO_BIN_EXE_scoopnet"))
        .args(args)
        .output()
        .expect("runs scoopnet");
    assert!(
        output.status.success(),
        "scoopnet {args:?} failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn the_quick_profile_collects_trains_evaluates_and_ships_weights_that_load() {
    let dir = std::env::temp_dir().join(format!("scoopnet-experiment-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (out, ship) = (dir.join("run"), dir.join("ship"));
    let output = scoopnet(&[
        "experiment",
        "--profile",
        "quick",
        "--out",
        out.to_str().unwrap(),
        "--ship",
        ship.to_str().unwrap(),
        "--ship-anyway",
    ]);
    let report = String::from_utf8(output.stdout).unwrap();
    let eval = out.join("eval");

    // Both phases recorded: 7 cells × 2 episodes each.
    for phase in ["phase1", "phase2"] {
        for cell in 1..=7 {
            for episode in 0..2 {
                let file = out.join(format!("data/{phase}/cell{cell}/episode-{episode:04}.mcap"));
                assert!(file.exists(), "{}", file.display());
            }
        }
    }
    // The figures and tables of the paper's Figure 5.
    for file in [
        "fig5a-multistep.svg",
        "fig5-pile.svg",
        "fig5-g.svg",
        "goal-pile.png",
        "goal-g.png",
        "strip-pile.png",
        "strip-g.png",
        "multistep.csv",
        "tasks.csv",
    ] {
        assert!(eval.join(file).exists(), "{file}");
    }
    // The strip: the goal, then each of the six models' final state, side by side.
    // (The PNG's IHDR: width and height, big-endian, at bytes 16 and 20.)
    let strip = std::fs::read(eval.join("strip-pile.png")).unwrap();
    let size = |at: usize| u32::from_be_bytes(strip[at..at + 4].try_into().unwrap());
    let (w, h) = (size(16), size(20));
    assert_eq!(w, 7 * (64 * 4 + 12) + 90, "{w} × {h}");
    let report_md = std::fs::read_to_string(eval.join("report.md")).unwrap();
    assert!(report_md.contains("(strip-pile.png)"), "{report_md}");
    let results = json(&eval.join("eval.json"));
    let summaries = results["summaries"].as_array().unwrap();
    let models = |task: &str| -> Vec<String> {
        summaries
            .iter()
            .filter(|s| s["task"] == task)
            .map(|s| s["model"].as_str().unwrap().to_string())
            .collect()
    };
    assert_eq!(
        models("pile"),
        [
            "heuristic",
            "single",
            "scoop-dump",
            "value",
            "oracle",
            "random"
        ]
    );
    assert_eq!(
        models("G"),
        ["heuristic", "single", "scoop-dump", "oracle", "random"],
        "the G task leaves out the value-net, as the paper does"
    );
    for s in summaries {
        let final_l1 = s["final_error_mm"].as_f64().unwrap();
        assert!(final_l1.is_finite() && final_l1 > 0.0, "{s}");
        assert!(s["final_emd_cm"].as_f64().unwrap() > 0.0, "{s}");
    }
    // The oracle plans on the simulator itself: it must end below where every run started.
    let oracle = summaries
        .iter()
        .find(|s| s["task"] == "pile" && s["model"] == "oracle")
        .unwrap();
    assert!(oracle["final_error_mm"].as_f64() < oracle["start_error_mm"].as_f64());
    let multistep = results["multistep"].as_array().unwrap();
    for model in ["no-change", "heuristic", "single", "scoop-dump", "oracle"] {
        assert!(
            multistep
                .iter()
                .any(|r| r["model"] == model && r["steps"] == 1),
            "{model} in the multi-step test"
        );
    }
    assert!(report.contains("## (b) The pile task") && report.contains("## (c) The G task"));
    assert!(report.contains("actions to heuristic's final"));

    // Shipped: the three nets and their provenance.
    let provenance = json(&ship.join("provenance.json"));
    assert_eq!(provenance["profile"], "quick");
    assert_eq!(provenance["data"]["phase1_actions"], 7 * 2 * 8);
    assert!(provenance["total_seconds"].as_f64().unwrap() > 0.0);
    assert!(
        provenance["command"]
            .as_str()
            .unwrap()
            .contains("--profile quick")
    );
    for net in ["single", "scoop-dump", "value"] {
        assert!(ship.join(net).join("weights.bpk").exists(), "{net}");
    }
    // Every training kept its best validation weights, and the quick profile's second seed
    // retrained the dynamics nets: both seeds are scored and summarised.
    for trained in provenance["training"].as_array().unwrap() {
        assert!(trained["best_step"].as_u64().is_some(), "{trained}");
    }
    let seeds = &provenance["train_seeds"];
    assert_eq!(seeds["runs"].as_array().unwrap().len(), 2, "{seeds}");
    for run in seeds["runs"].as_array().unwrap() {
        let models: Vec<&str> = run["rows"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r["model"].as_str().unwrap())
            .collect();
        assert!(
            models.contains(&"single") && models.contains(&"scoop-dump"),
            "{run}"
        );
    }
    assert!(
        out.join("nets/seed-2/scoop-dump/final/weights.bpk")
            .exists()
    );
    let seeds_csv = std::fs::read_to_string(eval.join("seeds.csv")).unwrap();
    assert!(
        seeds_csv.lines().any(|l| l.starts_with("2,scoop-dump,1,")),
        "{seeds_csv}"
    );
    let report_md = std::fs::read_to_string(eval.join("report.md")).unwrap();
    assert!(report_md.contains("## Training seeds"), "{report_md}");
    assert!(
        report_md.contains("beats the heuristic at every seed"),
        "{report_md}"
    );
    assert!(report_md.contains("## Training curves"), "{report_md}");
    assert!(eval.join("training-planning.svg").exists());
    // Each seed's nets planned the tasks against the heuristic's runs.
    for run in seeds["runs"].as_array().unwrap() {
        let planned: Vec<&str> = run["tasks"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["model"].as_str().unwrap())
            .collect();
        for net in ["scoop-dump", "single", "value"] {
            assert!(planned.contains(&net), "{net} in {run}");
        }
    }
    // The evaluation ships beside the weights, and provenance says whether each net won at
    // every seed. Without --ship-anyway, a recipe that did not win does not ship: the same
    // command resumes (every stage is done) and decides.
    assert!(ship.join("eval/report.md").exists());
    let wins = provenance["wins_at_every_seed"]["scoop-dump"]
        .as_bool()
        .unwrap();
    let strict = dir.join("ship-strict");
    scoopnet(&[
        "experiment",
        "--profile",
        "quick",
        "--out",
        out.to_str().unwrap(),
        "--ship",
        strict.to_str().unwrap(),
    ]);
    assert_eq!(strict.join("provenance.json").exists(), wins);
    // ...which plan loads (SCOOPNET_MODELS points the default at them) and eval takes.
    let planned = Command::new(env!("CARGO_BIN_EXE_scoopnet"))
        .env("SCOOPNET_MODELS", &ship)
        .args([
            "plan",
            "--model",
            "value",
            "--actions",
            "2",
            "--candidates",
            "16",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(
        planned.status.success(),
        "{}",
        String::from_utf8_lossy(&planned.stderr)
    );
    let planned: serde_json::Value = serde_json::from_slice(&planned.stdout).unwrap();
    assert_eq!(planned["region_error_mm"].as_array().unwrap().len(), 3);
    assert_eq!(planned["tray_errors_mm"].as_array().unwrap().len(), 3);
    assert_eq!(planned["region_description"], "the right half");
    assert!(
        planned["region"]["runs"]
            .as_array()
            .is_some_and(|r| r.len() == 48)
    );
    assert!(planned["holdable_goal"]["heights_mm"].is_array());
    let custom = dir.join("custom");
    scoopnet(&[
        "eval",
        "--profile",
        "quick",
        "--weights",
        ship.to_str().unwrap(),
        "--pile",
        "48,24,4,600",
        "--models",
        "heuristic,scoop-dump",
        "--out",
        custom.to_str().unwrap(),
    ]);
    // The task of each summary in an evaluation's eval.json.
    let task_names = |eval: &Path| -> Vec<String> {
        json(&eval.join("eval.json"))["summaries"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["task"].as_str().unwrap().to_owned())
            .collect()
    };
    assert_eq!(task_names(&custom), ["pile", "pile"]);
    // `--task` picks one of the paper's tasks; with a goal of its own it is refused.
    let only_g = dir.join("only-g");
    scoopnet(&[
        "eval",
        "--profile",
        "quick",
        "--task",
        "g",
        "--models",
        "heuristic",
        "--runs",
        "1",
        "--actions",
        "2",
        "--out",
        only_g.to_str().unwrap(),
    ]);
    assert_eq!(task_names(&only_g), ["G"]);
    let refused = Command::new(env!("CARGO_BIN_EXE_scoopnet"))
        .args(["eval", "--task", "pile", "--pile", "48,24,4,600", "--out"])
        .arg(dir.join("refused"))
        .output()
        .unwrap();
    assert!(!refused.status.success());
    assert!(
        String::from_utf8_lossy(&refused.stderr).contains("--task picks among the paper's tasks"),
        "{}",
        String::from_utf8_lossy(&refused.stderr)
    );

    // Rerunning the command resumes: nothing is collected, trained or evaluated again (the
    // evaluation and the seed study are kept byte for byte), and the log adds the rerun's
    // time to the stage times instead of replacing them.
    let stage_seconds = |log: &serde_json::Value| -> Vec<(String, f64)> {
        serde_json::from_value(log["stage_seconds"].clone()).unwrap()
    };
    let before = stage_seconds(&json(&out.join("experiment.json")));
    let (eval_before, seeds_before) = (
        std::fs::read(eval.join("eval.json")).unwrap(),
        std::fs::read(eval.join("seeds.json")).unwrap(),
    );
    scoopnet(&[
        "experiment",
        "--profile",
        "quick",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        std::fs::read(eval.join("eval.json")).unwrap() == eval_before,
        "the rerun evaluated again"
    );
    let seeds_after: serde_json::Value =
        serde_json::from_slice(&std::fs::read(eval.join("seeds.json")).unwrap()).unwrap();
    let seeds_before: serde_json::Value = serde_json::from_slice(&seeds_before).unwrap();
    assert_eq!(seeds_after["runs"], seeds_before["runs"]);
    let after = stage_seconds(&json(&out.join("experiment.json")));
    assert_eq!(after.len(), before.len());
    for ((stage, was), (same, now)) in before.iter().zip(&after) {
        assert_eq!(stage, same);
        assert!(
            now >= was,
            "{stage}: {now} s after resuming, {was} s before"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
