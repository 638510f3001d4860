//! The cells dashboard: one tile per cell.

use leptos::prelude::*;

use crate::colormap::HEIGHT_SCALE_MM;
use crate::draw::{Legend, Sparkline};
use crate::live::LiveLink;
use crate::pages::widgets::{
    ERROR_WITH_SPILL, GridView, LiveMap, MapMode, StateBadge, goal_grid, mm,
};
use crate::wire::ConnectionState;

#[component]
pub fn CellsPage() -> impl IntoView {
    let link = expect_context::<LiveLink>();
    let last_beat = move || {
        link.heartbeat
            .get()
            .map(|beat| format!("heartbeat #{} from server {:016x}", beat.seq, beat.boot_id))
            .unwrap_or_else(|| "no heartbeat yet".to_owned())
    };
    Effect::new(move |_| link.depth_cell.set(None));
    view! {
        <leptos_meta::Title text="Cells · scoopnet" />
        <section class="page" aria-labelledby="page-title">
            <h1 id="page-title">"Cells"</h1>
            <div class="lede-row">
                <p class="lede">"Live height-maps, goals and errors of the seven cells, on one colour scale:"</p>
                <Legend max_mm=Signal::derive(|| HEIGHT_SCALE_MM) />
            </div>
            <div class="tiles">
                <For each=move || link.cells.get() key=|n| *n let:cell>
                    <CellTile cell />
                </For>
            </div>
            <p id="last-heartbeat" hidden=true>{last_beat}</p>
        </section>
    }
}

/// "live", "stale" (no frame for a second) or the link's own state.
fn stream_state(link: LiveLink, cell: u8) -> Signal<&'static str> {
    let now = RwSignal::new(0.0);
    Effect::new(move |_| {
        link.tick.track();
        now.set(crate::live::browser::now_ms());
    });
    Signal::derive(move || {
        if link.state.get() != ConnectionState::Connected {
            return link.state.get().label();
        }
        let age = link
            .frames
            .with_value(|f| f.borrow().age_ms(cell, now.get()));
        match age {
            Some(age) if age < 1000.0 => "live",
            Some(_) => "stale",
            None => "waiting",
        }
    })
}

#[component]
fn CellTile(cell: u8) -> AnyView {
    let link = expect_context::<LiveLink>();
    let info = Signal::derive(move || link.info(cell));
    let state = Signal::derive(move || info.get().map(|i| i.status));
    let errors = Signal::derive(move || {
        info.get()
            .and_then(|i| i.run)
            .map(|r| r.errors_mm)
            .unwrap_or_default()
    });
    let goal = goal_grid(link, cell);
    let stream = stream_state(link, cell);
    view! {
        <article class="tile panel" data-cell=cell data-stream=stream aria-labelledby=format!("tile-{cell}")>
            <header class="tile-head">
                <h2 id=format!("tile-{cell}")>
                    <a href=format!("/cells/{cell}")>{format!("Cell {cell}")}</a>
                </h2>
                <StateBadge state />
                <span class="stream" data-stream=stream>{stream}</span>
                {move || info.get().and_then(|i| i.recording_stopped).map(|reason| view! {
                    <span class="badge not-recording" title=reason>"not recording"</span>
                })}
            </header>
            <LiveMap cell mode=MapMode::Height no_legend=true />
            <div class="tile-foot">
                <div class="goal-thumb">
                    <span class="muted">"goal"</span>
                    <GridView grid=goal label=format!("cell {cell} goal") />
                </div>
                <div class="tile-error">
                    <span class="muted">"error"</span>
                    <strong class="error-mm" title=ERROR_WITH_SPILL data-testid="error-mm">{move || match info.get() {
                        Some(i) if i.goal_seq == 0 => "no goal set".to_owned(),
                        i => mm(i.and_then(|i| i.error_mm)),
                    }}</strong>
                    <Sparkline values=errors />
                </div>
            </div>
        </article>
    }
    .into_any()
}
