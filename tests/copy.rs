//! `apprentice copy`, black-box: a SQLite database built through a real server
//! (a task, demonstrations, a fitted model, a latent run with completed, failed
//! and expired trials, an ES run with optimiser states, tokens) is copied to
//! PostgreSQL and from there to a fresh SQLite file; every table of both copies
//! equals the original row by row (reals bit for bit, text byte for byte,
//! NULLs), and a server on the PostgreSQL copy serves the same runs, continues
//! their trial numbers and ids without collisions and accepts the tokens. A
//! non-empty target, a source of other migrations and a missing source are refused.
//!
//! The PostgreSQL half needs `APPRENTICE_TEST_POSTGRES` (scripts/test.sh starts
//! a throwaway cluster); without it the test copies SQLite to SQLite only and
//! says on stderr that it skipped the rest.

mod common;

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use apprentice::store::copy::TABLES;
use common::ops::{cli, create_token, fresh_postgres_database};
use common::{create_run, create_task, min_jerk, promp_task, raw_task, Server};
use serde_json::{json, Value};
use sqlx::{Column as _, Connection as _, TypeInfo as _, ValueRef as _};

/// A stored value as the comparison sees it: reals by their bits.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Stored {
    Null,
    Int(i64),
    Real(u64),
    Text(String),
}

/// One table's rows in id order, each as its columns by name.
type Rows = Vec<BTreeMap<String, Stored>>;

/// A row's columns by name; reals by their bits.
fn stored_row<R: sqlx::Row>(row: &R, table: &str) -> BTreeMap<String, Stored>
where
    usize: sqlx::ColumnIndex<R>,
    for<'r> i64: sqlx::Decode<'r, R::Database> + sqlx::Type<R::Database>,
    for<'r> f64: sqlx::Decode<'r, R::Database> + sqlx::Type<R::Database>,
    for<'r> String: sqlx::Decode<'r, R::Database> + sqlx::Type<R::Database>,
{
    (0..row.len())
        .map(|i| {
            let raw = row.try_get_raw(i).unwrap();
            let value = if raw.is_null() {
                Stored::Null
            } else {
                match raw.type_info().name() {
                    "INTEGER" | "INT8" => Stored::Int(row.get(i)),
                    "REAL" | "FLOAT8" => Stored::Real(row.get::<f64, _>(i).to_bits()),
                    "TEXT" => Stored::Text(row.get(i)),
                    other => panic!("{table}: unexpected type {other}"),
                }
            };
            (row.columns()[i].name().to_owned(), value)
        })
        .collect()
}

/// `SELECT * FROM {table} ORDER BY id`.
fn select_all(table: &str) -> String {
    format!("SELECT * FROM {table} ORDER BY id")
}

/// Every table of `TABLES` in the SQLite file `db`.
async fn sqlite_tables(db: &Path) -> BTreeMap<&'static str, Rows> {
    let url = format!("sqlite:{}?mode=ro", db.display());
    let mut conn = sqlx::SqliteConnection::connect(&url).await.expect("open");
    let mut tables = BTreeMap::new();
    for table in TABLES {
        let rows = sqlx::query(&select_all(table)).fetch_all(&mut conn).await;
        let rows = rows.expect("read");
        tables.insert(table, rows.iter().map(|r| stored_row(r, table)).collect());
    }
    conn.close().await.unwrap();
    tables
}

/// Every table of `TABLES` in the PostgreSQL database `url`.
async fn postgres_tables(url: &str) -> BTreeMap<&'static str, Rows> {
    let mut conn = sqlx::PgConnection::connect(url).await.expect("connect");
    let mut tables = BTreeMap::new();
    for table in TABLES {
        let rows = sqlx::query(&select_all(table)).fetch_all(&mut conn).await;
        let rows = rows.expect("read");
        tables.insert(table, rows.iter().map(|r| stored_row(r, table)).collect());
    }
    conn.close().await.unwrap();
    tables
}

/// Runs `apprentice copy --from FROM --to TO`, which must succeed; returns its stdout.
fn copy(from: &str, to: &str) -> String {
    let output = cli(&["copy", "--from", from, "--to", to]);
    let stdout = String::from_utf8_lossy(&output.stdout).into_owned();
    assert!(
        output.status.success(),
        "copy {from} -> {to} failed: {}{stdout}",
        String::from_utf8_lossy(&output.stderr)
    );
    stdout
}

/// Asserts that two dumps hold the same tables with the same rows.
fn assert_same_rows(original: &BTreeMap<&str, Rows>, copied: &BTreeMap<&str, Rows>, what: &str) {
    for table in TABLES {
        let (a, b) = (&original[table], &copied[table]);
        assert_eq!(a.len(), b.len(), "{what}: {table} row count");
        for (row_a, row_b) in a.iter().zip(b) {
            assert_eq!(row_a, row_b, "{what}: a row of {table} differs");
        }
    }
}

/// What the original server answered about its runs, to compare with the copy's.
struct Served {
    runs: Vec<(i64, Value, Value)>,
    last_trial_id: i64,
}

/// Fills a fresh SQLite database through a real server and stops it; returns
/// the latent run, what the server answered about both runs, and the database.
async fn build_original() -> (i64, Served, Arc<tempfile::TempDir>) {
    let dir = Arc::new(tempfile::tempdir().unwrap());
    let mut server = Server::start_with(dir.clone(), &["--reaper-interval-ms", "100"]);
    let task = create_task(&server, promp_task()).await;
    let demonstrations: Vec<Value> = (0..8)
        .map(|i| {
            let goal = i as f64 / 7.0;
            json!({
                "context": [goal],
                "trajectory": min_jerk(&[0.0, 0.1], &[goal, 1.0 - goal / 3.0], 20),
                "reward": -0.1 * i as f64 - 1e-300,
                "label": format!("demo {i}")
            })
        })
        .collect();
    server.add_demonstrations(task, demonstrations).await;
    let model = server
        .ready_model(task, json!({"kind": "pca", "latent_dim": 2}))
        .await;

    // The latent run: completed, failed and expired trials, with their events.
    let latent = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "random"}, "space": {"kind": "latent", "model_id": model["id"]},
               "seed": 5, "lease_seconds": 1}),
    )
    .await;
    let ask = |context: f64| json!({"context": [context], "worker": "robot-1"});
    let first = server.ask(latent, ask(0.25)).await;
    server
        .tell(latent, first["id"].as_i64().unwrap(), 0.1 + 0.2)
        .await;
    let second = server.ask(latent, ask(0.5)).await;
    server
        .post(
            &format!("/v1/runs/{latent}/trials/{}/fail", second["id"]),
            json!({"reason": "the gripper slipped"}),
        )
        .await
        .expect(200);
    let abandoned = server.ask(latent, ask(0.75)).await;
    let deadline = Instant::now() + Duration::from_secs(30);
    while server
        .get_json(&format!("/v1/runs/{latent}/trials/{}", abandoned["id"]))
        .await["state"]
        != "expired"
    {
        assert!(Instant::now() < deadline, "the lease never expired");
        tokio::time::sleep(Duration::from_millis(50)).await; // poll interval
    }
    let fourth = server.ask(latent, ask(1.0)).await;
    server
        .tell(latent, fourth["id"].as_i64().unwrap(), -1.0 / 3.0)
        .await;

    // The ES run: a full population updates the distribution (a new snapshot).
    let raw = create_task(&server, raw_task()).await;
    let es = create_run(
        &server,
        raw,
        json!({"optimizer": {"kind": "ccmaes", "mean": [0, 0, 0], "sigma": 1.0, "population": 4},
               "seed": 6}),
    )
    .await;
    let mut last_trial_id = 0;
    for i in 0..5 {
        let trial = server
            .ask(es, json!({"context": [1.0 + i as f64 / 5.0]}))
            .await;
        last_trial_id = trial["id"].as_i64().unwrap();
        server
            .tell(es, last_trial_id, -(i as f64).sqrt() * std::f64::consts::PI)
            .await;
    }
    assert_eq!(
        server.get_json(&format!("/v1/runs/{es}")).await["generation"],
        1
    );

    let mut runs = Vec::new();
    for run in [latent, es] {
        let summary = server.get_json(&format!("/v1/runs/{run}")).await;
        let trials = server.get_json(&format!("/v1/runs/{run}/trials")).await;
        runs.push((run, summary, trials));
    }
    assert!(server.stop().success());
    (
        latent,
        Served {
            runs,
            last_trial_id,
        },
        dir,
    )
}

#[tokio::test]
async fn a_sqlite_database_moves_to_postgres_and_back_unchanged() {
    let (latent, served, dir) = build_original().await;
    let original = dir.path().join("apprentice.db");
    let (_, admin) = create_token(&original, &["--role", "admin", "--name", "lab"]);
    let run_arg = latent.to_string();
    let (_, worker) = create_token(&original, &["--role", "worker", "--run", &run_arg]);
    let before = sqlite_tables(&original).await;
    for table in TABLES {
        if table != "perception_models" {
            assert!(!before[table].is_empty(), "the original has no {table}");
        }
    }

    // SQLite to SQLite needs no server: it always runs.
    let sqlite_copy = dir.path().join("copy.db");
    let printed = copy(original.to_str().unwrap(), sqlite_copy.to_str().unwrap());
    assert!(printed.contains("trials: 9 rows"), "{printed}");
    assert_same_rows(
        &before,
        &sqlite_tables(&sqlite_copy).await,
        "SQLite -> SQLite",
    );

    let Some(url) = fresh_postgres_database().await else {
        eprintln!("SKIPPED: the PostgreSQL round trip (SQLite -> SQLite was checked)");
        return;
    };
    copy(original.to_str().unwrap(), &url);
    assert_same_rows(
        &before,
        &postgres_tables(&url).await,
        "SQLite -> PostgreSQL",
    );
    let back = dir.path().join("back.db");
    copy(&url, back.to_str().unwrap());
    assert_same_rows(
        &before,
        &sqlite_tables(&back).await,
        "SQLite -> PostgreSQL -> SQLite",
    );

    // A server on the PostgreSQL copy serves the same runs to the same tokens.
    let server = Server::start_db(dir.clone(), &url, &[]);
    assert_eq!(server.get("/v1/tasks").await.status, 401);
    let admin = Some(admin.as_str());
    for (run, summary, trials) in &served.runs {
        let (got, _) = server
            .send_as(admin, "GET", &format!("/v1/runs/{run}"), None)
            .await;
        assert_eq!(&got.expect(200).json, summary, "run {run}");
        let (got, _) = server
            .send_as(admin, "GET", &format!("/v1/runs/{run}/trials"), None)
            .await;
        assert_eq!(&got.expect(200).json, trials, "trials of run {run}");
    }
    // New trials continue the numbering, and new rows the ids, of the copy.
    let (asked, _) = server
        .send_as(
            Some(&worker),
            "POST",
            &format!("/v1/runs/{latent}/ask"),
            Some(&json!({"context": [0.5]})),
        )
        .await;
    let asked = asked.expect(200).json;
    assert_eq!(asked["number"], 5, "{asked}");
    assert_eq!(asked["id"], served.last_trial_id + 1, "{asked}");
    let (told, _) = server
        .send_as(
            Some(&worker),
            "POST",
            &format!("/v1/runs/{latent}/trials/{}/tell", asked["id"]),
            Some(&json!({"reward": 2.0})),
        )
        .await;
    assert_eq!(told.expect(200).json["state"], "completed");
    let (summary, _) = server
        .send_as(admin, "GET", &format!("/v1/runs/{latent}"), None)
        .await;
    assert_eq!(summary.expect(200).json["best_trial_id"], asked["id"]);
    let (task, _) = server
        .send_as(admin, "POST", "/v1/tasks", Some(&raw_task()))
        .await;
    assert_eq!(task.expect(201).json["id"], 3);
}

#[tokio::test]
async fn a_non_empty_target_or_a_source_of_other_migrations_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).to_str().unwrap().to_owned();
    let (source, target) = (path("source.db"), path("target.db"));
    assert!(cli(&["migrate", "--db", &source]).status.success());
    create_token(Path::new(&target), &["--role", "admin"]);

    let refused = |args: &[&str], expected: &str| {
        let output = cli(args);
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{args:?} succeeded");
        assert!(stderr.contains(expected), "{args:?}: {stderr}");
        assert!(!stderr.contains("panicked"), "{stderr}");
    };
    refused(
        &["copy", "--from", &source, "--to", &target],
        "is not empty (table tokens has rows)",
    );
    refused(
        &[
            "copy",
            "--from",
            &path("missing.db"),
            "--to",
            &path("new.db"),
        ],
        "there is no SQLite database",
    );
    refused(
        &["copy", "--from", &source, "--to", &source],
        "the same database",
    );

    let mut conn = sqlx::SqliteConnection::connect(&format!("sqlite:{source}"))
        .await
        .unwrap();
    sqlx::raw_sql(
        "INSERT INTO _sqlx_migrations (version, description, success, checksum, execution_time)
         VALUES (9999, 'from the future', 1, x'00', 0)",
    )
    .execute(&mut conn)
    .await
    .unwrap();
    conn.close().await.unwrap();
    refused(
        &["copy", "--from", &source, "--to", &path("new.db")],
        "has migration 9999, which this binary does not know",
    );
    assert!(
        !Path::new(&path("new.db")).exists(),
        "a refused copy created its target"
    );
}
