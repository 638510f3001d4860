//! The browser entry point: hydrates the server-rendered page.
//!
//! Built by `make site` with `cargo build -p frontend --target wasm32-unknown-unknown` and then
//! `wasm-bindgen --target web`; the server's `<HydrationScripts>` loads the result from `/pkg`.
#![cfg(target_arch = "wasm32")]
// The app's view types nest deeply.
#![recursion_limit = "256"]

use wasm_bindgen::prelude::wasm_bindgen;

/// Called by the module script that `HydrationScripts` writes into every page.
#[wasm_bindgen]
pub fn hydrate() {
    console_error_panic_hook::set_once();
    leptos::mount::hydrate_body(app::App);
}
