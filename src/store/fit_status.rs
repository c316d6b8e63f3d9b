//! The fit queue both fitted tables share (`models`, `perception_models`): a
//! row goes `queued` → `fitting` → `ready` or `failed` (with the reason), and
//! any server instance on the database may run it.
//!
//! An instance [`claim`]s the oldest queued row (PostgreSQL: `FOR UPDATE SKIP
//! LOCKED`, so concurrent claims take different rows), which marks it `fitting`
//! with the instance as lease owner, a lease expiry and one more attempt; it
//! extends the lease while it fits ([`heartbeat`]) and records the outcome only
//! while it still holds the lease ([`set_failed`], the tables' `set_ready`), or
//! gives the row back at shutdown ([`release`]). Any instance [`reap`]s rows
//! whose lease lapsed (their instance was killed or stalled): back to `queued`,
//! or `failed` once they used up their attempts.

use crate::api::ModelStatus;
use crate::store::sql::{query, query_scalar};
use crate::store::{Connection, StoreResult, Timestamp};

/// The reason stored for a fit whose instance stopped `attempts` times before it finished.
pub fn interrupted(attempts: i64) -> String {
    format!("the fit was interrupted {attempts} times (its server stopped or lost the fit's lease); create the model again")
}

/// A table whose rows follow the fit lifecycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FitTable {
    /// Latent models.
    Models,
    /// Perception models.
    PerceptionModels,
}

impl FitTable {
    /// Both tables, in the order a worker claims from them.
    pub const ALL: [FitTable; 2] = [FitTable::Models, FitTable::PerceptionModels];

    fn name(self) -> &'static str {
        match self {
            FitTable::Models => "models",
            FitTable::PerceptionModels => "perception_models",
        }
    }
}

/// A row an instance claimed: its id and which attempt this is (1 for the first).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Claim {
    /// The claimed row.
    pub id: i64,
    /// The attempt this claim makes.
    pub attempt: i64,
}

/// Claims the oldest `queued` row of `table` for `owner` until `lease_until`
/// (one more attempt); `None` when no row is queued (or, on PostgreSQL, every
/// queued row is being claimed by another transaction).
pub async fn claim(
    conn: &mut Connection,
    table: FitTable,
    owner: &str,
    now: Timestamp,
    lease_until: Timestamp,
) -> StoreResult<Option<Claim>> {
    let t = table.name();
    let skip_locked = conn.dialect().for_update_skip_locked();
    let select = format!("SELECT id FROM {t} WHERE status = $1 ORDER BY id LIMIT 1 {skip_locked}");
    let Some(id) = query_scalar::<i64>(&select)
        .bind(ModelStatus::Queued.as_str())
        .fetch_optional(&mut *conn)
        .await?
    else {
        return Ok(None);
    };
    let update = format!(
        "UPDATE {t} SET status = $1, lease_owner = $2, lease_expires_at = $3,
                attempts = attempts + 1, updated_at = $4
         WHERE id = $5 AND status = $6 RETURNING attempts"
    );
    let attempt = query_scalar::<i64>(&update)
        .bind(ModelStatus::Fitting.as_str())
        .bind(owner)
        .bind(lease_until.to_text())
        .bind(now.to_text())
        .bind(id)
        .bind(ModelStatus::Queued.as_str())
        .fetch_optional(conn)
        .await?;
    Ok(attempt.map(|attempt| Claim { id, attempt }))
}

/// Extends `owner`'s lease of row `id` to `until`; `false` when `owner` no
/// longer holds it (the lease lapsed and the row was reaped, or it finished).
pub async fn heartbeat(
    conn: &mut Connection,
    table: FitTable,
    id: i64,
    owner: &str,
    until: Timestamp,
) -> StoreResult<bool> {
    let sql = format!(
        "UPDATE {} SET lease_expires_at = $1 WHERE id = $2 AND status = $3 AND lease_owner = $4",
        table.name()
    );
    let done = query(&sql)
        .bind(until.to_text())
        .bind(id)
        .bind(ModelStatus::Fitting.as_str())
        .bind(owner)
        .execute(conn)
        .await?;
    Ok(done.rows_affected() == 1)
}

/// Gives `owner`'s claim of row `id` back to the queue without counting the
/// attempt (a graceful shutdown stopped the fit); `false` when `owner` no longer
/// holds it.
pub async fn release(
    conn: &mut Connection,
    table: FitTable,
    id: i64,
    owner: &str,
    now: Timestamp,
) -> StoreResult<bool> {
    let sql = format!(
        "UPDATE {} SET status = $1, lease_owner = NULL, lease_expires_at = NULL,
                attempts = attempts - 1, updated_at = $2
         WHERE id = $3 AND status = $4 AND lease_owner = $5 AND attempts > 0",
        table.name()
    );
    let done = query(&sql)
        .bind(ModelStatus::Queued.as_str())
        .bind(now.to_text())
        .bind(id)
        .bind(ModelStatus::Fitting.as_str())
        .bind(owner)
        .execute(conn)
        .await?;
    Ok(done.rows_affected() == 1)
}

/// Marks row `id` failed with the reason: a `fitting` row only while `owner`
/// holds its lease, a `queued` one (which nobody holds) always; `false` when
/// nothing changed.
pub async fn set_failed(
    conn: &mut Connection,
    table: FitTable,
    id: i64,
    owner: &str,
    error: &str,
    now: Timestamp,
) -> StoreResult<bool> {
    let sql = format!(
        "UPDATE {} SET status = $1, error = $2, lease_owner = NULL, lease_expires_at = NULL,
                updated_at = $3
         WHERE id = $4 AND (status = $5 OR (status = $6 AND lease_owner = $7))",
        table.name()
    );
    let done = query(&sql)
        .bind(ModelStatus::Failed.as_str())
        .bind(error)
        .bind(now.to_text())
        .bind(id)
        .bind(ModelStatus::Queued.as_str())
        .bind(ModelStatus::Fitting.as_str())
        .bind(owner)
        .execute(conn)
        .await?;
    Ok(done.rows_affected() == 1)
}

/// Which fitting rows [`reap`] takes back.
#[derive(Debug, Clone, Copy)]
pub enum Lapsed {
    /// Rows whose lease ended before this time (any instance, periodically).
    Before(Timestamp),
    /// Every fitting row: at the start of the one process a SQLite database
    /// has, every lease is its stopped predecessor's.
    All,
}

/// What [`reap`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Reaped {
    /// Rows put back in the queue.
    pub requeued: u64,
    /// Rows failed after `max_attempts` attempts.
    pub failed: u64,
}

/// Takes back the `fitting` rows of `table` whose lease lapsed: a row that made
/// `max_attempts` attempts fails ([`interrupted`]), the others are `queued`
/// again for any instance to claim.
pub async fn reap(
    conn: &mut Connection,
    table: FitTable,
    lapsed: Lapsed,
    max_attempts: i64,
    now: Timestamp,
) -> StoreResult<Reaped> {
    let t = table.name();
    let (lapsed_sql, before) = match lapsed {
        Lapsed::Before(time) => ("lease_expires_at < $4", time.to_text()),
        Lapsed::All => ("$4 = $4", String::new()),
    };
    let fail = format!(
        "UPDATE {t} SET status = $1, error = $2, lease_owner = NULL, lease_expires_at = NULL,
                updated_at = $3
         WHERE status = $5 AND {lapsed_sql} AND attempts >= $6"
    );
    let failed = query(&fail)
        .bind(ModelStatus::Failed.as_str())
        .bind(interrupted(max_attempts))
        .bind(now.to_text())
        .bind(before.as_str())
        .bind(ModelStatus::Fitting.as_str())
        .bind(max_attempts)
        .execute(&mut *conn)
        .await?
        .rows_affected();
    let requeue = format!(
        "UPDATE {t} SET status = $1, lease_owner = NULL, lease_expires_at = NULL, updated_at = $2
         WHERE status = $3 AND {lapsed_sql}"
    );
    let requeued = query(&requeue)
        .bind(ModelStatus::Queued.as_str())
        .bind(now.to_text())
        .bind(ModelStatus::Fitting.as_str())
        .bind(before.as_str())
        .execute(conn)
        .await?
        .rows_affected();
    Ok(Reaped { requeued, failed })
}

/// How many attempts row `id` has made, and its lease owner.
pub async fn attempts(
    conn: &mut Connection,
    table: FitTable,
    id: i64,
) -> StoreResult<Option<(i64, Option<String>)>> {
    crate::store::sql::query_as(&format!(
        "SELECT attempts, lease_owner FROM {} WHERE id = $1",
        table.name()
    ))
    .bind(id)
    .fetch_optional(conn)
    .await
}
