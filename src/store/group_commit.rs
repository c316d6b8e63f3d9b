//! Group commit on a writer connection, for both backends (SQLite: one writer
//! per process; PostgreSQL: one per run lane and one exclusive, see
//! [`super::postgres`]).
//!
//! A writer's transactions are serialised, one at a time on its connection,
//! but they do not each pay a `COMMIT` (an fsync under
//! SQLite's `synchronous = FULL` or PostgreSQL's `synchronous_commit = on`).
//! The first transaction of a group opens the outer transaction (SQLite:
//! `BEGIN IMMEDIATE`; PostgreSQL: `BEGIN` and the writer's advisory locks,
//! which every instance takes the same way); each later one runs inside it under its own
//! `SAVEPOINT member`. A transaction's [`WriteTransaction::commit`] ends its
//! part, hands the connection to the next queued transaction and waits; the
//! `RELEASE member` of its savepoint is sent with the statement that comes next
//! on the connection (the next member's `SAVEPOINT`, or the `COMMIT`), so a
//! member costs no round trip of its own to end. A committer task queues
//! for the connection behind every transaction already waiting (the lock is
//! FIFO), so when it gets the connection the group is everyone who was queued,
//! and it runs one `COMMIT` for all of them. Only after that `COMMIT` succeeded
//! does any member's `commit` return `Ok`, so an acknowledged write is on disk
//! and visible to every read connection (and every other instance), exactly as
//! with one commit each. On PostgreSQL the write lock is held from the group's
//! first statement to its `COMMIT`, so the other instances' groups wait for it
//! and grow meanwhile: one lock hold and one commit serve a batch of writes.
//!
//! A member that fails or is dropped rolls back its own part only (`ROLLBACK TO
//! member`, or the whole outer transaction when it is the group's first and
//! only member); the others are unaffected. A failed `COMMIT`, or a savepoint
//! statement that fails (SQLite rolled the outer transaction back by itself,
//! PostgreSQL's transaction was aborted by an error somebody ignored, or the
//! connection broke), rolls the group back and fails every member still
//! waiting: a `RELEASE` that fails, whether it ran alone or ahead of the next
//! member's `SAVEPOINT` or of the `COMMIT`, fails the whole group, because the
//! savepoint it was to end may still be there for a `ROLLBACK TO` to undo. The
//! connection then goes back to its pool, and the next group takes a
//! connection from the pool again (a fresh one, when that one was broken).
//!
//! Inside a group a member sees the writes of the members before it, as it
//! would if they had committed just before it began; if the group then fails,
//! it fails with them, so no acknowledged write ever depended on a lost one.

use std::future::Future;
use std::ops::{Deref, DerefMut};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Weak};

use sqlx::pool::PoolConnection;
use sqlx::Pool;
use tokio::sync::{oneshot, Mutex, Notify, OwnedMutexGuard};

use super::Timestamp;

/// What a member waiting for its group's `COMMIT` is told.
type Verdict = Result<(), String>;

/// How a backend's writer connection opens a group and a member.
pub trait Backend: Send + Sync + 'static {
    /// The sqlx database.
    type Db: sqlx::Database;

    /// What a group locks as it opens (PostgreSQL: which advisory locks), fixed
    /// per writer.
    type Lock: std::fmt::Debug + Send + Sync + 'static;

    /// Runs one statement that returns no rows.
    fn execute<'c>(
        conn: &'c mut PoolConnection<Self::Db>,
        sql: &'static str,
    ) -> impl Future<Output = Result<(), sqlx::Error>> + Send + 'c;

    /// Opens the group's outer transaction (taking `lock`) or a member's
    /// savepoint in it, and returns the time the member began: the database's
    /// clock where it decides leases (PostgreSQL), else the process clock.
    fn begin<'c>(
        conn: &'c mut PoolConnection<Self::Db>,
        opening: Opening,
        lock: &'c Self::Lock,
    ) -> impl Future<Output = Result<Timestamp, sqlx::Error>> + Send + 'c;

    /// `COMMIT`s the outer transaction, after `RELEASE member` when
    /// `release_last` (the last member's savepoint is still open).
    fn commit<'c>(
        conn: &'c mut PoolConnection<Self::Db>,
        release_last: bool,
    ) -> impl Future<Output = Result<(), sqlx::Error>> + Send + 'c;
}

/// What a write transaction's first statement opens.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Opening {
    /// The group's outer transaction.
    Group,
    /// A member's savepoint inside it; `release_previous`: the member before
    /// it committed its part and its savepoint is released first.
    Member {
        /// `RELEASE member` comes first.
        release_previous: bool,
    },
}

/// The writer connection with its group state, behind the FIFO lock.
#[derive(Debug)]
struct Group<B: Backend> {
    /// The writer connection, taken from `pool` when a group begins without one.
    conn: Option<PoolConnection<B::Db>>,
    /// Where the writer connection comes from and goes back to.
    pool: Pool<B::Db>,
    /// The writer was closed: transactions fail with `PoolClosed`.
    closed: bool,
    /// An outer transaction is open on `conn`.
    open: bool,
    /// The last member committed its part and its savepoint is not released
    /// yet: the next statement on `conn` releases it.
    release_due: bool,
    /// Members whose part is done and who wait for the group's `COMMIT`.
    waiting: Vec<oneshot::Sender<Verdict>>,
    /// Groups committed, and the members they held, since the writer opened.
    committed: Tally,
    /// Rollbacks (of a member or a whole group) since the writer opened.
    rollbacks: Arc<AtomicU64>,
}

/// How many groups, and how many members in them, were committed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Tally {
    /// `COMMIT`s that succeeded.
    pub groups: u64,
    /// Write transactions acknowledged by those `COMMIT`s.
    pub members: u64,
}

/// The shared half of the writer: the lock and the committer's wake-up.
#[derive(Debug)]
struct Shared<B: Backend> {
    group: Arc<Mutex<Group<B>>>,
    /// Woken whenever a member starts waiting for a `COMMIT`.
    commit_due: Arc<Notify>,
    /// The group's rollback count, readable without the lock.
    rollbacks: Arc<AtomicU64>,
    /// What each group locks as it opens.
    lock: B::Lock,
}

/// The process's writer connection, shared by every write transaction, with
/// its committer task.
#[derive(Debug)]
pub struct GroupWriter<B: Backend>(Arc<Shared<B>>);

impl<B: Backend> Clone for GroupWriter<B> {
    fn clone(&self) -> Self {
        GroupWriter(self.0.clone())
    }
}

/// A write transaction: the writer connection until [`WriteTransaction::commit`];
/// dropping it rolls its own writes back.
#[derive(Debug)]
pub struct WriteTransaction<B: Backend> {
    guard: Option<OwnedMutexGuard<Group<B>>>,
    /// Whether this transaction opened the outer transaction (and so has no savepoint).
    first: bool,
    /// Its opening statement releases the previous member's savepoint and has
    /// not yet succeeded: if it fails or is dropped, the whole group fails.
    releasing: bool,
    /// When this transaction began, by the backend's clock ([`Backend::begin`]).
    began_at: Timestamp,
    writer: GroupWriter<B>,
}

/// The error a member gets when its group failed after its own part succeeded.
fn group_failed(reason: &str) -> sqlx::Error {
    sqlx::Error::Io(std::io::Error::other(format!(
        "the group commit failed: {reason}"
    )))
}

impl<B: Backend> Group<B> {
    fn conn(&mut self) -> Result<&mut PoolConnection<B::Db>, sqlx::Error> {
        self.conn.as_mut().ok_or(sqlx::Error::PoolClosed)
    }

    /// Commits the open outer transaction and tells every waiting member.
    async fn commit_waiting(&mut self) {
        if !self.open {
            return;
        }
        let release_last = std::mem::take(&mut self.release_due);
        let outcome = match self.conn() {
            Ok(conn) => B::commit(conn, release_last).await,
            Err(e) => Err(e),
        };
        self.open = false;
        let verdict = match outcome {
            Ok(()) => {
                self.committed.groups += 1;
                self.committed.members += self.waiting.len() as u64;
                Ok(())
            }
            Err(error) => {
                tracing::error!(%error, members = self.waiting.len(), "group commit failed");
                self.roll_back_outer().await;
                Err(error.to_string())
            }
        };
        for member in self.waiting.drain(..) {
            // A member whose request was dropped no longer listens; its write
            // is committed all the same.
            let _ = member.send(verdict.clone());
        }
    }

    /// Rolls the outer transaction back (it may already be gone) and fails
    /// every waiting member with `reason`.
    async fn fail_group(&mut self, reason: &str) {
        self.roll_back_outer().await;
        for member in self.waiting.drain(..) {
            let _ = member.send(Err(reason.to_owned()));
        }
    }

    /// Rolls the outer transaction back and gives the connection back to its
    /// pool (a broken one is replaced there): the next group takes one anew.
    async fn roll_back_outer(&mut self) {
        self.rollbacks.fetch_add(1, Ordering::SeqCst);
        self.open = false;
        self.release_due = false;
        if let Some(mut conn) = self.conn.take() {
            // Fails harmlessly when SQLite already rolled the transaction back.
            let _ = B::execute(&mut conn, "ROLLBACK").await;
        }
    }

    /// Undoes one member's writes: the whole outer transaction for the group's
    /// first member (no one else has joined it yet), else back to its savepoint.
    async fn roll_back_member(&mut self, first: bool) {
        if first {
            self.roll_back_outer().await;
            return;
        }
        self.rollbacks.fetch_add(1, Ordering::SeqCst);
        let outcome = match self.conn() {
            Ok(conn) => match B::execute(conn, "ROLLBACK TO member").await {
                Ok(()) => B::execute(conn, "RELEASE member").await,
                Err(e) => Err(e),
            },
            Err(e) => Err(e),
        };
        if let Err(error) = outcome {
            self.fail_group(&error.to_string()).await;
        }
    }
}

impl<B: Backend> GroupWriter<B> {
    /// Takes its connections from `pool` (one at a time), opens every group
    /// with `lock`, and starts the committer task.
    pub fn new(pool: Pool<B::Db>, lock: B::Lock) -> GroupWriter<B> {
        let rollbacks = Arc::new(AtomicU64::new(0));
        let group = Arc::new(Mutex::new(Group {
            conn: None,
            pool,
            closed: false,
            open: false,
            release_due: false,
            waiting: Vec::new(),
            committed: Tally::default(),
            rollbacks: rollbacks.clone(),
        }));
        let commit_due = Arc::new(Notify::new());
        let shared = Arc::new(Shared {
            group: group.clone(),
            commit_due: commit_due.clone(),
            rollbacks,
            lock,
        });
        tokio::spawn(committer(group, Arc::downgrade(&shared), commit_due));
        GroupWriter(shared)
    }

    /// How many rollbacks (of one member's part or of a whole group) this
    /// writer has done. Row ids that a rolled-back write took may be handed out
    /// again (SQLite), so a value cached from a read inside a write transaction
    /// is only known to be committed while this count has not moved.
    pub fn rollbacks(&self) -> u64 {
        self.0.rollbacks.load(Ordering::SeqCst)
    }

    /// Starts a write transaction: waits for the writer connection, then opens
    /// the group's outer transaction or a savepoint inside it.
    pub async fn begin(&self) -> Result<WriteTransaction<B>, sqlx::Error> {
        let mut guard = self.0.group.clone().lock_owned().await;
        if guard.closed {
            return Err(sqlx::Error::PoolClosed);
        }
        if guard.conn.is_none() {
            guard.conn = Some(guard.pool.acquire().await?);
        }
        let first = !guard.open;
        let opening = if first {
            Opening::Group
        } else {
            Opening::Member {
                release_previous: std::mem::take(&mut guard.release_due),
            }
        };
        // Marked open before the statement runs: if this future is dropped
        // mid-statement, the transaction's drop rolls back whatever ran.
        guard.open = true;
        let mut tx = WriteTransaction {
            guard: Some(guard),
            first,
            releasing: opening
                == Opening::Member {
                    release_previous: true,
                },
            // Replaced by the backend's time once the statement has run.
            began_at: Timestamp::now(),
            writer: self.clone(),
        };
        let lock = &self.0.lock;
        tx.began_at = B::begin(tx.pool_connection(), opening, lock).await?;
        tx.releasing = false;
        Ok(tx)
    }

    /// Waits for the transactions in flight, commits a group still open, logs
    /// the tally and gives the writer connection back to its pool; later
    /// transactions fail with `PoolClosed`.
    pub async fn close(&self) {
        let mut group = self.0.group.lock().await;
        group.commit_waiting().await;
        let Tally { groups, members } = group.committed;
        tracing::info!(groups, members, "writer closed: group commits");
        group.closed = true;
        group.conn = None;
        self.0.commit_due.notify_one();
    }

    /// The groups and members committed so far.
    #[cfg(test)]
    async fn tally(&self) -> Tally {
        self.0.group.lock().await.committed
    }
}

impl<B: Backend> Drop for Shared<B> {
    fn drop(&mut self) {
        // Lets the committer see that the writer is gone.
        self.commit_due.notify_one();
    }
}

/// Commits each group: woken by a member that waits, it queues for the writer
/// connection behind every transaction already queued, then commits them all.
/// Ends when the writer is closed or dropped (`writer` has no strong handle
/// left). It keeps one handle on the group for its whole life, so the handles
/// on the group are the writer's, the committer's and those of the
/// transactions holding or queued for the lock.
async fn committer<B: Backend>(
    group: Arc<Mutex<Group<B>>>,
    writer: Weak<Shared<B>>,
    commit_due: Arc<Notify>,
) {
    loop {
        commit_due.notified().await;
        if writer.strong_count() == 0 {
            return;
        }
        let mut group = group.lock().await;
        if group.closed {
            return;
        }
        group.commit_waiting().await;
    }
}

impl<B: Backend> WriteTransaction<B> {
    /// Ends this transaction's part and returns once the group holding it is
    /// committed (on disk under full durability).
    pub async fn commit(mut self) -> Result<(), sqlx::Error> {
        let mut guard = self
            .guard
            .take()
            .expect("a live transaction holds the writer");
        // Released by the next statement on the connection (see the module doc).
        guard.release_due = !self.first;
        let (tell, verdict) = oneshot::channel();
        guard.waiting.push(tell);
        drop(guard);
        self.writer.0.commit_due.notify_one();
        match verdict.await {
            Ok(Ok(())) => Ok(()),
            Ok(Err(reason)) => Err(group_failed(&reason)),
            Err(_) => Err(group_failed("the writer was closed")),
        }
    }

    /// When this transaction began, by the backend's clock ([`Backend::begin`]).
    pub fn began_at(&self) -> Timestamp {
        self.began_at
    }

    fn pool_connection(&mut self) -> &mut PoolConnection<B::Db> {
        self.guard
            .as_mut()
            .expect("a live transaction holds the writer")
            .conn
            .as_mut()
            .expect("a transaction began on an open writer")
    }
}

impl<B: Backend> Drop for WriteTransaction<B> {
    fn drop(&mut self) {
        let Some(mut guard) = self.guard.take() else {
            return;
        };
        let (first, releasing) = (self.first, self.releasing);
        // The rollback needs the connection, which the guard keeps locked until
        // it is done; without a runtime (shutdown) the connection is closing anyway.
        if let Ok(runtime) = tokio::runtime::Handle::try_current() {
            runtime.spawn(async move {
                if releasing {
                    // The previous member's savepoint may or may not have been
                    // released: no `ROLLBACK TO` can be sure to undo only ours.
                    guard
                        .fail_group("a savepoint's release failed or was interrupted")
                        .await;
                } else {
                    guard.roll_back_member(first).await;
                }
            });
        }
    }
}

impl<B: Backend> Deref for WriteTransaction<B> {
    type Target = <B::Db as sqlx::Database>::Connection;
    fn deref(&self) -> &Self::Target {
        self.guard
            .as_ref()
            .expect("a live transaction holds the writer")
            .conn
            .as_deref()
            .expect("a transaction began on an open writer")
    }
}

impl<B: Backend> DerefMut for WriteTransaction<B> {
    fn deref_mut(&mut self) -> &mut Self::Target {
        self.pool_connection()
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::time::{Duration, Instant};

    use super::{Backend, GroupWriter, Tally};
    use crate::store::sql::{query, query_scalar};
    use crate::store::test_support::{fresh_postgres_store, fresh_store};
    use crate::store::{Database, Store};

    /// Runs `check` with the writer of a fresh store of each backend (PostgreSQL
    /// only where the test server is set).
    macro_rules! on_both_backends {
        ($check:ident) => {{
            let (store, _dir) = fresh_store().await;
            let Database::Sqlite(db) = &store.0 else {
                unreachable!("fresh_store opens SQLite")
            };
            $check(&store, &db.writer).await;
            if let Some((store, _guard)) = fresh_postgres_store().await {
                let Database::Postgres(db) = &store.0 else {
                    unreachable!("fresh_postgres_store opens PostgreSQL")
                };
                $check(&store, &db.writer).await;
                store.close().await;
            }
        }};
    }

    async fn rows(store: &Store, table: &str) -> Vec<i64> {
        let sql = format!("SELECT id FROM {table} ORDER BY id");
        query_scalar(sql.as_str())
            .fetch_all(&mut store.read().await.unwrap())
            .await
            .unwrap()
    }

    /// Creates the scratch tables `t` and, with a deferred foreign key into
    /// it, `child`, committed.
    async fn scratch_tables(store: &Store) {
        let mut tx = store.begin_write().await.unwrap();
        for sql in [
            "CREATE TABLE t (id BIGINT PRIMARY KEY)",
            "CREATE TABLE child (id BIGINT PRIMARY KEY, \
             t_id BIGINT REFERENCES t(id) DEFERRABLE INITIALLY DEFERRED)",
        ] {
            query(sql).execute(&mut tx).await.unwrap();
        }
        tx.commit().await.unwrap();
    }

    /// Marks a statement whose error the member ignores (an SQL comment).
    const IGNORED: &str = "-- error ignored\n";

    /// Runs `members` concurrently, queued for the writer in their order while
    /// the test holds it, so that they all form one group (unless one's failure
    /// ends it); returns their outcomes in order.
    async fn as_one_group<B: Backend>(
        store: &Store,
        writer: &GroupWriter<B>,
        members: Vec<Vec<&'static str>>,
    ) -> Vec<Result<(), String>> {
        let held = writer.0.group.clone().lock_owned().await;
        let mut handles = Vec::new();
        for statements in members {
            // Each member waiting for the lock holds a handle on it; the lock
            // is FIFO, so the members take it in this order.
            let queued_before = Arc::strong_count(&writer.0.group);
            let store = store.clone();
            handles.push(tokio::spawn(async move {
                let mut tx = store.begin_write().await.map_err(|e| e.to_string())?;
                for sql in statements {
                    let outcome = query(sql).execute(&mut tx).await;
                    if !sql.starts_with(IGNORED) {
                        outcome.map_err(|e| e.to_string())?;
                    }
                }
                tx.commit().await.map_err(|e| e.to_string())
            }));
            let deadline = Instant::now() + Duration::from_secs(10);
            while Arc::strong_count(&writer.0.group) <= queued_before {
                assert!(Instant::now() < deadline, "a member never queued");
                tokio::task::yield_now().await;
            }
        }
        drop(held);
        let mut outcomes = Vec::new();
        for handle in handles {
            outcomes.push(handle.await.unwrap());
        }
        outcomes
    }

    async fn queued_writers_share_one_commit<B: Backend>(store: &Store, writer: &GroupWriter<B>) {
        scratch_tables(store).await;
        let before = writer.tally().await;
        let epoch = store.rollback_epoch();
        let outcomes = as_one_group(
            store,
            writer,
            vec![
                vec!["INSERT INTO t (id) VALUES (1)"],
                // Its first insert lands, its second fails whichever order the
                // members take the writer in: only its own part goes.
                vec![
                    "INSERT INTO t (id) VALUES (2)",
                    "INSERT INTO t (id) VALUES (2)",
                ],
                vec!["INSERT INTO t (id) VALUES (3)"],
            ],
        )
        .await;
        assert!(outcomes[0].is_ok() && outcomes[2].is_ok(), "{outcomes:?}");
        let error = outcomes[1].as_ref().unwrap_err().to_lowercase();
        assert!(error.contains("unique"), "{error}");
        // Acknowledged means visible to every read connection.
        assert_eq!(rows(store, "t").await, vec![1, 3]);
        // On SQLite, whose row ids a rollback hands out again, the failed
        // member's rollback moves the epoch caches check.
        let moved = if store.is_shared() { 0 } else { 1 };
        assert_eq!(store.rollback_epoch(), epoch + moved);
        assert_eq!(
            writer.tally().await,
            Tally {
                groups: before.groups + 1,
                members: before.members + 2
            }
        );
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn queued_writers_share_one_commit_and_a_failed_one_rolls_back_alone() {
        on_both_backends!(queued_writers_share_one_commit);
    }

    async fn a_failed_commit_fails_every_member<B: Backend>(
        store: &Store,
        writer: &GroupWriter<B>,
    ) {
        scratch_tables(store).await;
        let rollbacks = writer.rollbacks();
        let outcomes = as_one_group(
            store,
            writer,
            vec![
                vec!["INSERT INTO t (id) VALUES (1)"],
                // A deferred foreign key is checked only by the group's COMMIT.
                vec!["INSERT INTO child (id, t_id) VALUES (1, 99)"],
                vec!["INSERT INTO t (id) VALUES (2)"],
            ],
        )
        .await;
        for outcome in &outcomes {
            let error = outcome.as_ref().unwrap_err().to_lowercase();
            assert!(error.contains("group commit failed"), "{error}");
            assert!(error.contains("foreign key"), "{error}");
        }
        assert!(rows(store, "t").await.is_empty());
        assert!(rows(store, "child").await.is_empty());
        assert!(writer.rollbacks() > rollbacks);
        // The writer carries on with the next group.
        let outcomes =
            as_one_group(store, writer, vec![vec!["INSERT INTO t (id) VALUES (5)"]]).await;
        assert_eq!(outcomes, vec![Ok(())]);
        assert_eq!(rows(store, "t").await, vec![5]);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_failed_commit_fails_every_member_and_keeps_nothing() {
        on_both_backends!(a_failed_commit_fails_every_member);
    }

    async fn a_dropped_first_member_rolls_back<B: Backend>(store: &Store, _: &GroupWriter<B>) {
        scratch_tables(store).await;
        let mut tx = store.begin_write().await.unwrap();
        query("INSERT INTO t (id) VALUES (7)")
            .execute(&mut tx)
            .await
            .unwrap();
        drop(tx);
        let mut tx = store.begin_write().await.unwrap();
        query("INSERT INTO t (id) VALUES (8)")
            .execute(&mut tx)
            .await
            .unwrap();
        tx.commit().await.unwrap();
        assert_eq!(rows(store, "t").await, vec![8]);
        store.close().await;
        let error = store.begin_write().await.unwrap_err();
        assert!(error.to_string().contains("closed"), "{error}");
    }

    #[tokio::test]
    async fn a_dropped_first_member_rolls_back_and_close_refuses_later_writes() {
        on_both_backends!(a_dropped_first_member_rolls_back);
    }

    /// On PostgreSQL an error aborts the whole outer transaction, so a member
    /// that ignores one and commits must not be acknowledged, nor may the
    /// members around it (their writes went with the abort): the next
    /// statement on the connection (the next member's `RELEASE` and
    /// `SAVEPOINT`, or the `COMMIT`, which on an aborted transaction would
    /// otherwise report a rollback as success) fails the whole group.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn an_ignored_error_on_postgres_fails_its_group_instead_of_a_silent_rollback() {
        let Some((store, _guard)) = fresh_postgres_store().await else {
            return;
        };
        let Database::Postgres(db) = &store.0 else {
            unreachable!("fresh_postgres_store opens PostgreSQL")
        };
        scratch_tables(&store).await;
        let ignored_duplicate = "-- error ignored\nINSERT INTO t (id) VALUES (2)";
        // Alone: its COMMIT fails.
        let outcomes = as_one_group(
            &store,
            &db.writer,
            vec![vec!["INSERT INTO t (id) VALUES (2)", ignored_duplicate]],
        )
        .await;
        assert!(outcomes[0].is_err(), "{outcomes:?}");
        // In a group. First: the next member's SAVEPOINT fails and its rollback
        // ends the group; the member after it opens a new one. In the middle or
        // last: the next member's RELEASE, or the COMMIT's, fails the group.
        for (position, expected) in [
            (0, vec![Err(()), Err(()), Ok(())]),
            (1, vec![Err(()), Err(()), Err(())]),
            (2, vec![Err(()), Err(()), Err(())]),
        ] {
            let mut members = vec![
                vec!["INSERT INTO t (id) VALUES (1)"],
                vec!["INSERT INTO t (id) VALUES (3)"],
            ];
            members.insert(
                position,
                vec!["INSERT INTO t (id) VALUES (2)", ignored_duplicate],
            );
            let outcomes = as_one_group(&store, &db.writer, members).await;
            let acknowledged: Vec<Result<(), ()>> = outcomes
                .iter()
                .map(|o| o.as_ref().map(drop).map_err(drop))
                .collect();
            assert_eq!(acknowledged, expected, "at {position}: {outcomes:?}");
            // What was acknowledged is stored; nothing else is.
            let stored = if position == 0 { vec![3] } else { vec![] };
            assert_eq!(rows(&store, "t").await, stored, "at {position}");
            let mut tx = store.begin_write().await.unwrap();
            query("DELETE FROM t").execute(&mut tx).await.unwrap();
            tx.commit().await.unwrap();
        }
        let outcomes = as_one_group(
            &store,
            &db.writer,
            vec![vec!["INSERT INTO t (id) VALUES (5)"]],
        )
        .await;
        assert_eq!(outcomes, vec![Ok(())]);
        assert_eq!(rows(&store, "t").await, vec![5]);
        store.close().await;
    }

    /// A connection that breaks under an open group (its backend is
    /// terminated) fails that group only: the next group runs on a fresh
    /// connection from the pool.
    #[tokio::test]
    async fn a_broken_writer_connection_is_replaced_by_the_next_group() {
        let Some((store, _guard)) = fresh_postgres_store().await else {
            return;
        };
        scratch_tables(&store).await;
        let mut tx = store.begin_write().await.unwrap();
        let backend: i64 = query_scalar("SELECT pg_backend_pid()::bigint")
            .fetch_one(&mut tx)
            .await
            .unwrap();
        query("INSERT INTO t (id) VALUES (1)")
            .execute(&mut tx)
            .await
            .unwrap();
        let terminated: bool = query_scalar("SELECT pg_terminate_backend($1::integer)")
            .bind(backend)
            .fetch_one(&mut store.read().await.unwrap())
            .await
            .unwrap();
        assert!(terminated);
        assert!(tx.commit().await.is_err());
        let mut tx = store.begin_write().await.unwrap();
        query("INSERT INTO t (id) VALUES (2)")
            .execute(&mut tx)
            .await
            .unwrap();
        tx.commit().await.unwrap();
        assert_eq!(rows(&store, "t").await, vec![2]);
        store.close().await;
    }
}
