//! Optimiser state snapshots: one row per state change of a run's optimiser.

use crate::store::sql::{query, query_scalar};

use crate::store::{Connection, StoreResult, Timestamp};

/// Appends a snapshot of a run's optimiser state; returns its id.
pub async fn insert(
    conn: &mut Connection,
    run_id: i64,
    generation: i64,
    format_version: i64,
    state_json: &str,
    now: Timestamp,
) -> StoreResult<i64> {
    let id = query_scalar(
        "INSERT INTO optimizer_states (run_id, generation, format_version, state_json, created_at)
         VALUES ($1, $2, $3, $4, $5) RETURNING id",
    )
    .bind(run_id)
    .bind(generation)
    .bind(format_version)
    .bind(state_json)
    .bind(now.to_text())
    .fetch_one(conn)
    .await?;
    Ok(id)
}

/// Id of the newest snapshot of a run (snapshots are append-only, so an id names
/// one immutable state).
pub async fn latest_id(conn: &mut Connection, run_id: i64) -> StoreResult<Option<i64>> {
    query_scalar("SELECT id FROM optimizer_states WHERE run_id = $1 ORDER BY id DESC LIMIT 1")
        .bind(run_id)
        .fetch_optional(conn)
        .await
}

/// The snapshot with this id: (format version, state JSON).
pub async fn get(conn: &mut Connection, id: i64) -> StoreResult<Option<(i64, String)>> {
    let row = query("SELECT format_version, state_json FROM optimizer_states WHERE id = $1")
        .bind(id)
        .fetch_optional(conn)
        .await?;
    row.map(|r| Ok((r.try_get("format_version")?, r.try_get("state_json")?)))
        .transpose()
}

/// At most `max_points` snapshots of a run, evenly thinned over its history
/// (always with the newest), oldest first, as (generation, format version, state JSON).
pub async fn history(
    conn: &mut Connection,
    run_id: i64,
    max_points: i64,
) -> StoreResult<Vec<(i64, i64, String)>> {
    // The stride ceil(n / max_points) is at least 1: a numbered row means n ≥ 1.
    let rows = query(
        "SELECT generation, format_version, state_json FROM optimizer_states
         WHERE id IN (
             SELECT id FROM (
                 SELECT id, row_number() OVER (ORDER BY id) AS rn, count(*) OVER () AS n
                 FROM optimizer_states WHERE run_id = $1) AS numbered
             WHERE (rn - 1) % ((n + $2 - 1) / $2) = 0 OR rn = n)
         ORDER BY id",
    )
    .bind(run_id)
    .bind(max_points.max(1))
    .fetch_all(conn)
    .await?;
    rows.iter()
        .map(|r| {
            Ok((
                r.try_get("generation")?,
                r.try_get("format_version")?,
                r.try_get("state_json")?,
            ))
        })
        .collect()
}
