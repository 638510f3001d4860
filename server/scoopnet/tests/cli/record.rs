//! `scoopnet record` end to end through the binary: a recorder killed with SIGKILL leaves a
//! file readable up to its last closed chunk, and `record recover` completes it.

use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

use scoopnet_recording::{Ending, RecordingReader, inspect};

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("scoopnet-record-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn count_messages(path: &std::path::Path) -> (usize, Option<Ending>) {
    let mut reader = RecordingReader::open(path).unwrap();
    let n = (&mut reader)
        .inspect(|m| assert!(m.is_ok(), "no damage before the open chunk: {m:?}"))
        .count();
    (n, reader.ending().cloned())
}

#[test]
fn a_killed_recorder_leaves_a_recoverable_file() {
    let out = temp("killed.mcap");
    let mut child = Command::new(env!("CARGO_BIN_EXE_scoopnet"))
        .args([
            "record",
            "sim",
            "--realtime",
            "--actions",
            "10000",
            "--seed",
            "4",
            "--out",
        ])
        .arg(&out)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Wait until a few actions' chunks are on disk (bounded), then kill -9.
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        std::thread::sleep(Duration::from_millis(250));
        if out.exists() && std::fs::metadata(&out).unwrap().len() > 3_000_000 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the recorder wrote too little in 60 s"
        );
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();

    let (messages, ending) = count_messages(&out);
    assert!(
        matches!(ending, Some(Ending::Unfinished { .. })),
        "{ending:?}"
    );
    assert!(messages > 20, "{messages} messages survived");
    let summary = inspect(&out).unwrap();
    assert!(!summary.complete);
    assert!(summary.topics.iter().any(|t| t.topic == "/cell1/action"));

    let recovered = temp("recovered.mcap");
    let status = Command::new(env!("CARGO_BIN_EXE_scoopnet"))
        .args(["record", "recover"])
        .arg(&out)
        .arg(&recovered)
        .stdout(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());
    let summary = inspect(&recovered).unwrap();
    assert!(summary.complete);
    assert_eq!(summary.messages as usize, messages);
}

#[test]
fn export_writes_one_png_per_state_and_a_csv_row_per_action() {
    let fixture =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/cell1-sim-seed7.mcap");
    let dir = temp("export");
    let status = Command::new(env!("CARGO_BIN_EXE_scoopnet"))
        .args(["record", "export"])
        .arg(&fixture)
        .arg("--out")
        .arg(&dir)
        .stdout(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());
    let pngs = std::fs::read_dir(&dir)
        .unwrap()
        .filter(|e| {
            let name = e.as_ref().unwrap().file_name();
            name.to_string_lossy().starts_with("heightmap-")
        })
        .count();
    assert_eq!(pngs, 6);
    assert!(dir.join("heightmap-0005.png").exists());
    let csv = std::fs::read_to_string(dir.join("actions.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 4);
    assert!(csv.starts_with("log_time_ns,cell,episode,index,model,start_x_cm"));
}

#[test]
fn a_damaged_file_is_an_error_naming_it() {
    let bad = temp("not-a-recording.mcap");
    std::fs::write(&bad, b"hello").unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_scoopnet"))
        .args(["record", "inspect"])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("not-a-recording.mcap") && stderr.contains("not an MCAP file"),
        "{stderr}"
    );
}
