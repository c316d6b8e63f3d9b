//! The fit lifecycle both fitted tables share (`models`, `perception_models`):
//! a row goes `queued` → `fitting` → `ready` or `failed` (with the reason), and
//! a restart fails the rows a stopped server left unfinished.

use crate::api::ModelStatus;
use crate::store::sql::query;
use crate::store::{Connection, StoreResult, Timestamp};

/// The reason stored for a fit a stopped server left unfinished.
pub const INTERRUPTED: &str = "the server stopped during the fit; create the model again";

/// A table whose rows follow the fit lifecycle.
#[derive(Debug, Clone, Copy)]
pub(super) enum FitTable {
    Models,
    PerceptionModels,
}

impl FitTable {
    fn name(self) -> &'static str {
        match self {
            FitTable::Models => "models",
            FitTable::PerceptionModels => "perception_models",
        }
    }
}

/// Marks a queued row as fitting.
pub(super) async fn set_fitting(
    conn: &mut Connection,
    table: FitTable,
    id: i64,
    now: Timestamp,
) -> StoreResult<()> {
    let sql = format!(
        "UPDATE {} SET status = $1, updated_at = $2 WHERE id = $3 AND status = $4",
        table.name()
    );
    query(&sql)
        .bind(ModelStatus::Fitting.as_str())
        .bind(now.to_text())
        .bind(id)
        .bind(ModelStatus::Queued.as_str())
        .execute(conn)
        .await?;
    Ok(())
}

/// Marks a row failed with the reason.
pub(super) async fn set_failed(
    conn: &mut Connection,
    table: FitTable,
    id: i64,
    error: &str,
    now: Timestamp,
) -> StoreResult<()> {
    let sql = format!(
        "UPDATE {} SET status = $1, error = $2, updated_at = $3 WHERE id = $4",
        table.name()
    );
    query(&sql)
        .bind(ModelStatus::Failed.as_str())
        .bind(error)
        .bind(now.to_text())
        .bind(id)
        .execute(conn)
        .await?;
    Ok(())
}

/// Fails every row left `queued` or `fitting` (by a server that stopped
/// mid-fit) with [`INTERRUPTED`]; returns how many.
pub(super) async fn fail_unfinished(
    conn: &mut Connection,
    table: FitTable,
    now: Timestamp,
) -> StoreResult<u64> {
    let sql = format!(
        "UPDATE {} SET status = $1, error = $2, updated_at = $3 WHERE status IN ($4, $5)",
        table.name()
    );
    let done = query(&sql)
        .bind(ModelStatus::Failed.as_str())
        .bind(INTERRUPTED)
        .bind(now.to_text())
        .bind(ModelStatus::Queued.as_str())
        .bind(ModelStatus::Fitting.as_str())
        .execute(conn)
        .await?;
    Ok(done.rows_affected())
}
