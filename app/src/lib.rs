//! scoopnet's web app: the Leptos components and the wire types shared by browser and server.
//!
//! The server renders [`shell`] for every page request (feature `ssr`); the `frontend` crate
//! hydrates [`App`] in the browser (feature `hydrate`). [`wire`] is plain serde and compiles
//! anywhere.
//!
//! ```
//! use app::wire::{reconnect_backoff_ms, ConnectionState};
//! assert_eq!(ConnectionState::Reconnecting.label(), "reconnecting");
//! assert_eq!(reconnect_backoff_ms(0), 250);
//! ```

mod api;
pub mod colormap;
pub mod contour;
mod draw;
pub mod goal_edit;
mod live;
mod pages;
mod shell;
pub mod wire;

pub use live::LiveLink;
pub use shell::{App, RequestCookies, shell};
