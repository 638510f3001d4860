//! Headless tests of the whole server: one binary, one module per area.

mod abuse;
mod foxglove;
mod goals;
mod replay;
mod retention;
mod runs;
mod server;
mod shell;
mod tls;
mod websocket;
