//! The guard in front of `/v1`: bearer-token authentication, roles, run scopes
//! and the rate limit. Health, metrics and `/openapi.json` are not guarded.
//!
//! With no active token every request is let through. Otherwise:
//! - 401 (with `WWW-Authenticate: Bearer`) without a token or with an unknown or
//!   revoked one;
//! - 403 when a worker token calls an admin route: workers may read (every GET,
//!   and the stateless decode, encode, map and predict POSTs) and ask, tell, heartbeat and fail; every other
//!   method or route (creating tasks, demonstrations, models and runs, and any
//!   future delete) needs an admin token;
//! - 403 when a run-scoped worker token leaves its run: it may use the routes
//!   under `/v1/runs/{its run}` and read its run's task (`/v1/tasks/{task}`, its
//!   demonstrations and models, decode), but not list tasks nor the task's runs.
//!
//! The rate limit takes one request from the bucket of the token, or of the
//! client's IP address for requests without a valid token (so guessing tokens
//! is limited too), before the 401/403 checks.

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::sync::Arc;
use std::time::Instant;

use axum::extract::{ConnectInfo, MatchedPath, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::limits::{too_many_requests, Client, RateLimiter};
use super::Problem;
use crate::service::auth::{Authenticator, Identity, Principal, Role, RunScope};

/// What the guard checks requests with.
#[derive(Debug, Clone)]
pub struct Guard {
    /// Identifies the bearer token of a request.
    pub authenticator: Arc<Authenticator>,
    /// The per-client rate limit, if one is configured.
    pub rate_limiter: Option<Arc<RateLimiter>>,
}

/// POST routes a worker token may call (every other non-GET route is admin-only).
const WORKER_POSTS: &[&str] = &[
    "/v1/runs/{run_id}/ask",
    "/v1/runs/{run_id}/trials/{trial_id}/tell",
    "/v1/runs/{run_id}/trials/{trial_id}/fail",
    "/v1/runs/{run_id}/trials/{trial_id}/heartbeat",
    "/v1/tasks/{task_id}/models/{model_id}/decode",
    "/v1/tasks/{task_id}/models/{model_id}/encode",
    "/v1/tasks/{task_id}/models/{model_id}/map",
    "/v1/tasks/{task_id}/models/{model_id}/perception/{perception_id}/predict",
];

/// Task routes a run-scoped token may not read although they name its task.
const OUTSIDE_RUN_SCOPE: &[&str] = &["/v1/tasks/{task_id}/runs"];

/// Middleware: authenticates, rate-limits and authorizes `/v1` requests.
pub async fn guard(State(guard): State<Guard>, request: Request, next: Next) -> Response {
    let path = request.uri().path();
    if path != "/v1" && !path.starts_with("/v1/") {
        return next.run(request).await;
    }
    let identity = match guard
        .authenticator
        .identify(bearer_token(request.headers()))
        .await
    {
        Ok(identity) => identity,
        Err(error) => return Problem::from(error).into_response(),
    };
    if let Some(limiter) = &guard.rate_limiter {
        let client = match identity {
            Identity::Token(principal) => Client::Token(principal.token_id),
            _ => Client::Address(peer_address(&request)),
        };
        if let Err(retry_after) = limiter.take(client, Instant::now()) {
            return too_many_requests(limiter.limit(), retry_after);
        }
    }
    match identity {
        Identity::Open => {}
        Identity::Missing => {
            return unauthorized(
                "this server requires a token: send Authorization: Bearer <token>",
                "Bearer realm=\"apprentice\"",
            )
        }
        Identity::Unknown => {
            return unauthorized(
                "unknown or revoked token",
                "Bearer realm=\"apprentice\", error=\"invalid_token\"",
            )
        }
        Identity::Token(principal) => {
            let route = request
                .extensions()
                .get::<MatchedPath>()
                .map(|m| m.as_str());
            if let Err(detail) = authorize(principal, request.method(), route, path) {
                return forbidden(detail);
            }
        }
    }
    next.run(request).await
}

/// The token of an `Authorization: Bearer <token>` header.
fn bearer_token(headers: &HeaderMap) -> Option<&str> {
    let value = headers.get(header::AUTHORIZATION)?.to_str().ok()?;
    let (scheme, token) = value.trim().split_once(' ')?;
    let token = token.trim();
    (scheme.eq_ignore_ascii_case("bearer") && !token.is_empty()).then_some(token)
}

fn peer_address(request: &Request) -> IpAddr {
    request
        .extensions()
        .get::<ConnectInfo<SocketAddr>>()
        .map_or(IpAddr::V4(Ipv4Addr::UNSPECIFIED), |c| c.0.ip())
}

/// Whether `principal` may call `method` on the matched `route` (the route
/// template, `None` for unrouted paths) at `path`; `Err` explains a refusal.
fn authorize(
    principal: Principal,
    method: &Method,
    route: Option<&str>,
    path: &str,
) -> Result<(), String> {
    let reads = method == Method::GET || method == Method::HEAD;
    let worker_post = method == Method::POST && route.is_some_and(|r| WORKER_POSTS.contains(&r));
    if principal.role == Role::Worker && !reads && !worker_post {
        return Err(format!(
            "a worker token may read and ask/tell/heartbeat/fail; {method} here needs an admin token"
        ));
    }
    match (principal.scope, route) {
        (Some(scope), Some(route)) if !in_scope(scope, route, path) => Err(format!(
            "this token is limited to run {} (and reading its task)",
            scope.run_id
        )),
        _ => Ok(()),
    }
}

/// Whether a request to `route` at `path` stays within `scope`.
fn in_scope(scope: RunScope, route: &str, path: &str) -> bool {
    if let Some(run_id) = path_id(route, path, "{run_id}") {
        return run_id == Some(scope.run_id);
    }
    if let Some(task_id) = path_id(route, path, "{task_id}") {
        return scope.task_id.is_some()
            && task_id == scope.task_id
            && !OUTSIDE_RUN_SCOPE.contains(&route);
    }
    false
}

/// The value of the path parameter `name` (e.g. `{run_id}`): `None` when the
/// route has no such parameter, `Some(None)` when its value is not an id.
fn path_id(route: &str, path: &str, name: &str) -> Option<Option<i64>> {
    route
        .split('/')
        .zip(path.split('/'))
        .find(|(template, _)| *template == name)
        .map(|(_, value)| value.parse().ok())
}

fn unauthorized(detail: &str, challenge: &'static str) -> Response {
    let mut response =
        Problem::new(StatusCode::UNAUTHORIZED, "unauthorized", detail).into_response();
    response.headers_mut().insert(
        header::WWW_AUTHENTICATE,
        HeaderValue::from_static(challenge),
    );
    response
}

fn forbidden(detail: String) -> Response {
    let mut response = Problem::new(StatusCode::FORBIDDEN, "forbidden", detail).into_response();
    response.headers_mut().insert(
        header::WWW_AUTHENTICATE,
        HeaderValue::from_static("Bearer realm=\"apprentice\", error=\"insufficient_scope\""),
    );
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    fn worker(scope: Option<RunScope>) -> Principal {
        Principal {
            token_id: 1,
            role: Role::Worker,
            scope,
        }
    }

    #[test]
    fn bearer_tokens_are_read_from_the_authorization_header() {
        let mut headers = HeaderMap::new();
        assert_eq!(bearer_token(&headers), None);
        headers.insert(
            header::AUTHORIZATION,
            HeaderValue::from_static("bearer  apt_x "),
        );
        assert_eq!(bearer_token(&headers), Some("apt_x"));
        headers.insert(
            header::AUTHORIZATION,
            HeaderValue::from_static("Basic apt_x"),
        );
        assert_eq!(bearer_token(&headers), None);
        headers.insert(header::AUTHORIZATION, HeaderValue::from_static("Bearer"));
        assert_eq!(bearer_token(&headers), None);
    }

    #[test]
    fn workers_read_and_work_admins_do_everything() {
        let admin = Principal {
            token_id: 2,
            role: Role::Admin,
            scope: None,
        };
        let tell = "/v1/runs/{run_id}/trials/{trial_id}/tell";
        let create = "/v1/tasks/{task_id}/runs";
        assert!(authorize(
            worker(None),
            &Method::POST,
            Some(tell),
            "/v1/runs/3/trials/4/tell"
        )
        .is_ok());
        assert!(authorize(worker(None), &Method::GET, Some(create), "/v1/tasks/1/runs").is_ok());
        assert!(authorize(
            worker(None),
            &Method::POST,
            Some(create),
            "/v1/tasks/1/runs"
        )
        .is_err());
        assert!(authorize(
            worker(None),
            &Method::DELETE,
            Some("/v1/runs/{run_id}"),
            "/v1/runs/1"
        )
        .is_err());
        assert!(authorize(worker(None), &Method::POST, None, "/v1/nowhere").is_err());
        assert!(authorize(admin, &Method::POST, Some(create), "/v1/tasks/1/runs").is_ok());
        assert!(authorize(
            admin,
            &Method::DELETE,
            Some("/v1/runs/{run_id}"),
            "/v1/runs/1"
        )
        .is_ok());
    }

    #[test]
    fn run_scoped_tokens_stay_on_their_run_and_its_task() {
        let scoped = worker(Some(RunScope {
            run_id: 5,
            task_id: Some(2),
        }));
        let ask = "/v1/runs/{run_id}/ask";
        assert!(authorize(scoped, &Method::POST, Some(ask), "/v1/runs/5/ask").is_ok());
        assert!(authorize(scoped, &Method::POST, Some(ask), "/v1/runs/6/ask").is_err());
        // Only the decimal id itself: an encoded or odd form is refused, not decoded.
        assert!(authorize(scoped, &Method::POST, Some(ask), "/v1/runs/%35/ask").is_err());
        assert!(authorize(
            scoped,
            &Method::GET,
            Some("/v1/runs/{run_id}/trials/{trial_id}"),
            "/v1/runs/5/trials/9"
        )
        .is_ok());
        assert!(authorize(
            scoped,
            &Method::GET,
            Some("/v1/tasks/{task_id}"),
            "/v1/tasks/2"
        )
        .is_ok());
        assert!(authorize(
            scoped,
            &Method::GET,
            Some("/v1/tasks/{task_id}"),
            "/v1/tasks/3"
        )
        .is_err());
        assert!(authorize(
            scoped,
            &Method::GET,
            Some("/v1/tasks/{task_id}/runs"),
            "/v1/tasks/2/runs"
        )
        .is_err());
        assert!(authorize(scoped, &Method::GET, Some("/v1/tasks"), "/v1/tasks").is_err());
        // Unrouted paths fall through to 404.
        assert!(authorize(scoped, &Method::GET, None, "/v1/nowhere").is_ok());
    }
}
