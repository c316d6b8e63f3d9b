//! The OpenAPI document, generated from the handlers' annotations.

use std::sync::OnceLock;

use utoipa::openapi::path::Operation;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityRequirement, SecurityScheme};
use utoipa::openapi::{ContentBuilder, HeaderBuilder, Ref, ResponseBuilder};
use utoipa::{Modify, OpenApi};

use super::{health, runs, tasks, trials};
use crate::api;

/// The API's OpenAPI description.
#[derive(OpenApi)]
#[openapi(
    info(title = "Apprentice", version = "1",
         description = "Contextual robot policy search over HTTP: tasks, demonstrations, latent models, runs and the ask/tell loop. Every error is application/problem+json (RFC 9457)."),
    paths(
        health::livez, health::readyz, health::metrics, health::openapi_json,
        tasks::create_task, tasks::list_tasks, tasks::get_task,
        tasks::add_demonstrations, tasks::list_demonstrations,
        tasks::create_model, tasks::list_models, tasks::get_model, tasks::decode,
        tasks::encode, tasks::map_poses, tasks::create_perception,
        tasks::list_perception, tasks::get_perception, tasks::predict,
        runs::create_run, runs::list_runs, runs::get_run, runs::policy,
        trials::ask, trials::tell, trials::fail, trials::heartbeat,
        trials::list_trials, trials::get_trial,
    ),
    components(schemas(api::ProblemDetails, api::FieldError, api::Init, api::Space)),
    modifiers(&BearerAuth),
    tags(
        (name = "health", description = "Liveness, readiness, metrics, this document"),
        (name = "tasks", description = "Tasks and their demonstrations"),
        (name = "models", description = "Latent models of demonstrations"),
        (name = "runs", description = "Optimiser runs and their policies"),
        (name = "trials", description = "The ask/tell loop"),
    )
)]
pub struct ApiDoc;

/// Adds the `bearer` security scheme and, on every `/v1` operation, the
/// requirement and the 401, 403, 429 and 503 answers of the guard and limits,
/// and the answers of the extractors (400, 413, 415, 422) where it takes input.
struct BearerAuth;

impl Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        openapi
            .components
            .get_or_insert_with(Default::default)
            .add_security_scheme(
                "bearer",
                SecurityScheme::Http(
                    HttpBuilder::new()
                        .scheme(HttpAuthScheme::Bearer)
                        .description(Some(
                            "A token from `apprentice token create`. Required on /v1 while any token is active; \
                             worker tokens may read and ask/tell/heartbeat/fail, admin tokens may do everything.",
                        ))
                        .build(),
                ),
            );
        for (path, item) in openapi.paths.paths.iter_mut() {
            if !path.starts_with("/v1/") {
                continue;
            }
            let operations = [
                &mut item.get,
                &mut item.put,
                &mut item.post,
                &mut item.delete,
                &mut item.patch,
            ];
            for operation in operations.into_iter().flatten() {
                guard_operation(operation);
                input_answers(operation);
            }
        }
    }
}

fn guard_operation(operation: &mut Operation) {
    operation.security = Some(vec![SecurityRequirement::new(
        "bearer",
        Vec::<String>::new(),
    )]);
    let answers = [
        (
            "401",
            "Missing, unknown or revoked token (with WWW-Authenticate: Bearer)",
            false,
        ),
        (
            "403",
            "The token's role or run scope does not allow this",
            false,
        ),
        (
            "429",
            "Over the rate limit; Retry-After gives the seconds to wait",
            true,
        ),
        (
            "503",
            "Not answered within the request timeout; repeat it",
            true,
        ),
    ];
    add_answers(operation, &answers);
}

/// The extractors' answers: 400 and 422 on operations with parameters or a
/// body (malformed or unusable input), 413 and 415 on those with a body.
fn input_answers(operation: &mut Operation) {
    let has_parameters = operation.parameters.as_ref().is_some_and(|p| !p.is_empty());
    let has_body = operation.request_body.is_some();
    if !(has_parameters || has_body) {
        return;
    }
    add_answers(
        operation,
        &[
            ("400", "Malformed JSON, path or query", false),
            (
                "422",
                "Well-formed but unusable values (`errors` names the fields)",
                false,
            ),
        ],
    );
    if has_body {
        add_answers(
            operation,
            &[
                ("413", "The body is over the route's limit", false),
                ("415", "The body is not application/json", false),
            ],
        );
    }
}

/// Adds problem+json answers (status, description, with Retry-After) that the
/// operation does not document yet.
fn add_answers(operation: &mut Operation, answers: &[(&str, &str, bool)]) {
    for &(status, description, retry_after) in answers {
        let mut response = ResponseBuilder::new().description(description).content(
            "application/problem+json",
            ContentBuilder::new()
                .schema(Some(Ref::from_schema_name("ProblemDetails")))
                .build(),
        );
        if retry_after {
            response = response.header(
                "Retry-After",
                HeaderBuilder::new()
                    .schema(
                        utoipa::openapi::ObjectBuilder::new()
                            .schema_type(utoipa::openapi::schema::Type::Integer),
                    )
                    .description(Some("seconds"))
                    .build(),
            );
        }
        operation
            .responses
            .responses
            .entry(status.to_owned())
            .or_insert_with(|| response.build().into());
    }
}

/// The document as pretty JSON with a trailing newline (the form committed in `openapi/`).
pub fn document_json() -> String {
    static DOCUMENT: OnceLock<String> = OnceLock::new();
    DOCUMENT
        .get_or_init(|| {
            let mut text = ApiDoc::openapi()
                .to_pretty_json()
                .expect("the OpenAPI document serializes");
            text.push('\n');
            text
        })
        .clone()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `openapi/openapi.json` is the generated document; regenerate it with
    /// `UPDATE_OPENAPI=1 cargo test --lib openapi`.
    #[test]
    fn committed_document_is_current() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/openapi/openapi.json");
        let generated = document_json();
        if std::env::var_os("UPDATE_OPENAPI").is_some() {
            std::fs::write(path, &generated).expect("write openapi/openapi.json");
        }
        let committed = std::fs::read_to_string(path).unwrap_or_default();
        assert!(
            committed == generated,
            "openapi/openapi.json is stale: run `UPDATE_OPENAPI=1 cargo test --lib openapi` and commit it"
        );
    }
}
