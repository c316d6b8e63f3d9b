//! Bearer tokens against the real server: tokens made with the real CLI on the
//! server's database file switch authentication on, roles and run scopes are
//! enforced, health stays open, revocation takes effect, and only hashes are stored.

mod common;

use std::time::{Duration, Instant};

use common::ops::{cli, create_token};
use common::{create_run, create_task, raw_task, Server};
use serde_json::{json, Value};
use sha2::{Digest, Sha256};

/// A row of `tokens`: id, hash, role, run_id, name, revoked_at.
type TokenRow = (
    i64,
    String,
    String,
    Option<i64>,
    Option<String>,
    Option<String>,
);

/// Polls `GET path` without a token until it answers `status` (the server
/// re-reads the tokens table once its cached copy is 1 s old).
async fn wait_for_status(server: &Server, path: &str, status: u16) {
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let (response, _) = server.send_as(None, "GET", path, None).await;
        if response.status == status {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "{path} still answers {}",
            response.status
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test]
async fn tokens_guard_v1_by_role_and_run_scope() {
    let server = Server::start();
    // No token yet: the API is open.
    let task = create_task(&server, raw_task()).await;
    let other_task = create_task(&server, raw_task()).await;
    let random = json!({"optimizer": {"kind": "random"}, "seed": 3});
    let run = create_run(&server, task, random.clone()).await;
    let other_run = create_run(&server, task, random.clone()).await;

    let (admin_id, admin) = create_token(&server.db, &["--role", "admin", "--name", "ops"]);
    let (_, worker) = create_token(&server.db, &["--role", "worker"]);
    let run_arg = run.to_string();
    let (scoped_id, scoped) = create_token(
        &server.db,
        &["--role", "worker", "--run", &run_arg, "--name", "robot-1"],
    );
    assert!(admin.starts_with("apt_") && admin.len() == 68, "{admin}");
    // The CLI refuses what makes no sense.
    assert!(!cli(&[
        "token",
        "create",
        "--db",
        server.db.to_str().unwrap(),
        "--role",
        "admin",
        "--run",
        &run_arg
    ])
    .status
    .success());
    assert!(!cli(&[
        "token",
        "create",
        "--db",
        server.db.to_str().unwrap(),
        "--role",
        "worker",
        "--run",
        "999"
    ])
    .status
    .success());

    wait_for_status(&server, "/v1/tasks", 401).await;

    // 401 without a token or with a wrong one, with a Bearer challenge.
    for token in [None, Some("apt_0000"), Some(&admin[..admin.len() - 1])] {
        let (response, headers) = server.send_as(token, "GET", "/v1/tasks", None).await;
        response.expect_problem(401);
        let challenge = headers["www-authenticate"].to_str().unwrap();
        assert!(challenge.starts_with("Bearer"), "{challenge}");
    }
    // Unknown /v1 routes do not leak either.
    let (response, _) = server.send_as(None, "GET", "/v1/nothing", None).await;
    response.expect_problem(401);
    let (response, _) = server
        .send_as(
            None,
            "POST",
            &format!("/v1/runs/{run}/ask"),
            Some(&json!({"context": [1.5]})),
        )
        .await;
    response.expect_problem(401);

    // Health, metrics and the document stay open.
    for path in ["/livez", "/readyz", "/metrics", "/openapi.json"] {
        server.get(path).await.expect(200);
    }

    // Admin: everything.
    let (response, _) = server
        .send_as(Some(&admin), "POST", "/v1/tasks", Some(&raw_task()))
        .await;
    response.expect(201);
    let (response, _) = server
        .send_as(
            Some(&admin),
            "POST",
            &format!("/v1/tasks/{task}/runs"),
            Some(&random),
        )
        .await;
    response.expect(201);

    // Worker: reads and the ask/tell loop on any run, but no creating.
    let (response, _) = server
        .send_as(Some(&worker), "GET", "/v1/tasks", None)
        .await;
    response.expect(200);
    let (response, headers) = server
        .send_as(Some(&worker), "POST", "/v1/tasks", Some(&raw_task()))
        .await;
    response.expect_problem(403);
    assert!(headers["www-authenticate"]
        .to_str()
        .unwrap()
        .contains("insufficient_scope"));
    let (response, _) = server
        .send_as(
            Some(&worker),
            "POST",
            &format!("/v1/tasks/{task}/runs"),
            Some(&random),
        )
        .await;
    response.expect_problem(403);
    let (response, _) = server
        .send_as(
            Some(&worker),
            "POST",
            &format!("/v1/tasks/{task}/demonstrations"),
            Some(&json!({"demonstrations": [{"context": [1.5], "weights": [0.0, 0.0, 0.0]}]})),
        )
        .await;
    response.expect_problem(403);
    let trial = loop_once(&server, &worker, other_run).await;
    assert_eq!(trial["state"], "completed");

    // Run-scoped worker: its run (ask, tell, heartbeat, fail, trials, summary,
    // policy) and reading its run's task, nothing else.
    let ask = json!({"context": [1.5], "worker": "robot-1"});
    let (response, _) = server
        .send_as(
            Some(&scoped),
            "POST",
            &format!("/v1/runs/{run}/ask"),
            Some(&ask),
        )
        .await;
    let leased = response.expect(200).json;
    let id = leased["id"].as_i64().unwrap();
    for (method, path, body) in [
        (
            "POST",
            format!("/v1/runs/{run}/trials/{id}/heartbeat"),
            None,
        ),
        (
            "POST",
            format!("/v1/runs/{run}/trials/{id}/tell"),
            Some(json!({"reward": -1.0})),
        ),
        ("GET", format!("/v1/runs/{run}/trials/{id}"), None),
        ("GET", format!("/v1/runs/{run}/trials"), None),
        ("GET", format!("/v1/runs/{run}"), None),
        ("GET", format!("/v1/runs/{run}/policy?context=1.5"), None),
        ("GET", format!("/v1/tasks/{task}"), None),
        ("GET", format!("/v1/tasks/{task}/demonstrations"), None),
    ] {
        let (response, _) = server
            .send_as(Some(&scoped), method, &path, body.as_ref())
            .await;
        response.expect(200);
    }
    let (response, _) = server
        .send_as(
            Some(&scoped),
            "POST",
            &format!("/v1/runs/{run}/ask"),
            Some(&ask),
        )
        .await;
    let second = response.expect(200).json["id"].as_i64().unwrap();
    let (response, _) = server
        .send_as(
            Some(&scoped),
            "POST",
            &format!("/v1/runs/{run}/trials/{second}/fail"),
            Some(&json!({"reason": "dropped the cup"})),
        )
        .await;
    response.expect(200);
    for (method, path, body) in [
        (
            "POST",
            format!("/v1/runs/{other_run}/ask"),
            Some(ask.clone()),
        ),
        ("GET", format!("/v1/runs/{other_run}"), None),
        ("GET", format!("/v1/runs/{other_run}/trials"), None),
        ("GET", format!("/v1/tasks/{other_task}"), None),
        ("GET", format!("/v1/tasks/{task}/runs"), None),
        ("GET", "/v1/tasks".to_owned(), None),
        (
            "POST",
            format!("/v1/tasks/{task}/runs"),
            Some(random.clone()),
        ),
    ] {
        let (response, _) = server
            .send_as(Some(&scoped), method, &path, body.as_ref())
            .await;
        response.expect_problem(403);
    }

    // The table holds hashes, roles, scopes and names; never a token.
    let pool = server.db_pool().await;
    let rows: Vec<TokenRow> =
        sqlx::query_as("SELECT id, hash, role, run_id, name, revoked_at FROM tokens ORDER BY id")
            .fetch_all(&pool)
            .await
            .unwrap();
    pool.close().await;
    assert_eq!(rows.len(), 3);
    let expected = [
        (admin_id, &admin, "admin", None),
        (scoped_id, &scoped, "worker", Some(run)),
    ];
    for (id, token, role, run_id) in expected {
        let row = rows.iter().find(|r| r.0 == id).unwrap();
        assert_eq!(row.1, format!("{:x}", Sha256::digest(token.as_bytes())));
        assert_eq!((row.2.as_str(), row.3, &row.5), (role, run_id, &None));
    }
    for file in ["apprentice.db", "apprentice.db-wal"] {
        let bytes = std::fs::read(server.dir().path().join(file)).unwrap_or_default();
        for token in [&admin, &worker, &scoped] {
            let secret = &token.as_bytes()[4..];
            assert!(
                !bytes.windows(secret.len()).any(|w| w == secret),
                "{file} contains a token"
            );
        }
    }
    let listed = cli(&["token", "list", "--db", server.db.to_str().unwrap()]);
    let listed = String::from_utf8(listed.stdout).unwrap();
    assert!(
        listed.contains("robot-1") && !listed.contains(&scoped[4..]),
        "{listed}"
    );

    // Revoking the scoped token: 401 within the cache lifetime; the others still work.
    let revoked = cli(&[
        "token",
        "revoke",
        &scoped_id.to_string(),
        "--db",
        server.db.to_str().unwrap(),
    ]);
    assert!(revoked.status.success());
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let (response, _) = server
            .send_as(Some(&scoped), "GET", &format!("/v1/runs/{run}"), None)
            .await;
        if response.status == 401 {
            break;
        }
        assert!(Instant::now() < deadline, "revoked token still accepted");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let (response, _) = server
        .send_as(Some(&worker), "GET", &format!("/v1/runs/{run}"), None)
        .await;
    response.expect(200);
    assert!(!cli(&[
        "token",
        "revoke",
        "999",
        "--db",
        server.db.to_str().unwrap()
    ])
    .status
    .success());
}

#[tokio::test]
async fn revoking_the_last_token_opens_the_api_again() {
    let dir = std::sync::Arc::new(tempfile::tempdir().unwrap());
    let (id, token) = create_token(&dir.path().join("apprentice.db"), &["--role", "admin"]);
    // Tokens created before the server starts are on from the first request.
    let server = Server::start_with(dir, &["--auth-cache-ms", "0"]);
    server.get("/v1/tasks").await.expect_problem(401);
    let (response, _) = server.send_as(Some(&token), "GET", "/v1/tasks", None).await;
    response.expect(200);
    let db = server.db.to_str().unwrap().to_owned();
    assert!(cli(&["token", "revoke", &id.to_string(), "--db", &db])
        .status
        .success());
    // --auth-cache-ms 0 reads the table on every request: no wait.
    server.get("/v1/tasks").await.expect(200);
    let (response, _) = server.send_as(Some(&token), "GET", "/v1/tasks", None).await;
    response.expect(200);
}

/// Ask and tell once on `run` with `token`; returns the told trial.
async fn loop_once(server: &Server, token: &str, run: i64) -> Value {
    let (response, _) = server
        .send_as(
            Some(token),
            "POST",
            &format!("/v1/runs/{run}/ask"),
            Some(&json!({"context": [1.2]})),
        )
        .await;
    let id = response.expect(200).json["id"].as_i64().unwrap();
    let (response, _) = server
        .send_as(
            Some(token),
            "POST",
            &format!("/v1/runs/{run}/trials/{id}/tell"),
            Some(&json!({"reward": 0.5})),
        )
        .await;
    response.expect(200).json
}
