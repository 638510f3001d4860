//! One component per top-level page. Later issues fill each page with its live content.

use leptos::prelude::*;

use crate::live::LiveLink;

/// Live overview of the seven cells.
#[component]
pub fn CellsPage() -> impl IntoView {
    let link = expect_context::<LiveLink>();
    let last_beat = move || {
        link.heartbeat
            .get()
            .map(|beat| format!("heartbeat #{} from server {:016x}", beat.seq, beat.boot_id))
            .unwrap_or_else(|| "no heartbeat yet".to_owned())
    };
    view! {
        <section class="page" aria-labelledby="page-title">
            <h1 id="page-title">"Cells"</h1>
            <p class="lede">"Live height-maps, goals and errors of the seven cells."</p>
            <p class="muted" id="last-heartbeat">{last_beat}</p>
        </section>
    }
}

/// The goal designer.
#[component]
pub fn GoalsPage() -> impl IntoView {
    view! {
        <section class="page" aria-labelledby="page-title">
            <h1 id="page-title">"Goals"</h1>
            <p class="lede">"Goal height-maps: piles, glyphs and free brush strokes."</p>
        </section>
    }
}

/// Autonomous runs: proposals, approvals and history.
#[component]
pub fn RunsPage() -> impl IntoView {
    view! {
        <section class="page" aria-labelledby="page-title">
            <h1 id="page-title">"Runs"</h1>
            <p class="lede">"Autonomous runs awaiting approval, running, and finished."</p>
        </section>
    }
}

/// MCAP recordings of the cells' sensor streams.
#[component]
pub fn RecordingsPage() -> impl IntoView {
    view! {
        <section class="page" aria-labelledby="page-title">
            <h1 id="page-title">"Recordings"</h1>
            <p class="lede">"Every cell's sensor stream, recorded to MCAP."</p>
        </section>
    }
}

/// Any path the router does not know.
#[component]
pub fn NotFound() -> impl IntoView {
    view! {
        <section class="page" aria-labelledby="page-title">
            <h1 id="page-title">"Not found"</h1>
            <p class="lede">
                "No page here. " <a href="/cells">"Back to the cells"</a>
            </p>
        </section>
    }
}
