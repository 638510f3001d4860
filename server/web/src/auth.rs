//! Logins, sessions, roles, the Origin check and the login rate limit.
//!
//! A login sets `scoopnet_session`, an HttpOnly, SameSite=Strict cookie holding a random
//! 256-bit token; the server keeps the token's account, role and expiry in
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

#[derive(Debug, Clone, Serialize, Deserialize)]
struct Session {
    user: String,
    role: Role,
    /// Seconds since the Unix epoch.
    expires_unix_s: u64,
}

fn now_unix_s() -> u64 {
    scoopnet_world::clock::unix_us() / 1_000_000
}

/// Logged-in sessions by token, kept in `data_dir/sessions.json` (mode 0600) so that a server
/// restart does not log everyone out.
pub struct Sessions {
    map: Mutex<HashMap<String, Session>>,
    ttl: Duration,
    file: Option<PathBuf>,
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

    fn create(&self, user: String, role: Role) -> anyhow::Result<String> {
        let mut bytes = [0u8; 32];
        getrandom::fill(&mut bytes).map_err(|e| anyhow::anyhow!("no randomness: {e}"))?;
        let token: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
        let mut map = self.map.lock().expect("sessions");
        let now = now_unix_s();
        map.retain(|_, s| s.expires_unix_s > now);
        map.insert(
            token.clone(),
            Session {
                user,
                role,
                expires_unix_s: now + self.ttl.as_secs(),
            },
        );
        self.save(&map);
        Ok(token)
    }

    fn get(&self, token: &str) -> Option<Session> {
        let map = self.map.lock().expect("sessions");
        map.get(token)
            .filter(|s| s.expires_unix_s > now_unix_s())
            .cloned()
    }

    fn remove(&self, token: &str) {
        let mut map = self.map.lock().expect("sessions");
        if map.remove(token).is_some() {
            self.save(&map);
        }
    }

    fn ttl(&self) -> Duration {
        self.ttl
    }
}

/// Sliding-window counts of failed logins, by client address and by account name.
#[derive(Default)]
pub struct LoginLimiter {
    failures: Mutex<HashMap<String, VecDeque<Instant>>>,
}

impl LoginLimiter {
    /// `Err(seconds to wait)` when any key is over its allowance.
    fn check(&self, keys: &[(String, usize)]) -> Result<(), u64> {
        let mut map = self.failures.lock().expect("login limiter");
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
        if wait > 0 { Err(wait) } else { Ok(()) }
    }

    fn fail(&self, keys: &[(String, usize)]) {
        let mut map = self.failures.lock().expect("login limiter");
        for (key, _) in keys {
            map.entry(key.clone())
                .or_default()
                .push_back(Instant::now());
        }
    }
}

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
        let session = session_token(&parts.headers)
            .and_then(|token| state.sessions.get(&token))
            .ok_or_else(|| {
                ApiFailure::new(StatusCode::UNAUTHORIZED, Some("session"), "log in first")
            })?;
        Ok(Viewer {
            user: session.user,
            role: session.role,
        })
    }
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

fn session_cookie(token: &str, max_age: Duration) -> HeaderValue {
    HeaderValue::from_str(&format!(
        "{SESSION_COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/; Max-Age={}",
        max_age.as_secs()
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
    let keys = [
        (
            format!("ip:{}", ip.map(|ip| ip.to_string()).unwrap_or_default()),
            LOGIN_FAILURES_PER_ADDRESS,
        ),
        (
            format!("user:{}", body.username),
            LOGIN_FAILURES_PER_ACCOUNT,
        ),
    ];
    if let Err(wait_s) = state.login_limiter.check(&keys) {
        tracing::warn!(target: "audit", user = body.username, ?ip, "login refused: too many failures");
        let mut response = ApiFailure::new(
            StatusCode::TOO_MANY_REQUESTS,
            Some("username"),
            format!("too many failed logins; try again in {wait_s} s"),
        )
        .into_response();
        response
            .headers_mut()
            .insert(header::RETRY_AFTER, HeaderValue::from(wait_s));
        return Ok(response);
    }
    let users_file: PathBuf = state.config.users_file.clone();
    let (name, password) = (body.username.clone(), body.password);
    // Argon2 costs tens of milliseconds: off the async runtime.
    let verified = tokio::task::spawn_blocking(move || {
        Users::load(&users_file).map(|users| users.and_then(|u| u.verify(&name, &password)))
    })
    .await
    .map_err(|e| ApiFailure::internal(format!("login check: {e}")))?
    .map_err(|e| ApiFailure::internal(format!("reading the users file: {e:#}")))?;
    let Some(role) = verified else {
        state.login_limiter.fail(&keys);
        tracing::warn!(target: "audit", user = body.username, ?ip, "login failed");
        return Err(ApiFailure::new(
            StatusCode::UNAUTHORIZED,
            Some("password"),
            "wrong username or password",
        ));
    };
    let role = Role::from(role);
    let token = state
        .sessions
        .create(body.username.clone(), role)
        .map_err(|e| ApiFailure::internal(e.to_string()))?;
    tracing::info!(target: "audit", user = body.username, ?role, ?ip, "logged in");
    let mut response = axum::Json(Me {
        user: body.username,
        role,
    })
    .into_response();
    response.headers_mut().insert(
        header::SET_COOKIE,
        session_cookie(&token, state.sessions.ttl()),
    );
    Ok(response)
}

/// `POST /api/logout`: ends the session and clears the cookie.
pub async fn logout(State(state): State<WebState>, headers: HeaderMap) -> Response {
    if let Some(token) = session_token(&headers) {
        state.sessions.remove(&token);
    }
    let mut response = StatusCode::NO_CONTENT.into_response();
    response
        .headers_mut()
        .insert(header::SET_COOKIE, session_cookie("", Duration::ZERO));
    response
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

/// Refuses mutating requests and websocket upgrades whose `Origin` is neither this server
/// nor one of `allowed_origins`. (Requests without an Origin come from non-browser clients,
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
    if let Some(origin) = request.headers().get(header::ORIGIN) {
        let origin = origin.to_str().unwrap_or("");
        let host = request
            .headers()
            .get(header::HOST)
            .and_then(|h| h.to_str().ok())
            .unwrap_or("");
        let own = [format!("http://{host}"), format!("https://{host}")];
        let allowed = own.iter().any(|o| o == origin)
            || state.config.allowed_origins.iter().any(|o| o == origin);
        if !allowed {
            tracing::warn!(target: "audit", origin, path = %request.uri().path(), "cross-origin request refused");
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sessions_survive_a_reopen_and_expire() {
        let dir = std::env::temp_dir().join(format!("scoopnet-sessions-{}", std::process::id()));
        let file = dir.join("sessions.json");
        let _ = std::fs::remove_dir_all(&dir);
        let sessions = Sessions::open(Some(file.clone()), Duration::from_secs(3600));
        let token = sessions.create("ada".into(), Role::Operator).unwrap();
        assert_eq!(token.len(), 64);
        let reopened = Sessions::open(Some(file.clone()), Duration::from_secs(3600));
        let session = reopened.get(&token).expect("kept across a restart");
        assert_eq!(
            (session.user.as_str(), session.role),
            ("ada", Role::Operator)
        );
        assert!(reopened.get("not-a-token").is_none());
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
        let token = short.create("vic".into(), Role::Viewer).unwrap();
        assert!(
            short.get(&token).is_none(),
            "a zero-length session has expired"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_limiter_counts_failures_per_key_in_a_window() {
        let limiter = LoginLimiter::default();
        let keys = [("user:ada".to_owned(), 2), ("ip:1".to_owned(), 10)];
        assert!(limiter.check(&keys).is_ok());
        limiter.fail(&keys);
        assert!(limiter.check(&keys).is_ok());
        limiter.fail(&keys);
        let wait = limiter.check(&keys).unwrap_err();
        assert!((1..=60).contains(&wait), "{wait}");
        // Another account from the same address is not held up by ada's failures.
        assert!(
            limiter
                .check(&[("user:bob".to_owned(), 2), ("ip:1".to_owned(), 10)])
                .is_ok()
        );
    }
}
