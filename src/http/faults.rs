//! Fault injection for black-box tests (`--fault-injection`; never mounted
//! otherwise): requests that panic where real bugs would, so tests can check
//! that a panic answers 500 problem+json and the server keeps serving, and a
//! request whose blocking work outlives its timeout, so tests can check the
//! work stops.

use axum::extract::{Path, State};
use axum::routing::post;
use axum::Router;

use super::Problem;
use crate::service::{App, FaultSite};

pub(super) fn router() -> Router<App> {
    Router::new()
        .route("/v1/faults/panic/{site}", post(panic_at))
        .route("/v1/faults/stall", post(stall))
}

/// Blocking work that runs until the request is gone (its timeout).
async fn stall(State(app): State<App>) -> Result<(), Problem> {
    Ok(app.injected_stall().await?)
}

/// Panics in the handler (`handler`) or in blocking work (`blocking`).
async fn panic_at(State(app): State<App>, Path(site): Path<String>) -> Result<(), Problem> {
    let site = match site.as_str() {
        "handler" => FaultSite::Handler,
        "blocking" => FaultSite::BlockingWork,
        _ => {
            return Err(Problem::invalid_field(
                "site",
                "must be handler or blocking",
            ))
        }
    };
    Ok(app.injected_panic(site).await?)
}
