//! The browser's calls of the JSON API (`fetch`, same-origin, so the session cookie and the
//! Origin header go along). Only ever called from event handlers and effects, which run in
//! the browser.

use serde::Serialize;
use serde::de::DeserializeOwned;
use wasm_bindgen::JsCast;
use wasm_bindgen_futures::JsFuture;

use crate::wire::ApiError;

/// Why a call failed: the server's error, or the network's.
#[derive(Debug, Clone, PartialEq)]
pub struct Failure {
    pub status: u16,
    pub error: ApiError,
}

impl Failure {
    fn network(message: String) -> Self {
        Self {
            status: 0,
            error: ApiError {
                error: message,
                field: None,
            },
        }
    }

    /// The call was abandoned on purpose ([`call_until`]'s signal fired).
    pub fn is_cancelled(&self) -> bool {
        self.status == 0 && self.error.error.contains("AbortError")
    }

    /// What to show: the server's message (it names the field).
    pub fn message(&self) -> String {
        self.error.error.clone()
    }
}

fn js_error(value: wasm_bindgen::JsValue) -> Failure {
    // A DOMException (an aborted fetch is an `AbortError`) stringifies to "{}": read its name
    // and message instead.
    let field = |name: &str| {
        js_sys::Reflect::get(&value, &wasm_bindgen::JsValue::from_str(name))
            .ok()
            .and_then(|v| v.as_string())
            .filter(|v| !v.is_empty())
    };
    let message = value
        .as_string()
        .or_else(|| match (field("name"), field("message")) {
            (Some(name), Some(message)) => Some(format!("{name}: {message}")),
            (name, message) => name.or(message),
        })
        .or_else(|| {
            js_sys::JSON::stringify(&value)
                .ok()
                .and_then(|s| s.as_string())
        })
        .unwrap_or_else(|| "network error".to_owned());
    Failure::network(message)
}

async fn send(
    method: &str,
    path: &str,
    body: Option<String>,
) -> Result<web_sys::Response, Failure> {
    send_until(method, path, body, None).await
}

/// As [`send`], abandoned when `signal` fires (the browser then closes the request, and the
/// server stops the work it was doing for it).
async fn send_until(
    method: &str,
    path: &str,
    body: Option<String>,
    signal: Option<&web_sys::AbortSignal>,
) -> Result<web_sys::Response, Failure> {
    let init = web_sys::RequestInit::new();
    init.set_method(method);
    if let Some(signal) = signal {
        init.set_signal(Some(signal));
    }
    if let Some(body) = &body {
        init.set_body(&wasm_bindgen::JsValue::from_str(body));
    }
    let request = web_sys::Request::new_with_str_and_init(path, &init).map_err(js_error)?;
    if body.is_some() {
        request
            .headers()
            .set("content-type", "application/json")
            .map_err(js_error)?;
    }
    let window = web_sys::window().ok_or_else(|| Failure::network("no window".into()))?;
    let response: web_sys::Response = JsFuture::from(window.fetch_with_request(&request))
        .await
        .map_err(js_error)?
        .dyn_into()
        .map_err(js_error)?;
    if response.ok() {
        return Ok(response);
    }
    let status = response.status();
    let text = match response.text() {
        Ok(promise) => JsFuture::from(promise)
            .await
            .ok()
            .and_then(|t| t.as_string()),
        Err(_) => None,
    }
    .unwrap_or_default();
    let error = serde_json::from_str(&text).unwrap_or(ApiError {
        error: format!("{status} {text}"),
        field: None,
    });
    Err(Failure { status, error })
}

async fn json<T: DeserializeOwned>(response: web_sys::Response) -> Result<T, Failure> {
    let text = JsFuture::from(response.text().map_err(js_error)?)
        .await
        .map_err(js_error)?
        .as_string()
        .unwrap_or_default();
    serde_json::from_str(&text).map_err(|e| Failure::network(format!("bad answer: {e}")))
}

/// `GET path` as JSON.
pub async fn get<T: DeserializeOwned>(path: &str) -> Result<T, Failure> {
    json(send("GET", path, None).await?).await
}

/// `GET path` as bytes.
pub async fn get_bytes(path: &str) -> Result<Vec<u8>, Failure> {
    let response = send("GET", path, None).await?;
    let buffer = JsFuture::from(response.array_buffer().map_err(js_error)?)
        .await
        .map_err(js_error)?;
    Ok(js_sys::Uint8Array::new(&buffer).to_vec())
}

/// `method path` with a JSON body, answered with JSON.
pub async fn call<T: DeserializeOwned>(
    method: &str,
    path: &str,
    body: &impl Serialize,
) -> Result<T, Failure> {
    let body = serde_json::to_string(body).map_err(|e| Failure::network(e.to_string()))?;
    json(send(method, path, Some(body)).await?).await
}

/// As [`call`], abandoned when `signal` fires (an operator cancelling a long preview): the
/// failure then has status 0 and [`Failure::is_cancelled`].
pub async fn call_until<T: DeserializeOwned>(
    method: &str,
    path: &str,
    body: &impl Serialize,
    signal: &web_sys::AbortSignal,
) -> Result<T, Failure> {
    let body = serde_json::to_string(body).map_err(|e| Failure::network(e.to_string()))?;
    json(send_until(method, path, Some(body), Some(signal)).await?).await
}

/// `method path` with a JSON body, ignoring the answer's body.
pub async fn call_unit(method: &str, path: &str, body: &impl Serialize) -> Result<(), Failure> {
    let body = serde_json::to_string(body).map_err(|e| Failure::network(e.to_string()))?;
    send(method, path, Some(body)).await.map(|_| ())
}
