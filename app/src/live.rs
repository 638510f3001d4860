//! The browser's live link to the server: who is logged in, one websocket at `/ws` (reopened
//! with backoff), every cell's state, and the newest grid frames.
//!
//! [`LiveLink`] holds the reactive state and is provided as context by [`crate::App`]. Grid
//! frames arrive up to 210 times a second; they are kept outside the reactive graph in
//! [`Frames`] and the canvases redraw from there on the next animation frame ([`LiveLink::tick`]
//! moves once per animation frame that brought something new), so the page never re-renders
//! per frame. On the server everything stays in its initial state, which is what the
//! server-rendered HTML shows before the script runs.

use std::cell::RefCell;
use std::collections::{BTreeMap, HashMap};
use std::rc::Rc;

use leptos::prelude::*;

use crate::wire::{CellInfo, ConnectionState, GridFrame, GridKind, Heartbeat, Me, Role};

/// The newest frame of each kind per cell, and when it arrived (ms, `performance.now()`).
#[derive(Default)]
pub struct Frames {
    latest: HashMap<(u8, GridKind), (GridFrame, f64)>,
}

impl Frames {
    pub fn get(&self, cell: u8, kind: GridKind) -> Option<&GridFrame> {
        self.latest.get(&(cell, kind)).map(|(f, _)| f)
    }

    /// Milliseconds since the newest height-map of `cell` arrived.
    pub fn age_ms(&self, cell: u8, now_ms: f64) -> Option<f64> {
        self.latest
            .get(&(cell, GridKind::HeightMap))
            .map(|(_, at)| now_ms - at)
    }

    pub fn put(&mut self, frame: GridFrame, now_ms: f64) {
        self.latest
            .insert((frame.cell, frame.kind), (frame, now_ms));
    }
}

/// Reactive state of the link. Cheap to copy: it holds arena handles.
#[derive(Clone, Copy)]
pub struct LiveLink {
    /// What the indicator shows.
    pub state: RwSignal<ConnectionState>,
    /// The most recent heartbeat, if any has arrived.
    pub heartbeat: RwSignal<Option<Heartbeat>>,
    /// Set when a heartbeat comes from another server process than the one before (the
    /// server restarted while this page was open); the shell says so until dismissed.
    pub restarted: RwSignal<bool>,
    /// The logged-in account (None until `/api/me` answers, or when logged out).
    pub me: RwSignal<Option<Me>>,
    /// Whether `/api/me` has answered at all.
    pub checked: RwSignal<bool>,
    /// The server's cells (from the socket's greeting).
    pub cells: RwSignal<Vec<u8>>,
    /// Each cell's latest state.
    pub infos: RwSignal<BTreeMap<u8, CellInfo>>,
    /// The cell whose depth preview the page wants.
    pub depth_cell: RwSignal<Option<u8>>,
    /// Moves once per animation frame in which new grid frames arrived.
    pub tick: RwSignal<u64>,
    /// The newest grid frames (outside the reactive graph).
    pub frames: StoredValue<Rc<RefCell<Frames>>, LocalStorage>,
}

impl LiveLink {
    pub(crate) fn new() -> Self {
        Self {
            state: RwSignal::new(ConnectionState::Connecting),
            heartbeat: RwSignal::new(None),
            restarted: RwSignal::new(false),
            me: RwSignal::new(None),
            checked: RwSignal::new(false),
            cells: RwSignal::new(Vec::new()),
            infos: RwSignal::new(BTreeMap::new()),
            depth_cell: RwSignal::new(None),
            tick: RwSignal::new(0),
            frames: StoredValue::new_local(Rc::new(RefCell::new(Frames::default()))),
        }
    }

    /// Whether the account may change things (operators see the controls).
    pub fn is_operator(&self) -> bool {
        self.me.get().is_some_and(|me| me.role == Role::Operator)
    }

    /// Runs `f` on the newest frame of `kind` for `cell`, if any.
    pub fn with_frame<R>(
        &self,
        cell: u8,
        kind: GridKind,
        f: impl FnOnce(&GridFrame) -> R,
    ) -> Option<R> {
        self.frames
            .with_value(|frames| frames.borrow().get(cell, kind).map(f))
    }

    pub fn info(&self, cell: u8) -> Option<CellInfo> {
        self.infos.with(|infos| infos.get(&cell).cloned())
    }
}

impl Default for LiveLink {
    fn default() -> Self {
        Self::new()
    }
}

/// Checks the session and, when logged in, opens the socket. A no-op during server-side
/// rendering (effects run only in the browser).
pub(crate) fn start(link: LiveLink) {
    Effect::new(move |_| browser::check_session(link));
    // (Re)subscribe whenever the cells or the wanted depth preview change.
    Effect::new(move |_| {
        let cells = link.cells.get();
        let depth = link.depth_cell.get();
        let _connected = link.state.get() == ConnectionState::Connected;
        browser::subscribe(&cells, depth);
    });
}

pub(crate) mod browser {
    use std::cell::{Cell, RefCell};
    use std::rc::Rc;
    use std::time::Duration;

    use leptos::prelude::*;
    use wasm_bindgen::{JsCast, closure::Closure};
    use web_sys::{BinaryType, CloseEvent, MessageEvent, WebSocket};

    use super::LiveLink;
    use crate::wire::{
        ClientMessage, ConnectionState, GridFrame, Me, ServerMessage, WS_PATH, reconnect_backoff_ms,
    };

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
        static FRAME_PENDING: Cell<bool> = const { Cell::new(false) };
    }

    pub fn now_ms() -> f64 {
        web_sys::window()
            .and_then(|w| w.performance())
            .map_or(0.0, |p| p.now())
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

    fn on_login_page() -> bool {
        web_sys::window()
            .and_then(|w| w.location().pathname().ok())
            .is_some_and(|p| p == "/login")
    }

    /// Asks who is logged in; connects, or sends the browser to the login page. The login
    /// page does not ask: the server sends only a browser without a session there, and the
    /// question would only log a 401 in the console.
    pub fn check_session(link: LiveLink) {
        if on_login_page() {
            link.me.set(None);
            link.checked.set(true);
            return;
        }
        leptos::task::spawn_local(async move {
            match crate::api::get::<Me>("/api/me").await {
                Ok(me) => {
                    link.me.set(Some(me));
                    link.checked.set(true);
                    connect(link, 0);
                }
                Err(failure) => {
                    link.me.set(None);
                    link.checked.set(true);
                    if failure.status == 401 && !on_login_page() {
                        let _ = web_sys::window().map(|w| w.location().set_href("/login"));
                    }
                }
            }
        });
    }

    /// Sends the subscription on the open socket (no-op when closed; reopening resends it).
    pub fn subscribe(cells: &[u8], depth: Option<u8>) {
        let message = ClientMessage::Subscribe {
            cells: cells.to_vec(),
            depth: depth.filter(|d| cells.contains(d)).into_iter().collect(),
        };
        ACTIVE.with(|active| {
            if let Some(socket) = active.borrow().as_ref()
                && socket.ws.ready_state() == WebSocket::OPEN
            {
                let _ = socket.ws.send_with_str(&message.to_json());
            }
        });
    }

    /// Bumps `tick` on the next animation frame (once however many frames arrived).
    fn schedule_tick(link: LiveLink) {
        if FRAME_PENDING.with(|p| p.replace(true)) {
            return;
        }
        request_animation_frame(move || {
            FRAME_PENDING.with(|p| p.set(false));
            link.tick.update(|t| *t += 1);
        });
    }

    fn handle_text(link: LiveLink, text: &str) {
        match ServerMessage::from_json(text) {
            Ok(ServerMessage::Heartbeat(beat)) => {
                let previous = link.heartbeat.get_untracked().map(|b| b.boot_id);
                if previous.is_some_and(|boot| boot != beat.boot_id) {
                    link.restarted.set(true);
                }
                link.heartbeat.set(Some(beat));
            }
            Ok(ServerMessage::Hello(hello)) => {
                link.cells.set(hello.cells);
                link.me.set(Some(Me {
                    user: hello.user,
                    role: hello.role,
                }));
            }
            Ok(ServerMessage::Cell(info)) => {
                let info = *info;
                link.infos.update(|infos| {
                    infos.insert(info.cell, info);
                });
            }
            Ok(ServerMessage::Error { message }) => {
                leptos::logging::warn!("the server refused a message: {message}")
            }
            Err(error) => leptos::logging::warn!("ignoring bad message from server: {error}"),
        }
    }

    /// Connects; `attempt` counts failures since the link was last open.
    pub(super) fn connect(link: LiveLink, attempt: u32) {
        let Some(ws) = ws_url().and_then(|url| WebSocket::new(&url).ok()) else {
            retry_later(link, attempt);
            return;
        };
        ws.set_binary_type(BinaryType::Arraybuffer);
        let opened = Rc::new(Cell::new(false));

        let on_open = {
            let opened = opened.clone();
            Closure::<dyn FnMut()>::new(move || {
                opened.set(true);
                link.state.set(ConnectionState::Connected);
            })
        };
        let on_message = Closure::<dyn FnMut(MessageEvent)>::new(move |event: MessageEvent| {
            let data = event.data();
            if let Some(text) = data.as_string() {
                handle_text(link, &text);
                return;
            }
            let Ok(buffer) = data.dyn_into::<js_sys::ArrayBuffer>() else {
                return;
            };
            match GridFrame::decode(&js_sys::Uint8Array::new(&buffer).to_vec()) {
                Ok(frame) => {
                    let now = now_ms();
                    link.frames
                        .with_value(|frames| frames.borrow_mut().put(frame, now));
                    schedule_tick(link);
                }
                Err(error) => leptos::logging::warn!("ignoring bad frame: {error}"),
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
