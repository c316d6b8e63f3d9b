//! Persistence: the store interface the service uses, and its backends.
//!
//! This module is the interface: [`Store`] (open, read, begin a write, close),
//! the [`ReadConnection`] and [`WriteTransaction`] handles, the [`Connection`]
//! every repository function takes, [`StoreError`], [`Timestamp`] and the JSON
//! column helpers. The repositories themselves (`tasks`, `trials`, …: plain async
//! functions per aggregate, knowing nothing of HTTP or numerics) and the
//! connection handling live in one backend module, today [`sqlite`]: one SQLite
//! file with one writer connection (every read-modify-write runs on it, and
//! concurrent ones share one commit) and a small pool of read connections. A second
//! backend is a sibling module with the same items (see docs/ARCHITECTURE.md,
//! "Storage"); the contract suite in `contract.rs` runs against each one.
//! Nothing outside `store` names a sqlx type.

#[cfg(test)]
pub(crate) mod contract;
pub mod sqlite;

use sqlite as backend;

pub use backend::{
    demonstrations, models, optimizer_states, perception, runs, tasks, tokens, trials,
};

use std::ops::{Deref, DerefMut};
use std::path::Path;
use std::str::FromStr;

use time::format_description::well_known::Rfc3339;
use time::OffsetDateTime;

/// Errors of the persistence layer.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database refused or failed a statement, or a column was missing or of
    /// the wrong type.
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
    /// A stored state column holds a value no enum variant spells.
    #[error("unknown value {value:?} stored in {column}")]
    UnknownValue {
        /// The column that held it.
        column: &'static str,
        /// The stored text.
        value: String,
    },
}

/// Result of a store operation.
pub type StoreResult<T> = Result<T, StoreError>;

/// A connection of the backend, as every repository function takes it; a
/// [`ReadConnection`] and a [`WriteTransaction`] dereference to one.
pub type Connection = backend::Connection;

/// An open database.
#[derive(Clone, Debug)]
pub struct Store(backend::Database);

/// A connection for reads outside a write transaction; dropping it returns it.
#[derive(Debug)]
pub struct ReadConnection(backend::ReadConnection);

/// A write transaction; [`WriteTransaction::commit`] ends it, and dropping it rolls back.
#[derive(Debug)]
pub struct WriteTransaction(backend::WriteTransaction);

/// When a commit reaches the disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Durability {
    /// Every commit is on disk before it is acknowledged; survives a crash of
    /// the process, the OS or the machine (SQLite: `synchronous = FULL`).
    #[default]
    Full,
    /// Commits survive a crash of the process but the last ones may be lost on
    /// power loss or an OS crash (SQLite: `synchronous = NORMAL`).
    Normal,
}

impl Store {
    /// Opens (creating if missing) the database at `path` with up to
    /// `read_connections` read connections, and applies pending migrations.
    pub async fn open(
        path: &Path,
        read_connections: u32,
        durability: Durability,
    ) -> StoreResult<Store> {
        Ok(Store(
            backend::Database::open(path, read_connections, durability).await?,
        ))
    }

    /// Applies pending migrations to the database at `path` and closes it;
    /// returns how many migrations the database has applied.
    pub async fn migrate(path: &Path) -> StoreResult<usize> {
        let store = Store::open(path, 1, Durability::Full).await?;
        let applied = store.0.applied_migrations().await;
        store.close().await;
        applied
    }

    /// Starts a write transaction; writes are serialised, one transaction at a time.
    pub async fn begin_write(&self) -> StoreResult<WriteTransaction> {
        Ok(WriteTransaction(self.0.begin_write().await?))
    }

    /// A read connection, for queries outside write transactions.
    pub async fn read(&self) -> StoreResult<ReadConnection> {
        Ok(ReadConnection(self.0.read().await?))
    }

    /// True when the database answers and every embedded migration is applied.
    pub async fn is_ready(&self) -> bool {
        self.0.is_ready().await
    }

    /// Flushes what the backend buffers (SQLite: checkpoints the WAL), logs the
    /// outcome and closes every connection.
    pub async fn close(&self) {
        self.0.close().await
    }
}

impl WriteTransaction {
    /// Commits the transaction.
    pub async fn commit(self) -> StoreResult<()> {
        Ok(self.0.commit().await?)
    }
}

impl Deref for ReadConnection {
    type Target = Connection;
    fn deref(&self) -> &Connection {
        &self.0
    }
}

impl DerefMut for ReadConnection {
    fn deref_mut(&mut self) -> &mut Connection {
        &mut self.0
    }
}

impl Deref for WriteTransaction {
    type Target = Connection;
    fn deref(&self) -> &Connection {
        &self.0
    }
}

impl DerefMut for WriteTransaction {
    fn deref_mut(&mut self) -> &mut Connection {
        &mut self.0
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

/// Parses a stored state column into its enum; a text no variant spells is a
/// [`StoreError::UnknownValue`] naming `column`.
pub fn parse_stored<T: FromStr>(column: &'static str, text: &str) -> StoreResult<T> {
    text.parse().map_err(|_| StoreError::UnknownValue {
        column,
        value: text.to_owned(),
    })
}

#[cfg(test)]
pub(crate) mod test_support {
    use super::{tasks, Connection, Durability, Store, Timestamp};

    /// Inserts a context-free raw task with `dim` parameters; returns its id.
    pub async fn insert_raw_task(conn: &mut Connection, dim: i64) -> i64 {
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
        let store = Store::open(&dir.path().join("test.db"), 2, Durability::Full)
            .await
            .expect("open store");
        (store, dir)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::TrialState;

    #[test]
    fn timestamps_round_trip_and_sort() {
        let a = Timestamp::now();
        let b = a.plus_seconds(90);
        assert!(a.to_text() < b.to_text());
        assert_eq!(Timestamp::parse(&a.to_text()), Some(a));
        assert_eq!(a.to_text().len(), "2026-12-13T14:00:00.000Z".len());
    }

    #[test]
    fn unknown_stored_states_are_errors_naming_the_column() {
        let state: TrialState = parse_stored("trials.state", "expired").unwrap();
        assert_eq!(state, TrialState::Expired);
        let error = parse_stored::<TrialState>("trials.state", "done").unwrap_err();
        assert!(
            matches!(&error, StoreError::UnknownValue { column: "trials.state", value } if value == "done"),
            "{error}"
        );
    }

    #[tokio::test]
    async fn open_applies_migrations_and_is_ready() {
        let (store, _dir) = test_support::fresh_store().await;
        assert!(store.is_ready().await);
    }
}
