//! The one query interface of the repositories, over either backend.
//!
//! The repositories write SQL once, with `$1`-style placeholders (which SQLite
//! and PostgreSQL both read) and the column types both schemas share (64-bit
//! integers, doubles, text), and run it through [`query`] or [`query_scalar`] on
//! a [`Connection`]; the statement goes to that connection's native sqlx driver,
//! so neither backend pays for a runtime-typed driver. Where the dialects differ
//! a repository matches on [`Connection::dialect`].

use std::marker::PhantomData;

use sqlx::postgres::PgRow;
use sqlx::sqlite::SqliteRow;
use sqlx::{ColumnIndex, Decode, Postgres, Sqlite, Type};

use super::{Connection, Native, StoreResult};

/// The SQL dialect of a connection.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dialect {
    /// SQLite.
    Sqlite,
    /// PostgreSQL.
    Postgres,
}

impl Dialect {
    /// The clause that makes SQLite use the partial index `index` (its planner
    /// has no statistics to pick it); nothing on PostgreSQL, whose planner has.
    pub fn indexed_by(self, index: &str) -> String {
        match self {
            Dialect::Sqlite => format!("INDEXED BY {index}"),
            Dialect::Postgres => String::new(),
        }
    }

    /// The clause that makes a `SELECT` lock the rows it returns and pass over
    /// rows other transactions hold (PostgreSQL); nothing on SQLite, whose one
    /// writer runs one claim at a time.
    pub fn for_update_skip_locked(self) -> &'static str {
        match self {
            Dialect::Sqlite => "",
            Dialect::Postgres => "FOR UPDATE SKIP LOCKED",
        }
    }
}

/// A bound parameter; a NULL keeps its type, which PostgreSQL needs.
#[derive(Debug, Clone)]
pub enum Param {
    /// A 64-bit integer (also booleans, stored as 0/1).
    Int(Option<i64>),
    /// A double.
    Real(Option<f64>),
    /// Text (also timestamps and JSON).
    Text(Option<String>),
}

/// A value a query can bind.
pub trait ToParam {
    /// The parameter.
    fn to_param(self) -> Param;
}

macro_rules! to_param {
    ($($ty:ty => |$v:ident| $param:expr;)*) => {
        $(impl ToParam for $ty {
            fn to_param(self) -> Param {
                let $v = self;
                $param
            }
        })*
    };
}

to_param! {
    Param => |v| v;
    i64 => |v| Param::Int(Some(v));
    Option<i64> => |v| Param::Int(v);
    bool => |v| Param::Int(Some(i64::from(v)));
    f64 => |v| Param::Real(Some(v));
    Option<f64> => |v| Param::Real(v);
    String => |v| Param::Text(Some(v));
    Option<String> => |v| Param::Text(v);
    &String => |v| Param::Text(Some(v.clone()));
    &Option<String> => |v| Param::Text(v.clone());
    &str => |v| Param::Text(Some(v.to_owned()));
    &&str => |v| Param::Text(Some((*v).to_owned()));
    &f64 => |v| Param::Real(Some(*v));
    &i64 => |v| Param::Int(Some(*v));
    Option<&str> => |v| Param::Text(v.map(str::to_owned));
}

/// A statement with its parameters, not yet run.
#[derive(Debug)]
#[must_use = "a query does nothing until it is run on a connection"]
pub struct Query<'s> {
    sql: &'s str,
    params: Vec<Param>,
}

/// A statement whose rows are read as their first column, of type `T`.
#[derive(Debug)]
#[must_use = "a query does nothing until it is run on a connection"]
pub struct QueryScalar<'s, T> {
    query: Query<'s>,
    column: PhantomData<fn() -> T>,
}

/// A result row of either backend.
pub enum Row {
    /// A row read from SQLite.
    Sqlite(SqliteRow),
    /// A row read from PostgreSQL.
    Postgres(PgRow),
}

impl std::fmt::Debug for Row {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Row::Sqlite(_) => f.write_str("Row::Sqlite"),
            Row::Postgres(row) => row.fmt(f),
        }
    }
}

/// What a statement changed.
#[derive(Debug, Clone, Copy)]
pub struct Done {
    rows_affected: u64,
}

impl Done {
    /// How many rows the statement inserted, updated or deleted.
    pub fn rows_affected(&self) -> u64 {
        self.rows_affected
    }
}

/// A type both backends decode.
pub trait Column<'r>:
    Decode<'r, Sqlite> + Type<Sqlite> + Decode<'r, Postgres> + Type<Postgres>
{
}
impl<'r, T> Column<'r> for T where
    T: Decode<'r, Sqlite> + Type<Sqlite> + Decode<'r, Postgres> + Type<Postgres>
{
}

/// A column name or index both backends' rows accept.
pub trait Index: ColumnIndex<SqliteRow> + ColumnIndex<PgRow> {}
impl<I: ColumnIndex<SqliteRow> + ColumnIndex<PgRow>> Index for I {}

impl Row {
    /// The column `index` decoded as `T`; a missing column or another type is an error.
    pub fn try_get<'r, T: Column<'r>, I: Index>(&'r self, index: I) -> Result<T, sqlx::Error> {
        match self {
            Row::Sqlite(row) => sqlx::Row::try_get(row, index),
            Row::Postgres(row) => sqlx::Row::try_get(row, index),
        }
    }
}

/// A row type read from a result row, column by column (tuples of columns).
pub trait FromRow: Sized {
    /// Decodes `row`.
    fn from_row(row: &Row) -> Result<Self, sqlx::Error>;
}

macro_rules! tuple_from_row {
    ($($name:ident: $index:tt),+) => {
        impl<$($name: for<'r> Column<'r>),+> FromRow for ($($name,)+) {
            fn from_row(row: &Row) -> Result<Self, sqlx::Error> {
                Ok(($(row.try_get::<$name, usize>($index)?,)+))
            }
        }
    };
}

tuple_from_row!(A: 0);
tuple_from_row!(A: 0, B: 1);
tuple_from_row!(A: 0, B: 1, C: 2);

/// A statement whose rows are read as `T` (a tuple of columns).
#[derive(Debug)]
#[must_use = "a query does nothing until it is run on a connection"]
pub struct QueryAs<'s, T> {
    query: Query<'s>,
    row: PhantomData<fn() -> T>,
}

/// A statement whose rows are read as tuples of their columns.
pub fn query_as<T: FromRow>(sql: &str) -> QueryAs<'_, T> {
    QueryAs {
        query: query(sql),
        row: PhantomData,
    }
}

impl<'s, T: FromRow> QueryAs<'s, T> {
    /// Binds the next placeholder.
    pub fn bind(self, value: impl ToParam) -> Self {
        QueryAs {
            query: self.query.bind(value),
            row: PhantomData,
        }
    }

    /// Every row.
    pub async fn fetch_all(self, conn: &mut Connection) -> StoreResult<Vec<T>> {
        let rows = self.query.fetch_all(conn).await?;
        Ok(rows.iter().map(T::from_row).collect::<Result<_, _>>()?)
    }

    /// The first row, if any.
    pub async fn fetch_optional(self, conn: &mut Connection) -> StoreResult<Option<T>> {
        let row = self.query.fetch_optional(conn).await?;
        Ok(row.as_ref().map(T::from_row).transpose()?)
    }
}

/// A statement with `$N` placeholders.
pub fn query(sql: &str) -> Query<'_> {
    Query {
        sql,
        params: Vec::new(),
    }
}

/// A statement whose rows are read as their first column.
pub fn query_scalar<T>(sql: &str) -> QueryScalar<'_, T> {
    QueryScalar {
        query: query(sql),
        column: PhantomData,
    }
}

/// The native sqlx query of `sql` with `params` bound, for database `DB`.
fn native<'q, DB: sqlx::Database>(
    sql: &'q str,
    params: Vec<Param>,
) -> sqlx::query::Query<'q, DB, <DB as sqlx::Database>::Arguments<'q>>
where
    Option<i64>: sqlx::Encode<'q, DB> + Type<DB>,
    Option<f64>: sqlx::Encode<'q, DB> + Type<DB>,
    Option<String>: sqlx::Encode<'q, DB> + Type<DB>,
{
    params
        .into_iter()
        .fold(sqlx::query(sql), |query, param| match param {
            Param::Int(v) => query.bind(v),
            Param::Real(v) => query.bind(v),
            Param::Text(v) => query.bind(v),
        })
}

impl<'s> Query<'s> {
    /// Binds the next placeholder.
    pub fn bind(mut self, value: impl ToParam) -> Self {
        self.params.push(value.to_param());
        self
    }

    /// Runs the statement; returns what it changed.
    pub async fn execute(self, conn: &mut Connection) -> StoreResult<Done> {
        let rows_affected = match conn.native() {
            Native::Sqlite(c) => native(self.sql, self.params)
                .execute(c)
                .await?
                .rows_affected(),
            Native::Postgres(c) => native(self.sql, self.params)
                .execute(c)
                .await?
                .rows_affected(),
        };
        Ok(Done { rows_affected })
    }

    /// Every row of the result.
    pub async fn fetch_all(self, conn: &mut Connection) -> StoreResult<Vec<Row>> {
        Ok(match conn.native() {
            Native::Sqlite(c) => (native(self.sql, self.params).fetch_all(c).await?)
                .into_iter()
                .map(Row::Sqlite)
                .collect(),
            Native::Postgres(c) => (native(self.sql, self.params).fetch_all(c).await?)
                .into_iter()
                .map(Row::Postgres)
                .collect(),
        })
    }

    /// The first row of the result, if any.
    pub async fn fetch_optional(self, conn: &mut Connection) -> StoreResult<Option<Row>> {
        Ok(match conn.native() {
            Native::Sqlite(c) => {
                (native(self.sql, self.params).fetch_optional(c).await?).map(Row::Sqlite)
            }
            Native::Postgres(c) => {
                (native(self.sql, self.params).fetch_optional(c).await?).map(Row::Postgres)
            }
        })
    }

    /// The first row of the result; none is [`sqlx::Error::RowNotFound`].
    pub async fn fetch_one(self, conn: &mut Connection) -> StoreResult<Row> {
        self.fetch_optional(conn)
            .await?
            .ok_or_else(|| sqlx::Error::RowNotFound.into())
    }
}

impl<'s, T> QueryScalar<'s, T>
where
    T: for<'r> Column<'r>,
{
    /// Binds the next placeholder.
    pub fn bind(self, value: impl ToParam) -> Self {
        QueryScalar {
            query: self.query.bind(value),
            column: PhantomData,
        }
    }

    /// The first column of every row.
    pub async fn fetch_all(self, conn: &mut Connection) -> StoreResult<Vec<T>> {
        let rows = self.query.fetch_all(conn).await?;
        Ok(rows
            .iter()
            .map(|row| row.try_get(0))
            .collect::<Result<_, _>>()?)
    }

    /// The first column of the first row, if any.
    pub async fn fetch_optional(self, conn: &mut Connection) -> StoreResult<Option<T>> {
        let row = self.query.fetch_optional(conn).await?;
        Ok(row.map(|row| row.try_get(0)).transpose()?)
    }

    /// The first column of the first row; none is [`sqlx::Error::RowNotFound`].
    pub async fn fetch_one(self, conn: &mut Connection) -> StoreResult<T> {
        let row = self.query.fetch_one(conn).await?;
        Ok(row.try_get(0)?)
    }
}

/// Reads the text column `column` that holds one value of a closed set (a state);
/// a value no variant spells is a [`super::StoreError::UnknownValue`] naming `qualified`
/// (`table.column`).
pub fn text_enum<T: std::str::FromStr>(
    row: &Row,
    column: &str,
    qualified: &'static str,
) -> StoreResult<T> {
    super::parse_stored(qualified, row.try_get(column)?)
}
