//! The HTML document, the app shell (header, navigation, connection indicator) and the routes.

use leptos::prelude::*;
use leptos_meta::{MetaTags, Stylesheet, Title, provide_meta_context};
use leptos_router::{
    ParamSegment, StaticSegment,
    components::{A, Route, Router, Routes},
};

use crate::live::{self, LiveLink};
use crate::pages::{
    CellPage, CellsPage, ComparePage, ComparisonPage, GoalsPage, LoginPage, NotFound,
    RecordingsPage, ReplayPage, RunsPage,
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

    let (dark, set_dark) = signal(saved_theme_is_dark());
    let toggle_theme = move |_| {
        set_dark.update(|d| *d = !*d);
        save_theme(dark.get_untracked());
    };

    // "true" once the browser has hydrated the page (effects run only there): before that a
    // click follows the server-rendered HTML alone. Browser tests wait for it.
    let hydrated = RwSignal::new(false);
    Effect::new(move |_| hydrated.set(true));

    view! {
        <Stylesheet id="scoopnet" href="/pkg/scoopnet.css" />
        <Title text="scoopnet" />
        <leptos_meta::Link rel="icon" type_="image/svg+xml" href=FAVICON />
        <Router>
            <div
                class="shell"
                data-theme=move || if dark.get() { "dark" } else { "light" }
                data-hydrated=move || hydrated.get().to_string()
            >
                <header class="app-header">
                    <a class="brand" href="/">
                        "scoopnet"
                    </a>
                    <nav aria-label="Main">
                        <A href="/cells">"Cells"</A>
                        <A href="/goals">"Goals"</A>
                        <A href="/runs">"Runs"</A>
                        <A href="/compare">"Compare"</A>
                        <A href="/recordings">"Recordings"</A>
                    </nav>
                    <div class="header-tools">
                        <UserMenu link />
                        <ConnectionIndicator link />
                        <button
                            id="theme-toggle"
                            type="button"
                            aria-pressed=move || dark.get().to_string()
                            on:click=toggle_theme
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
                        <Route path=StaticSegment("compare") view=ComparePage />
                        <Route path=(StaticSegment("compare"), ParamSegment("id")) view=ComparisonPage />
                        <Route path=StaticSegment("recordings") view=RecordingsPage />
                    </Routes>
                </main>
            </div>
        </Router>
    }
}

/// The cookie that keeps the operator's theme: read by the server as it renders a page and by
/// the browser as it hydrates it, so both agree and a dark page never flashes light.
pub const THEME_COOKIE: &str = "scoopnet_theme";

/// Whether a `Cookie` header (or `document.cookie`) chooses the dark theme.
pub fn cookie_chooses_dark(cookies: &str) -> bool {
    cookies
        .split(';')
        .filter_map(|pair| pair.trim().split_once('='))
        .any(|(name, value)| name == THEME_COOKIE && value == "dark")
}

/// The theme chosen last: on the server from the request's cookies (the web layer provides
/// them as [`RequestCookies`]), in the browser from `document.cookie`.
fn saved_theme_is_dark() -> bool {
    #[cfg(feature = "hydrate")]
    {
        use wasm_bindgen::JsCast;
        web_sys::window()
            .and_then(|w| w.document())
            .and_then(|d| d.dyn_into::<web_sys::HtmlDocument>().ok())
            .and_then(|d| d.cookie().ok())
            .is_some_and(|c| cookie_chooses_dark(&c))
    }
    #[cfg(not(feature = "hydrate"))]
    {
        use_context::<RequestCookies>().is_some_and(|c| cookie_chooses_dark(&c.0))
    }
}

/// The page request's `Cookie` header, as the server hands it to the app when it renders.
#[derive(Debug, Clone, Default)]
pub struct RequestCookies(pub String);

fn save_theme(dark: bool) {
    #[cfg(feature = "hydrate")]
    {
        use wasm_bindgen::JsCast;
        let value = if dark { "dark" } else { "light" };
        if let Some(document) = web_sys::window()
            .and_then(|w| w.document())
            .and_then(|d| d.dyn_into::<web_sys::HtmlDocument>().ok())
        {
            let cookie = format!("{THEME_COOKIE}={value}; path=/; max-age=31536000; SameSite=Lax");
            let _ = document.set_cookie(&cookie);
        }
    }
    #[cfg(not(feature = "hydrate"))]
    let _ = dark;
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
    // Logged out (the login page opens no live link): say so rather than "connecting".
    let logged_out = move || link.checked.get() && link.me.get().is_none();
    let state = move || {
        if logged_out() {
            "logged out"
        } else {
            link.state.get().label()
        }
    };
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
