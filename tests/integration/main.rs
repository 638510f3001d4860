//! Headless tests of the whole server: one binary, one module per area.

mod replay;
mod server;
mod shell;
mod websocket;
