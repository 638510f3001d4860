//! The HTML document, the app shell (header, navigation, connection indicator) and the routes.

use leptos::prelude::*;
use leptos_meta::{MetaTags, Stylesheet, Title, provide_meta_context};
use leptos_router::{
    ParamSegment, StaticSegment,
    components::{A, Route, Router, Routes},
};

use crate::live::{self, LiveLink};
use crate::pages::{
    CellPage, CellsPage, GoalsPage, LoginPage, NotFound, RecordingsPage, ReplayPage, RunsPage,
};

/// The whole HTML document the server streams for a page request.
pub fn shell(options: LeptosOptions) -> impl IntoView {
    view! {
        <!DOCTYPE html>
        <html lang="en">
            <head>
                <meta charset="utf-8" />
                <meta name="viewport" content="width=device-width, initial-scale=1" />
                <HydrationScripts options />
                <MetaTags />
            </head>
            <body>
                <App />
            </body>
        </html>
    }
}

/// The tab's icon: a pile of beans on a tray, inline (no extra request).
const FAVICON: &str = "data:image/svg+xml,%3Csvg xmlns='http://www.w3.org/2000/svg' viewBox='0 0 32 32'%3E%3Crect x='2' y='24' width='28' height='5' rx='1' fill='%23556070'/%3E%3Cpath d='M5 24 Q16 4 27 24 Z' fill='%23a4643a'/%3E%3C/svg%3E";

/// The application: shell plus the routed page.
#[component]
pub fn App() -> impl IntoView {
    provide_meta_context();
    let link = LiveLink::new();
    provide_context(link);
    live::start(link);

    let (dark, set_dark) = signal(false);

    view! {
        <Stylesheet id="scoopnet" href="/pkg/scoopnet.css" />
        <Title text="scoopnet" />
        <leptos_meta::Link rel="icon" type_="image/svg+xml" href=FAVICON />
        <Router>
            <div class="shell" data-theme=move || if dark.get() { "dark" } else { "light" }>
                <header class="app-header">
                    <a class="brand" href="/">
                        "scoopnet"
                    </a>
                    <nav aria-label="Main">
                        <A href="/cells">"Cells"</A>
                        <A href="/goals">"Goals"</A>
                        <A href="/runs">"Runs"</A>
                        <A href="/recordings">"Recordings"</A>
                    </nav>
                    <div class="header-tools">
                        <UserMenu link />
                        <ConnectionIndicator link />
                        <button
                            id="theme-toggle"
                            type="button"
                            aria-pressed=move || dark.get().to_string()
                            on:click=move |_| set_dark.update(|d| *d = !*d)
                        >
                            {move || if dark.get() { "Light theme" } else { "Dark theme" }}
                        </button>
                    </div>
                </header>
                <Show when=move || link.restarted.get()>
                    <p class="warning restart-notice" role="alert" id="server-restarted">
                        "The server restarted while this page was open: the cells kept their goals; a run that was running has ended (see Runs). "
                        <button type="button" on:click=move |_| link.restarted.set(false)>"Dismiss"</button>
                    </p>
                </Show>
                <main>
                    <Routes fallback=NotFound>
                        <Route path=StaticSegment("") view=CellsPage />
                        <Route path=StaticSegment("cells") view=CellsPage />
                        <Route path=(StaticSegment("cells"), ParamSegment("cell")) view=CellPage />
                        <Route path=StaticSegment("login") view=LoginPage />
                        <Route path=(StaticSegment("recordings"), ParamSegment("name")) view=ReplayPage />
                        <Route path=StaticSegment("goals") view=GoalsPage />
                        <Route path=StaticSegment("runs") view=RunsPage />
                        <Route path=StaticSegment("recordings") view=RecordingsPage />
                    </Routes>
                </main>
            </div>
        </Router>
    }
}

/// Who is logged in, as what, and the way out.
#[component]
fn UserMenu(link: LiveLink) -> impl IntoView {
    let logout = move |_| {
        leptos::task::spawn_local(async move {
            let _ = crate::api::call_unit("POST", "/api/logout", &serde_json::json!({})).await;
            let _ = web_sys::window().map(|w| w.location().set_href("/login"));
        });
    };
    view! {
        <span class="user" id="user-menu">
            {move || match link.me.get() {
                Some(me) => view! {
                    <span class="user-name">{me.user}</span>
                    <span class="role" data-role=format!("{:?}", me.role).to_lowercase()>{format!("{:?}", me.role).to_lowercase()}</span>
                    <button id="logout" type="button" on:click=logout>"Log out"</button>
                }
                .into_any(),
                None => view! { <a href="/login">"Log in"</a> }.into_any(),
            }}
        </span>
    }
}

/// "connected / reconnecting" badge, plus the server's uptime from the last heartbeat.
#[component]
fn ConnectionIndicator(link: LiveLink) -> impl IntoView {
    let state = move || link.state.get().label();
    // While disconnected the last uptime would be a frozen lie: none is shown.
    let uptime = move || {
        if link.state.get() != crate::wire::ConnectionState::Connected {
            return String::new();
        }
        link.heartbeat
            .get()
            .map(|beat| format!("up {:.0} s", beat.uptime_s))
            .unwrap_or_default()
    };
    view! {
        <span class="conn" role="status" aria-live="polite" data-state=state>
            <span class="conn-dot" aria-hidden="true"></span>
            <span class="conn-label">{state}</span>
            <span class="conn-uptime">{uptime}</span>
        </span>
    }
}
