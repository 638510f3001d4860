//! The login page.

use leptos::prelude::*;

use crate::live::LiveLink;
use crate::wire::{LoginRequest, Me};

#[component]
pub fn LoginPage() -> impl IntoView {
    let link = expect_context::<LiveLink>();
    let username = RwSignal::new(String::new());
    let password = RwSignal::new(String::new());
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
        let request = LoginRequest {
            username: username.get_untracked(),
            password: password.get_untracked(),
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
                        prop:value=username
                        on:input=move |ev| username.set(event_target_value(&ev))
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
                        prop:value=password
                        on:input=move |ev| password.set(event_target_value(&ev))
                    />
                </label>
                <p class="error" id="login-error" role="alert">{move || error.get().unwrap_or_default()}</p>
                <button type="submit" class="primary" disabled=busy>"Log in"</button>
            </form>
        </section>
    }
}
