//! scoopnet's server side: configuration and the axum router that serves the Leptos app.
//!
//! The binary (`src/main.rs`) parses the command line and calls into this library, so that
//! headless tests can build the same [`web::router`] and serve it on port 0.
//!
//! ```no_run
//! # async fn demo() -> anyhow::Result<()> {
//! let config = scoopnet::config::ServeConfig::default();
//! let state = scoopnet::web::WebState::new(&config);
//! let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
//! axum::serve(listener, scoopnet::web::router(state)).await?;
//! # Ok(()) }
//! ```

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
