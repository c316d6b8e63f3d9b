//! The PostgreSQL backend: sqlx over a pool on one database that any number of
//! server instances share.
//!
//! Every write transaction first takes one transaction-scoped advisory lock
//! ([`WRITE_LOCK`]), so the writes of all instances run one at a time, as on
//! SQLite's single writer: each read-modify-write (the next trial number, a tell,
//! an optimiser's generation update, lease expiry, a fit's claim) sees every
//! write committed before it, and no two writers can deadlock (the lock is the
//! first one every write takes). Reads run in parallel on any instance.
//! `Durability::Normal` turns `synchronous_commit` off for the sessions.

use std::str::FromStr;
use std::time::Duration;

use sqlx::migrate::Migrator;
use sqlx::pool::PoolConnection;
use sqlx::postgres::{PgConnectOptions, PgPool, PgPoolOptions};
use sqlx::{Postgres, Transaction};

use super::{Durability, StoreResult};

/// The schema migrations, embedded from `migrations/postgres/` at compile time.
pub static MIGRATOR: Migrator = sqlx::migrate!("./migrations/postgres");

/// The key of the advisory lock every write transaction takes first.
pub const WRITE_LOCK: i64 = 0x4150_5052_454e_5449; // "APPRENTI"

/// A connection borrowed from the pool.
pub type ReadConnection = PoolConnection<Postgres>;

/// A transaction holding the write lock.
pub type WriteTransaction = Transaction<'static, Postgres>;

/// An open PostgreSQL database.
#[derive(Clone, Debug)]
pub struct Database {
    pool: PgPool,
}

/// Checks that `url` is a PostgreSQL connection URL sqlx can use.
pub fn check_url(url: &str) -> Result<(), String> {
    PgConnectOptions::from_str(url)
        .map(drop)
        .map_err(|error| format!("not a usable PostgreSQL URL ({}): {error}", redacted(url)))
}

/// `url` with its password replaced by `***`, for logs and messages.
pub fn redacted(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_owned();
    };
    match rest.split_once('@') {
        Some((user_info, host)) => match user_info.split_once(':') {
            Some((user, _password)) => format!("{scheme}://{user}:***@{host}"),
            None => url.to_owned(),
        },
        None => url.to_owned(),
    }
}

/// A pool of up to `connections` on the database at `url`, not migrated; the
/// first connection fails within seconds when the server does not answer.
pub async fn pool(url: &str, connections: u32, durability: Durability) -> StoreResult<PgPool> {
    let mut options = PgConnectOptions::from_str(url)?;
    if durability == Durability::Normal {
        options = options.options([("synchronous_commit", "off")]);
    }
    Ok(PgPoolOptions::new()
        .max_connections(connections)
        .acquire_timeout(Duration::from_secs(10))
        .connect_with(options)
        .await?)
}

impl Database {
    /// Connects to the database at `url` (failing within seconds when it does
    /// not answer) and applies pending migrations; concurrent instances
    /// migrate one at a time (sqlx takes an advisory lock).
    pub async fn open(
        url: &str,
        read_connections: u32,
        durability: Durability,
    ) -> StoreResult<Database> {
        // Reads and writes share the pool; writes wait on the lock, not on the
        // pool, so a few connections beyond the readers keep them apart.
        let pool = pool(url, read_connections.max(1) + 4, durability).await?;
        MIGRATOR.run(&pool).await?;
        Ok(Database { pool })
    }

    /// How many migrations the database has applied.
    pub async fn applied_migrations(&self) -> StoreResult<usize> {
        let applied: i64 =
            sqlx::query_scalar("SELECT count(*) FROM _sqlx_migrations WHERE success")
                .fetch_one(&self.pool)
                .await?;
        Ok(applied as usize)
    }

    /// Starts a transaction and takes the write lock.
    pub async fn begin_write(&self) -> StoreResult<WriteTransaction> {
        let mut tx = self.pool.begin().await?;
        sqlx::query("SELECT pg_advisory_xact_lock($1)")
            .bind(WRITE_LOCK)
            .execute(&mut *tx)
            .await?;
        Ok(tx)
    }

    /// A connection from the pool.
    pub async fn read(&self) -> StoreResult<ReadConnection> {
        Ok(self.pool.acquire().await?)
    }

    /// True when the database answers and every embedded migration is applied.
    pub async fn is_ready(&self) -> bool {
        matches!(self.applied_migrations().await, Ok(n) if n == MIGRATOR.iter().count())
    }

    /// Closes every connection.
    pub async fn close(&self) {
        self.pool.close().await;
        tracing::info!("PostgreSQL connections closed");
    }
}

#[cfg(test)]
mod tests {
    use super::redacted;

    #[test]
    fn passwords_are_redacted() {
        assert_eq!(
            redacted("postgres://app:secret@db:5432/apprentice"),
            "postgres://app:***@db:5432/apprentice"
        );
        assert_eq!(
            redacted("postgres://db/apprentice"),
            "postgres://db/apprentice"
        );
    }
}
