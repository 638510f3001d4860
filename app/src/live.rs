//! The browser's live link to the server: one websocket at `/ws`, reopened with backoff.
//!
//! [`LiveLink`] holds the link's reactive state and is provided as context by [`crate::App`].
//! On the server it stays in its initial state (`connecting`, no heartbeat), which is exactly
//! what the server-rendered HTML shows before the script runs.

use leptos::prelude::*;

use crate::wire::{ConnectionState, Heartbeat};

/// Reactive state of the websocket link. Cheap to copy: it holds arena handles.
#[derive(Clone, Copy)]
pub struct LiveLink {
    /// What the indicator shows.
    pub state: RwSignal<ConnectionState>,
    /// The most recent heartbeat, if any has arrived.
    pub heartbeat: RwSignal<Option<Heartbeat>>,
}

impl LiveLink {
    pub(crate) fn new() -> Self {
        Self {
            state: RwSignal::new(ConnectionState::Connecting),
            heartbeat: RwSignal::new(None),
        }
    }
}

impl Default for LiveLink {
    fn default() -> Self {
        Self::new()
    }
}

/// Opens the socket once the app has hydrated. A no-op during server-side rendering.
pub(crate) fn start(link: LiveLink) {
    #[cfg(feature = "hydrate")]
    Effect::new(move |_| browser::connect(link, 0));
    #[cfg(not(feature = "hydrate"))]
    let _ = link;
}

#[cfg(feature = "hydrate")]
mod browser {
    use std::cell::{Cell, RefCell};
    use std::rc::Rc;
    use std::time::Duration;

    use leptos::prelude::*;
    use wasm_bindgen::{JsCast, closure::Closure};
    use web_sys::{CloseEvent, MessageEvent, WebSocket};

    use super::LiveLink;
    use crate::wire::{ConnectionState, ServerMessage, WS_PATH, reconnect_backoff_ms};

    /// The open socket and its event handlers, kept alive together. Replacing it drops the
    /// previous socket's handlers, so reconnecting never leaks closures.
    struct Socket {
        ws: WebSocket,
        _on_open: Closure<dyn FnMut()>,
        _on_message: Closure<dyn FnMut(MessageEvent)>,
        _on_close: Closure<dyn FnMut(CloseEvent)>,
    }

    thread_local! {
        static ACTIVE: RefCell<Option<Socket>> = const { RefCell::new(None) };
    }

    fn ws_url() -> Option<String> {
        let location = web_sys::window()?.location();
        let scheme = if location.protocol().ok()? == "https:" {
            "wss"
        } else {
            "ws"
        };
        Some(format!("{scheme}://{}{WS_PATH}", location.host().ok()?))
    }

    /// Connects; `attempt` counts failures since the link was last open.
    pub(super) fn connect(link: LiveLink, attempt: u32) {
        let Some(ws) = ws_url().and_then(|url| WebSocket::new(&url).ok()) else {
            retry_later(link, attempt);
            return;
        };
        let opened = Rc::new(Cell::new(false));

        let on_open = {
            let opened = opened.clone();
            Closure::<dyn FnMut()>::new(move || {
                opened.set(true);
                link.state.set(ConnectionState::Connected);
            })
        };
        let on_message = Closure::<dyn FnMut(MessageEvent)>::new(move |event: MessageEvent| {
            let Some(text) = event.data().as_string() else {
                return;
            };
            match ServerMessage::from_json(&text) {
                Ok(ServerMessage::Heartbeat(beat)) => link.heartbeat.set(Some(beat)),
                Ok(_) => {}
                Err(error) => leptos::logging::warn!("ignoring bad message from server: {error}"),
            }
        });
        let on_close = Closure::<dyn FnMut(CloseEvent)>::new(move |_event: CloseEvent| {
            link.state.set(ConnectionState::Reconnecting);
            let next_attempt = if opened.get() {
                0
            } else {
                attempt.saturating_add(1)
            };
            retry_later(link, next_attempt);
        });
        ws.set_onopen(Some(on_open.as_ref().unchecked_ref()));
        ws.set_onmessage(Some(on_message.as_ref().unchecked_ref()));
        ws.set_onclose(Some(on_close.as_ref().unchecked_ref()));

        let previous = ACTIVE.with(|active| {
            active.replace(Some(Socket {
                ws,
                _on_open: on_open,
                _on_message: on_message,
                _on_close: on_close,
            }))
        });
        if let Some(previous) = previous {
            previous.ws.set_onopen(None);
            previous.ws.set_onmessage(None);
            previous.ws.set_onclose(None);
            let _ = previous.ws.close();
        }
    }

    fn retry_later(link: LiveLink, attempt: u32) {
        let delay = Duration::from_millis(u64::from(reconnect_backoff_ms(attempt)));
        set_timeout(move || connect(link, attempt), delay);
    }
}
