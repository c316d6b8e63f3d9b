//! `apprentice demo` as a newcomer runs it: the real binary starts its embedded
//! server, the real `apprentice-sim` works the experiment, and the database and
//! plot it prints exist and hold the run.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// `apprentice-sim` beside `apprentice`, where the demo looks first.
/// `cargo test --workspace` (the test command) has just built it with the same
/// features as everything else; run alone, this test builds it when missing.
fn sim_binary() -> PathBuf {
    let server = PathBuf::from(env!("CARGO_BIN_EXE_apprentice"));
    let sim = server.with_file_name("apprentice-sim");
    if !sim.is_file() {
        let mut build = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
        build.args([
            "build",
            "-q",
            "-p",
            "apprentice-sim",
            "--bin",
            "apprentice-sim",
        ]);
        if server.parent().is_some_and(|p| p.ends_with("release")) {
            build.arg("--release");
        }
        assert!(build.status().expect("run cargo build").success());
    }
    assert!(sim.is_file(), "{} was not built", sim.display());
    sim
}

/// Runs `apprentice demo ARGS...` in `cwd`.
fn demo(cwd: &Path, args: &[&str]) -> Output {
    sim_binary();
    Command::new(env!("CARGO_BIN_EXE_apprentice"))
        .arg("demo")
        .args(args)
        .current_dir(cwd)
        .env_remove("APPRENTICE_SIM")
        .output()
        .expect("run apprentice demo")
}

/// The value after `label` on the line that starts with it.
fn line_value(stdout: &str, label: &str) -> PathBuf {
    let line = stdout
        .lines()
        .find(|l| l.starts_with(label))
        .unwrap_or_else(|| panic!("no {label:?} line in:\n{stdout}"));
    PathBuf::from(line[label.len()..].trim())
}

/// Rows of the `learning_curve` view and trials of run 1, read from the file.
async fn stored(db: &Path) -> (i64, Vec<(String, Option<String>)>) {
    let options = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(db)
        .read_only(true);
    let pool = sqlx::SqlitePool::connect_with(options).await.expect("open");
    let curve: i64 = sqlx::query_scalar("SELECT count(*) FROM learning_curve")
        .fetch_one(&pool)
        .await
        .expect("learning_curve");
    let trials = sqlx::query_as("SELECT state, latent_json FROM trials ORDER BY id")
        .fetch_all(&pool)
        .await
        .expect("trials");
    pool.close().await;
    (curve, trials)
}

#[tokio::test]
async fn default_demo_runs_bo_ucb_on_a_cgplvm_of_feeding_demonstrations() {
    let cwd = tempfile::tempdir().unwrap();
    let out = demo(cwd.path(), &["--episodes", "12", "--demos", "20"]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "demo failed:\n{stdout}\n{stderr}");
    assert!(
        stderr.contains("feeding with bo-ucb in a cgplvm:2 latent space"),
        "{stderr}"
    );

    let db = line_value(&stdout, "database:");
    assert!(db.starts_with(cwd.path().canonicalize().unwrap()));
    let svg = line_value(&stdout, "learning curve:");
    let plot = std::fs::read_to_string(&svg).expect("plot file");
    assert!(plot.starts_with("<svg") && plot.contains("polyline"));
    assert!(stdout.contains(&format!(
        "sqlite3 {} 'select * from learning_curve'",
        db.display()
    )));

    // The server shut down cleanly: the WAL was checkpointed into the file.
    assert!(!db.with_extension("db-wal").exists());
    let (curve, trials) = stored(&db).await;
    assert_eq!(curve, 12);
    assert_eq!(trials.len(), 12);
    for (state, latent) in &trials {
        assert_eq!(state, "completed");
        let latent: Vec<f64> = serde_json::from_str(latent.as_deref().expect("latent trial"))
            .expect("latent coordinates");
        assert_eq!(latent.len(), 2);
    }
}

#[tokio::test]
async fn demo_refuses_a_directory_that_holds_a_database() {
    let cwd = tempfile::tempdir().unwrap();
    let args = [
        "sphere:3x1",
        "--optimizer",
        "random",
        "--episodes",
        "5",
        "--dir",
        "here",
    ];
    let first = demo(cwd.path(), &args);
    assert!(first.status.success(), "{first:?}");
    let (curve, _) = stored(&cwd.path().join("here/apprentice.db")).await;
    assert_eq!(curve, 5);

    let again = demo(cwd.path(), &args);
    assert!(!again.status.success());
    let stderr = String::from_utf8_lossy(&again.stderr);
    assert!(stderr.contains("already holds a database"), "{stderr}");
    let (curve, _) = stored(&cwd.path().join("here/apprentice.db")).await;
    assert_eq!(curve, 5, "the refused demo changed the database");
}

#[tokio::test]
async fn demo_keeps_serving_the_dashboard_until_interrupted() {
    use std::io::{BufRead, BufReader};
    use std::process::Stdio;

    sim_binary();
    let cwd = tempfile::tempdir().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_apprentice"))
        .args([
            "demo",
            "sphere:3x1",
            "--optimizer",
            "random",
            "--episodes",
            "6",
        ])
        .arg("--keep-serving")
        .current_dir(cwd.path())
        .env_remove("APPRENTICE_SIM")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run apprentice demo");
    let mut stderr = BufReader::new(child.stderr.take().unwrap());
    let mut announced = String::new();
    while !announced.starts_with("dashboard ") {
        announced.clear();
        assert!(
            stderr.read_line(&mut announced).unwrap() > 0,
            "no dashboard line"
        );
    }
    // Drain the rest (the experiment's progress) so no pipe fills up.
    std::thread::spawn(move || stderr.lines().map_while(Result::ok).for_each(drop));
    let mut stdout = BufReader::new(child.stdout.take().unwrap()).lines();
    let serving = stdout
        .by_ref()
        .map_while(Result::ok)
        .find(|l| l.starts_with("dashboard:"))
        .expect("a dashboard line after the experiment");
    let url = serving["dashboard:".len()..]
        .split_whitespace()
        .next()
        .unwrap();
    assert_eq!(
        url,
        announced["dashboard ".len()..]
            .split_whitespace()
            .next()
            .unwrap()
    );

    // The experiment is over and the dashboard still answers, with its 6 trials.
    let page = reqwest::get(format!("{url}/runs/1")).await.unwrap();
    assert_eq!(page.status(), 200);
    let html = page.text().await.unwrap();
    assert!(html.contains("<dd id=\"count-completed\">6</dd>"), "{html}");

    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    assert!(child.wait().unwrap().success());
}
