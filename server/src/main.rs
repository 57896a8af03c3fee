//! `telearm-server`: runs the server (default) or an admin subcommand.

use std::io::{BufRead, IsTerminal};
use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::{Parser, Subcommand};
use telearm_server::store::{Db, Location, Role};
use telearm_server::{Config, admin};

#[derive(Parser, Debug)]
#[command(
    name = "telearm-server",
    version,
    about = "telearm server: sessions, range of motion, progress, live relay"
)]
struct Cli {
    /// The database: a SQLite file (created if missing), or a PostgreSQL database as
    /// postgres://USER:PASSWORD@HOST:PORT/NAME (it must exist; the tables are created).
    #[arg(
        long,
        env = "TELEARM_DATABASE",
        default_value = "telearm.db",
        global = true
    )]
    database: Location,
    /// Log filter (tracing env-filter syntax, e.g. `info` or `telearm_server=debug`).
    #[arg(long, env = "TELEARM_LOG", default_value = "info", global = true)]
    log: String,
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    serve: ServeArgs,
}

/// The server's options. Global, so that `telearm-server serve --listen ...` works as well
/// as `telearm-server --listen ...`; the admin subcommands accept and ignore them (a
/// deployment's TELEARM_* environment stays valid for them).
#[derive(clap::Args, Debug)]
struct ServeArgs {
    /// Address to listen on.
    #[arg(
        long,
        global = true,
        env = "TELEARM_LISTEN",
        default_value = "127.0.0.1:8080"
    )]
    listen: SocketAddr,
    /// URL under which browsers reach the server (https:// makes cookies Secure).
    #[arg(long, global = true, env = "TELEARM_PUBLIC_URL")]
    public_url: Option<String>,
    /// Serve HTTPS and WSS with this certificate chain (PEM, the server's certificate
    /// first, then intermediates); needs --tls-key. Cookies become Secure.
    #[arg(long, global = true, env = "TELEARM_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// Private key of --tls-cert (PEM, unencrypted; PKCS#8, RSA or EC).
    #[arg(long, global = true, env = "TELEARM_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Directory of the built web app, served at / (default: the copy built into this
    /// binary, if it was built after `npm run build` in web/)
    #[arg(long, global = true, env = "TELEARM_WEB_DIR")]
    web_dir: Option<PathBuf>,
    /// Largest size of the database file in MiB (default: no limit but the disk). When
    /// reached, agents are told the storage is full and keep their data until there is room.
    #[arg(long, global = true, env = "TELEARM_MAX_DB_MIB", value_parser = clap::value_parser!(u64).range(1..))]
    max_db_mib: Option<u64>,
    /// NATS server for the live relay between several instances on one PostgreSQL
    /// database (e.g. nats://127.0.0.1:4222): a physician on any instance sees a patient
    /// whose agent uploads to another. Without it, live fan-out stays in this process. The
    /// server starts and ingests whether NATS is up or not (it reconnects by itself).
    #[arg(long, global = true, env = "TELEARM_NATS")]
    nats: Option<String>,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run the server (the default).
    Serve,
    /// Create an account; the password is read from the terminal (twice) or one line of stdin.
    CreateUser {
        /// Login name.
        #[arg(long)]
        username: String,
        /// Name shown in the app (defaults to the login name).
        #[arg(long)]
        display_name: Option<String>,
        /// Make it an admin account instead of a physician.
        #[arg(long)]
        admin: bool,
    },
    /// Set a new password (read like create-user) and end the user's login sessions.
    ResetPassword {
        /// Login name.
        #[arg(long)]
        username: String,
    },
    /// List accounts.
    ListUsers,
    /// Online backup of the database into a new file (safe while the server runs; SQLite:
    /// for PostgreSQL use pg_dump, docs/server.md).
    Backup {
        /// Destination file (must not exist).
        #[arg(long)]
        output: PathBuf,
    },
    /// Move the clinic's SQLite database (--database) into an empty PostgreSQL database,
    /// with a count and a checksum per table on both sides. Stop the server first.
    MigrateToPostgres {
        /// The PostgreSQL database: postgres://USER:PASSWORD@HOST:PORT/NAME (it must exist
        /// and be empty; its tables are created).
        #[arg(long)]
        to: Location,
    },
}

fn read_password() -> anyhow::Result<String> {
    if std::io::stdin().is_terminal() {
        let a = rpassword::prompt_password("Password: ").context("cannot read password")?;
        let b = rpassword::prompt_password("Repeat password: ").context("cannot read password")?;
        if a != b {
            bail!("the two passwords differ; nothing changed");
        }
        Ok(a)
    } else {
        let mut line = String::new();
        std::io::stdin()
            .lock()
            .read_line(&mut line)
            .context("cannot read the password from stdin")?;
        Ok(line.trim_end_matches(['\r', '\n']).to_owned())
    }
}

async fn open(location: &Location) -> anyhow::Result<Db> {
    Db::open(location.clone())
        .await
        .with_context(|| format!("cannot open database {location}"))
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_new(&cli.log)
        .with_context(|| format!("bad --log filter {:?}", cli.log))?;
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        // Colours only on a terminal: a service's log goes to a file or the journal.
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    match cli.command.unwrap_or(Command::Serve) {
        Command::Serve => {
            let mut config = Config::new(cli.database);
            config.listen = cli.serve.listen;
            config.public_url = cli.serve.public_url;
            config.web_dir = cli.serve.web_dir;
            config.max_db_bytes = cli.serve.max_db_mib.map(|m| m * 1024 * 1024);
            config.tls = cli.serve.tls_cert.zip(cli.serve.tls_key);
            config.nats = cli.serve.nats;
            let scheme = if config.tls.is_some() {
                "https"
            } else {
                "http"
            };
            let server = telearm_server::spawn(config).await?;
            println!("telearm-server listening on {scheme}://{}", server.addr);
            wait_for_signal().await;
            tracing::info!("shutting down: finishing in-flight writes");
            server.shutdown().await?;
        }
        Command::CreateUser {
            username,
            display_name,
            admin: is_admin,
        } => {
            let password = read_password()?;
            let db = open(&cli.database).await?;
            let role = if is_admin {
                Role::Admin
            } else {
                Role::Physician
            };
            let display = display_name.unwrap_or_else(|| username.clone());
            admin::create_account(&db, &username, &display, role, &password)
                .await
                .with_context(|| format!("cannot create user {username:?}"))?;
            db.close().await;
            println!("created {} {username}", role.as_str());
        }
        Command::ResetPassword { username } => {
            let password = read_password()?;
            let db = open(&cli.database).await?;
            admin::reset_password(&db, &username, &password)
                .await
                .with_context(|| format!("cannot reset the password of {username:?}"))?;
            db.close().await;
            println!("password of {username} changed; their sessions were logged out");
        }
        Command::ListUsers => {
            let db = open(&cli.database).await?;
            println!(
                "{:<24} {:<10} {:<30} created_at_ms",
                "username", "role", "display_name"
            );
            for u in db.list_users().await? {
                println!(
                    "{:<24} {:<10} {:<30} {}",
                    u.username,
                    u.role.as_str(),
                    u.display_name,
                    u.created_at_ms
                );
            }
            db.close().await;
        }
        Command::Backup { output } => {
            if output.exists() {
                bail!("{} exists; choose a new file name", output.display());
            }
            let db = open(&cli.database).await?;
            db.backup(&output)
                .await
                .with_context(|| format!("backup to {} failed", output.display()))?;
            db.close().await;
            println!("backup written to {}", output.display());
        }
        Command::MigrateToPostgres { to } => migrate_to_postgres(&cli.database, &to).await?,
    }
    Ok(())
}

async fn migrate_to_postgres(from: &Location, to: &Location) -> anyhow::Result<()> {
    let Location::Sqlite(path) = from else {
        bail!("--database must be the SQLite file to move (it is {from})");
    };
    if !path.exists() {
        bail!(
            "{} does not exist; give the clinic's database with --database",
            path.display()
        );
    }
    if !matches!(to, Location::Postgres(_)) {
        bail!("--to must be a postgres:// URL (it is {to})");
    }
    let source = open(from).await?;
    // Staged batches into chunks first, as a server at rest leaves them.
    let (writer, task) = telearm_server::store::writer::IngestWriter::start(source.clone(), None);
    writer
        .settle()
        .await
        .context("cannot compact the staged batches")?;
    writer.stop().await;
    let _ = task.await;
    let target = open(to).await?;
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg:24} [{bar:40}] {pos}/{len} rows")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let report = telearm_server::store::copy::sqlite_to_postgres(
        &source,
        &target,
        &mut |table, done, total| {
            bar.set_message(table.to_owned());
            bar.set_length(total);
            bar.set_position(done);
        },
    )
    .await
    .with_context(|| {
        format!(
            "cannot move {} into {to}; nothing was committed unless every table copied",
            path.display()
        )
    })?;
    bar.finish_and_clear();
    println!("{:<24} {:>10}  checksum (source = target)", "table", "rows");
    for t in &report {
        println!("{:<24} {:>10}  {:016x}", t.table, t.rows, t.checksum);
    }
    let rows: u64 = report.iter().map(|t| t.rows).sum();
    println!(
        "moved {rows} rows in {} tables from {} to {to}; start the server with --database {to}",
        report.len(),
        path.display()
    );
    source.close().await;
    target.close().await;
    Ok(())
}

async fn wait_for_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        if let Ok(mut term) = signal(SignalKind::terminate()) {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
            return;
        }
    }
    let _ = tokio::signal::ctrl_c().await;
}
