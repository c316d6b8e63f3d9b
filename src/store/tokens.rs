//! Tokens repository: bearer tokens, of which only the SHA-256 hash is stored.

use crate::store::sql::{query, query_scalar};

use crate::store::{Connection, StoreResult, Timestamp};

/// A token ready to insert.
#[derive(Debug, Clone)]
pub struct NewTokenRecord<'a> {
    /// SHA-256 of the token, 64 lowercase hex characters.
    pub hash: &'a str,
    /// `admin` or `worker`.
    pub role: &'a str,
    /// The run a worker token is limited to, if any.
    pub run_id: Option<i64>,
    /// A label for humans, e.g. the machine the token is for.
    pub name: Option<&'a str>,
}

/// A stored token, as listed by `apprentice token list`.
#[derive(Debug, Clone)]
pub struct TokenRecord {
    /// Token id (what `apprentice token revoke` takes).
    pub id: i64,
    /// `admin` or `worker`.
    pub role: String,
    /// The run a worker token is limited to.
    pub run_id: Option<i64>,
    /// The label given at creation.
    pub name: Option<String>,
    /// Creation time.
    pub created_at: String,
    /// Revocation time; `None` while the token is valid.
    pub revoked_at: Option<String>,
}

/// A token that is not revoked, with what checking a request against it needs.
#[derive(Debug, Clone)]
pub struct ActiveToken {
    /// Token id.
    pub id: i64,
    /// SHA-256 of the token as 64 hex characters.
    pub hash: String,
    /// `admin` or `worker`.
    pub role: String,
    /// The run a worker token is limited to.
    pub run_id: Option<i64>,
    /// The task of that run.
    pub task_id: Option<i64>,
}

/// Inserts a token and returns its id.
pub async fn insert(
    conn: &mut Connection,
    token: &NewTokenRecord<'_>,
    now: Timestamp,
) -> StoreResult<i64> {
    let id = query_scalar::<i64>(
        "INSERT INTO tokens (hash, role, run_id, name, created_at) VALUES ($1, $2, $3, $4, $5) RETURNING id",
    )
    .bind(token.hash)
    .bind(token.role)
    .bind(token.run_id)
    .bind(token.name)
    .bind(now.to_text())
    .fetch_one(conn)
    .await?;
    Ok(id)
}

/// Every token, revoked ones included, in creation order.
pub async fn list(conn: &mut Connection) -> StoreResult<Vec<TokenRecord>> {
    let rows =
        query("SELECT id, role, run_id, name, created_at, revoked_at FROM tokens ORDER BY id")
            .fetch_all(&mut *conn)
            .await?;
    rows.iter()
        .map(|row| {
            Ok(TokenRecord {
                id: row.try_get("id")?,
                role: row.try_get("role")?,
                run_id: row.try_get("run_id")?,
                name: row.try_get("name")?,
                created_at: row.try_get("created_at")?,
                revoked_at: row.try_get("revoked_at")?,
            })
        })
        .collect()
}

/// The tokens that are not revoked, with the task of each run-scoped one.
pub async fn active(conn: &mut Connection) -> StoreResult<Vec<ActiveToken>> {
    let rows = query(
        "SELECT t.id, t.hash, t.role, t.run_id, r.task_id
         FROM tokens t LEFT JOIN runs r ON r.id = t.run_id
         WHERE t.revoked_at IS NULL ORDER BY t.id",
    )
    .fetch_all(&mut *conn)
    .await?;
    rows.iter()
        .map(|row| {
            Ok(ActiveToken {
                id: row.try_get("id")?,
                hash: row.try_get("hash")?,
                role: row.try_get("role")?,
                run_id: row.try_get("run_id")?,
                task_id: row.try_get("task_id")?,
            })
        })
        .collect()
}

/// Marks token `id` revoked. `None` when there is no such token, `Some(false)`
/// when it was revoked before (its revocation time is kept).
pub async fn revoke(conn: &mut Connection, id: i64, now: Timestamp) -> StoreResult<Option<bool>> {
    let exists: Option<Option<String>> =
        query_scalar("SELECT revoked_at FROM tokens WHERE id = $1")
            .bind(id)
            .fetch_optional(&mut *conn)
            .await?;
    match exists {
        None => Ok(None),
        Some(Some(_)) => Ok(Some(false)),
        Some(None) => {
            query("UPDATE tokens SET revoked_at = $1 WHERE id = $2")
                .bind(now.to_text())
                .bind(id)
                .execute(conn)
                .await?;
            Ok(Some(true))
        }
    }
}
