//! scoopnet's server side: configuration, the web layer over the cell runtime, and every
//! command-line tool's work.
//!
//! The binary (`src/main.rs`) parses the command line and calls into this library, so that
//! headless tests start the same server ([`web::start`], [`web::serve`]) on port 0.
//!
//! ```no_run
//! # async fn demo() -> anyhow::Result<()> {
//! use scoopnet_world::SimConfig;
//! let config = scoopnet::config::ServeConfig::default();
//! let hosted = scoopnet::plan::HostedModels::load(&SimConfig::default(), None, 1);
//! let (models, missing) = hosted.into_model_set(7);
//! let state = scoopnet::web::start(&config, SimConfig::default(), models, missing)?;
//! let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
//! scoopnet::web::serve(listener, state, std::future::pending()).await?;
//! # Ok(()) }
//! ```

#![recursion_limit = "256"]

pub mod bench;
pub mod client;
pub mod config;
pub mod experiment;
pub mod goals;
pub mod images;
pub mod load;
pub mod plan;
pub mod record;
pub mod sim_report;
pub mod tradeoff;
pub mod train;
pub mod users;
pub mod web;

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
