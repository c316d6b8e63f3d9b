//! The `apprentice` command: `serve` runs the service, `migrate` prepares a
//! database, `copy` copies one into a new database (e.g. SQLite to PostgreSQL),
//! `token` manages bearer tokens, `demo` runs a simulated experiment on an
//! embedded server.

use std::io::IsTerminal;

use clap::{Parser, Subcommand};
use tracing_subscriber::EnvFilter;

use apprentice::config::{CopyConfig, DemoConfig, RoleFlag, ServeConfig, TokenCommand};
use apprentice::service::auth::{self, Role};
use apprentice::store::{Durability, Location, Store};

/// Apprentice: contextual robot policy search over HTTP.
#[derive(Debug, Parser)]
#[command(name = "apprentice", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the HTTP service (creates and migrates the database if needed).
    Serve(ServeConfig),
    /// Apply pending migrations to a database and exit.
    Migrate {
        /// Database: a SQLite file or a `postgres://` URL.
        #[arg(long, env = "APPRENTICE_DB", default_value = "apprentice.db")]
        db: Location,
    },
    /// Copy every row of one database into a new, empty one, keeping ids (e.g.
    /// a SQLite file to PostgreSQL); stop the servers on the source first.
    Copy(CopyConfig),
    /// Create, list or revoke bearer tokens (with any active token, `/v1` needs one).
    #[command(subcommand)]
    Token(TokenCommand),
    /// Start a server on a free port with a fresh database, run an
    /// `apprentice-sim experiment` against it, and print where the database
    /// and the learning curve are.
    Demo(DemoConfig),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    // The demo's own output is the experiment's progress: only server warnings.
    let default_level = match cli.command {
        Command::Demo(_) => "warn",
        _ => "info",
    };
    tracing_subscriber::fmt()
        .with_env_filter(
            EnvFilter::try_from_env("APPRENTICE_LOG")
                .unwrap_or_else(|_| EnvFilter::new(default_level)),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    runtime.block_on(async {
        match cli.command {
            Command::Serve(config) => apprentice::server::serve(config).await,
            Command::Migrate { db } => {
                let applied = apprentice::store::Store::migrate(&db).await?;
                println!("{db}: {applied} migrations applied");
                Ok(())
            }
            Command::Copy(config) => copy(config).await,
            Command::Token(command) => token(command).await,
            Command::Demo(config) => apprentice::demo::demo(config).await,
        }
    })
}

/// Runs `apprentice copy`: one line per table, then a summary.
async fn copy(config: CopyConfig) -> anyhow::Result<()> {
    let copied = apprentice::store::copy::copy(&config.from, &config.to).await?;
    for table in &copied {
        println!("{}: {} rows", table.table, table.rows);
        for column in &table.source_only {
            eprintln!(
                "warning: {}.{column} is not in the target's schema and was not copied",
                table.table
            );
        }
    }
    let rows: u64 = copied.iter().map(|t| t.rows).sum();
    println!("copied {rows} rows from {} to {}", config.from, config.to);
    Ok(())
}

/// Runs an `apprentice token` command against its database file.
async fn token(command: TokenCommand) -> anyhow::Result<()> {
    let db = match &command {
        TokenCommand::Create { db, .. }
        | TokenCommand::List { db }
        | TokenCommand::Revoke { db, .. } => db.clone(),
    };
    let store = Store::open(&db, 1, Durability::Full).await?;
    let result = match command {
        TokenCommand::Create {
            role, run, name, ..
        } => {
            let role = match role {
                RoleFlag::Admin => Role::Admin,
                RoleFlag::Worker => Role::Worker,
            };
            auth::create_token(&store, role, run, name.as_deref())
                .await
                .map(|created| {
                    eprintln!(
                        "token {} ({}{}) created; it is shown only this once:",
                        created.id,
                        role.as_str(),
                        run.map(|r| format!(", run {r}")).unwrap_or_default()
                    );
                    println!("{}", created.token);
                })
        }
        TokenCommand::List { .. } => auth::list_tokens(&store).await.map(|tokens| {
            println!("id\trole\trun\tname\tcreated_at\trevoked_at");
            for t in tokens {
                println!(
                    "{}\t{}\t{}\t{}\t{}\t{}",
                    t.id,
                    t.role,
                    t.run_id
                        .map(|r| r.to_string())
                        .unwrap_or_else(|| "-".into()),
                    t.name.as_deref().unwrap_or("-"),
                    t.created_at,
                    t.revoked_at.as_deref().unwrap_or("-"),
                );
            }
        }),
        TokenCommand::Revoke { id, .. } => auth::revoke_token(&store, id).await.map(|revoked| {
            if revoked {
                println!("token {id} revoked");
            } else {
                println!("token {id} was already revoked");
            }
        }),
    };
    store.close().await;
    Ok(result?)
}
