//! The served OpenAPI document equals the committed one, lists every operation
//! of the API contract, and every operation it lists is routed by the server.

mod common;

use common::Server;
use serde_json::Value;

/// The operations of the contract in `docs/API.md`, which clients rely on.
const CONTRACT: &[(&str, &str)] = &[
    ("get", "/livez"),
    ("get", "/readyz"),
    ("get", "/metrics"),
    ("get", "/openapi.json"),
    ("post", "/v1/tasks"),
    ("get", "/v1/tasks"),
    ("get", "/v1/tasks/{task_id}"),
    ("post", "/v1/tasks/{task_id}/demonstrations"),
    ("get", "/v1/tasks/{task_id}/demonstrations"),
    ("post", "/v1/tasks/{task_id}/models"),
    ("get", "/v1/tasks/{task_id}/models"),
    ("get", "/v1/tasks/{task_id}/models/{model_id}"),
    ("post", "/v1/tasks/{task_id}/models/{model_id}/decode"),
    ("post", "/v1/tasks/{task_id}/models/{model_id}/encode"),
    ("post", "/v1/tasks/{task_id}/runs"),
    ("get", "/v1/tasks/{task_id}/runs"),
    ("get", "/v1/runs/{run_id}"),
    ("post", "/v1/runs/{run_id}/ask"),
    ("post", "/v1/runs/{run_id}/trials/{trial_id}/tell"),
    ("post", "/v1/runs/{run_id}/trials/{trial_id}/fail"),
    ("post", "/v1/runs/{run_id}/trials/{trial_id}/heartbeat"),
    ("get", "/v1/runs/{run_id}/trials"),
    ("get", "/v1/runs/{run_id}/trials/{trial_id}"),
    ("get", "/v1/runs/{run_id}/policy"),
];

fn operations(document: &Value) -> Vec<(String, String)> {
    let mut ops = Vec::new();
    for (path, item) in document["paths"].as_object().expect("paths") {
        for method in item.as_object().expect("path item").keys() {
            ops.push((method.clone(), path.clone()));
        }
    }
    ops
}

#[tokio::test]
async fn served_document_is_the_committed_file() {
    let server = Server::start();
    let served = server.get("/openapi.json").await.expect(200);
    assert!(served.content_type.starts_with("application/json"));
    let committed =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/openapi/openapi.json"))
            .expect("openapi/openapi.json is committed");
    assert_eq!(
        served.text, committed,
        "regenerate with UPDATE_OPENAPI=1 cargo test --lib openapi"
    );
    assert_eq!(served.json["openapi"], "3.1.0");
}

#[tokio::test]
async fn every_contract_operation_is_documented() {
    let server = Server::start();
    let document = server.get_json("/openapi.json").await;
    let documented = operations(&document);
    for (method, path) in CONTRACT {
        assert!(
            documented.contains(&(method.to_string(), path.to_string())),
            "{method} {path} is missing from openapi.json"
        );
    }
}

/// A documented operation that the router does not serve would answer with the
/// fallback's "no such route" 404 or with 405; every other answer means a handler ran.
#[tokio::test]
async fn every_documented_operation_is_routed() {
    let server = Server::start();
    let document = server.get_json("/openapi.json").await;
    for (method, path) in operations(&document) {
        let concrete = path
            .replace("{task_id}", "424242")
            .replace("{run_id}", "424242")
            .replace("{model_id}", "424242")
            .replace("{trial_id}", "424242");
        let body = (method == "post").then(|| serde_json::json!({}));
        let response = server
            .send(&method.to_uppercase(), &concrete, body.as_ref())
            .await;
        assert_ne!(response.status, 405, "{method} {path} is not routed");
        let fallback = response.status == 404 && response.json["detail"] == "no such route";
        assert!(!fallback, "{method} {path} is documented but not routed");
    }
}

/// Path parameters are exactly the `{names}` of their path; every other parameter
/// is an optional query parameter (a generated client would otherwise put `limit`
/// into the path and make it mandatory).
#[tokio::test]
async fn parameters_are_where_the_server_reads_them() {
    let server = Server::start();
    let document = server.get_json("/openapi.json").await;
    let mut queries = 0;
    for (path, item) in document["paths"].as_object().expect("paths") {
        for (method, operation) in item.as_object().expect("path item") {
            for parameter in operation["parameters"].as_array().into_iter().flatten() {
                let name = parameter["name"].as_str().expect("name");
                let in_path = path.contains(&format!("{{{name}}}"));
                let expected = if in_path { "path" } else { "query" };
                assert_eq!(
                    parameter["in"], expected,
                    "{method} {path} parameter {name}"
                );
                if !in_path {
                    queries += 1;
                    assert_ne!(parameter["required"], true, "{method} {path} {name}");
                }
            }
        }
    }
    assert!(queries >= 10, "only {queries} query parameters documented");
}
