//! Copying a whole database to a new, empty one on either backend (`apprentice
//! copy`): SQLite to PostgreSQL to move a lab onto a shared database, or back.
//!
//! The source is opened without migrating it and must have exactly the
//! migrations this binary embeds for its backend; it is read in one read-only
//! transaction (a consistent snapshot). The target is opened as a server would
//! open it (created and migrated), must hold no rows in any table, and receives
//! every row in one write transaction, so a failed copy leaves it empty.
//!
//! Rows are copied column by column as the two schemas have them at run time
//! (SQLite's `pragma_table_info`, PostgreSQL's `information_schema.columns`):
//! every column both tables share, with its value unchanged (integers, doubles
//! bit for bit, text byte for byte, NULLs), ids included. So a column a later
//! migration adds to both schemas is copied without a change here. The tables go
//! in foreign-key order ([`TABLES`]), each in id order. On PostgreSQL the
//! identity sequences are then set past the copied ids, so new rows do not
//! collide with them.

use std::collections::BTreeSet;
use std::path::PathBuf;

use super::sql::{query, query_as, query_scalar, Dialect, Param};
use super::{postgres, sqlite, Connection, Durability, Handle, Location, Store, StoreError};

/// Every table of the schema, in foreign-key order: each table only references
/// tables before it (and `demonstrations` itself, through lower ids).
pub const TABLES: [&str; 9] = [
    "tasks",
    "demonstrations",
    "models",
    "perception_models",
    "runs",
    "trials",
    "trial_events",
    "optimizer_states",
    "tokens",
];

/// Parameters one `INSERT` may bind at most (SQLite allows 32766, PostgreSQL 65535).
const MAX_PARAMS: usize = 30_000;
/// Rows read and inserted at a time (bounds the memory a copy takes).
const MAX_ROWS: usize = 64;

/// Why a copy did not happen; the target is left as it was (or empty and migrated).
#[derive(Debug, thiserror::Error)]
pub enum CopyError {
    /// The database refused a statement, or opening one failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The source SQLite file does not exist.
    #[error("there is no SQLite database at {0}")]
    NoSource(PathBuf),
    /// Source and target name the same database.
    #[error("the source and the target are the same database ({0})")]
    SameDatabase(String),
    /// The source's migrations are not this binary's.
    #[error("the source {location} {difference}")]
    Migrations {
        /// The source, without its password.
        location: String,
        /// What differs and what to do about it.
        difference: String,
    },
    /// The target already holds rows.
    #[error(
        "the target {location} is not empty (table {table} has rows): copy into a new database"
    )]
    NotEmpty {
        /// The target, without its password.
        location: String,
        /// The first table found with rows.
        table: &'static str,
    },
    /// A database has a table the copy does not know.
    #[error("table {0} is not one the copy knows (apprentice::store::copy::TABLES)")]
    UnknownTable(String),
    /// A shared column has different types on the two sides.
    #[error(
        "column {table}.{column} is {source_type} in the source but {target_type} in the target"
    )]
    ColumnType {
        /// The table.
        table: &'static str,
        /// The column.
        column: String,
        /// Its type in the source.
        source_type: String,
        /// Its type in the target.
        target_type: String,
    },
    /// A table lacks its `id` on one side, so it cannot be copied in id order.
    #[error("table {0} has no id column in both databases")]
    NoId(&'static str),
    /// A column's type is not one of the schema's (integer, double, text).
    #[error("column {table}.{column} has type {column_type}, which the copy does not know")]
    UnknownType {
        /// The table.
        table: &'static str,
        /// The column.
        column: String,
        /// Its declared type.
        column_type: String,
    },
}

impl From<sqlx::Error> for CopyError {
    fn from(error: sqlx::Error) -> Self {
        CopyError::Store(StoreError::Database(error))
    }
}

/// What one table's copy did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TableCopy {
    /// The table.
    pub table: &'static str,
    /// Rows copied.
    pub rows: u64,
    /// Columns the source has and the target does not (not copied).
    pub source_only: Vec<String>,
}

/// The storage class of a column, as both schemas use them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Int,
    Real,
    Text,
}

impl Kind {
    /// The kind of a declared type (SQLite's `pragma_table_info` type or
    /// PostgreSQL's `information_schema` `data_type`).
    fn of(declared: &str) -> Option<Kind> {
        match declared.to_ascii_lowercase().as_str() {
            "integer" | "int" | "bigint" | "smallint" => Some(Kind::Int),
            "real" | "double precision" | "double" => Some(Kind::Real),
            "text" | "character varying" | "varchar" => Some(Kind::Text),
            _ => None,
        }
    }

    /// Column `index` of `row` as a parameter of this kind.
    fn read(self, row: &super::sql::Row, index: usize) -> Result<Param, sqlx::Error> {
        Ok(match self {
            Kind::Int => Param::Int(row.try_get(index)?),
            Kind::Real => Param::Real(row.try_get(index)?),
            Kind::Text => Param::Text(row.try_get(index)?),
        })
    }
}

/// A column of a table: its name, declared type and kind.
#[derive(Debug, Clone)]
struct Column {
    name: String,
    declared: String,
    kind: Kind,
}

/// Copies every row of the database at `from` into the new or empty database at
/// `to` (created and migrated when needed), keeping ids; returns what each
/// table's copy did.
pub async fn copy(from: &Location, to: &Location) -> Result<Vec<TableCopy>, CopyError> {
    if from == to {
        return Err(CopyError::SameDatabase(from.to_string()));
    }
    let mut source = open_source(from).await?;
    let copied = copy_from(&mut source.conn, to).await;
    // The read-only snapshot ends either way; nothing was written to the source.
    let ended = query("ROLLBACK").execute(&mut source.conn).await;
    source.close().await;
    let copied = copied?;
    ended?;
    Ok(copied)
}

/// The source: one connection in a read-only transaction, and its pool.
struct Source {
    conn: Connection,
    pool: SourcePool,
}

enum SourcePool {
    Sqlite(sqlx::SqlitePool),
    Postgres(sqlx::PgPool),
}

impl Source {
    async fn close(self) {
        drop(self.conn);
        match self.pool {
            SourcePool::Sqlite(pool) => pool.close().await,
            SourcePool::Postgres(pool) => pool.close().await,
        }
    }
}

/// Opens the database at `location` without migrating it, checks that its
/// migrations are this binary's and starts a read-only transaction on it.
async fn open_source(location: &Location) -> Result<Source, CopyError> {
    let (mut conn, pool, embedded) = match location {
        Location::Sqlite(path) => {
            if !path.is_file() {
                return Err(CopyError::NoSource(path.clone()));
            }
            let pool = sqlite::read_only_pool(path).await?;
            let conn = Connection(Handle::SqliteRead(pool.acquire().await?));
            (conn, SourcePool::Sqlite(pool), &sqlite::MIGRATOR)
        }
        Location::Postgres(url) => {
            let pool = postgres::pool(url, 1, Durability::Full).await?;
            let conn = Connection(Handle::PostgresRead(pool.acquire().await?));
            (conn, SourcePool::Postgres(pool), &postgres::MIGRATOR)
        }
    };
    let applied: Vec<(i64, Vec<u8>)> =
        query_as("SELECT version, checksum FROM _sqlx_migrations WHERE success ORDER BY version")
            .fetch_all(&mut conn)
            .await
            .map_err(|_| CopyError::Migrations {
                location: location.to_string(),
                difference: "has no migration table: it is not an apprentice database".into(),
            })?;
    let embedded: Vec<(i64, Vec<u8>)> = embedded
        .iter()
        .map(|m| (m.version, m.checksum.to_vec()))
        .collect();
    if let Some(difference) = migration_difference(&applied, &embedded, location) {
        return Err(CopyError::Migrations {
            location: location.to_string(),
            difference,
        });
    }
    let begin = match conn.dialect() {
        Dialect::Sqlite => "BEGIN",
        Dialect::Postgres => "BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY",
    };
    query(begin).execute(&mut conn).await?;
    Ok(Source { conn, pool })
}

/// How the `applied` migrations (version, checksum) differ from the `embedded`
/// ones, with what to do; `None` when they are the same.
fn migration_difference(
    applied: &[(i64, Vec<u8>)],
    embedded: &[(i64, Vec<u8>)],
    location: &Location,
) -> Option<String> {
    let versions = |list: &[(i64, Vec<u8>)]| list.iter().map(|m| m.0).collect::<BTreeSet<_>>();
    let (have, want) = (versions(applied), versions(embedded));
    if let Some(newer) = have.difference(&want).next() {
        return Some(format!(
            "has migration {newer}, which this binary does not know: copy it with the apprentice that migrated it"
        ));
    }
    if let Some(missing) = want.difference(&have).next() {
        return Some(format!(
            "lacks migration {missing}: migrate it first with `apprentice migrate --db {location}`"
        ));
    }
    let changed = applied
        .iter()
        .zip(embedded)
        .find(|(a, e)| a.1 != e.1)
        .map(|(a, _)| a.0)?;
    Some(format!(
        "applied a migration {changed} that differs from this binary's: copy it with the apprentice that migrated it"
    ))
}

/// Copies every table from the `source` snapshot into the database at `to`.
async fn copy_from(source: &mut Connection, to: &Location) -> Result<Vec<TableCopy>, CopyError> {
    check_tables(source).await?;
    let target = Store::open(to, 1, Durability::Full).await?;
    let copied = copy_into(source, &target, to).await;
    target.close().await;
    copied
}

async fn copy_into(
    source: &mut Connection,
    target: &Store,
    to: &Location,
) -> Result<Vec<TableCopy>, CopyError> {
    let mut tx = target.begin_write().await?;
    check_tables(&mut tx).await?;
    for table in TABLES {
        let any: Option<i64> = query_scalar(&format!("SELECT id FROM {table} LIMIT 1"))
            .fetch_optional(&mut tx)
            .await?;
        if any.is_some() {
            return Err(CopyError::NotEmpty {
                location: to.to_string(),
                table,
            });
        }
    }
    let mut copied = Vec::with_capacity(TABLES.len());
    for table in TABLES {
        copied.push(copy_table(source, &mut tx, table).await?);
    }
    if tx.dialect() == Dialect::Postgres {
        for table in TABLES {
            // The next id is one past the largest copied (1 for an empty table).
            let sql = format!(
                "SELECT setval(pg_get_serial_sequence('{table}', 'id'),
                               COALESCE((SELECT max(id) FROM {table}), 0) + 1, false)"
            );
            query(&sql).execute(&mut tx).await?;
        }
    }
    tx.commit().await?;
    Ok(copied)
}

/// Refuses a database with a table [`TABLES`] does not list.
async fn check_tables(conn: &mut Connection) -> Result<(), CopyError> {
    match tables(conn)
        .await?
        .into_iter()
        .find(|t| !TABLES.contains(&t.as_str()))
    {
        Some(unknown) => Err(CopyError::UnknownTable(unknown)),
        None => Ok(()),
    }
}

/// The tables of the database (without the migrations' own), by name.
async fn tables(conn: &mut Connection) -> Result<Vec<String>, CopyError> {
    let sql = match conn.dialect() {
        Dialect::Sqlite => {
            "SELECT name FROM sqlite_master WHERE type = 'table'
             AND name NOT LIKE 'sqlite\\_%' ESCAPE '\\' AND name <> '_sqlx_migrations' ORDER BY name"
        }
        Dialect::Postgres => {
            "SELECT table_name::text FROM information_schema.tables
             WHERE table_schema = current_schema() AND table_type = 'BASE TABLE'
             AND table_name <> '_sqlx_migrations' ORDER BY 1"
        }
    };
    Ok(query_scalar(sql).fetch_all(conn).await?)
}

/// The columns of `table` in their schema order.
async fn columns(conn: &mut Connection, table: &'static str) -> Result<Vec<Column>, CopyError> {
    let sql = match conn.dialect() {
        Dialect::Sqlite => "SELECT name, type FROM pragma_table_info($1) ORDER BY cid",
        Dialect::Postgres => {
            "SELECT column_name::text, data_type::text FROM information_schema.columns
             WHERE table_schema = current_schema() AND table_name = $1 ORDER BY ordinal_position"
        }
    };
    let rows: Vec<(String, String)> = query_as(sql).bind(table).fetch_all(conn).await?;
    rows.into_iter()
        .map(|(name, declared)| match Kind::of(&declared) {
            Some(kind) => Ok(Column {
                name,
                declared,
                kind,
            }),
            None => Err(CopyError::UnknownType {
                table,
                column: name,
                column_type: declared,
            }),
        })
        .collect()
}

/// Copies the rows of `table` in id order, the columns both sides have.
async fn copy_table(
    source: &mut Connection,
    target: &mut Connection,
    table: &'static str,
) -> Result<TableCopy, CopyError> {
    let target_columns = columns(target, table).await?;
    let mut shared = Vec::new();
    let mut source_only = Vec::new();
    for column in columns(source, table).await? {
        match target_columns.iter().find(|c| c.name == column.name) {
            Some(other) if other.kind != column.kind => {
                return Err(CopyError::ColumnType {
                    table,
                    column: column.name,
                    source_type: column.declared,
                    target_type: other.declared.clone(),
                })
            }
            Some(_) => shared.push(column),
            None => source_only.push(column.name),
        }
    }
    let names = shared
        .iter()
        .map(|c| format!("\"{}\"", c.name))
        .collect::<Vec<_>>()
        .join(", ");
    let id = shared
        .iter()
        .position(|c| c.name == "id")
        .ok_or(CopyError::NoId(table))?;
    let page = (MAX_PARAMS / shared.len()).clamp(1, MAX_ROWS);
    let select = format!("SELECT {names} FROM {table} WHERE id > $1 ORDER BY id LIMIT {page}");
    let mut last = i64::MIN;
    let mut rows = 0;
    loop {
        let batch = query(&select).bind(last).fetch_all(source).await?;
        let Some(final_row) = batch.last() else {
            break;
        };
        last = final_row.try_get(id)?;
        let mut insert = format!("INSERT INTO {table} ({names}) VALUES ");
        let mut params = Vec::with_capacity(batch.len() * shared.len());
        for (r, row) in batch.iter().enumerate() {
            insert.push_str(if r == 0 { "(" } else { ", (" });
            for (c, column) in shared.iter().enumerate() {
                params.push(column.kind.read(row, c)?);
                let comma = if c == 0 { "" } else { ", " };
                insert.push_str(&format!("{comma}${}", params.len()));
            }
            insert.push(')');
        }
        let inserted = params
            .into_iter()
            .fold(query(&insert), |q, p| q.bind(p))
            .execute(target)
            .await?;
        rows += inserted.rows_affected();
    }
    Ok(TableCopy {
        table,
        rows,
        source_only,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::test_support::{fresh_postgres_store, fresh_store};

    async fn assert_lists_every_table(store: &Store) {
        let mut conn = store.read().await.unwrap();
        let found: BTreeSet<String> = tables(&mut conn).await.unwrap().into_iter().collect();
        let listed: BTreeSet<String> = TABLES.iter().map(|t| t.to_string()).collect();
        assert_eq!(
            found, listed,
            "the schema's tables and the copy's TABLES differ: add a new table to TABLES in foreign-key order"
        );
    }

    #[tokio::test]
    async fn the_copy_lists_every_table_of_the_sqlite_schema() {
        let (store, _dir) = fresh_store().await;
        assert_lists_every_table(&store).await;
    }

    #[tokio::test]
    async fn the_copy_lists_every_table_of_the_postgres_schema() {
        let Some((store, _guard)) = fresh_postgres_store().await else {
            return;
        };
        assert_lists_every_table(&store).await;
        store.close().await;
    }

    #[tokio::test]
    async fn every_column_has_a_kind_the_copy_reads() {
        let (store, _dir) = fresh_store().await;
        let mut conn = store.read().await.unwrap();
        for table in TABLES {
            assert!(!columns(&mut conn, table).await.unwrap().is_empty());
        }
    }

    #[test]
    fn migration_differences_say_what_to_do() {
        let at = Location::Sqlite("a.db".into());
        let m = |v: i64, c: u8| (v, vec![c]);
        assert_eq!(migration_difference(&[m(1, 1)], &[m(1, 1)], &at), None);
        let older = migration_difference(&[m(1, 1)], &[m(1, 1), m(2, 2)], &at).unwrap();
        assert!(older.contains("lacks migration 2"), "{older}");
        assert!(older.contains("apprentice migrate --db a.db"), "{older}");
        let newer = migration_difference(&[m(1, 1), m(3, 3)], &[m(1, 1)], &at).unwrap();
        assert!(newer.contains("migration 3"), "{newer}");
        let changed = migration_difference(&[m(1, 9)], &[m(1, 1)], &at).unwrap();
        assert!(changed.contains("differs"), "{changed}");
    }
}
