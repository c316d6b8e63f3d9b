//! Persistence: the store interface the service uses, and its backends.
//!
//! This module is the interface: [`Store`] (open, read, begin a write, close),
//! the [`ReadConnection`] and [`WriteTransaction`] handles, the [`Connection`]
//! every repository function takes, [`StoreError`], [`Timestamp`] and the JSON
//! column helpers. The repositories themselves (`tasks`, `trials`, …: plain async
//! functions per aggregate, knowing nothing of HTTP or numerics) and the
//! connection handling: the repositories are shared by both backends (their SQL
//! goes through [`sql`], which dispatches to the connection's native driver),
//! and each backend module holds its connection handling. [`sqlite`]: one SQLite
//! file with one writer connection (every read-modify-write runs on it) and a
//! small pool of read connections. [`postgres`]: a pool on a PostgreSQL
//! database shared by any number of server instances, whose write transactions
//! serialize on one advisory lock. On both, a process's concurrent write
//! transactions share one commit ([`group_commit`]). [`Location`] picks
//! the backend at run time (see docs/ARCHITECTURE.md, "Storage"); the contract
//! suite in `contract.rs` runs against each one. Nothing outside `store` names a
//! sqlx type.

#[cfg(test)]
pub(crate) mod contract;
pub mod copy;
pub mod demonstrations;
pub mod fit_status;
pub mod group_commit;
pub mod models;
pub mod optimizer_states;
pub mod perception;
pub mod postgres;
pub mod runs;
pub mod sql;
pub mod sqlite;
pub mod tasks;
pub mod tokens;
pub mod trials;

use std::fmt;
use std::ops::{Deref, DerefMut};
use std::path::PathBuf;
use std::str::FromStr;

use sql::Dialect;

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
    /// The database has a migration this binary does not know: a newer
    /// version of the service migrated it.
    #[error("the database has migration {0}, which this binary does not know: it was migrated by a newer apprentice; run that version (or a newer one) instead")]
    NewerSchema(i64),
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

/// Where the database is: a SQLite file or a PostgreSQL server.
///
/// `postgres://…` or `postgresql://…` is a PostgreSQL connection URL; `sqlite:PATH`
/// or any other text is the path of a SQLite file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Location {
    /// A SQLite database file.
    Sqlite(PathBuf),
    /// A PostgreSQL connection URL.
    Postgres(String),
}

impl FromStr for Location {
    type Err = String;
    fn from_str(text: &str) -> Result<Self, Self::Err> {
        if text.starts_with("postgres://") || text.starts_with("postgresql://") {
            postgres::check_url(text)?;
            return Ok(Location::Postgres(text.to_owned()));
        }
        let path = text
            .strip_prefix("sqlite://")
            .or_else(|| text.strip_prefix("sqlite:"))
            .unwrap_or(text);
        if path.is_empty() {
            return Err("the database path is empty".into());
        }
        Ok(Location::Sqlite(PathBuf::from(path)))
    }
}

impl fmt::Display for Location {
    /// The file path, or the URL without its password.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Location::Sqlite(path) => write!(f, "{}", path.display()),
            Location::Postgres(url) => f.write_str(&postgres::redacted(url)),
        }
    }
}

/// A connection, as every repository function takes it; a [`ReadConnection`]
/// and a [`WriteTransaction`] dereference to one.
#[derive(Debug)]
pub struct Connection(Handle);

/// The backend's handle behind a [`Connection`].
#[derive(Debug)]
enum Handle {
    SqliteRead(sqlite::ReadConnection),
    SqliteWrite(sqlite::WriteTransaction),
    PostgresRead(postgres::ReadConnection),
    PostgresWrite(postgres::WriteTransaction),
    PostgresRowLocked(postgres::RowLockedTransaction),
}

/// The native connection a statement runs on (see [`sql`]).
enum Native<'c> {
    Sqlite(&'c mut sqlx::SqliteConnection),
    Postgres(&'c mut sqlx::PgConnection),
}

impl Connection {
    /// The SQL dialect of this connection's backend.
    pub fn dialect(&self) -> Dialect {
        match self.0 {
            Handle::SqliteRead(_) | Handle::SqliteWrite(_) => Dialect::Sqlite,
            Handle::PostgresRead(_) | Handle::PostgresWrite(_) | Handle::PostgresRowLocked(_) => {
                Dialect::Postgres
            }
        }
    }

    fn native(&mut self) -> Native<'_> {
        match &mut self.0 {
            Handle::SqliteRead(c) => Native::Sqlite(c),
            Handle::SqliteWrite(c) => Native::Sqlite(c),
            Handle::PostgresRead(c) => Native::Postgres(c),
            Handle::PostgresWrite(c) => Native::Postgres(c),
            Handle::PostgresRowLocked(c) => Native::Postgres(&mut c.tx),
        }
    }
}

/// An open database.
#[derive(Clone, Debug)]
pub struct Store(Database);

#[derive(Clone, Debug)]
enum Database {
    Sqlite(sqlite::Database),
    Postgres(postgres::Database),
}

/// A connection for reads outside a write transaction; dropping it returns it.
#[derive(Debug)]
pub struct ReadConnection(Connection);

/// A write transaction; [`WriteTransaction::commit`] ends it, and dropping it rolls back.
#[derive(Debug)]
pub struct WriteTransaction(Connection);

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
    /// Opens the database at `location` (a SQLite file is created if missing)
    /// with up to `read_connections` read connections, and applies pending
    /// migrations. A database with migrations newer than this binary is refused.
    pub async fn open(
        location: &Location,
        read_connections: u32,
        durability: Durability,
    ) -> StoreResult<Store> {
        let opened = match location {
            Location::Sqlite(path) => sqlite::Database::open(path, read_connections, durability)
                .await
                .map(Database::Sqlite),
            Location::Postgres(url) => postgres::Database::open(url, read_connections, durability)
                .await
                .map(Database::Postgres),
        };
        match opened {
            Ok(database) => Ok(Store(database)),
            Err(StoreError::Migration(sqlx::migrate::MigrateError::VersionMissing(version))) => {
                Err(StoreError::NewerSchema(version))
            }
            Err(error) => Err(error),
        }
    }

    /// Applies pending migrations to the database at `location` and closes it;
    /// returns how many migrations the database has applied.
    pub async fn migrate(location: &Location) -> StoreResult<usize> {
        let store = Store::open(location, 1, Durability::Full).await?;
        let applied = match &store.0 {
            Database::Sqlite(db) => db.applied_migrations().await,
            Database::Postgres(db) => db.applied_migrations().await,
        };
        store.close().await;
        applied
    }

    /// Starts a write transaction that may write anything; writes are
    /// serialised, one transaction at a time (on PostgreSQL across every
    /// instance on the database, and with every [`Store::begin_run_write`]).
    pub async fn begin_write(&self) -> StoreResult<WriteTransaction> {
        Ok(WriteTransaction(Connection(match &self.0 {
            Database::Sqlite(db) => Handle::SqliteWrite(db.begin_write().await?),
            Database::Postgres(db) => Handle::PostgresWrite(db.begin_write().await?),
        })))
    }

    /// Starts a write transaction that writes the trials, events and optimiser
    /// states of run `run_id` only. It is serialised with every other write of
    /// the run and with every [`Store::begin_write`]; on PostgreSQL, writes of
    /// runs in different lanes run at the same time
    /// ([`postgres::RUN_LANES`]). On SQLite it is [`Store::begin_write`].
    pub async fn begin_run_write(&self, run_id: i64) -> StoreResult<WriteTransaction> {
        Ok(WriteTransaction(Connection(match &self.0 {
            Database::Sqlite(db) => Handle::SqliteWrite(db.begin_write().await?),
            Database::Postgres(db) => Handle::PostgresWrite(db.begin_run_write(run_id).await?),
        })))
    }

    /// Starts a short write transaction for statements that lock the rows they
    /// change themselves (the fit queue's claim, heartbeat and give-back). On
    /// PostgreSQL it skips the write lock, so fit claims and heartbeats of every
    /// instance never wait behind trial writes (and `FOR UPDATE SKIP LOCKED`
    /// lets concurrent claims take different rows); on SQLite it is a write
    /// transaction like any other (one writer).
    pub async fn begin_row_locked(&self) -> StoreResult<WriteTransaction> {
        Ok(WriteTransaction(Connection(match &self.0 {
            Database::Sqlite(db) => Handle::SqliteWrite(db.begin_write().await?),
            Database::Postgres(db) => Handle::PostgresRowLocked(db.begin_row_locked().await?),
        })))
    }

    /// A read connection, for queries outside write transactions.
    pub async fn read(&self) -> StoreResult<ReadConnection> {
        Ok(ReadConnection(Connection(match &self.0 {
            Database::Sqlite(db) => Handle::SqliteRead(db.read().await?),
            Database::Postgres(db) => Handle::PostgresRead(db.read().await?),
        })))
    }

    /// True when the database answers and every embedded migration is applied.
    pub async fn is_ready(&self) -> bool {
        match &self.0 {
            Database::Sqlite(db) => db.is_ready().await,
            Database::Postgres(db) => db.is_ready().await,
        }
    }

    /// A count that moves whenever a write transaction of this process rolls
    /// back in a way that may let a later write reuse its row ids (SQLite hands
    /// out rolled-back ids again; PostgreSQL's sequences never do, so it stays
    /// 0). A cache filled from a read inside a write transaction keeps the
    /// count it saw before the read and trusts the entry only while it is unchanged.
    pub fn rollback_epoch(&self) -> u64 {
        match &self.0 {
            Database::Sqlite(db) => db.rollbacks(),
            Database::Postgres(_) => 0,
        }
    }

    /// Keeps PostgreSQL's planner statistics of `trials` fresh enough to know
    /// every busy run (see [`postgres::Database::refresh_statistics`]); `true`
    /// when it analyzed. Nothing on SQLite, where none are gathered: its
    /// planner ranks indexes by how many of their columns a query constrains,
    /// and where that chose badly the query names its index (`INDEXED BY`).
    pub async fn refresh_statistics(&self) -> StoreResult<bool> {
        match &self.0 {
            Database::Sqlite(_) => Ok(false),
            Database::Postgres(db) => db.refresh_statistics().await,
        }
    }

    /// Whether several server instances may share this database (PostgreSQL),
    /// so start-up must leave other instances' work alone.
    pub fn is_shared(&self) -> bool {
        matches!(self.0, Database::Postgres(_))
    }

    /// Flushes what the backend buffers (SQLite: checkpoints the WAL), logs the
    /// outcome and closes every connection.
    pub async fn close(&self) {
        match &self.0 {
            Database::Sqlite(db) => db.close().await,
            Database::Postgres(db) => db.close().await,
        }
    }
}

impl WriteTransaction {
    /// Commits the transaction.
    pub async fn commit(self) -> StoreResult<()> {
        match (self.0).0 {
            Handle::SqliteWrite(tx) => tx.commit().await?,
            Handle::PostgresWrite(tx) => tx.commit().await?,
            Handle::PostgresRowLocked(tx) => tx.tx.commit().await?,
            Handle::SqliteRead(_) | Handle::PostgresRead(_) => {
                unreachable!("a write transaction holds a write handle")
            }
        }
        Ok(())
    }
}

impl WriteTransaction {
    /// The time that decides leases and stamps the rows this transaction
    /// writes: on PostgreSQL the database's clock as the transaction took the
    /// write lock (one clock for every instance); on SQLite, one machine's
    /// database, the process clock as the transaction began.
    pub fn now(&self) -> Timestamp {
        match &(self.0).0 {
            Handle::SqliteWrite(tx) => tx.began_at(),
            Handle::PostgresWrite(tx) => tx.began_at(),
            Handle::PostgresRowLocked(tx) => tx.now,
            Handle::SqliteRead(_) | Handle::PostgresRead(_) => {
                unreachable!("a write transaction holds a write handle")
            }
        }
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

/// A point in time, stored as RFC 3339 UTC text with milliseconds. The times
/// that decide leases come from [`WriteTransaction::now`] (the database's clock
/// on PostgreSQL).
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
    use super::{tasks, Connection, Durability, Location, Store, Timestamp};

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
        let location = Location::Sqlite(dir.path().join("test.db"));
        let store = Store::open(&location, 2, Durability::Full)
            .await
            .expect("open store");
        (store, dir)
    }

    /// A trial of a new run on a new task, leased until `lease_end`: (run id, trial id).
    pub async fn run_fixture_lease(store: &Store, lease_end: Timestamp) -> (i64, i64) {
        let run_id = super::contract::run_fixture(store).await;
        (
            run_id,
            super::contract::lease(store, run_id, lease_end).await,
        )
    }

    /// [`fresh_store`] for the contract suite, which skips backends it cannot reach.
    pub async fn fresh_sqlite_store() -> Option<(Store, tempfile::TempDir)> {
        Some(fresh_store().await)
    }

    /// The environment variable naming the test PostgreSQL server: a URL of a
    /// role that may create databases (scripts/lib/postgres.sh sets it).
    pub const TEST_POSTGRES: &str = "APPRENTICE_TEST_POSTGRES";

    /// Drops its test database when dropped.
    #[derive(Debug)]
    pub struct DropDatabase {
        admin_url: String,
        name: String,
    }

    impl Drop for DropDatabase {
        fn drop(&mut self) {
            let (admin_url, name) = (self.admin_url.clone(), self.name.clone());
            // Drop runs inside the test's runtime, which cannot block on its own
            // futures: a thread with its own runtime drops the database.
            let dropped = std::thread::spawn(move || {
                tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()
                    .expect("a runtime")
                    .block_on(admin_execute(
                        &admin_url,
                        &format!("DROP DATABASE {name} WITH (FORCE)"),
                    ))
            })
            .join();
            if !matches!(dropped, Ok(Ok(()))) {
                eprintln!("could not drop test database {}", self.name);
            }
        }
    }

    async fn admin_execute(admin_url: &str, sql: &str) -> Result<(), sqlx::Error> {
        use sqlx::Connection as _;
        let mut admin = sqlx::PgConnection::connect(admin_url).await?;
        sqlx::raw_sql(sql).execute(&mut admin).await?;
        admin.close().await
    }

    /// The URL of a new, empty database on the test PostgreSQL server, with the
    /// guard that drops it; `None` (saying so on stderr) when
    /// [`TEST_POSTGRES`] is unset.
    pub async fn fresh_postgres_database() -> Option<(String, DropDatabase)> {
        let Ok(admin_url) = std::env::var(TEST_POSTGRES) else {
            eprintln!("SKIPPED: PostgreSQL tests need {TEST_POSTGRES}=postgres://… (scripts/test.sh starts a server)");
            return None;
        };
        let name = format!(
            "apprentice_test_{:016x}",
            getrandom::u64().expect("OS randomness")
        );
        admin_execute(&admin_url, &format!("CREATE DATABASE {name}"))
            .await
            .expect("create the test database");
        let base = admin_url.split('?').next().unwrap_or(&admin_url);
        let server = base.rsplit_once('/').map_or(base, |(server, _)| server);
        Some((format!("{server}/{name}"), DropDatabase { admin_url, name }))
    }

    /// A fresh, migrated database on the test PostgreSQL server; `None` when
    /// [`TEST_POSTGRES`] is unset.
    pub async fn fresh_postgres_store() -> Option<(Store, DropDatabase)> {
        let (url, guard) = fresh_postgres_database().await?;
        let store = Store::open(&Location::Postgres(url), 2, Durability::Full)
            .await
            .expect("open the PostgreSQL store");
        Some((store, guard))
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
