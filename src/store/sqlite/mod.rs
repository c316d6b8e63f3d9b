//! The SQLite backend: sqlx over one SQLite file.
//!
//! One writer connection (every read-modify-write runs on it, concurrent ones
//! sharing one `BEGIN IMMEDIATE … COMMIT` with a savepoint each: see
//! [`super::group_commit`]) and a small pool of read connections, all in WAL mode with `busy_timeout`,
//! foreign keys on and, by default, `synchronous = FULL`, so an acknowledged
//! commit survives a crash of the process or the machine (see [`Durability`]).
//! The repositories (shared with PostgreSQL, in `store`) hold the SQL.

use std::path::Path;
use std::time::Duration;

use sqlx::migrate::Migrator;
use sqlx::pool::PoolConnection;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::Sqlite;

use super::group_commit::{self, GroupWriter, Opening};
use super::{Durability, StoreResult, Timestamp};

/// The schema migrations, embedded from `migrations/` at compile time.
pub static MIGRATOR: Migrator = sqlx::migrate!("./migrations");

/// A connection borrowed from the read pool.
pub type ReadConnection = PoolConnection<Sqlite>;

/// A write transaction on the writer connection, in its group.
pub type WriteTransaction = group_commit::WriteTransaction<GroupBackend>;

/// SQLite's side of the group commit.
#[derive(Debug)]
pub struct GroupBackend;

impl group_commit::Backend for GroupBackend {
    type Db = Sqlite;
    /// One writer connection: `BEGIN IMMEDIATE` locks the whole database.
    type Lock = ();

    async fn execute(
        conn: &mut PoolConnection<Sqlite>,
        sql: &'static str,
    ) -> Result<(), sqlx::Error> {
        sqlx::query(sql).execute(&mut **conn).await.map(drop)
    }

    /// `BEGIN IMMEDIATE` or `SAVEPOINT member` (after `RELEASE member` when
    /// due), then the process clock (one machine's database: its clock decides).
    async fn begin(
        conn: &mut PoolConnection<Sqlite>,
        opening: Opening,
        _: &(),
    ) -> Result<Timestamp, sqlx::Error> {
        match opening {
            Opening::Group => Self::execute(conn, "BEGIN IMMEDIATE").await?,
            Opening::Member { release_previous } => {
                if release_previous {
                    Self::execute(conn, "RELEASE member").await?;
                }
                Self::execute(conn, "SAVEPOINT member").await?;
            }
        }
        Ok(Timestamp::now())
    }

    async fn commit(
        conn: &mut PoolConnection<Sqlite>,
        release_last: bool,
    ) -> Result<(), sqlx::Error> {
        if release_last {
            Self::execute(conn, "RELEASE member").await?;
        }
        Self::execute(conn, "COMMIT").await
    }
}

/// An open SQLite database: the writer connection (its one-connection pool,
/// and the group committer that holds it) and the read pool.
#[derive(Clone, Debug)]
pub struct Database {
    writer_pool: SqlitePool,
    pub(super) writer: GroupWriter<GroupBackend>,
    reader: SqlitePool,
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

/// A read-only pool of one connection on the existing database at `path`,
/// neither created nor migrated (the source of a copy).
pub async fn read_only_pool(path: &Path) -> StoreResult<SqlitePool> {
    let options = connect_options(path, Durability::Full)
        .create_if_missing(false)
        .read_only(true);
    Ok(SqlitePoolOptions::new()
        .max_connections(1)
        .acquire_timeout(Duration::from_secs(30))
        .connect_with(options)
        .await?)
}

impl Database {
    /// Opens (creating if missing) the database at `path` and applies pending migrations.
    pub async fn open(
        path: &Path,
        read_connections: u32,
        durability: Durability,
    ) -> StoreResult<Database> {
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
        let group_writer = GroupWriter::new(writer.clone(), ());
        let reader = SqlitePoolOptions::new()
            .max_connections(read_connections.max(1))
            .test_before_acquire(false)
            .acquire_timeout(Duration::from_secs(30))
            .connect_with(connect_options(path, durability).read_only(true))
            .await?;
        Ok(Database {
            writer_pool: writer,
            writer: group_writer,
            reader,
        })
    }

    /// How many migrations the database has applied.
    pub async fn applied_migrations(&self) -> StoreResult<usize> {
        let applied: i64 =
            sqlx::query_scalar("SELECT count(*) FROM _sqlx_migrations WHERE success")
                .fetch_one(&self.reader)
                .await?;
        Ok(applied as usize)
    }

    /// Starts a write transaction on the single writer connection: a group's
    /// `BEGIN IMMEDIATE`, or a savepoint in the group already open.
    pub async fn begin_write(&self) -> StoreResult<WriteTransaction> {
        Ok(self.writer.begin().await?)
    }

    /// How many rollbacks the writer has done (see [`GroupWriter::rollbacks`]).
    pub fn rollbacks(&self) -> u64 {
        self.writer.rollbacks()
    }

    /// A connection from the read pool.
    pub async fn read(&self) -> StoreResult<ReadConnection> {
        Ok(self.reader.acquire().await?)
    }

    /// True when the database answers and every embedded migration is applied.
    pub async fn is_ready(&self) -> bool {
        matches!(self.applied_migrations().await, Ok(n) if n == MIGRATOR.iter().count())
    }

    /// Closes the read pool, commits the open group, checkpoints the WAL into
    /// the main file (`PRAGMA wal_checkpoint(TRUNCATE)`, which also empties the
    /// `-wal` file), logs the outcome and closes the writer.
    pub async fn close(&self) {
        self.reader.close().await;
        // Gives the connection back to its pool, which the checkpoint then borrows it from.
        self.writer.close().await;
        let checkpoint: Result<(i64, i64, i64), _> =
            sqlx::query_as("PRAGMA wal_checkpoint(TRUNCATE)")
                .fetch_one(&self.writer_pool)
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
        self.writer_pool.close().await;
    }
}

#[cfg(test)]
mod tests {
    use crate::store::sql::{query, query_scalar};
    use crate::store::test_support::{fresh_store, insert_raw_task};

    #[tokio::test]
    async fn the_schema_has_its_views_and_runs_in_wal_mode() {
        let (store, _dir) = fresh_store().await;
        let mut conn = store.read().await.unwrap();
        let views: Vec<String> =
            query_scalar("SELECT name FROM sqlite_master WHERE type = 'view' ORDER BY name")
                .fetch_all(&mut conn)
                .await
                .unwrap();
        assert_eq!(views, vec!["learning_curve", "trial_summary"]);
        let journal: String = query_scalar("PRAGMA journal_mode")
            .fetch_one(&mut conn)
            .await
            .unwrap();
        assert_eq!(journal, "wal");
    }

    #[tokio::test]
    async fn infinite_reals_are_refused_by_the_schema() {
        let (store, _dir) = fresh_store().await;
        let mut tx = store.begin_write().await.unwrap();
        let task_id = insert_raw_task(&mut tx, 1).await;
        let result = query(
            "INSERT INTO demonstrations (task_id, context_json, weights_json, reward, created_at)
             VALUES ($1, '[]', '[0]', $2, 'now')",
        )
        .bind(task_id)
        .bind(f64::INFINITY)
        .execute(&mut tx)
        .await;
        let error = result.expect_err("an infinite reward must violate the CHECK");
        assert!(error.to_string().contains("CHECK"), "{error}");
    }
}
