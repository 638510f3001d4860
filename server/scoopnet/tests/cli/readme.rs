//! The READMEs show commands a reader will type: every `scoopnet` subcommand and flag they name
//! must exist, as `scoopnet … --help` lists it.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// `scoopnet <path> --help`, or `None` when that is not a command.
fn help(cache: &mut HashMap<Vec<String>, Option<String>>, path: &[String]) -> Option<String> {
    cache
        .entry(path.to_vec())
        .or_insert_with(|| {
            let output = Command::new(env!("CARGO_BIN_EXE_scoopnet"))
                .args(path)
                .arg("--help")
                .output()
                .expect("runs scoopnet");
            output
                .status
                .success()
                .then(|| String::from_utf8_lossy(&output.stdout).into_owned())
        })
        .clone()
}

/// The subcommands a help text lists under "Commands:".
fn subcommands(help: &str) -> Vec<String> {
    help.lines()
        .skip_while(|l| !l.starts_with("Commands:"))
        .skip(1)
        .take_while(|l| l.starts_with("  "))
        .filter_map(|l| l.split_whitespace().next().map(str::to_owned))
        .collect()
}

/// Whether `help` lists `flag` (followed by a space, `=`, `,`, `<` or the line's end).
fn lists(help: &str, flag: &str) -> bool {
    help.match_indices(flag).any(|(at, _)| {
        let next = help[at + flag.len()..].chars().next();
        next.is_none_or(|c| !(c.is_ascii_alphanumeric() || c == '-' || c == '_'))
    })
}

/// The command lines of a Markdown text: each line of a fenced block (continuations joined)
/// and each inline code span.
fn command_lines(md: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut fenced = false;
    let mut pending = String::new();
    let mut prose = String::new();
    for line in md.lines() {
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
            continue;
        }
        if fenced {
            pending.push_str(line.trim_end_matches('\\'));
            pending.push(' ');
            if !line.ends_with('\\') {
                out.push(std::mem::take(&mut pending));
            }
        } else {
            prose.push_str(line);
            prose.push(' ');
        }
    }
    // Inline spans may wrap across lines of prose.
    out.extend(prose.split('`').skip(1).step_by(2).map(str::to_owned));
    out
}

#[test]
fn every_scoopnet_command_and_flag_the_readmes_show_exists() {
    let mut files = vec![repo().join("README.md")];
    for entry in std::fs::read_dir(repo().join("server")).unwrap() {
        let readme = entry.unwrap().path().join("README.md");
        if readme.exists() {
            files.push(readme);
        }
    }
    let mut cache = HashMap::new();
    let mut checked = 0;
    let mut missing = Vec::new();
    for file in &files {
        let md = std::fs::read_to_string(file).unwrap();
        for line in command_lines(&md) {
            let mut rest = line.as_str();
            while let Some(at) = rest.find("scoopnet ") {
                let before = rest[..at].chars().last();
                let tail = &rest[at + "scoopnet ".len()..];
                rest = tail;
                if before.is_some_and(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') {
                    continue;
                }
                let words: Vec<&str> = tail
                    .split_whitespace()
                    .take_while(|w| !matches!(*w, "#" | "|" | "&&" | ";" | "&" | ">"))
                    .collect();
                let mut path: Vec<String> = Vec::new();
                let mut text = help(&mut cache, &path).expect("scoopnet --help");
                for word in &words {
                    let word = word.trim_matches(|c| c == '`' || c == ',' || c == '.');
                    if subcommands(&text).iter().any(|s| s == word) {
                        path.push(word.to_owned());
                        text = help(&mut cache, &path).expect("a listed subcommand has help");
                        continue;
                    }
                    let flag = word.trim_start_matches('[');
                    if !flag.starts_with("--") || flag == "--help" {
                        continue;
                    }
                    let flag: String = flag
                        .chars()
                        .take_while(|c| c.is_ascii_alphanumeric() || *c == '-')
                        .collect();
                    checked += 1;
                    if !lists(&text, &flag) {
                        missing.push(format!(
                            "{}: `scoopnet {}` has no {flag}",
                            file.strip_prefix(repo()).unwrap_or(file).display(),
                            path.join(" ")
                        ));
                    }
                }
            }
        }
    }
    missing.sort();
    missing.dedup();
    assert!(missing.is_empty(), "{}", missing.join("\n"));
    assert!(
        checked > 50,
        "only {checked} flags found: is the parser reading the READMEs?"
    );
}
