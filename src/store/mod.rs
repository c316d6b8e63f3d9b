//! Persistence: sqlx over one SQLite file.
//!
//! One writer connection (every read-modify-write runs in `BEGIN IMMEDIATE` on it)
//! and a small pool of read connections, all in WAL mode with `busy_timeout`,
//! foreign keys on and, by default, `synchronous = FULL`, so an acknowledged
//! commit survives a crash of the process or the machine (see [`Durability`]). Repositories are plain async functions per
//! aggregate taking an executor; they know nothing of HTTP or numerics.

pub mod demonstrations;
pub mod models;
pub mod optimizer_states;
pub mod runs;
pub mod tasks;
pub mod tokens;
pub mod trials;

use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

use sqlx::migrate::Migrator;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{Sqlite, Transaction};
use time::format_description::well_known::Rfc3339;
use time::OffsetDateTime;

/// The schema migrations, embedded from `migrations/` at compile time.
pub static MIGRATOR: Migrator = sqlx::migrate!("./migrations");

/// Errors of the persistence layer.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database refused or failed a statement.
    #[error("database error: {0}")]
    Database(#[from] sqlx::Error),
    /// Applying the migrations failed.
    #[error("migration error: {0}")]
    Migration(#[from] sqlx::migrate::MigrateError),
    /// A stored JSON column did not decode.
    #[error("corrupt stored JSON in {column}: {source}")]
    CorruptJson {
        /// The column that failed to decode.
        column: &'static str,
        /// The decoding error.
        source: serde_json::Error,
    },
}

/// Result of a store operation.
pub type StoreResult<T> = Result<T, StoreError>;

/// A connection of this backend as the repository functions take it; a write
/// transaction dereferences to one.
pub type Connection = sqlx::SqliteConnection;

/// A write transaction on the writer connection; `commit().await` ends it, and
/// dropping it rolls back.
pub type WriteTransaction = Transaction<'static, Sqlite>;

/// An open database: the writer connection and the read pool.
#[derive(Clone, Debug)]
pub struct Store {
    writer: SqlitePool,
    reader: SqlitePool,
}

/// When a commit reaches the disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Durability {
    /// `synchronous = FULL`: every commit is fsynced before it is acknowledged;
    /// survives a crash of the process, the OS or the machine.
    #[default]
    Full,
    /// `synchronous = NORMAL`: commits survive a crash of the process (the WAL is
    /// in the OS cache) but the last ones may be lost on power loss or an OS crash.
    Normal,
}

fn connect_options(path: &Path, durability: Durability) -> SqliteConnectOptions {
    SqliteConnectOptions::new()
        .filename(path)
        .create_if_missing(true)
        .journal_mode(SqliteJournalMode::Wal)
        .synchronous(match durability {
            Durability::Full => SqliteSynchronous::Full,
            Durability::Normal => SqliteSynchronous::Normal,
        })
        .busy_timeout(Duration::from_secs(10))
        .foreign_keys(true)
}

impl Store {
    /// Opens (creating if missing) the database at `path` and applies pending migrations.
    pub async fn open(
        path: &Path,
        read_connections: u32,
        durability: Durability,
    ) -> StoreResult<Store> {
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .min_connections(1)
            // No ping round trip to the connection thread on every acquire: a
            // broken connection surfaces as an error of the statement instead.
            .test_before_acquire(false)
            .acquire_timeout(Duration::from_secs(30))
            .connect_with(connect_options(path, durability))
            .await?;
        MIGRATOR.run(&writer).await?;
        let reader = SqlitePoolOptions::new()
            .max_connections(read_connections.max(1))
            .test_before_acquire(false)
            .acquire_timeout(Duration::from_secs(30))
            .connect_with(connect_options(path, durability).read_only(true))
            .await?;
        Ok(Store { writer, reader })
    }

    /// Applies pending migrations to the database at `path` and closes it.
    pub async fn migrate(path: &Path) -> StoreResult<usize> {
        let store = Store::open(path, 1, Durability::Full).await?;
        let applied: i64 =
            sqlx::query_scalar("SELECT count(*) FROM _sqlx_migrations WHERE success")
                .fetch_one(&store.reader)
                .await?;
        store.close().await;
        Ok(applied as usize)
    }

    /// Starts a write transaction with `BEGIN IMMEDIATE` on the single writer connection.
    pub async fn begin_write(&self) -> StoreResult<WriteTransaction> {
        Ok(self.writer.begin_with("BEGIN IMMEDIATE").await?)
    }

    /// The read pool, for queries outside write transactions.
    pub fn reader(&self) -> &SqlitePool {
        &self.reader
    }

    /// True when the database answers and every embedded migration is applied.
    pub async fn is_ready(&self) -> bool {
        let applied: Result<i64, _> =
            sqlx::query_scalar("SELECT count(*) FROM _sqlx_migrations WHERE success")
                .fetch_one(&self.reader)
                .await;
        matches!(applied, Ok(n) if n as usize == MIGRATOR.iter().count())
    }

    /// Closes the read pool, checkpoints the WAL into the main file
    /// (`PRAGMA wal_checkpoint(TRUNCATE)`, which also empties the `-wal` file),
    /// logs the outcome and closes the writer.
    pub async fn close(&self) {
        self.reader.close().await;
        let checkpoint: Result<(i64, i64, i64), _> =
            sqlx::query_as("PRAGMA wal_checkpoint(TRUNCATE)")
                .fetch_one(&self.writer)
                .await;
        match checkpoint {
            Ok((0, frames, checkpointed)) => {
                tracing::info!(frames, checkpointed, "WAL checkpointed and truncated")
            }
            Ok((_, frames, checkpointed)) => tracing::warn!(
                frames,
                checkpointed,
                "WAL checkpoint incomplete: another connection is reading"
            ),
            Err(error) => tracing::warn!(%error, "WAL checkpoint on close failed"),
        }
        self.writer.close().await;
    }
}

/// A point in time on the server's clock, stored as RFC 3339 UTC text with milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct Timestamp(OffsetDateTime);

impl Timestamp {
    /// The server's current time, truncated to milliseconds.
    pub fn now() -> Timestamp {
        let now = OffsetDateTime::now_utc();
        let truncated = now
            .replace_millisecond(now.millisecond())
            .expect("a millisecond taken from a valid time is valid");
        Timestamp(truncated)
    }

    /// This time plus `seconds`.
    pub fn plus_seconds(self, seconds: i64) -> Timestamp {
        Timestamp(self.0 + time::Duration::seconds(seconds))
    }

    /// The fixed-width text form `YYYY-MM-DDTHH:MM:SS.mmmZ`, which sorts in time order.
    pub fn to_text(self) -> String {
        let t = self.0;
        format!(
            "{:04}-{:02}-{:02}T{:02}:{:02}:{:02}.{:03}Z",
            t.year(),
            u8::from(t.month()),
            t.day(),
            t.hour(),
            t.minute(),
            t.second(),
            t.millisecond()
        )
    }

    /// Parses the stored text form (any RFC 3339 time is accepted).
    pub fn parse(text: &str) -> Option<Timestamp> {
        OffsetDateTime::parse(text, &Rfc3339)
            .ok()
            .map(|t| Timestamp(t.to_offset(time::UtcOffset::UTC)))
    }
}

impl FromStr for Timestamp {
    type Err = String;
    fn from_str(text: &str) -> Result<Self, Self::Err> {
        Timestamp::parse(text).ok_or_else(|| format!("not an RFC 3339 time: {text}"))
    }
}

/// Encodes a value as JSON text for a `*_json` column.
pub fn to_json<T: serde::Serialize + ?Sized>(value: &T) -> String {
    serde_json::to_string(value).expect("API values always serialize to JSON")
}

/// Decodes a `*_json` column.
pub fn from_json<T: serde::de::DeserializeOwned>(
    column: &'static str,
    text: &str,
) -> StoreResult<T> {
    serde_json::from_str(text).map_err(|source| StoreError::CorruptJson { column, source })
}

/// Decodes an optional `*_json` column.
pub fn from_json_opt<T: serde::de::DeserializeOwned>(
    column: &'static str,
    text: Option<&str>,
) -> StoreResult<Option<T>> {
    text.map(|t| from_json(column, t)).transpose()
}

#[cfg(test)]
pub(crate) mod test_support {
    use super::{tasks, Store, Timestamp};

    /// Inserts a context-free raw task with `dim` parameters; returns its id.
    pub async fn insert_raw_task(conn: &mut sqlx::SqliteConnection, dim: i64) -> i64 {
        let record = tasks::NewTaskRecord {
            name: "t".into(),
            context_json: "[]".into(),
            context_dim: 0,
            trajectory_json: None,
            encoding_kind: "raw",
            encoding_json: format!(r#"{{"kind":"raw","dim":{dim}}}"#),
            parameter_dim: dim,
            bounds_json: None,
            metadata_json: "{}".into(),
        };
        tasks::insert(conn, &record, Timestamp::now())
            .await
            .unwrap()
    }

    /// A fresh database in a temporary directory (kept alive by the returned guard).
    pub async fn fresh_store() -> (Store, tempfile::TempDir) {
        let dir = tempfile::tempdir().expect("temp dir");
        let store = Store::open(&dir.path().join("test.db"), 2, super::Durability::Full)
            .await
            .expect("open store");
        (store, dir)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timestamps_round_trip_and_sort() {
        let a = Timestamp::now();
        let b = a.plus_seconds(90);
        assert!(a.to_text() < b.to_text());
        assert_eq!(Timestamp::parse(&a.to_text()), Some(a));
        assert_eq!(a.to_text().len(), "2026-12-13T14:00:00.000Z".len());
    }

    #[tokio::test]
    async fn open_applies_migrations_and_is_ready() {
        let (store, _dir) = test_support::fresh_store().await;
        assert!(store.is_ready().await);
        let views: Vec<String> =
            sqlx::query_scalar("SELECT name FROM sqlite_master WHERE type = 'view' ORDER BY name")
                .fetch_all(store.reader())
                .await
                .unwrap();
        assert_eq!(views, vec!["learning_curve", "trial_summary"]);
        let journal: String = sqlx::query_scalar("PRAGMA journal_mode")
            .fetch_one(store.reader())
            .await
            .unwrap();
        assert_eq!(journal, "wal");
    }

    #[tokio::test]
    async fn infinite_reals_are_refused_by_the_schema() {
        let (store, _dir) = test_support::fresh_store().await;
        let mut tx = store.begin_write().await.unwrap();
        let task_id = test_support::insert_raw_task(&mut tx, 1).await;
        let result = sqlx::query(
            "INSERT INTO demonstrations (task_id, context_json, weights_json, reward, created_at)
             VALUES (?, '[]', '[0]', ?, 'now')",
        )
        .bind(task_id)
        .bind(f64::INFINITY)
        .execute(&mut *tx)
        .await;
        let error = result.expect_err("an infinite reward must violate the CHECK");
        assert!(error.to_string().contains("CHECK"), "{error}");
    }
}
