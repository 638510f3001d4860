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
pub mod config;
pub mod experiment;
pub mod goals;
pub mod images;
pub mod plan;
pub mod record;
pub mod sim_report;
pub mod tradeoff;
pub mod train;
pub mod users;
pub mod web;
