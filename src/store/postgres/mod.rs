//! The PostgreSQL backend: sqlx over a pool on one database that any number of
//! server instances share.
//!
//! Every write transaction runs under transaction-scoped advisory locks that
//! every instance takes the same way, so each read-modify-write (the next
//! trial number, a tell, an optimiser's generation update, lease expiry) sees
//! every write committed before it that it could conflict with:
//! - a write of one run's trials and optimiser state (ask, tell, fail,
//!   heartbeat, a refit's new state) takes [`WRITE_LOCK`] shared and then its
//!   run's lane lock ([`lane`], [`lane_lock`]; one of [`RUN_LANES`]) exclusively, so
//!   writes of runs in different lanes run at the same time, on every
//!   instance, and writes of runs in one lane run one at a time;
//! - every other write (tasks, models, runs' creation, lease expiry over all
//!   runs, tokens, a copy) takes [`WRITE_LOCK`] exclusively, so it runs alone,
//!   as every write did on SQLite's single writer.
//!
//! No two writers can deadlock on these locks: a write takes at most the two,
//! in that order. Within an instance, concurrent write transactions of one
//! lane (or of the exclusive writer) share one lock hold and one `COMMIT`
//! ([`super::group_commit`]): the group's first takes the locks, the others
//! run under a savepoint each in the same transaction. Reads run in parallel on
//! any instance; the fit queue's claims and heartbeats lock their own rows
//! instead ([`Database::begin_row_locked`]). `Durability::Normal` turns
//! `synchronous_commit` off for the sessions.

use std::future::Future;
use std::str::FromStr;
use std::time::Duration;

use sqlx::migrate::Migrator;
use sqlx::pool::PoolConnection;
use sqlx::postgres::{PgConnectOptions, PgPool, PgPoolOptions};
use sqlx::{Postgres, Row, Transaction};

use super::group_commit::{self, GroupWriter, Opening};
use super::{Durability, StoreError, StoreResult, Timestamp};

/// The schema migrations, embedded from `migrations/postgres/` at compile time.
pub static MIGRATOR: Migrator = sqlx::migrate!("./migrations/postgres");

/// The key of the advisory lock every write transaction takes first: shared
/// by the writes of one run, exclusive by every other write.
pub const WRITE_LOCK: i64 = 0x4150_5052_454e_5449; // "APPRENTI"

/// How many lanes the runs' writes are spread over (run id modulo this). Every
/// instance on a database must use the same count: it is part of the locking
/// protocol, like the keys.
pub const RUN_LANES: i64 = 4;

/// The lane of run `run_id`.
pub fn lane(run_id: i64) -> usize {
    run_id.rem_euclid(RUN_LANES) as usize
}

/// The key of the advisory lock of lane `lane`.
pub fn lane_lock(lane: usize) -> i64 {
    WRITE_LOCK + 1 + lane as i64
}

/// A connection borrowed from the pool.
pub type ReadConnection = PoolConnection<Postgres>;

/// A write transaction under the write lock, in its instance's group.
pub type WriteTransaction = group_commit::WriteTransaction<GroupBackend>;

/// A transaction without the write lock and the database's time when it began.
#[derive(Debug)]
pub struct RowLockedTransaction {
    /// The transaction.
    pub tx: Transaction<'static, Postgres>,
    /// The database's `clock_timestamp()` as the transaction began.
    pub now: Timestamp,
}

/// The database's current time (`clock_timestamp()`, not the transaction's
/// start) as the schema's RFC 3339 UTC text with milliseconds.
macro_rules! clock {
    () => {
        r#"to_char(clock_timestamp() AT TIME ZONE 'UTC', 'YYYY-MM-DD"T"HH24:MI:SS.MS"Z"')"#
    };
}

/// Opens a group of the exclusive writer: the transaction, then the write
/// lock, then the clock once the lock is held (the fenced subquery takes the
/// lock before the clock is read), in one round trip, so the times of
/// successive writes follow their commit order on every instance. The key is
/// [`WRITE_LOCK`].
const BEGIN_GROUP: &str = concat!(
    "BEGIN; SELECT ",
    clock!(),
    " FROM (SELECT pg_advisory_xact_lock(4706349924882469961) OFFSET 0) AS locked"
);

/// Opens a group of a lane's writer like [`BEGIN_GROUP`], with [`WRITE_LOCK`]
/// shared and then the lane's lock `lane_key` exclusive (each fence takes its
/// lock before the query around it runs).
fn begin_lane_group(lane_key: i64) -> String {
    format!(
        "BEGIN; SELECT {} FROM (SELECT pg_advisory_xact_lock({lane_key}) \
         FROM (SELECT pg_advisory_xact_lock_shared({WRITE_LOCK}) OFFSET 0) AS shared \
         OFFSET 0) AS locked",
        clock!()
    )
}

/// The statements that open a writer's groups and take its locks.
#[derive(Debug)]
pub struct GroupLock(std::borrow::Cow<'static, str>);

/// Opens a member of an open group, under the lock the group holds, with the clock.
const BEGIN_MEMBER: &str = concat!("SAVEPOINT member; SELECT ", clock!());

/// [`BEGIN_MEMBER`] after releasing the savepoint of the member before.
const RELEASE_AND_BEGIN_MEMBER: &str =
    concat!("RELEASE member; SAVEPOINT member; SELECT ", clock!());

/// PostgreSQL's side of the group commit.
#[derive(Debug)]
pub struct GroupBackend;

impl group_commit::Backend for GroupBackend {
    type Db = Postgres;
    type Lock = GroupLock;

    async fn execute(
        conn: &mut PoolConnection<Postgres>,
        sql: &'static str,
    ) -> Result<(), sqlx::Error> {
        sqlx::query(sql).execute(&mut **conn).await.map(drop)
    }

    fn begin<'c>(
        conn: &'c mut PoolConnection<Postgres>,
        opening: Opening,
        lock: &'c GroupLock,
    ) -> impl Future<Output = Result<Timestamp, sqlx::Error>> + Send + 'c {
        let sql = match opening {
            Opening::Group => &*lock.0,
            Opening::Member {
                release_previous: false,
            } => BEGIN_MEMBER,
            Opening::Member {
                release_previous: true,
            } => RELEASE_AND_BEGIN_MEMBER,
        };
        async move {
            let text = begin_with_clock(conn, sql).await?;
            parse_clock(&text).map_err(|error| sqlx::Error::Decode(error.to_string().into()))
        }
    }

    /// One round trip. A `COMMIT` of a transaction an error aborted ends it
    /// with a rollback and no error, so a statement that fails on an aborted
    /// transaction goes first (the last member's `RELEASE`, else a `SELECT`):
    /// its error skips the `COMMIT`, and the group is rolled back and failed.
    async fn commit(
        conn: &mut PoolConnection<Postgres>,
        release_last: bool,
    ) -> Result<(), sqlx::Error> {
        let sql = if release_last {
            "RELEASE member; COMMIT"
        } else {
            "SELECT 1; COMMIT"
        };
        sqlx::Executor::execute(&mut **conn, sqlx::raw_sql(sql))
            .await
            .map(drop)
    }
}

/// Runs `sql` (statements, the last one reading the clock) in one round trip
/// and returns the clock's text.
async fn begin_with_clock(conn: &mut sqlx::PgConnection, sql: &str) -> Result<String, sqlx::Error> {
    sqlx::Executor::fetch_one(conn, sqlx::raw_sql(sql))
        .await?
        .try_get(0)
}

/// An open PostgreSQL database: the pool, this instance's exclusive writer and
/// its writer of each run lane.
#[derive(Clone, Debug)]
pub struct Database {
    pool: PgPool,
    pub(super) writer: GroupWriter<GroupBackend>,
    lane_writers: Vec<GroupWriter<GroupBackend>>,
}

/// Changes to `trials` after which [`Database::refresh_statistics`] analyzes
/// it at the least (autovacuum's own threshold is 50 + 10 % of the rows).
const REANALYZE_CHANGES: i64 = 500;

/// The fraction of `trials`' rows whose change makes
/// [`Database::refresh_statistics`] analyze it.
const REANALYZE_FRACTION: f64 = 0.05;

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
        // Reads and writes share the pool; each writer keeps one connection,
        // and a few beyond the readers and writers keep them apart.
        let writers = 1 + RUN_LANES as u32;
        let pool = pool(url, read_connections.max(1) + writers + 4, durability).await?;
        MIGRATOR.run(&pool).await?;
        let writer = GroupWriter::new(pool.clone(), GroupLock(BEGIN_GROUP.into()));
        let lane_writers = (0..RUN_LANES as usize)
            .map(|lane| {
                let opening = begin_lane_group(lane_lock(lane));
                GroupWriter::new(pool.clone(), GroupLock(opening.into()))
            })
            .collect();
        Ok(Database {
            pool,
            writer,
            lane_writers,
        })
    }

    /// How many migrations the database has applied.
    pub async fn applied_migrations(&self) -> StoreResult<usize> {
        let applied: i64 =
            sqlx::query_scalar("SELECT count(*) FROM _sqlx_migrations WHERE success")
                .fetch_one(&self.pool)
                .await?;
        Ok(applied as usize)
    }

    /// Starts a write transaction in the group of this instance's exclusive
    /// writer: the group's first opens a transaction and takes the write lock
    /// exclusively, the others join it under a savepoint; each reads the
    /// database's clock as it begins.
    pub async fn begin_write(&self) -> StoreResult<WriteTransaction> {
        Ok(self.writer.begin().await?)
    }

    /// [`Database::begin_write`] for a write of run `run_id` only, in the
    /// group of its lane's writer, under the write lock shared and the lane's
    /// lock.
    pub async fn begin_run_write(&self, run_id: i64) -> StoreResult<WriteTransaction> {
        Ok(self.lane_writers[lane(run_id)].begin().await?)
    }

    /// Starts a transaction without the write lock, with the database's time:
    /// for statements that lock the one row they change themselves (the fit
    /// queue's claim with `FOR UPDATE SKIP LOCKED`, its guarded heartbeats).
    pub async fn begin_row_locked(&self) -> StoreResult<RowLockedTransaction> {
        let mut tx = self.pool.begin().await?;
        let now: String = sqlx::query_scalar(concat!("SELECT ", clock!()))
            .fetch_one(&mut *tx)
            .await?;
        Ok(RowLockedTransaction {
            tx,
            now: parse_clock(&now)?,
        })
    }

    /// A connection from the pool.
    pub async fn read(&self) -> StoreResult<ReadConnection> {
        Ok(self.pool.acquire().await?)
    }

    /// True when the database answers and every embedded migration is applied.
    pub async fn is_ready(&self) -> bool {
        matches!(self.applied_migrations().await, Ok(n) if n == MIGRATOR.iter().count())
    }

    /// Analyzes `trials` when the changes since its last `ANALYZE` (by
    /// anyone: autovacuum, an operator, another instance) reach
    /// [`REANALYZE_CHANGES`] or [`REANALYZE_FRACTION`] of its rows, whichever
    /// is more; `true` when this call ran `ANALYZE`.
    ///
    /// Where the statistics do not know a run (a new database, or a run that
    /// began after the last `ANALYZE`), the planner estimates one row for it,
    /// every index that matches a hot statement then costs the same, and the
    /// one it picks may read every trial of the run (measured: the tell's
    /// count of a generation's tells read all completed trials of the run
    /// through `trials_completed_by_reward`). Autovacuum analyzes after 10 %
    /// of the table changed and looks once a minute: on a table of a million
    /// trials a new run would have grown to a hundred thousand first.
    pub async fn refresh_statistics(&self) -> StoreResult<bool> {
        let (changes, rows): (i64, f32) = sqlx::query_as(
            "SELECT s.n_mod_since_analyze, c.reltuples FROM pg_stat_user_tables s
             JOIN pg_class c ON c.oid = s.relid WHERE s.relid = 'trials'::regclass",
        )
        .fetch_one(&self.pool)
        .await?;
        let due = REANALYZE_CHANGES.max((f64::from(rows.max(0.0)) * REANALYZE_FRACTION) as i64);
        if changes < due {
            return Ok(false);
        }
        sqlx::query("ANALYZE trials").execute(&self.pool).await?;
        tracing::debug!(changes, rows, "analyzed trials");
        Ok(true)
    }

    /// Commits the open group, then closes every connection.
    pub async fn close(&self) {
        for writer in &self.lane_writers {
            writer.close().await;
        }
        self.writer.close().await;
        self.pool.close().await;
        tracing::info!("PostgreSQL connections closed");
    }
}

/// The clock's text as a [`Timestamp`].
fn parse_clock(text: &str) -> StoreResult<Timestamp> {
    Timestamp::parse(text).ok_or_else(|| StoreError::UnknownValue {
        column: "clock_timestamp()",
        value: text.to_owned(),
    })
}

#[cfg(test)]
mod tests {
    use std::time::{Duration, Instant};

    use super::{redacted, BEGIN_GROUP, REANALYZE_CHANGES, RUN_LANES, WRITE_LOCK};
    use crate::store::test_support::{fresh_postgres_database, run_fixture_lease};
    use crate::store::{trials, Database, Durability, Location, Store, Timestamp};

    /// The times that decide leases follow the database's clock, not the
    /// process's: with the database's clock an hour ahead (a
    /// `clock_timestamp()` that the search path finds before `pg_catalog`'s;
    /// `public` stays first, where the tables are),
    /// every write transaction's time is an hour ahead, and a trial lease that
    /// is live by the process's clock expires by the database's.
    #[tokio::test]
    async fn lease_times_follow_the_database_clock() {
        use sqlx::Connection as _;
        let Some((url, _guard)) = fresh_postgres_database().await else {
            return;
        };
        let location = Location::Postgres(url.clone());
        let store = Store::open(&location, 1, Durability::Full).await.unwrap();
        let live = run_fixture_lease(&store, Timestamp::now().plus_seconds(1800)).await;
        store.close().await;
        let mut conn = sqlx::PgConnection::connect(&url).await.unwrap();
        sqlx::raw_sql(
            "CREATE SCHEMA skewed;
             CREATE FUNCTION skewed.clock_timestamp() RETURNS timestamptz LANGUAGE sql VOLATILE
                 AS $$ SELECT pg_catalog.clock_timestamp() + interval '1 hour' $$;
             DO $$ BEGIN
                 EXECUTE format('ALTER DATABASE %I SET search_path = public, skewed, pg_catalog',
                                current_database());
             END $$;",
        )
        .execute(&mut conn)
        .await
        .unwrap();
        conn.close().await.unwrap();

        let store = Store::open(&location, 1, Durability::Full).await.unwrap();
        let process = Timestamp::now();
        let mut tx = store.begin_write().await.unwrap();
        let locked = tx.now();
        let row_locked = store.begin_row_locked().await.unwrap().now();
        for t in [locked, row_locked] {
            assert!(
                process.plus_seconds(3590) < t && t < process.plus_seconds(3610),
                "{t:?} is not an hour after {process:?}"
            );
        }
        assert_eq!(trials::expire_lapsed(&mut tx, locked).await.unwrap(), 1);
        tx.commit().await.unwrap();
        let mut conn = store.read().await.unwrap();
        let trial = trials::get(&mut conn, live.0, live.1)
            .await
            .unwrap()
            .unwrap();
        assert_eq!(trial.state, crate::api::TrialState::Expired);
        drop(conn);
        store.close().await;
    }

    /// Inserts `rows` leased trials of the run numbered from `first`; the
    /// counts reach the shared statistics as the transaction ends.
    async fn insert_trials(conn: &mut sqlx::PgConnection, run_id: i64, first: i64, rows: i64) {
        let sql = format!(
            "SELECT pg_stat_force_next_flush();
             INSERT INTO trials (run_id, number, state, context_json, weights_json,
                                 lease_expires_at, created_at)
             SELECT {run_id}, n, 'leased', '[]', '[0]', 'x', 'x'
             FROM generate_series({first}, {}) AS n",
            first + rows - 1
        );
        sqlx::raw_sql(&sql).execute(conn).await.unwrap();
    }

    /// When `trials` was last analyzed by hand (not by autovacuum).
    async fn last_analyze(conn: &mut sqlx::PgConnection) -> Result<Option<String>, sqlx::Error> {
        sqlx::query_scalar(
            "SELECT last_analyze::text FROM pg_stat_user_tables WHERE relname = 'trials'",
        )
        .fetch_one(conn)
        .await
    }

    /// `trials` is analyzed once [`REANALYZE_CHANGES`] rows changed since its
    /// last `ANALYZE`, and not again until as many more changed.
    #[tokio::test]
    async fn trials_are_analyzed_when_enough_of_them_changed() {
        use sqlx::Connection as _;
        let Some((url, _guard)) = fresh_postgres_database().await else {
            return;
        };
        let store = Store::open(&Location::Postgres(url.clone()), 1, Durability::Full)
            .await
            .unwrap();
        let Database::Postgres(db) = &store.0 else {
            unreachable!("a postgres:// location opens PostgreSQL")
        };
        let (run_id, _) = run_fixture_lease(&store, Timestamp::now()).await;
        let mut conn = sqlx::PgConnection::connect(&url).await.unwrap();
        insert_trials(&mut conn, run_id, 2, REANALYZE_CHANGES - 10).await;
        assert!(!db.refresh_statistics().await.unwrap());
        assert_eq!(last_analyze(&mut conn).await.unwrap(), None);
        insert_trials(&mut conn, run_id, REANALYZE_CHANGES - 8, 10).await;
        assert!(db.refresh_statistics().await.unwrap());
        assert!(last_analyze(&mut conn).await.unwrap().is_some());
        assert!(!db.refresh_statistics().await.unwrap());
        conn.close().await.unwrap();
        store.close().await;
    }

    /// The checks' functions (`is_finite`, `json_valid`) refuse what they
    /// refused before they moved to PL/pgSQL: ±inf and NaN, text that is not
    /// JSON; and they let finite reals and JSON through.
    #[tokio::test]
    async fn non_finite_reals_and_text_that_is_not_json_are_refused() {
        use sqlx::Connection as _;
        let Some((url, _guard)) = fresh_postgres_database().await else {
            return;
        };
        let store = Store::open(&Location::Postgres(url.clone()), 1, Durability::Full)
            .await
            .unwrap();
        store.close().await;
        let mut conn = sqlx::PgConnection::connect(&url).await.unwrap();
        let task_id: i64 = sqlx::query_scalar(
            "INSERT INTO tasks (name, context_json, context_dim, encoding_kind, encoding_json,
                                parameter_dim, created_at)
             VALUES ('t', '[]', 0, 'raw', '{\"kind\":\"raw\",\"dim\":1}', 1, 'now') RETURNING id",
        )
        .fetch_one(&mut conn)
        .await
        .unwrap();
        let insert = |weights: &'static str, reward: f64| {
            sqlx::query(
                "INSERT INTO demonstrations (task_id, context_json, weights_json, reward, created_at)
                 VALUES ($1, '[]', $2, $3, 'now')",
            )
            .bind(task_id)
            .bind(weights)
            .bind(reward)
        };
        for reward in [f64::INFINITY, f64::NEG_INFINITY, f64::NAN] {
            let error = insert("[0]", reward).execute(&mut conn).await.unwrap_err();
            assert!(error.to_string().contains("check constraint"), "{error}");
        }
        let error = insert("[0", 1.0).execute(&mut conn).await.unwrap_err();
        assert!(error.to_string().contains("json"), "{error}");
        insert("[0.5]", -f64::MAX).execute(&mut conn).await.unwrap();
        let stored: i64 = sqlx::query_scalar("SELECT count(*) FROM demonstrations")
            .fetch_one(&mut conn)
            .await
            .unwrap();
        assert_eq!(stored, 1);
        conn.close().await.unwrap();
    }

    /// Waits until a session of the database waits for an advisory lock.
    async fn until_a_session_waits_for_a_lock(conn: &mut sqlx::PgConnection) {
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            let waiting: i64 = sqlx::query_scalar(
                "SELECT count(*) FROM pg_locks WHERE locktype = 'advisory' AND NOT granted",
            )
            .fetch_one(&mut *conn)
            .await
            .unwrap();
            if waiting > 0 {
                return;
            }
            assert!(Instant::now() < deadline, "no session waits for a lock");
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }

    /// Two instances on one database: a write of a run in another lane than
    /// an open one begins at once; a write of a run in the same lane, and an
    /// exclusive write, wait until the open one commits; a run's write waits
    /// for an open exclusive one.
    #[tokio::test]
    async fn writes_of_runs_in_different_lanes_do_not_wait_for_each_other() {
        use sqlx::Connection as _;
        let Some((url, _guard)) = fresh_postgres_database().await else {
            return;
        };
        let location = Location::Postgres(url.clone());
        let (one, two) = (
            Store::open(&location, 1, Durability::Full).await.unwrap(),
            Store::open(&location, 1, Durability::Full).await.unwrap(),
        );
        let (Database::Postgres(first), Database::Postgres(second)) = (&one.0, &two.0) else {
            unreachable!("a postgres:// location opens PostgreSQL")
        };
        let mut observer = sqlx::PgConnection::connect(&url).await.unwrap();
        let open_for = Duration::from_secs(10);

        let held = first.begin_run_write(1).await.unwrap();
        let other_lane = tokio::time::timeout(open_for, second.begin_run_write(2))
            .await
            .expect("a run of another lane does not wait")
            .unwrap();
        other_lane.commit().await.unwrap();
        held.commit().await.unwrap();

        let waiters = [
            ("a run of the same lane", Some(1 + RUN_LANES)),
            ("an exclusive write", None),
        ];
        for (what, run) in waiters {
            let held = first.begin_run_write(1).await.unwrap();
            let second = second.clone();
            let waiter = tokio::spawn(async move {
                let tx = match run {
                    Some(run) => second.begin_run_write(run).await,
                    None => second.begin_write().await,
                };
                tx.unwrap().commit().await.unwrap();
            });
            until_a_session_waits_for_a_lock(&mut observer).await;
            assert!(!waiter.is_finished(), "{what} did not wait");
            held.commit().await.unwrap();
            tokio::time::timeout(open_for, waiter)
                .await
                .unwrap_or_else(|_| panic!("{what} waited past the commit"))
                .unwrap();
        }

        let exclusive = second.begin_write().await.unwrap();
        let first_clone = first.clone();
        let waiter = tokio::spawn(async move {
            first_clone
                .begin_run_write(3)
                .await
                .unwrap()
                .commit()
                .await
                .unwrap();
        });
        until_a_session_waits_for_a_lock(&mut observer).await;
        assert!(
            !waiter.is_finished(),
            "a run's write did not wait for an exclusive one"
        );
        exclusive.commit().await.unwrap();
        tokio::time::timeout(open_for, waiter)
            .await
            .unwrap()
            .unwrap();

        observer.close().await.unwrap();
        one.close().await;
        two.close().await;
    }

    #[test]
    fn the_group_takes_the_write_lock() {
        assert!(BEGIN_GROUP.contains(&format!("pg_advisory_xact_lock({WRITE_LOCK})")));
    }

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
