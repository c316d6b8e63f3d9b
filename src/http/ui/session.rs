//! Dashboard sign-in: a form that exchanges a bearer token for a session cookie.
//!
//! While no token is active the dashboard is open (and says so on every page).
//! Otherwise every `/ui` route but the login form and the static assets needs a
//! session: `POST /ui/login` with a valid admin or worker token (run-scoped
//! tokens are refused: they may read one run, and the dashboard shows all of
//! them) creates one, and the browser gets a random session id in an `HttpOnly`,
//! `SameSite=Strict` cookie scoped to `/ui`. The token itself travels only in
//! that POST body: never in a URL, a cookie or a log line.
//!
//! Sessions live in memory: the map holds the token's id, not the token, and
//! each request re-checks that the token is still active (through the
//! authenticator's cache), so a revoked token's sessions end within
//! `--auth-cache-ms`. A restart ends every session (people sign in again);
//! nothing about sessions is stored in the database. Sessions also end after
//! [`SESSION_LIFETIME`], and at most [`MAX_SESSIONS`] exist (the oldest go first).

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use std::net::SocketAddr;

use axum::extract::{ConnectInfo, Extension, Form, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Redirect, Response};
use serde::Deserialize;

use super::html::{esc, Viewer};
use super::{page_response, UiState};
use crate::http::limits::{too_many_requests, Client};
use crate::http::Problem;
use crate::service::auth::Identity;

/// Name of the session cookie.
pub const COOKIE: &str = "apprentice_session";
/// How long a session lasts after sign-in.
pub const SESSION_LIFETIME: Duration = Duration::from_secs(12 * 3600);
/// Sessions kept at most.
pub const MAX_SESSIONS: usize = 10_000;

/// The signed-in sessions: random id → token id.
#[derive(Debug, Default)]
pub struct Sessions {
    map: Mutex<HashMap<String, Session>>,
}

#[derive(Debug, Clone, Copy)]
struct Session {
    token_id: i64,
    created: Instant,
}

impl Sessions {
    /// A new session for `token_id`; returns its id (32 random bytes in hex).
    fn create(&self, token_id: i64) -> Result<String, Problem> {
        let mut bytes = [0u8; 32];
        getrandom::fill(&mut bytes).map_err(|e| {
            tracing::error!(error = %e, "no randomness for a session id");
            Problem::for_status(StatusCode::INTERNAL_SERVER_ERROR)
        })?;
        let id: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
        let now = Instant::now();
        let mut map = self.map.lock().unwrap_or_else(|e| e.into_inner());
        map.retain(|_, s| now.duration_since(s.created) < SESSION_LIFETIME);
        while map.len() >= MAX_SESSIONS {
            let oldest = map
                .iter()
                .min_by_key(|(_, s)| s.created)
                .map(|(id, _)| id.clone());
            match oldest {
                Some(oldest) => map.remove(&oldest),
                None => break,
            };
        }
        map.insert(
            id.clone(),
            Session {
                token_id,
                created: now,
            },
        );
        Ok(id)
    }

    /// The token id of a live session.
    fn token_of(&self, id: &str) -> Option<i64> {
        let mut map = self.map.lock().unwrap_or_else(|e| e.into_inner());
        match map.get(id) {
            Some(s) if s.created.elapsed() < SESSION_LIFETIME => Some(s.token_id),
            Some(_) => {
                map.remove(id);
                None
            }
            None => None,
        }
    }

    fn remove(&self, id: &str) {
        self.map
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(id);
    }
}

/// Whether a form post comes from another site (login CSRF: a foreign page
/// signing the browser in with the attacker's token): the browser says so in
/// `Sec-Fetch-Site`, or an `Origin` names another host than `Host`.
fn is_cross_site(headers: &HeaderMap) -> bool {
    let header = |name: &str| headers.get(name).and_then(|v| v.to_str().ok());
    if let Some(site) = header("sec-fetch-site") {
        return !matches!(site, "same-origin" | "none");
    }
    match (header("origin"), header("host")) {
        (Some(origin), Some(host)) => {
            origin.split_once("://").map(|(_, authority)| authority) != Some(host)
        }
        (Some(_), None) => true,
        (None, _) => false,
    }
}

/// The session id of the request's cookie.
fn session_cookie(headers: &HeaderMap) -> Option<&str> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|pair| pair.trim().split_once('='))
        .find(|(name, _)| *name == COOKIE)
        .map(|(_, value)| value)
}

/// Middleware over every `/ui` route: lets the login form and the assets
/// through, otherwise finds the viewer (open, or the session's token) and puts
/// it in the request's extensions; without a valid session a page request is
/// redirected to the login form and a `/ui/api` request answered 401.
pub async fn require_viewer(
    State(ui): State<UiState>,
    mut request: Request,
    next: Next,
) -> Response {
    let path = request.uri().path();
    if path == "/ui/login" || path.starts_with("/ui/assets/") {
        return next.run(request).await;
    }
    let viewer = match viewer_of(&ui, request.headers()).await {
        Ok(Some(viewer)) => viewer,
        Ok(None) if path.starts_with("/ui/api/") => {
            return Problem::new(
                StatusCode::UNAUTHORIZED,
                "unauthorized",
                "sign in at /ui/login first",
            )
            .into_response()
        }
        Ok(None) => return Redirect::to("/ui/login").into_response(),
        Err(problem) => return problem.into_response(),
    };
    request.extensions_mut().insert(viewer);
    next.run(request).await
}

/// The viewer of a request: `Open` with no active token, the session's token
/// if it is still active, else `None`.
async fn viewer_of(ui: &UiState, headers: &HeaderMap) -> Result<Option<Viewer>, Problem> {
    let authenticator = &ui.guard.authenticator;
    if authenticator.identify(None).await? == Identity::Open {
        return Ok(Some(Viewer::Open));
    }
    let Some(token_id) = session_cookie(headers).and_then(|id| ui.sessions.token_of(id)) else {
        return Ok(None);
    };
    Ok(authenticator
        .active_principal(token_id)
        .await?
        .map(|principal| Viewer::Token {
            token_id,
            role: principal.role.as_str(),
        }))
}

/// `GET /ui/login`: the sign-in form.
pub async fn login_form(State(ui): State<UiState>) -> Result<Response, Problem> {
    if ui.guard.authenticator.identify(None).await? == Identity::Open {
        return Ok(Redirect::to("/ui").into_response());
    }
    Ok(login_page(StatusCode::OK, None))
}

/// The form body of `POST /ui/login`.
#[derive(Debug, Deserialize)]
pub struct LoginForm {
    token: String,
}

/// `POST /ui/login`: a valid admin or worker token starts a session (303 to
/// the dashboard with the cookie); anything else shows the form again (401/403).
/// Attempts count against the client address's rate limit.
pub async fn login(
    State(ui): State<UiState>,
    peer: Option<Extension<ConnectInfo<SocketAddr>>>,
    headers: HeaderMap,
    Form(form): Form<LoginForm>,
) -> Result<Response, Problem> {
    if is_cross_site(&headers) {
        return Ok(login_page(
            StatusCode::FORBIDDEN,
            Some("sign in from this dashboard's own form (a cross-site sign-in is refused)"),
        ));
    }
    if let (Some(limiter), Some(peer)) = (&ui.guard.rate_limiter, peer) {
        if let Err(retry_after) = limiter.take(Client::Address(peer.0 .0.ip()), Instant::now()) {
            return Ok(too_many_requests(limiter.limit(), retry_after));
        }
    }
    let principal = match ui
        .guard
        .authenticator
        .identify(Some(form.token.trim()))
        .await?
    {
        Identity::Open => return Ok(Redirect::to("/ui").into_response()),
        Identity::Token(principal) => principal,
        Identity::Missing | Identity::Unknown => {
            return Ok(login_page(
                StatusCode::UNAUTHORIZED,
                Some("unknown or revoked token"),
            ))
        }
    };
    if principal.scope.is_some() {
        return Ok(login_page(
            StatusCode::FORBIDDEN,
            Some("a run-scoped token cannot open the dashboard (it shows every run); use an unscoped admin or worker token"),
        ));
    }
    let session = ui.sessions.create(principal.token_id)?;
    tracing::info!(
        token_id = principal.token_id,
        role = principal.role.as_str(),
        "dashboard sign-in"
    );
    let mut response = Redirect::to("/ui").into_response();
    let cookie = format!(
        "{COOKIE}={session}; Path=/ui; HttpOnly; SameSite=Strict; Max-Age={}",
        SESSION_LIFETIME.as_secs()
    );
    response.headers_mut().insert(
        header::SET_COOKIE,
        HeaderValue::from_str(&cookie)
            .map_err(|_| Problem::for_status(StatusCode::INTERNAL_SERVER_ERROR))?,
    );
    Ok(response)
}

/// `POST /ui/logout`: ends the session and clears the cookie.
pub async fn logout(State(ui): State<UiState>, headers: HeaderMap) -> Response {
    if let Some(id) = session_cookie(&headers) {
        ui.sessions.remove(id);
    }
    let mut response = Redirect::to("/ui/login").into_response();
    response.headers_mut().insert(
        header::SET_COOKIE,
        HeaderValue::from_static(
            "apprentice_session=; Path=/ui; HttpOnly; SameSite=Strict; Max-Age=0",
        ),
    );
    response
}

fn login_page(status: StatusCode, error: Option<&str>) -> Response {
    let error = error
        .map(|e| format!("<p id=\"login-error\" class=\"warn\">{}</p>", esc(e)))
        .unwrap_or_default();
    let body = format!(
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\">\
         <title>sign in · apprentice</title>\
         <link rel=\"stylesheet\" href=\"/ui/assets/dashboard.css\"></head><body>\
         <main class=\"login\"><h1>apprentice dashboard</h1>\
         <p>This server requires a token. Paste an admin or worker token \
         (<code>apprentice token create</code>); the dashboard only reads.</p>{error}\
         <form method=\"post\" action=\"/ui/login\">\
         <input type=\"password\" name=\"token\" id=\"token\" autocomplete=\"off\" \
         placeholder=\"apt_…\" required>\
         <button type=\"submit\" id=\"sign-in\">sign in</button></form></main></body></html>"
    );
    page_response(status, body)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_session_cookie_is_found_among_others() {
        let mut headers = HeaderMap::new();
        assert_eq!(session_cookie(&headers), None);
        headers.insert(
            header::COOKIE,
            HeaderValue::from_static("a=1; apprentice_session=abc ; b=2"),
        );
        assert_eq!(session_cookie(&headers), Some("abc"));
    }

    #[test]
    fn cross_site_sign_ins_are_told_apart() {
        let with = |pairs: &[(&'static str, &'static str)]| {
            let mut headers = HeaderMap::new();
            for (name, value) in pairs {
                headers.insert(*name, HeaderValue::from_static(value));
            }
            is_cross_site(&headers)
        };
        assert!(!with(&[]));
        assert!(!with(&[("sec-fetch-site", "same-origin")]));
        assert!(with(&[("sec-fetch-site", "cross-site")]));
        assert!(with(&[("sec-fetch-site", "same-site")]));
        assert!(!with(&[
            ("origin", "http://127.0.0.1:8080"),
            ("host", "127.0.0.1:8080")
        ]));
        assert!(with(&[
            ("origin", "https://evil.example"),
            ("host", "127.0.0.1:8080")
        ]));
        assert!(with(&[("origin", "null"), ("host", "127.0.0.1:8080")]));
    }

    #[test]
    fn sessions_are_random_and_removable() {
        let sessions = Sessions::default();
        let a = sessions.create(7).unwrap();
        let b = sessions.create(7).unwrap();
        assert_ne!(a, b);
        assert_eq!(a.len(), 64);
        assert_eq!(sessions.token_of(&a), Some(7));
        sessions.remove(&a);
        assert_eq!(sessions.token_of(&a), None);
        assert_eq!(sessions.token_of(&b), Some(7));
        assert_eq!(sessions.token_of("guess"), None);
    }
}
