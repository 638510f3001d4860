//! One module per page; [`widgets`] holds what several share.

mod cell;
mod cells;
mod compare;
mod goals;
mod login;
mod recordings;
mod runs;
pub(crate) mod widgets;

use leptos::prelude::*;

pub use cell::CellPage;
pub use cells::CellsPage;
pub use compare::{ComparePage, ComparisonPage};
pub use goals::GoalsPage;
pub use login::LoginPage;
pub use recordings::{RecordingsPage, ReplayPage, ReplayViewer};
pub use runs::RunsPage;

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
