//! Graceful shutdown: SIGTERM while tells are in flight loses no acknowledged
//! tell, and the WAL is checkpointed into the main file before the exit.

mod common;

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use common::{create_run, create_task, raw_task, Server};
use serde_json::json;

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn sigterm_finishes_in_flight_tells_and_checkpoints_the_wal() {
    let mut server = Server::start();
    let task = create_task(&server, raw_task()).await;
    let run = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "random"}, "seed": 11}),
    )
    .await;
    const TRIALS: usize = 400;
    let mut ids = Vec::with_capacity(TRIALS);
    for _ in 0..TRIALS {
        ids.push(
            server.ask(run, json!({"context": [1.5]})).await["id"]
                .as_i64()
                .unwrap(),
        );
    }

    // Eight clients tell their share of the trials as fast as they can; SIGTERM
    // arrives once some tells were acknowledged, while the others are in flight.
    let acknowledged = Arc::new(AtomicUsize::new(0));
    let base = server.base.clone();
    let mut clients = Vec::new();
    for chunk in ids.chunks(TRIALS / 8) {
        let chunk = chunk.to_vec();
        let base = base.clone();
        let acknowledged = acknowledged.clone();
        clients.push(tokio::spawn(async move {
            let http = reqwest::Client::new();
            let mut told = Vec::new();
            for id in chunk {
                let reward = -(id as f64);
                let sent = http
                    .post(format!("{base}/v1/runs/{run}/trials/{id}/tell"))
                    .json(&json!({"reward": reward}))
                    .send()
                    .await;
                match sent {
                    Ok(response) if response.status() == 200 => {
                        told.push((id, reward));
                        acknowledged.fetch_add(1, Ordering::SeqCst);
                    }
                    // Refused or cut off by the shutdown: not acknowledged.
                    _ => break,
                }
            }
            told
        }));
    }
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    while acknowledged.load(Ordering::SeqCst) < 40 {
        assert!(
            std::time::Instant::now() < deadline,
            "tells do not get through"
        );
        tokio::time::sleep(std::time::Duration::from_millis(2)).await;
    }
    server.terminate();
    let mut told = Vec::new();
    for client in clients {
        told.extend(client.await.unwrap());
    }
    let status = tokio::task::spawn_blocking(move || {
        let status = server.wait();
        (status, server)
    })
    .await
    .unwrap();
    let (status, server) = status;
    let log = server.log();
    assert!(
        status.success(),
        "SIGTERM must exit cleanly: {status:?}\n{log}"
    );
    assert!(
        told.len() >= 40 && told.len() < TRIALS,
        "{} tells acknowledged",
        told.len()
    );

    // The WAL was folded into the main file: the -wal file is gone or empty.
    let wal = server.db.with_extension("db-wal");
    let wal_size = std::fs::metadata(&wal).map(|m| m.len()).unwrap_or(0);
    assert_eq!(
        wal_size,
        0,
        "{} still holds {wal_size} bytes",
        wal.display()
    );
    assert!(log.contains("WAL checkpointed"), "{log}");

    // Every acknowledged tell is in the database, with its reward.
    // (Read-write: a read-only connection cannot open a WAL database without its -wal file.)
    let pool = sqlx::SqlitePool::connect_with(
        sqlx::sqlite::SqliteConnectOptions::new().filename(&server.db),
    )
    .await
    .unwrap();
    for (id, reward) in &told {
        let stored: (String, Option<f64>) =
            sqlx::query_as("SELECT state, reward FROM trials WHERE id = ?")
                .bind(id)
                .fetch_one(&pool)
                .await
                .unwrap();
        assert_eq!(
            stored,
            ("completed".to_owned(), Some(*reward)),
            "trial {id}"
        );
    }
    let completed: i64 =
        sqlx::query_scalar("SELECT count(*) FROM trials WHERE run_id = ? AND state = 'completed'")
            .bind(run)
            .fetch_one(&pool)
            .await
            .unwrap();
    // A tell may have committed with its answer cut off, never the other way round.
    assert!(completed as usize >= told.len());
    pool.close().await;
}
