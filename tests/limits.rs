//! Rate limit, request timeout and per-route body limits against the real server.

mod common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::ops::create_token;
use common::{create_task, raw_task, Server};
use serde_json::json;

/// The `Retry-After` of a 429, in seconds.
fn retry_after(headers: &reqwest::header::HeaderMap) -> u64 {
    headers["retry-after"].to_str().unwrap().parse().unwrap()
}

#[tokio::test]
async fn without_tokens_each_client_address_has_a_bucket() {
    let server = Server::start_with(
        Arc::new(tempfile::tempdir().unwrap()),
        &["--rate-limit-per-second", "0.5", "--rate-limit-burst", "3"],
    );
    for _ in 0..3 {
        server.get("/v1/tasks").await.expect(200);
    }
    let (response, headers) = server.send_as(None, "GET", "/v1/tasks", None).await;
    assert_eq!(response.json["type"], "/problems/rate-limited");
    response.expect_problem(429);
    // One request refills in 1 / 0.5 = 2 seconds.
    assert_eq!(retry_after(&headers), 2);
    // Health and metrics are not limited.
    for _ in 0..5 {
        server.get("/livez").await.expect(200);
    }
}

#[tokio::test]
async fn with_tokens_each_token_has_a_bucket_and_guessing_is_limited_too() {
    let dir = Arc::new(tempfile::tempdir().unwrap());
    let db = dir.path().join("apprentice.db");
    let (_, first) = create_token(&db, &["--role", "worker"]);
    let (_, second) = create_token(&db, &["--role", "worker"]);
    let server = Server::start_with(
        dir,
        &["--rate-limit-per-second", "0.2", "--rate-limit-burst", "2"],
    );
    for _ in 0..2 {
        let (response, _) = server.send_as(Some(&first), "GET", "/v1/tasks", None).await;
        response.expect(200);
    }
    let (response, headers) = server.send_as(Some(&first), "GET", "/v1/tasks", None).await;
    response.expect_problem(429);
    assert_eq!(retry_after(&headers), 5);
    // The other token is unaffected.
    for _ in 0..2 {
        let (response, _) = server
            .send_as(Some(&second), "GET", "/v1/tasks", None)
            .await;
        response.expect(200);
    }
    // Without a valid token the client address's bucket is used: 401, 401, then 429.
    for _ in 0..2 {
        let (response, _) = server
            .send_as(Some("apt_guess"), "GET", "/v1/tasks", None)
            .await;
        response.expect_problem(401);
    }
    let (response, headers) = server
        .send_as(Some("apt_guess"), "GET", "/v1/tasks", None)
        .await;
    response.expect_problem(429);
    assert!(retry_after(&headers) >= 1);
}

#[tokio::test]
async fn a_request_not_answered_in_time_is_a_503_problem_and_stores_nothing() {
    let server = Server::start_with(
        Arc::new(tempfile::tempdir().unwrap()),
        &["--request-timeout-ms", "300"],
    );
    let before = server.row_counts().await;
    // A client that announces a body and stalls holds a request open.
    let address = server.base.trim_start_matches("http://");
    let mut stream = TcpStream::connect(address).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let started = Instant::now();
    stream
        .write_all(
            b"POST /v1/tasks HTTP/1.1\r\nHost: test\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n{\"name\": ",
        )
        .unwrap();
    let mut answer = Vec::new();
    let mut buffer = [0u8; 4096];
    while !String::from_utf8_lossy(&answer).contains("}") {
        let n = stream
            .read(&mut buffer)
            .expect("an answer before the read timeout");
        assert!(n > 0, "connection closed without an answer");
        answer.extend_from_slice(&buffer[..n]);
    }
    let elapsed = started.elapsed();
    let answer = String::from_utf8_lossy(&answer);
    assert!(answer.starts_with("HTTP/1.1 503"), "{answer}");
    assert!(
        answer
            .to_ascii_lowercase()
            .contains("content-type: application/problem+json"),
        "{answer}"
    );
    assert!(
        answer.to_ascii_lowercase().contains("retry-after: 1"),
        "{answer}"
    );
    assert!(answer.contains("/problems/timeout"), "{answer}");
    assert!(elapsed >= Duration::from_millis(300), "{elapsed:?}");
    assert!(elapsed < Duration::from_secs(5), "{elapsed:?}");
    // Requests that finish in time are unaffected, and the timed-out one stored nothing.
    server.get("/v1/tasks").await.expect(200);
    assert_eq!(server.row_counts().await, before);
}

#[tokio::test]
async fn body_limits_are_per_route() {
    let server = Server::start_with(
        Arc::new(tempfile::tempdir().unwrap()),
        &[
            "--body-limit",
            "4000",
            "--demonstration-body-limit",
            "200000",
        ],
    );
    let task = create_task(&server, raw_task()).await;
    // Over the default limit on task creation: 413.
    let mut big_task = raw_task();
    big_task["metadata"] = json!({"blob": "x".repeat(5000)});
    server.post("/v1/tasks", big_task).await.expect_problem(413);
    // The same size is fine for demonstrations, which have their own limit ...
    let demos = |n: usize| {
        json!({"demonstrations": (0..n)
            .map(|i| json!({"context": [1.5], "weights": [0.1, 0.2, (i % 10) as f64 * 0.1], "label": "instructor"}))
            .collect::<Vec<_>>()})
    };
    let path = format!("/v1/tasks/{task}/demonstrations");
    let small = demos(200);
    assert!(serde_json::to_vec(&small).unwrap().len() > 4000);
    server.post(&path, small).await.expect(201);
    // ... and refused over it.
    let large = demos(4000);
    assert!(serde_json::to_vec(&large).unwrap().len() > 200_000);
    server.post(&path, large).await.expect_problem(413);
    let counts = server.row_counts().await;
    assert!(counts.contains(&("tasks".to_owned(), 1)), "{counts:?}");
    assert!(
        counts.contains(&("demonstrations".to_owned(), 200)),
        "{counts:?}"
    );
}
