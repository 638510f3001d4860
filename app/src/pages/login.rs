//! The login page.

use leptos::prelude::*;

use crate::live::LiveLink;
use crate::wire::{LoginRequest, Me};

#[component]
pub fn LoginPage() -> impl IntoView {
    let link = expect_context::<LiveLink>();
    // The fields are read from the DOM when the form is submitted, never written from a
    // signal: what someone typed before the script ran (a slow link, a password manager) must
    // survive hydration.
    let username = NodeRef::<leptos::html::Input>::new();
    let password = NodeRef::<leptos::html::Input>::new();
    // After a form login that failed (posted before the script ran), the server sent the
    // browser back here with the reason: say it, on the server-rendered page too.
    let failed = leptos_router::hooks::use_query_map()
        .with_untracked(|q| q.get("failed"))
        .map(|reason| crate::wire::login_failure_message(&reason).to_owned());
    let error = RwSignal::new(failed);
    let busy = RwSignal::new(false);
    let submit = move |ev: leptos::ev::SubmitEvent| {
        ev.prevent_default();
        busy.set(true);
        error.set(None);
        let value = |field: NodeRef<leptos::html::Input>| {
            field
                .get_untracked()
                .map(|input| input.value())
                .unwrap_or_default()
        };
        let request = LoginRequest {
            username: value(username),
            password: value(password),
        };
        leptos::task::spawn_local(async move {
            match crate::api::call::<Me>("POST", "/api/login", &request).await {
                Ok(me) => {
                    link.me.set(Some(me));
                    // A full load: the socket opens with the new session.
                    let _ = web_sys::window().map(|w| w.location().set_href("/cells"));
                }
                Err(failure) => {
                    error.set(Some(failure.message()));
                    busy.set(false);
                }
            }
        });
    };
    view! {
        <leptos_meta::Title text="Log in · scoopnet" />
        <section class="page login" aria-labelledby="page-title">
            <h1 id="page-title">"Log in"</h1>
            // Before the app's script runs, the browser posts the form itself (to the server's
            // form login, never as a GET with the password in the URL).
            <form class="panel login-form" method="post" action="/api/login/form" on:submit=submit>
                <label>
                    "Username"
                    <input
                        id="login-username"
                        name="username"
                        autocomplete="username"
                        required
                        node_ref=username
                    />
                </label>
                <label>
                    "Password"
                    <input
                        id="login-password"
                        name="password"
                        type="password"
                        autocomplete="current-password"
                        required
                        node_ref=password
                    />
                </label>
                <p class="error" id="login-error" role="alert">{move || error.get().unwrap_or_default()}</p>
                <button type="submit" class="primary" disabled=busy>"Log in"</button>
            </form>
        </section>
    }
}
