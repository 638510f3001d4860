//! `scoopnet-lab`: the experiment side of scoopnet, with no web layer. Planning runs on a
//! simulated cell ([`plan`]), benchmarks ([`bench`], [`tradeoff`]), the simulator's report
//! ([`sim_report`]), recording simulated cells ([`record`]), training the nets on recordings
//! ([`train`]), and the paper's experiment pipeline with its evaluation, plots and report
//! ([`experiment`]). PNG renderings for people are in [`images`].
//!
//! ```no_run
//! use scoopnet_lab::plan::{PlanRequest, run};
//! use scoopnet_planner::{CemConfig, ModelChoice};
//! use scoopnet_world::SimConfig;
//!
//! let config = SimConfig::default();
//! let request = PlanRequest {
//!     model: ModelChoice::Heuristic,
//!     weights: None,
//!     goal: scoopnet_goals::pile_task(&config),
//!     cem: CemConfig::default(),
//!     actions: 10,
//!     seed: 1,
//!     perceived: true,
//!     world: scoopnet_lab::worlds::WorldChoice::HeightField,
//! };
//! let report = run(&config, &request, |_, _, _| {}).unwrap();
//! assert_eq!(report.region_error_mm.len(), 11);
//! ```

pub mod bench;
pub mod calibrate;
pub mod diagnose;
pub mod experiment;
pub mod images;
pub mod particle_report;
pub mod plan;
pub mod record;
pub mod sim_report;
pub mod tradeoff;
pub mod train;
pub mod worlds;

/// A progress bar for long CLI work; `{msg}` may be replaced as the work goes (e.g. with the
/// current loss).
pub fn progress_bar(
    len: u64,
    message: impl Into<std::borrow::Cow<'static, str>>,
) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len).with_style(
        indicatif::ProgressStyle::with_template(
            "{msg} [{bar:30}] {pos}/{len} ({per_sec}, ETA {eta})",
        )
        .expect("valid template"),
    );
    bar.set_message(message);
    bar
}
