//! Logins, sessions, roles, the Origin check and the login rate limit.
//!
//! A login sets `scoopnet_session`, an HttpOnly, SameSite=Strict cookie holding a random
//! 256-bit token; the server keeps the account, role and expiry under a hash of the token in
//! `data_dir/sessions.json` (mode 0600), so a restart keeps everyone logged in. [`Viewer`] and [`Operator`] are extractors: a handler that takes one refuses
//! requests without a session (401) or with too small a role (403).

use std::collections::{HashMap, VecDeque};
use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use app::wire::{LoginRequest, Me, Role};
use axum::extract::{ConnectInfo, FromRequest, FromRequestParts, Request, State};
use axum::http::{HeaderMap, HeaderValue, Method, StatusCode, header, request::Parts};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use scoopnet_world::files::{Access, write_atomic};

use super::WebState;
use super::error::{ApiFailure, Body};
use crate::users::Users;

/// The session cookie's name.
pub const SESSION_COOKIE: &str = "scoopnet_session";

/// Failed logins allowed per account name in [`LOGIN_WINDOW`].
pub const LOGIN_FAILURES_PER_ACCOUNT: usize = 5;
/// Failed logins allowed per client address in [`LOGIN_WINDOW`] (several people may share one).
pub const LOGIN_FAILURES_PER_ADDRESS: usize = 20;
pub const LOGIN_WINDOW: Duration = Duration::from_secs(60);
/// The most distinct account names and addresses the login limiter tracks at once.
pub const LIMITER_KEYS: usize = 10_000;

#[derive(Debug, Clone, Serialize, Deserialize)]
struct Session {
    user: String,
    role: Role,
    /// Seconds since the Unix epoch.
    expires_unix_s: u64,
    /// The fingerprint of the account's password when the session opened
    /// ([`crate::users::credential_fingerprint`]): a new password ends it.
    #[serde(default)]
    credential: String,
    /// A Foxglove link's token: the key of the login session that minted it. Such a token
    /// opens only `/foxglove`, never counts as a session cookie, and ends with its login.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    foxglove_of: Option<String>,
    /// When it was issued, µs since the Unix epoch (distinct per session: the oldest
    /// Foxglove link is the one to end).
    #[serde(default)]
    issued_us: u64,
}

/// How a request names its session.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Via {
    /// The session cookie: a login session.
    Cookie,
    /// A Foxglove link's `?token=` (only `/foxglove` reads it).
    FoxgloveToken,
}

/// The longest a Foxglove link lives (and never past the login that minted it).
pub const FOXGLOVE_TOKEN_TTL: Duration = Duration::from_secs(12 * 3600);
/// Foxglove links an account may mint per [`FOXGLOVE_MINT_WINDOW`].
pub const FOXGLOVE_MINTS_PER_WINDOW: usize = 10;
pub const FOXGLOVE_MINT_WINDOW: Duration = Duration::from_secs(3600);
/// Live Foxglove links per account; minting another ends the oldest.
pub const FOXGLOVE_TOKENS_PER_ACCOUNT: usize = 4;

/// Why no Foxglove link was minted.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum MintRefusal {
    /// The caller's login is gone.
    NoLogin,
    /// Over the account's allowance: retry after this many seconds.
    TooMany(u64),
    Failed(String),
}

fn now_unix_s() -> u64 {
    scoopnet_world::clock::unix_us() / 1_000_000
}

/// What a session is filed under: a BLAKE2s-256 hash of its token, so that neither memory nor
/// `sessions.json` holds a working login (a copied file logs nobody in).
fn token_key(token: &str) -> String {
    use blake2::Digest as _;
    blake2::Blake2s256::digest(token.as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Logged-in sessions by the hash of their token, kept in `data_dir/sessions.json` (mode 0600)
/// so that a server restart does not log everyone out.
pub struct Sessions {
    map: Mutex<HashMap<String, Session>>,
    ttl: Duration,
    file: Option<PathBuf>,
    /// When each account minted its recent Foxglove links (bounded: one entry per account
    /// that minted within the window, at most [`FOXGLOVE_MINTS_PER_WINDOW`] times each).
    mints: Mutex<HashMap<String, VecDeque<Instant>>>,
}

impl Sessions {
    /// Sessions saved in `file` (read now, dropping expired ones), or in memory only.
    pub fn open(file: Option<PathBuf>, ttl: Duration) -> Self {
        let mut map: HashMap<String, Session> = file
            .as_ref()
            .and_then(|f| std::fs::read_to_string(f).ok())
            .and_then(|text| serde_json::from_str(&text).ok())
            .unwrap_or_default();
        let now = now_unix_s();
        map.retain(|_, s| s.expires_unix_s > now);
        Self {
            map: Mutex::new(map),
            ttl,
            file,
            mints: Mutex::new(HashMap::new()),
        }
    }

    fn save(&self, map: &HashMap<String, Session>) {
        let Some(file) = &self.file else { return };
        let write = || -> std::io::Result<()> {
            if let Some(dir) = file.parent() {
                std::fs::create_dir_all(dir)?;
            }
            let bytes = serde_json::to_vec(map).expect("sessions serialise");
            write_atomic(file, &bytes, Access::Secret)
        };
        if let Err(e) = write() {
            tracing::error!(file = %file.display(), "saving sessions: {e}");
        }
    }

    /// An issue time after every session's in `map`.
    fn issue_time(map: &HashMap<String, Session>) -> u64 {
        let latest = map.values().map(|s| s.issued_us).max().unwrap_or(0);
        scoopnet_world::clock::unix_us().max(latest + 1)
    }

    fn new_token() -> anyhow::Result<String> {
        let mut bytes = [0u8; 32];
        getrandom::fill(&mut bytes).map_err(|e| anyhow::anyhow!("no randomness: {e}"))?;
        Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
    }

    /// A login session for `user` (with `role` and the fingerprint of its password).
    fn create(&self, user: String, role: Role, credential: String) -> anyhow::Result<String> {
        let token = Self::new_token()?;
        let mut map = self.map.lock().expect("sessions");
        let now = now_unix_s();
        map.retain(|_, s| s.expires_unix_s > now);
        let issued_us = Self::issue_time(&map);
        map.insert(
            token_key(&token),
            Session {
                user,
                role,
                expires_unix_s: now + self.ttl.as_secs(),
                credential,
                foxglove_of: None,
                issued_us,
            },
        );
        self.save(&map);
        Ok(token)
    }

    /// A Foxglove link for the login session `login`: read-only, at most
    /// [`FOXGLOVE_TOKEN_TTL`] and never past the login, rate-limited per account
    /// ([`FOXGLOVE_MINTS_PER_WINDOW`]), at most [`FOXGLOVE_TOKENS_PER_ACCOUNT`] live (the
    /// oldest ends). Returns the token and its expiry (Unix seconds).
    fn create_foxglove(&self, login: &str) -> Result<(String, u64), MintRefusal> {
        let login_key = token_key(login);
        let now = now_unix_s();
        let parent = {
            let map = self.map.lock().expect("sessions");
            map.get(&login_key)
                .filter(|s| s.expires_unix_s > now && s.foxglove_of.is_none())
                .cloned()
                .ok_or(MintRefusal::NoLogin)?
        };
        {
            let mut mints = self.mints.lock().expect("foxglove mints");
            let at = Instant::now();
            mints.retain(|_, times| {
                while times
                    .front()
                    .is_some_and(|t| at - *t > FOXGLOVE_MINT_WINDOW)
                {
                    times.pop_front();
                }
                !times.is_empty()
            });
            let times = mints.entry(parent.user.clone()).or_default();
            if times.len() >= FOXGLOVE_MINTS_PER_WINDOW {
                let oldest = *times.front().expect("non-empty");
                let wait = FOXGLOVE_MINT_WINDOW.saturating_sub(at - oldest);
                return Err(MintRefusal::TooMany(wait.as_secs().max(1)));
            }
            times.push_back(at);
        }
        let token = Self::new_token().map_err(|e| MintRefusal::Failed(e.to_string()))?;
        let expires = parent
            .expires_unix_s
            .min(now + FOXGLOVE_TOKEN_TTL.as_secs());
        let mut map = self.map.lock().expect("sessions");
        map.retain(|_, s| s.expires_unix_s > now);
        let mut live: Vec<(String, u64)> = map
            .iter()
            .filter(|(_, s)| s.user == parent.user && s.foxglove_of.is_some())
            .map(|(k, s)| (k.clone(), s.issued_us))
            .collect();
        live.sort_by_key(|(_, issued)| *issued);
        let excess = (live.len() + 1).saturating_sub(FOXGLOVE_TOKENS_PER_ACCOUNT);
        for (key, _) in live.into_iter().take(excess) {
            map.remove(&key);
        }
        let issued_us = Self::issue_time(&map);
        map.insert(
            token_key(&token),
            Session {
                expires_unix_s: expires,
                foxglove_of: Some(login_key),
                issued_us,
                ..parent
            },
        );
        self.save(&map);
        Ok((token, expires))
    }

    fn get(&self, token: &str) -> Option<Session> {
        let map = self.map.lock().expect("sessions");
        map.get(&token_key(token))
            .filter(|s| s.expires_unix_s > now_unix_s())
            .cloned()
    }

    /// The session `token` names as it may be used `via`, if it still stands for `accounts`:
    /// unexpired, opened with the account's current password, a login for the cookie and a
    /// Foxglove link (whose login still stands, with the role it was minted with) for
    /// `?token=`. Returns the session and the account's current role.
    fn resolve(
        &self,
        token: &str,
        via: Via,
        accounts: &crate::users::Accounts,
    ) -> Option<(Session, crate::users::Role)> {
        let session = self.get(token)?;
        let (role, credential) = accounts.current(&session.user)?;
        if session.credential != credential {
            return None;
        }
        match (via, &session.foxglove_of) {
            (Via::Cookie, None) => Some((session, role)),
            (Via::FoxgloveToken, Some(login)) => {
                let map = self.map.lock().expect("sessions");
                let login_stands = map
                    .get(login)
                    .is_some_and(|l| l.expires_unix_s > now_unix_s() && l.credential == credential);
                drop(map);
                (login_stands && Role::from(role) == session.role).then_some((session, role))
            }
            _ => None,
        }
    }

    /// Ends the session `token` and every Foxglove link it minted.
    fn remove(&self, token: &str) {
        let key = token_key(token);
        let mut map = self.map.lock().expect("sessions");
        let before = map.len();
        map.remove(&key);
        map.retain(|_, s| s.foxglove_of.as_deref() != Some(key.as_str()));
        if map.len() != before {
            self.save(&map);
        }
    }

    fn ttl(&self) -> Duration {
        self.ttl
    }
}

/// Password checks (Argon2id, ~19 MiB and tens of ms each) running at once; the rest queue.
pub const LOGIN_CHECKS_AT_ONCE: usize = 2;
/// Logins that may wait for a check; beyond it a login gets 503 at once.
pub const LOGIN_QUEUE: usize = 8;

/// Sliding-window counts of login attempts, by client address and by account name. An
/// attempt is counted *before* its password is checked (and forgiven once it succeeds), so a
/// burst of simultaneous guesses gets no more checks than the allowance; the checks
/// themselves go through a small fixed pool with a bounded queue, so no burst can make the
/// server run more than [`LOGIN_CHECKS_AT_ONCE`] Argon2 checks at a time.
pub struct LoginLimiter {
    attempts: Mutex<HashMap<String, VecDeque<Instant>>>,
    checks: tokio::sync::Semaphore,
    queue: tokio::sync::Semaphore,
}

impl Default for LoginLimiter {
    fn default() -> Self {
        Self {
            attempts: Mutex::new(HashMap::new()),
            checks: tokio::sync::Semaphore::new(LOGIN_CHECKS_AT_ONCE),
            queue: tokio::sync::Semaphore::new(LOGIN_QUEUE),
        }
    }
}

/// Why a login was not even checked.
enum Refusal {
    /// Over the allowance: retry after this many seconds.
    TooMany(u64),
    /// The check queue is full.
    Busy,
}

impl LoginLimiter {
    /// Counts an attempt for every key, unless one is over its allowance (`Err(seconds to
    /// wait)`), in one step: of simultaneous attempts at most the allowance get through.
    fn admit(&self, keys: &[(String, usize)]) -> Result<(), u64> {
        let mut map = self.attempts.lock().expect("login limiter");
        let now = Instant::now();
        let mut wait = 0;
        for (key, allowed) in keys {
            if let Some(times) = map.get_mut(key) {
                while times.front().is_some_and(|t| now - *t > LOGIN_WINDOW) {
                    times.pop_front();
                }
                if times.len() >= *allowed {
                    let oldest = *times.front().expect("non-empty");
                    let left = LOGIN_WINDOW.saturating_sub(now - oldest);
                    wait = wait.max(left.as_secs().max(1));
                }
            }
        }
        map.retain(|_, times| !times.is_empty());
        if wait > 0 {
            return Err(wait);
        }
        // Bounded bookkeeping: past LIMITER_KEYS distinct names and addresses in one window,
        // attempts under new keys wait for the window to move on.
        let new_keys = keys.iter().filter(|(k, _)| !map.contains_key(k)).count();
        if map.len() + new_keys > LIMITER_KEYS {
            return Err(LOGIN_WINDOW.as_secs());
        }
        for (key, _) in keys {
            map.entry(key.clone()).or_default().push_back(now);
        }
        Ok(())
    }

    /// A successful login's attempt does not count against its keys.
    fn forgive(&self, keys: &[(String, usize)]) {
        let mut map = self.attempts.lock().expect("login limiter");
        for (key, _) in keys {
            if let Some(times) = map.get_mut(key) {
                times.pop_back();
            }
        }
    }

    /// Admits an attempt and waits for a check slot; the slot is held while the returned
    /// permits live.
    async fn slot(
        &self,
        keys: &[(String, usize)],
    ) -> Result<
        (
            tokio::sync::SemaphorePermit<'_>,
            tokio::sync::SemaphorePermit<'_>,
        ),
        Refusal,
    > {
        self.admit(keys).map_err(Refusal::TooMany)?;
        let queued = self.queue.try_acquire().map_err(|_| Refusal::Busy)?;
        let checking = self.checks.acquire().await.map_err(|_| Refusal::Busy)?;
        Ok((queued, checking))
    }
}

/// User input as it may appear in a log line: at most [`LOGGED_CHARS`] characters, quoted and
/// escaped, with `…` where it was cut.
pub fn clip(input: &str) -> String {
    let mut chars = input.chars();
    let kept: String = chars.by_ref().take(LOGGED_CHARS).collect();
    let more = if chars.next().is_some() { "…" } else { "" };
    format!("{kept:?}{more}")
}

/// The most characters of user input a log line carries.
pub const LOGGED_CHARS: usize = 64;

/// A logged-in account of either role.
#[derive(Debug, Clone)]
pub struct Viewer {
    pub user: String,
    pub role: Role,
}

/// A logged-in operator.
#[derive(Debug, Clone)]
pub struct Operator {
    pub user: String,
}

fn session_token(headers: &HeaderMap) -> Option<String> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|pair| pair.trim().split_once('='))
        .find(|(name, _)| *name == SESSION_COOKIE)
        .map(|(_, value)| value.to_owned())
}

impl FromRequestParts<WebState> for Viewer {
    type Rejection = ApiFailure;

    async fn from_request_parts(
        parts: &mut Parts,
        state: &WebState,
    ) -> Result<Self, Self::Rejection> {
        viewer_of(state, &parts.headers, None)
    }
}

/// Who a request is from: the session named by `token` when one is given (a Foxglove client's
/// `?token=`; the cookie is then not looked at), else by the session cookie. The account's
/// role is read as it is now, so a demotion or a removal counts at once.
pub fn viewer_of(
    state: &WebState,
    headers: &HeaderMap,
    token: Option<&str>,
) -> Result<Viewer, ApiFailure> {
    let (token, via) = match token {
        Some(token) => (Some(token.to_owned()), Via::FoxgloveToken),
        None => (session_token(headers), Via::Cookie),
    };
    let (session, role) = token
        .and_then(|token| state.sessions.resolve(&token, via, &state.accounts))
        .ok_or_else(|| {
            ApiFailure::new(
                StatusCode::UNAUTHORIZED,
                Some("session"),
                "log in first (a session ends at logout, when its account is removed or its \
                 password changes)",
            )
        })?;
    Ok(Viewer {
        user: session.user,
        role: Role::from(role),
    })
}

/// What `POST /api/foxglove/token` answers.
#[derive(Debug, Serialize)]
pub struct FoxgloveLink {
    /// A read-only link for the caller's Foxglove client: it opens `/foxglove` and nothing
    /// else, and ends with the login that minted it (logout, a role or password change, the
    /// account's removal), after at most 12 h.
    pub token: String,
    /// The address to open in Foxglove ("Open connection" → Foxglove WebSocket).
    pub url: String,
    /// When the link ends at the latest, Unix seconds.
    pub expires_unix_s: u64,
}

/// `POST /api/foxglove/token`: a session token for a Foxglove client, which cannot carry this
/// site's cookie. 404 while Foxglove live is off.
pub async fn foxglove_token(
    viewer: Viewer,
    State(state): State<WebState>,
    headers: HeaderMap,
) -> Result<axum::Json<FoxgloveLink>, ApiFailure> {
    if state.foxglove.is_none() {
        return Err(ApiFailure::not_found(
            "path",
            "Foxglove live is off: set [server.foxglove] enabled = true",
        ));
    }
    let login = session_token(&headers).ok_or_else(|| {
        ApiFailure::new(StatusCode::UNAUTHORIZED, Some("session"), "log in first")
    })?;
    let (token, expires_unix_s) = match state.sessions.create_foxglove(&login) {
        Ok(minted) => minted,
        Err(MintRefusal::NoLogin) => {
            return Err(ApiFailure::new(
                StatusCode::UNAUTHORIZED,
                Some("session"),
                "log in first",
            ));
        }
        Err(MintRefusal::TooMany(wait_s)) => {
            tracing::warn!(target: "audit", user = viewer.user, "foxglove token refused: too many");
            return Err(ApiFailure::new(
                StatusCode::TOO_MANY_REQUESTS,
                Some("token"),
                format!(
                    "at most {FOXGLOVE_MINTS_PER_WINDOW} Foxglove links an hour per account; \
                     try again in {wait_s} s"
                ),
            ));
        }
        Err(MintRefusal::Failed(e)) => return Err(ApiFailure::internal(e)),
    };
    let host = headers
        .get(header::HOST)
        .and_then(|h| h.to_str().ok())
        .filter(|h| host_allowed(h, &state.config.allowed_origins))
        .map_or_else(|| state.config.addr.to_string(), str::to_owned);
    tracing::info!(target: "audit", user = viewer.user, "foxglove token issued");
    Ok(axum::Json(FoxgloveLink {
        url: format!(
            "ws://{host}{}?token={token}",
            crate::foxglove::FOXGLOVE_PATH
        ),
        token,
        expires_unix_s,
    }))
}

impl FromRequestParts<WebState> for Operator {
    type Rejection = ApiFailure;

    async fn from_request_parts(
        parts: &mut Parts,
        state: &WebState,
    ) -> Result<Self, Self::Rejection> {
        let viewer = Viewer::from_request_parts(parts, state).await?;
        if viewer.role != Role::Operator {
            tracing::warn!(target: "audit", user = viewer.user, path = %parts.uri.path(), "refused: operator role needed");
            return Err(ApiFailure::new(
                StatusCode::FORBIDDEN,
                Some("role"),
                format!("{} is a viewer: this needs the operator role", viewer.user),
            ));
        }
        Ok(Operator { user: viewer.user })
    }
}

fn client_ip(parts_ext: &axum::http::Extensions) -> Option<IpAddr> {
    parts_ext
        .get::<ConnectInfo<SocketAddr>>()
        .map(|ConnectInfo(addr)| addr.ip())
}

/// The session cookie; `Secure` (sent over HTTPS only) when the server speaks HTTPS.
fn session_cookie(token: &str, max_age: Duration, secure: bool) -> HeaderValue {
    HeaderValue::from_str(&format!(
        "{SESSION_COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/; Max-Age={}{}",
        max_age.as_secs(),
        if secure { "; Secure" } else { "" }
    ))
    .expect("a cookie of hex and ascii")
}

/// `POST /api/login`: checks the password against the users file (re-read each time, so
/// `scoopnet users add` takes effect at once) and sets the session cookie.
pub async fn login(
    State(state): State<WebState>,
    request: Request,
) -> Result<Response, ApiFailure> {
    let ip = client_ip(request.extensions());
    let Body(body) = Body::<LoginRequest>::from_request(request, &state).await?;
    let (me, cookie) = match authenticate(&state, ip, body).await {
        Ok(ok) => ok,
        Err(refusal) => return Ok(refusal),
    };
    let mut response = axum::Json(me).into_response();
    response.headers_mut().insert(header::SET_COOKIE, cookie);
    Ok(response)
}

/// `POST /api/login/form`: the login form as the browser sends it before (or without) the app's
/// script: the same check, then a redirect to the cells (`303`, cookie set) or back to the
/// form (`/login?failed=REASON`, REASON one of [`app::wire::LOGIN_FAILURES`]). Credentials
/// travel in the body, never in a URL.
pub async fn login_form(State(state): State<WebState>, request: Request) -> Response {
    let ip = client_ip(request.extensions());
    let redirect = |to: &'static str| {
        (
            StatusCode::SEE_OTHER,
            [(header::LOCATION, HeaderValue::from_static(to))],
        )
            .into_response()
    };
    let Ok(axum::Form(body)) = axum::Form::<LoginRequest>::from_request(request, &state).await
    else {
        return redirect("/login?failed=form");
    };
    match authenticate(&state, ip, body).await {
        Ok((_, cookie)) => {
            let mut response = redirect("/cells");
            response.headers_mut().insert(header::SET_COOKIE, cookie);
            response
        }
        Err(failure) => redirect(match failure.status() {
            StatusCode::UNAUTHORIZED => "/login?failed=credentials",
            StatusCode::TOO_MANY_REQUESTS => "/login?failed=throttled",
            StatusCode::SERVICE_UNAVAILABLE => "/login?failed=busy",
            _ => "/login?failed=error",
        }),
    }
}

/// Checks a login against the limits and the users file: the account and its session cookie,
/// or the refusal to answer with (429, 503, 401, 500).
async fn authenticate(
    state: &WebState,
    ip: Option<IpAddr>,
    body: LoginRequest,
) -> Result<(Me, HeaderValue), Response> {
    let keys = [
        (
            format!("ip:{}", ip.map(|ip| ip.to_string()).unwrap_or_default()),
            LOGIN_FAILURES_PER_ADDRESS,
        ),
        (
            // Clipped: a key is at most LOGGED_CHARS characters whatever the body holds.
            format!(
                "user:{}",
                body.username.chars().take(LOGGED_CHARS).collect::<String>()
            ),
            LOGIN_FAILURES_PER_ACCOUNT,
        ),
    ];
    let logged_user = clip(&body.username);
    let _slot = match state.login_limiter.slot(&keys).await {
        Ok(slot) => slot,
        Err(Refusal::TooMany(wait_s)) => {
            tracing::warn!(target: "audit", user = logged_user, ?ip, "login refused: too many attempts");
            let mut response = ApiFailure::new(
                StatusCode::TOO_MANY_REQUESTS,
                Some("username"),
                format!("too many failed logins; try again in {wait_s} s"),
            )
            .into_response();
            response
                .headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(wait_s));
            return Err(response);
        }
        Err(Refusal::Busy) => {
            tracing::warn!(target: "audit", user = logged_user, ?ip, "login refused: checks busy");
            let mut response = ApiFailure::new(
                StatusCode::SERVICE_UNAVAILABLE,
                Some("username"),
                "too many logins at once; try again in a second",
            )
            .into_response();
            response
                .headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(1));
            return Err(response);
        }
    };
    let users_file: PathBuf = state.config.users_file();
    let (name, password) = (body.username.clone(), body.password);
    // Argon2 costs tens of milliseconds: off the async runtime, one of a fixed few at a time.
    let verified = tokio::task::spawn_blocking(move || {
        Users::load(&users_file).map(|users| users.and_then(|u| u.verify(&name, &password)))
    })
    .await
    .map_err(|e| ApiFailure::internal(format!("login check: {e}")).into_response())?
    .map_err(|e| ApiFailure::internal(format!("reading the users file: {e:#}")).into_response())?;
    let Some(role) = verified else {
        tracing::warn!(target: "audit", user = logged_user, ?ip, "login failed");
        return Err(ApiFailure::new(
            StatusCode::UNAUTHORIZED,
            Some("password"),
            "wrong username or password",
        )
        .into_response());
    };
    state.login_limiter.forgive(&keys);
    let role = Role::from(role);
    // The password's fingerprint as the users file holds it now (the check just read it).
    let credential = state
        .accounts
        .current(&body.username)
        .map(|(_, credential)| credential)
        .unwrap_or_default();
    let token = state
        .sessions
        .create(body.username.clone(), role, credential)
        .map_err(|e| ApiFailure::internal(e.to_string()).into_response())?;
    tracing::info!(target: "audit", user = logged_user, ?role, ?ip, "logged in");
    let me = Me {
        user: body.username,
        role,
    };
    Ok((
        me,
        session_cookie(&token, state.sessions.ttl(), state.https()),
    ))
}

/// `POST /api/logout`: ends the session and clears the cookie.
pub async fn logout(State(state): State<WebState>, headers: HeaderMap) -> Response {
    if let Some(token) = session_token(&headers) {
        state.sessions.remove(&token);
    }
    let mut response = StatusCode::NO_CONTENT.into_response();
    response.headers_mut().insert(
        header::SET_COOKIE,
        session_cookie("", Duration::ZERO, state.https()),
    );
    response
}

/// Whether the session behind `headers` still stands, with the same account and role: what
/// an open socket checks every heartbeat (a logout or a role change closes it).
pub fn session_still_valid(state: &WebState, headers: &HeaderMap, as_viewer: &Viewer) -> bool {
    session_token(headers)
        .and_then(|token| state.sessions.resolve(&token, Via::Cookie, &state.accounts))
        .is_some_and(|(session, role)| {
            session.user == as_viewer.user && Role::from(role) == as_viewer.role
        })
}

/// `GET /api/me`.
pub async fn me(viewer: Viewer) -> axum::Json<Me> {
    axum::Json(Me {
        user: viewer.user,
        role: viewer.role,
    })
}

impl From<crate::users::Role> for Role {
    fn from(role: crate::users::Role) -> Self {
        match role {
            crate::users::Role::Viewer => Role::Viewer,
            crate::users::Role::Operator => Role::Operator,
        }
    }
}

/// Whether a mutating request's `Host` may be this server: an IP address, `localhost`, or the
/// host of an allowed origin. A name that merely resolves here (DNS rebinding: a hostile page
/// whose name points at 127.0.0.1, so that its origin equals its host) is not.
pub fn host_allowed(host: &str, allowed_origins: &[String]) -> bool {
    let name = match host.rsplit_once(':') {
        Some((name, port)) if port.bytes().all(|b| b.is_ascii_digit()) => name,
        _ => host,
    };
    let name = name.trim_start_matches('[').trim_end_matches(']');
    name.parse::<IpAddr>().is_ok()
        || name.eq_ignore_ascii_case("localhost")
        || allowed_origins.iter().any(|origin| {
            let allowed = origin.split_once("://").map_or(origin.as_str(), |(_, h)| h);
            allowed.eq_ignore_ascii_case(host)
        })
}

/// Refuses mutating requests and websocket upgrades whose `Host` is not this server (see
/// [`host_allowed`]) or whose `Origin` is neither this server nor one of `allowed_origins`. (Requests without an Origin come from non-browser clients,
/// which cannot be made to send someone else's cookie.)
pub async fn check_origin(State(state): State<WebState>, request: Request, next: Next) -> Response {
    let upgrade = request
        .headers()
        .get(header::UPGRADE)
        .is_some_and(|v| v.as_bytes().eq_ignore_ascii_case(b"websocket"));
    let safe = matches!(
        *request.method(),
        Method::GET | Method::HEAD | Method::OPTIONS
    );
    if safe && !upgrade {
        return next.run(request).await;
    }
    // A Foxglove client (the Foxglove app runs on its own origin) is let in by the token in
    // its URL, which no other site can know; its cookie is not used (see `viewer_of`).
    let foxglove_token = request.uri().path() == crate::foxglove::FOXGLOVE_PATH
        && crate::foxglove::query_token(request.uri()).is_some();
    if safe && foxglove_token {
        return next.run(request).await;
    }
    let host = request
        .headers()
        .get(header::HOST)
        .and_then(|h| h.to_str().ok())
        .unwrap_or("");
    if !host_allowed(host, &state.config.allowed_origins) {
        let host = clip(host);
        tracing::warn!(target: "audit", host, path = clip(request.uri().path()), "request for a foreign host refused");
        return ApiFailure::new(
            StatusCode::FORBIDDEN,
            Some("host"),
            format!(
                "host {host} is not this server's: use its address, or add the origin to server.allowed_origins"
            ),
        )
        .into_response();
    }
    if let Some(origin) = request.headers().get(header::ORIGIN) {
        let origin = origin.to_str().unwrap_or("");
        let host = request
            .headers()
            .get(header::HOST)
            .and_then(|h| h.to_str().ok())
            .unwrap_or("");
        // Over HTTPS, a page of the server's own host on plain HTTP is not its own.
        let own = [format!("https://{host}"), format!("http://{host}")];
        let own = if state.https() { &own[..1] } else { &own[..] };
        let allowed = own.iter().any(|o| o == origin)
            || state.config.allowed_origins.iter().any(|o| o == origin);
        if !allowed {
            let origin = clip(origin);
            tracing::warn!(target: "audit", origin, path = clip(request.uri().path()), "cross-origin request refused");
            return ApiFailure::new(
                StatusCode::FORBIDDEN,
                Some("origin"),
                format!("cross-origin request from {origin} refused"),
            )
            .into_response();
        }
    }
    next.run(request).await
}

/// Pages need a session: a page requested without a live one is redirected to the login page
/// by the server (303), before any HTML or script reaches the browser. The login page, the
/// bundle and assets, `/healthz` and `/ws` need none, and the API answers 401 by itself.
pub async fn require_session(
    State(state): State<WebState>,
    request: Request,
    next: Next,
) -> Response {
    let path = request.uri().path();
    let open = path == "/login"
        || ["/api/", "/pkg/", "/assets/"]
            .iter()
            .any(|prefix| path.starts_with(prefix))
        || path == app::wire::WS_PATH
        || path == crate::foxglove::FOXGLOVE_PATH
        || path == "/healthz"
        || path == "/favicon.ico";
    if open || !matches!(*request.method(), Method::GET | Method::HEAD) {
        return next.run(request).await;
    }
    let signed_in = session_token(request.headers())
        .and_then(|token| state.sessions.resolve(&token, Via::Cookie, &state.accounts))
        .is_some();
    if signed_in {
        next.run(request).await
    } else {
        axum::response::Redirect::to("/login").into_response()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A users file with `ada` (operator) in a fresh folder, and its accounts.
    fn accounts(tag: &str) -> (PathBuf, crate::users::Accounts) {
        let dir = std::env::temp_dir().join(format!("scoopnet-acc-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let file = dir.join("users.toml");
        let mut users = Users::default();
        users
            .add(
                "ada",
                crate::users::Role::Operator,
                "correct horse battery",
                false,
            )
            .unwrap();
        users.save(&file).unwrap();
        (file.clone(), crate::users::Accounts::new(file))
    }

    fn login(sessions: &Sessions, accounts: &crate::users::Accounts) -> String {
        let (role, credential) = accounts.current("ada").unwrap();
        sessions
            .create("ada".into(), Role::from(role), credential)
            .unwrap()
    }

    #[test]
    fn a_foxglove_link_is_read_only_bounded_and_ends_with_its_login() {
        let (_, accounts) = accounts("fox");
        let sessions = Sessions::open(None, Duration::from_secs(48 * 3600));
        let cookie = login(&sessions, &accounts);
        assert!(sessions.resolve(&cookie, Via::Cookie, &accounts).is_some());
        // A login is not a Foxglove link, and a link is never a session cookie.
        assert!(
            sessions
                .resolve(&cookie, Via::FoxgloveToken, &accounts)
                .is_none()
        );
        let (link, expires) = sessions.create_foxglove(&cookie).unwrap();
        assert!(
            sessions
                .resolve(&link, Via::FoxgloveToken, &accounts)
                .is_some()
        );
        assert!(sessions.resolve(&link, Via::Cookie, &accounts).is_none());
        assert!(expires <= now_unix_s() + FOXGLOVE_TOKEN_TTL.as_secs());
        // A link cannot mint links.
        assert_eq!(sessions.create_foxglove(&link), Err(MintRefusal::NoLogin));
        // At most FOXGLOVE_TOKENS_PER_ACCOUNT live: the oldest goes.
        let more: Vec<String> = (0..FOXGLOVE_TOKENS_PER_ACCOUNT)
            .map(|_| sessions.create_foxglove(&cookie).unwrap().0)
            .collect();
        assert!(
            sessions
                .resolve(&link, Via::FoxgloveToken, &accounts)
                .is_none()
        );
        assert!(
            more.iter()
                .all(|t| sessions.resolve(t, Via::FoxgloveToken, &accounts).is_some())
        );
        // Rate-limited per account.
        for _ in more.len() + 1..FOXGLOVE_MINTS_PER_WINDOW {
            sessions.create_foxglove(&cookie).unwrap();
        }
        assert!(matches!(
            sessions.create_foxglove(&cookie),
            Err(MintRefusal::TooMany(wait)) if wait > 0
        ));
        // Logging out ends the login and every link it minted.
        let live = more.last().unwrap().clone();
        sessions.remove(&cookie);
        assert!(
            sessions
                .resolve(&live, Via::FoxgloveToken, &accounts)
                .is_none()
        );
        assert!(
            sessions.map.lock().unwrap().is_empty(),
            "nothing left behind"
        );
    }

    #[test]
    fn a_new_password_or_role_ends_the_account_s_sessions_and_links() {
        let (file, accounts) = accounts("pw");
        let sessions = Sessions::open(None, Duration::from_secs(3600));
        let cookie = login(&sessions, &accounts);
        let (link, _) = sessions.create_foxglove(&cookie).unwrap();
        // A demotion: the login stands with its new role, the link (minted as an operator)
        // does not.
        let mut users = Users::load(&file).unwrap().unwrap();
        users.users[0].role = crate::users::Role::Viewer;
        users.save(&file).unwrap();
        std::thread::sleep(Duration::from_millis(20));
        let (_, role) = sessions.resolve(&cookie, Via::Cookie, &accounts).unwrap();
        assert_eq!(role, crate::users::Role::Viewer);
        assert!(
            sessions
                .resolve(&link, Via::FoxgloveToken, &accounts)
                .is_none()
        );
        // A new password (`users add ada --replace`) ends the login too.
        let mut users = Users::load(&file).unwrap().unwrap();
        users
            .add(
                "ada",
                crate::users::Role::Viewer,
                "another long password",
                true,
            )
            .unwrap();
        users.save(&file).unwrap();
        std::thread::sleep(Duration::from_millis(20));
        assert!(sessions.resolve(&cookie, Via::Cookie, &accounts).is_none());
        let fresh = login(&sessions, &accounts);
        assert!(sessions.resolve(&fresh, Via::Cookie, &accounts).is_some());
    }

    #[test]
    fn the_login_limiter_clips_names_and_holds_a_bounded_number_of_keys() {
        let limiter = LoginLimiter::default();
        for k in 0..LIMITER_KEYS {
            limiter.admit(&[(format!("user:{k}"), 5)]).unwrap();
        }
        assert!(limiter.admit(&[("user:one-more".into(), 5)]).is_err());
        // A key already tracked still counts.
        assert!(limiter.admit(&[("user:7".into(), 5)]).is_ok());
        assert_eq!(limiter.attempts.lock().unwrap().len(), LIMITER_KEYS);
    }

    #[test]
    fn sessions_survive_a_reopen_and_expire() {
        let dir = std::env::temp_dir().join(format!("scoopnet-sessions-{}", std::process::id()));
        let file = dir.join("sessions.json");
        let _ = std::fs::remove_dir_all(&dir);
        let sessions = Sessions::open(Some(file.clone()), Duration::from_secs(3600));
        let token = sessions
            .create("ada".into(), Role::Operator, "c1".into())
            .unwrap();
        assert_eq!(token.len(), 64);
        let reopened = Sessions::open(Some(file.clone()), Duration::from_secs(3600));
        let session = reopened.get(&token).expect("kept across a restart");
        assert_eq!(
            (session.user.as_str(), session.role),
            ("ada", Role::Operator)
        );
        assert!(reopened.get("not-a-token").is_none());
        let stored = std::fs::read_to_string(&file).unwrap();
        assert!(!stored.contains(&token), "the file holds no working token");
        assert!(stored.contains(&token_key(&token)));
        reopened.remove(&token);
        assert!(
            Sessions::open(Some(file.clone()), Duration::from_secs(3600))
                .get(&token)
                .is_none()
        );
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt as _;
            let mode = std::fs::metadata(&file).unwrap().permissions().mode();
            assert_eq!(mode & 0o777, 0o600);
        }
        let short = Sessions::open(None, Duration::ZERO);
        let token = short
            .create("vic".into(), Role::Viewer, "c2".into())
            .unwrap();
        assert!(
            short.get(&token).is_none(),
            "a zero-length session has expired"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_limiter_counts_attempts_per_key_in_a_window_before_they_are_checked() {
        let limiter = LoginLimiter::default();
        let keys = [("user:ada".to_owned(), 2), ("ip:1".to_owned(), 10)];
        assert!(limiter.admit(&keys).is_ok());
        assert!(limiter.admit(&keys).is_ok());
        let wait = limiter.admit(&keys).unwrap_err();
        assert!((1..=60).contains(&wait), "{wait}");
        // A success is forgiven: ada may try again.
        limiter.forgive(&keys);
        assert!(limiter.admit(&keys).is_ok());
        // Another account from the same address is not held up by ada's attempts.
        assert!(
            limiter
                .admit(&[("user:bob".to_owned(), 2), ("ip:1".to_owned(), 10)])
                .is_ok()
        );
    }

    #[test]
    fn a_burst_of_simultaneous_attempts_gets_no_more_than_the_allowance() {
        let limiter = LoginLimiter::default();
        let keys = [("user:ada".to_owned(), LOGIN_FAILURES_PER_ACCOUNT)];
        let admitted = std::thread::scope(|scope| {
            let handles: Vec<_> = (0..24)
                .map(|_| scope.spawn(|| limiter.admit(&keys).is_ok()))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().unwrap())
                .filter(|ok| *ok)
                .count()
        });
        assert_eq!(admitted, LOGIN_FAILURES_PER_ACCOUNT);
    }

    #[test]
    fn logged_input_is_clipped_and_escaped() {
        assert_eq!(clip("ada"), "\"ada\"");
        let long = "x".repeat(1_000_000);
        let clipped = clip(&long);
        assert!(clipped.len() < 80, "{}", clipped.len());
        assert!(clipped.ends_with('…'));
        assert_eq!(clip("a\nb"), "\"a\\nb\"", "newlines cannot forge log lines");
    }

    #[test]
    fn only_addresses_localhost_and_allowed_origins_are_this_servers_hosts() {
        let allowed = vec!["https://lab.example.org".to_owned()];
        for host in [
            "127.0.0.1:3000",
            "[::1]:3000",
            "10.0.0.7",
            "localhost:3000",
            "lab.example.org",
        ] {
            assert!(host_allowed(host, &allowed), "{host}");
        }
        for host in [
            "evil.example.com:3000",
            "127.0.0.1.evil.com",
            "",
            "lab.example.org.evil:80",
        ] {
            assert!(!host_allowed(host, &allowed), "{host}");
        }
    }
}
