//! Group commit on the single writer connection.
//!
//! Write transactions are still serialised, one at a time on the one writer
//! connection, but they no longer each pay a `COMMIT` (an fsync under
//! `synchronous = FULL`). The first transaction of a group opens an outer
//! `BEGIN IMMEDIATE`; each later one runs inside it under its own
//! `SAVEPOINT member`. A transaction's [`WriteTransaction::commit`] ends its
//! part (nothing for the first, `RELEASE member` for the others), hands the
//! connection to the next queued transaction and waits: a committer task queues
//! for the connection behind every transaction already waiting (the lock is
//! FIFO), so when it gets the connection the group is everyone who was queued,
//! and it runs one `COMMIT` for all of them. Only after that `COMMIT` succeeded
//! does any member's `commit` return `Ok`, so an acknowledged write is on disk
//! and visible to every read connection, exactly as with one commit each.
//!
//! A member that fails or is dropped rolls back its own part only (`ROLLBACK TO
//! member`, or the whole outer transaction when it is the group's first and
//! only member); the others are unaffected. A failed `COMMIT`, or a savepoint
//! statement that fails (SQLite rolled the outer transaction back by itself),
//! rolls the group back and fails every member still waiting.
//!
//! Inside a group a member sees the writes of the members before it, as it
//! would if they had committed just before it began; if the group then fails,
//! it fails with them, so no acknowledged write ever depended on a lost one.

use std::ops::{Deref, DerefMut};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Weak};

use sqlx::pool::PoolConnection;
use sqlx::Sqlite;
use tokio::sync::{oneshot, Mutex, Notify, OwnedMutexGuard};

/// The writer connection's native type.
type Connection = sqlx::SqliteConnection;

/// What a member waiting for its group's `COMMIT` is told.
type Verdict = Result<(), String>;

/// The writer connection with its group state, behind the FIFO lock.
#[derive(Debug)]
struct Group {
    /// The writer connection; `None` once the database is closed.
    conn: Option<PoolConnection<Sqlite>>,
    /// An outer transaction is open on `conn`.
    open: bool,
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
struct Shared {
    group: Arc<Mutex<Group>>,
    /// Woken whenever a member starts waiting for a `COMMIT`.
    commit_due: Arc<Notify>,
    /// The group's rollback count, readable without the lock.
    rollbacks: Arc<AtomicU64>,
}

/// The single writer connection, shared by every write transaction, with its
/// committer task.
#[derive(Debug, Clone)]
pub struct GroupWriter(Arc<Shared>);

/// A write transaction: the writer connection until [`WriteTransaction::commit`];
/// dropping it rolls its own writes back.
#[derive(Debug)]
pub struct WriteTransaction {
    guard: Option<OwnedMutexGuard<Group>>,
    /// Whether this transaction opened the outer transaction (and so has no savepoint).
    first: bool,
    writer: GroupWriter,
}

/// The error a member gets when its group failed after its own part succeeded.
fn group_failed(reason: &str) -> sqlx::Error {
    sqlx::Error::Io(std::io::Error::other(format!(
        "the group commit failed: {reason}"
    )))
}

async fn run(conn: &mut Connection, sql: &'static str) -> Result<(), sqlx::Error> {
    sqlx::query(sql).execute(conn).await.map(|_| ())
}

impl Group {
    fn conn(&mut self) -> Result<&mut Connection, sqlx::Error> {
        self.conn.as_deref_mut().ok_or(sqlx::Error::PoolClosed)
    }

    /// Commits the open outer transaction and tells every waiting member.
    async fn commit_waiting(&mut self) {
        if !self.open {
            return;
        }
        let outcome = match self.conn() {
            Ok(conn) => run(conn, "COMMIT").await,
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

    async fn roll_back_outer(&mut self) {
        self.rollbacks.fetch_add(1, Ordering::SeqCst);
        self.open = false;
        if let Ok(conn) = self.conn() {
            // Fails harmlessly when SQLite already rolled the transaction back.
            let _ = run(conn, "ROLLBACK").await;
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
            Ok(conn) => match run(conn, "ROLLBACK TO member").await {
                Ok(()) => run(conn, "RELEASE member").await,
                Err(e) => Err(e),
            },
            Err(e) => Err(e),
        };
        if let Err(error) = outcome {
            self.fail_group(&error.to_string()).await;
        }
    }
}

impl GroupWriter {
    /// Takes `conn` as the writer connection and starts the committer task.
    pub fn new(conn: PoolConnection<Sqlite>) -> GroupWriter {
        let rollbacks = Arc::new(AtomicU64::new(0));
        let group = Arc::new(Mutex::new(Group {
            conn: Some(conn),
            open: false,
            waiting: Vec::new(),
            committed: Tally::default(),
            rollbacks: rollbacks.clone(),
        }));
        let commit_due = Arc::new(Notify::new());
        let shared = Arc::new(Shared {
            group: group.clone(),
            commit_due: commit_due.clone(),
            rollbacks,
        });
        tokio::spawn(committer(group, Arc::downgrade(&shared), commit_due));
        GroupWriter(shared)
    }

    /// How many rollbacks (of one member's part or of a whole group) this
    /// writer has done. Row ids that a rolled-back write took may be handed out
    /// again, so a value cached from a read inside a write transaction is only
    /// known to be committed while this count has not moved.
    pub fn rollbacks(&self) -> u64 {
        self.0.rollbacks.load(Ordering::SeqCst)
    }

    /// Starts a write transaction: waits for the writer connection, then opens
    /// the group's outer transaction or a savepoint inside it.
    pub async fn begin(&self) -> Result<WriteTransaction, sqlx::Error> {
        let mut guard = self.0.group.clone().lock_owned().await;
        guard.conn()?;
        let first = !guard.open;
        // Marked open before the statement runs: if this future is dropped
        // mid-statement, the transaction's drop rolls back whatever ran.
        guard.open = true;
        let mut tx = WriteTransaction {
            guard: Some(guard),
            first,
            writer: self.clone(),
        };
        run(
            &mut tx,
            if first {
                "BEGIN IMMEDIATE"
            } else {
                "SAVEPOINT member"
            },
        )
        .await?;
        Ok(tx)
    }

    /// Waits for the transactions in flight, commits a group still open, logs
    /// the tally and takes the writer connection out, so that later
    /// transactions fail with `PoolClosed`; the caller gives it back to its
    /// pool by dropping it.
    pub async fn close(&self) -> Option<PoolConnection<Sqlite>> {
        let mut group = self.0.group.lock().await;
        group.commit_waiting().await;
        let Tally { groups, members } = group.committed;
        tracing::info!(groups, members, "writer closed: group commits");
        let conn = group.conn.take();
        self.0.commit_due.notify_one();
        conn
    }
}

impl Drop for Shared {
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
async fn committer(group: Arc<Mutex<Group>>, writer: Weak<Shared>, commit_due: Arc<Notify>) {
    loop {
        commit_due.notified().await;
        if writer.strong_count() == 0 {
            return;
        }
        let mut group = group.lock().await;
        if group.conn.is_none() {
            return;
        }
        group.commit_waiting().await;
    }
}

impl WriteTransaction {
    /// Ends this transaction's part and returns once the group holding it is
    /// committed (on disk under `synchronous = FULL`).
    pub async fn commit(mut self) -> Result<(), sqlx::Error> {
        if !self.first {
            // On failure (SQLite rolled the outer transaction back, or the
            // connection broke) the drop of `self` fails the whole group.
            run(&mut self, "RELEASE member").await?;
        }
        let mut guard = self
            .guard
            .take()
            .expect("a live transaction holds the writer");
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

    fn conn_ref(&self) -> &Group {
        self.guard
            .as_ref()
            .expect("a live transaction holds the writer")
    }
}

impl Drop for WriteTransaction {
    fn drop(&mut self) {
        let Some(mut guard) = self.guard.take() else {
            return;
        };
        let first = self.first;
        // The rollback needs the connection, which the guard keeps locked until
        // it is done; without a runtime (shutdown) the connection is closing anyway.
        if let Ok(runtime) = tokio::runtime::Handle::try_current() {
            runtime.spawn(async move { guard.roll_back_member(first).await });
        }
    }
}

impl Deref for WriteTransaction {
    type Target = Connection;
    fn deref(&self) -> &Connection {
        self.conn_ref()
            .conn
            .as_deref()
            .expect("a transaction began on an open writer")
    }
}

impl DerefMut for WriteTransaction {
    fn deref_mut(&mut self) -> &mut Connection {
        self.guard
            .as_mut()
            .expect("a live transaction holds the writer")
            .conn
            .as_deref_mut()
            .expect("a transaction began on an open writer")
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::time::{Duration, Instant};

    use super::{GroupWriter, Tally};
    use crate::store::sql::{query, query_scalar};
    use crate::store::test_support::fresh_store;
    use crate::store::{Database, Store};

    fn writer(store: &Store) -> &GroupWriter {
        match &store.0 {
            Database::Sqlite(db) => &db.writer,
            Database::Postgres(_) => unreachable!("fresh_store opens SQLite"),
        }
    }

    async fn tally(store: &Store) -> Tally {
        writer(store).0.group.lock().await.committed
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
            "CREATE TABLE t (id INTEGER PRIMARY KEY)",
            "CREATE TABLE child (id INTEGER PRIMARY KEY, \
             t_id INTEGER REFERENCES t(id) DEFERRABLE INITIALLY DEFERRED)",
        ] {
            query(sql).execute(&mut tx).await.unwrap();
        }
        tx.commit().await.unwrap();
    }

    /// Runs `members` concurrently, each queued for the writer while the test
    /// holds it, so that they all form one group; returns their outcomes in
    /// order.
    async fn as_one_group(
        store: &Store,
        members: Vec<Vec<&'static str>>,
    ) -> Vec<Result<(), String>> {
        let held = writer(store).0.group.clone().lock_owned().await;
        let queued_before = Arc::strong_count(&writer(store).0.group);
        let count = members.len();
        let mut handles = Vec::new();
        for statements in members {
            let store = store.clone();
            handles.push(tokio::spawn(async move {
                let mut tx = store.begin_write().await.map_err(|e| e.to_string())?;
                for sql in statements {
                    query(sql)
                        .execute(&mut tx)
                        .await
                        .map_err(|e| e.to_string())?;
                }
                tx.commit().await.map_err(|e| e.to_string())
            }));
        }
        // Each member waiting for the lock holds a handle on it.
        let deadline = Instant::now() + Duration::from_secs(10);
        while Arc::strong_count(&writer(store).0.group) < queued_before + count {
            assert!(Instant::now() < deadline, "members never queued");
            tokio::task::yield_now().await;
        }
        drop(held);
        let mut outcomes = Vec::new();
        for handle in handles {
            outcomes.push(handle.await.unwrap());
        }
        outcomes
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn queued_writers_share_one_commit_and_a_failed_one_rolls_back_alone() {
        let (store, _dir) = fresh_store().await;
        scratch_tables(&store).await;
        let before = tally(&store).await;
        let epoch = store.rollback_epoch();
        let outcomes = as_one_group(
            &store,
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
        assert!(
            outcomes[1].as_ref().unwrap_err().contains("UNIQUE"),
            "{outcomes:?}"
        );
        // Acknowledged means visible to every read connection.
        assert_eq!(rows(&store, "t").await, vec![1, 3]);
        // The failed member's rollback moves the epoch caches check.
        assert_eq!(store.rollback_epoch(), epoch + 1);
        let after = tally(&store).await;
        assert_eq!(
            after,
            Tally {
                groups: before.groups + 1,
                members: before.members + 2
            }
        );
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_failed_commit_fails_every_member_and_keeps_nothing() {
        let (store, _dir) = fresh_store().await;
        scratch_tables(&store).await;
        let epoch = store.rollback_epoch();
        let outcomes = as_one_group(
            &store,
            vec![
                vec!["INSERT INTO t (id) VALUES (1)"],
                // A deferred foreign key is checked only by the group's COMMIT.
                vec!["INSERT INTO child (id, t_id) VALUES (1, 99)"],
                vec!["INSERT INTO t (id) VALUES (2)"],
            ],
        )
        .await;
        for outcome in &outcomes {
            let error = outcome.as_ref().unwrap_err();
            assert!(error.contains("group commit failed"), "{error}");
            assert!(error.contains("FOREIGN KEY"), "{error}");
        }
        assert!(rows(&store, "t").await.is_empty());
        assert!(rows(&store, "child").await.is_empty());
        assert!(store.rollback_epoch() > epoch);
        // The writer carries on with the next group.
        let outcomes = as_one_group(&store, vec![vec!["INSERT INTO t (id) VALUES (5)"]]).await;
        assert_eq!(outcomes, vec![Ok(())]);
        assert_eq!(rows(&store, "t").await, vec![5]);
    }

    #[tokio::test]
    async fn a_dropped_first_member_rolls_back_and_close_refuses_later_writes() {
        let (store, _dir) = fresh_store().await;
        scratch_tables(&store).await;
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
        assert_eq!(rows(&store, "t").await, vec![8]);
        store.close().await;
        let error = store.begin_write().await.unwrap_err();
        assert!(error.to_string().contains("closed"), "{error}");
    }
}
