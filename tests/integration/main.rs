//! Headless tests of the whole server: one binary, one module per area.

mod shell;
mod websocket;
