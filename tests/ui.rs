//! The dashboard (`/ui`) against the real server: its pages show the numbers
//! the database holds, its trial filter, paging and CSV agree with the API,
//! the live cursor returns only new tells, text is escaped, and sign-in is
//! enforced when tokens exist (the browser suite, `tests/browser/`, drives the
//! same pages in Chromium).

mod common;

use common::ops::{cli, create_token};
use common::{create_run, create_task, min_jerk, promp_task, Server};
use serde_json::{json, Value};

/// A client that does not follow redirects and keeps no cookies.
fn bare_client() -> reqwest::Client {
    reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap()
}

async fn page(server: &Server, path: &str) -> String {
    let response = server.get(path).await.expect(200);
    assert!(
        response.content_type.starts_with("text/html"),
        "{path}: {}",
        response.content_type
    );
    response.text
}

/// The text of the element with this id (no nested markup).
fn element<'a>(html: &'a str, id: &str) -> &'a str {
    let start = html
        .find(&format!("id=\"{id}\">"))
        .unwrap_or_else(|| panic!("no #{id} in {html}"));
    let rest = &html[start + id.len() + 6..];
    &rest[..rest.find('<').unwrap()]
}

/// A task (with a markup name) with two demonstrations and a C-REPS run of
/// 23 told trials, one failed and one leased; returns (task, run, rewards).
async fn fixture(server: &Server) -> (i64, i64, Vec<f64>) {
    let mut task = promp_task();
    task["name"] = json!("reach <b>&</b>");
    let task = create_task(server, task).await;
    server
        .post(
            &format!("/v1/tasks/{task}/demonstrations"),
            json!({"demonstrations": [
                {"context": [0.2], "trajectory": min_jerk(&[0.0, 1.0], &[0.2, -1.0], 20)},
                {"context": [0.8], "trajectory": min_jerk(&[0.0, 1.0], &[0.8, -1.0], 20)}
            ]}),
        )
        .await
        .expect(201);
    let run = create_run(
        server,
        task,
        json!({"optimizer": {"kind": "creps", "samples_per_update": 10}, "seed": 4}),
    )
    .await;
    let mut rewards = Vec::new();
    for i in 0..23 {
        let trial = server
            .ask(run, json!({"context": [i as f64 / 23.0], "worker": "w=1"}))
            .await;
        let reward = -((i * 7 % 23) as f64) - 0.5;
        server
            .post(
                &format!("/v1/runs/{run}/trials/{}/tell", trial["id"]),
                json!({"reward": reward, "success": i % 3 == 0}),
            )
            .await
            .expect(200);
        rewards.push(reward);
    }
    let failed = server.ask(run, json!({"context": [0.5]})).await;
    server
        .post(
            &format!("/v1/runs/{run}/trials/{}/fail", failed["id"]),
            json!({"reason": "dropped, \"badly\""}),
        )
        .await
        .expect(200);
    server
        .ask(run, json!({"context": [0.5], "worker": "w2"}))
        .await;
    (task, run, rewards)
}

#[tokio::test]
async fn pages_show_what_the_database_holds() {
    let server = Server::start();
    let (task, run, rewards) = fixture(&server).await;
    let best = rewards.iter().cloned().fold(f64::MIN, f64::max);

    let tasks = page(&server, "/ui").await;
    assert!(tasks.contains("authentication is off"), "{tasks}");
    assert!(tasks.contains("reach &lt;b&gt;&amp;&lt;/b&gt;"));
    assert!(!tasks.contains("<b>&</b>"), "the task name is not escaped");
    assert!(tasks.contains("<span class=\"demonstrations\">2</span>"));
    assert!(tasks.contains("<span class=\"runs\">1</span>"));

    let task_page = page(&server, &format!("/ui/tasks/{task}")).await;
    assert_eq!(element(&task_page, "demo-count"), "2");
    // The page data carries both demonstrations' trajectories for the plot.
    let data_start = task_page.find("id=\"page-data\">").unwrap() + 15;
    let data_end = data_start + task_page[data_start..].find("</script>").unwrap();
    let data: Value = serde_json::from_str(&task_page[data_start..data_end]).unwrap();
    assert_eq!(data["demonstrations"].as_array().unwrap().len(), 2);
    assert_eq!(
        data["demonstrations"][1]["trajectory"]
            .as_array()
            .unwrap()
            .len(),
        20
    );
    assert_eq!(data["task"]["name"], "reach <b>&</b>");

    let runs = page(&server, "/ui/runs").await;
    assert!(runs.contains(&format!(
        "<span data-run=\"{run}\" data-field=\"completed\">23</span>"
    )));
    let overview: Value = server.get_json("/ui/api/runs").await;
    assert_eq!(overview[0]["completed"], 23);
    assert_eq!(overview[0]["failed"], 1);
    assert_eq!(overview[0]["leased"], 1);

    let run_page = page(&server, &format!("/ui/runs/{run}")).await;
    let summary = server.get_json(&format!("/v1/runs/{run}")).await;
    assert_eq!(element(&run_page, "count-completed"), "23");
    assert_eq!(element(&run_page, "count-failed"), "1");
    assert_eq!(element(&run_page, "count-leased"), "1");
    assert_eq!(
        element(&run_page, "run-generation"),
        summary["generation"].to_string()
    );
    let shown_best: f64 = element(&run_page, "best-reward").parse().unwrap();
    assert_eq!(shown_best, best);
    assert_eq!(summary["best_reward"], best);
    assert!(run_page.contains(">w2<"), "the lease in flight is listed");

    // The trials table: the filter shows one state, paging goes on by cursor.
    let failed = page(&server, &format!("/ui/runs/{run}?state=failed")).await;
    let table = &failed[failed.find("id=\"trials\"").unwrap()..];
    assert_eq!(table.matches("class=\"state-failed\"").count(), 1);
    assert_eq!(table.matches("class=\"state-completed\"").count(), 0);
    assert!(
        !run_page.contains("id=\"next-page\""),
        "25 trials fit one page"
    );
    let trials = server
        .get_json(&format!("/v1/runs/{run}/trials?state=completed"))
        .await;
    let twentieth = trials["items"][19]["id"].as_i64().unwrap();
    let rest = page(
        &server,
        &format!("/ui/runs/{run}?state=completed&after={twentieth}"),
    )
    .await;
    let table = &rest[rest.find("id=\"trials\"").unwrap()..];
    assert_eq!(table.matches("class=\"state-completed\"").count(), 3);
    assert!(rest.contains("first page"));
    server
        .get(&format!("/ui/runs/{run}?state=nonsense"))
        .await
        .expect_problem(422);

    // CSV: every trial, the same rewards as the API, text fields quoted.
    let csv = server
        .get(&format!("/ui/runs/{run}/trials.csv"))
        .await
        .expect(200);
    assert!(csv.content_type.starts_with("text/csv"));
    let lines: Vec<&str> = csv.text.lines().collect();
    assert_eq!(lines.len(), 1 + 25);
    assert!(lines[0].starts_with("id,number,state,"));
    let told: Vec<f64> = lines[1..24]
        .iter()
        .map(|l| l.split(',').nth(5).unwrap().parse().unwrap())
        .collect();
    assert_eq!(told, rewards);
    assert!(csv.text.contains("\"dropped, \"\"badly\"\"\""));
    let completed = server
        .get(&format!("/ui/runs/{run}/trials.csv?state=completed"))
        .await
        .expect(200);
    assert_eq!(completed.text.lines().count(), 1 + 23);

    // The live cursor: everything first, then only what is new.
    let live = server.get_json(&format!("/ui/api/runs/{run}/live")).await;
    assert_eq!(live["curve"]["reward"], json!(rewards));
    assert_eq!(live["summary"]["trials"]["completed"], 23);
    let cursor = live["curve"]["cursor"].as_str().unwrap().to_owned();
    let query = format!("/ui/api/runs/{run}/live?cursor={}", urlencode(&cursor));
    let nothing = server.get_json(&query).await;
    assert_eq!(nothing["curve"]["reward"], json!([]));
    assert_eq!(nothing["curve"]["cursor"], cursor.as_str());
    let leased = live["leases"][0]["id"].as_i64().unwrap();
    server.tell(run, leased, 3.0).await;
    let new = server.get_json(&query).await;
    assert_eq!(new["curve"]["reward"], json!([3.0]));
    assert_eq!(new["curve"]["id"], json!([leased]));
    assert_eq!(new["leases"], json!([]));
    server
        .get(&format!("/ui/api/runs/{run}/live?cursor=garbage"))
        .await
        .expect_problem(422);

    // Telemetry over generations: C-REPS's KL and entropy, one point per snapshot.
    let telemetry = server
        .get_json(&format!("/ui/api/runs/{run}/telemetry"))
        .await;
    let generations = telemetry["generation"].as_array().unwrap().len();
    assert_eq!(
        generations as i64,
        summary["generation"].as_i64().unwrap() + 1
    );
    for series in ["kl", "entropy", "eta"] {
        assert_eq!(
            telemetry["series"][series].as_array().unwrap().len(),
            generations
        );
    }
    let policy = server
        .get_json(&format!("/ui/api/runs/{run}/policy?context=0.5"))
        .await;
    assert_eq!(policy["trajectory"].as_array().unwrap().len(), 20);

    let other = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "random"}, "seed": 1}),
    )
    .await;
    let compare = page(&server, &format!("/ui/compare?run={run}&run={other}")).await;
    assert!(compare.contains(&format!("href=\"/ui/runs/{other}\"")));
    server
        .get(&format!("/ui/compare?run={run}"))
        .await
        .expect_problem(422);
    server.get("/ui/runs/999").await.expect_problem(404);

    // The dashboard's routes are not part of the public API document.
    let document = server.get_json("/openapi.json").await;
    let paths = document["paths"].as_object().unwrap();
    assert!(
        paths.keys().all(|p| !p.starts_with("/ui")),
        "{:?}",
        paths.keys()
    );
}

fn urlencode(text: &str) -> String {
    text.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'.' | b'_' => (b as char).to_string(),
            _ => format!("%{b:02X}"),
        })
        .collect()
}

#[tokio::test]
async fn the_dashboard_needs_a_session_once_tokens_exist() {
    let dir = std::sync::Arc::new(tempfile::tempdir().unwrap());
    let server = Server::start_with(dir, &["--auth-cache-ms", "0"]);
    let (_, admin) = create_token(&server.db, &["--role", "admin"]);
    let (worker_id, worker) = create_token(&server.db, &["--role", "worker"]);
    let http = bare_client();
    let get = |path: &str, cookie: Option<&str>| {
        let mut request = http.get(format!("{}{path}", server.base));
        if let Some(cookie) = cookie {
            request = request.header("cookie", cookie);
        }
        request.send()
    };

    // Without a session: pages redirect to the form, JSON is 401, assets are open.
    let redirect = get("/ui/runs", None).await.unwrap();
    assert_eq!(redirect.status(), 303);
    assert_eq!(redirect.headers()["location"], "/ui/login");
    assert_eq!(get("/ui/api/runs", None).await.unwrap().status(), 401);
    assert_eq!(
        get("/ui/assets/uPlot.iife.min.js", None)
            .await
            .unwrap()
            .status(),
        200
    );
    let form = get("/ui/login", None).await.unwrap();
    assert_eq!(form.status(), 200);
    assert!(form
        .text()
        .await
        .unwrap()
        .contains("type=\"password\" name=\"token\""));

    let login = |token: String| {
        http.post(format!("{}/ui/login", server.base))
            .form(&[("token", token)])
            .send()
    };
    // A sign-in posted from another site is refused (login CSRF), even with
    // a valid token.
    let foreign = http
        .post(format!("{}/ui/login", server.base))
        .header("origin", "https://elsewhere.example")
        .form(&[("token", admin.clone())])
        .send()
        .await
        .unwrap();
    assert_eq!(foreign.status(), 403);
    assert!(foreign.headers().get("set-cookie").is_none());
    let wrong = login(format!("{admin}x")).await.unwrap();
    assert_eq!(wrong.status(), 401);
    assert!(wrong.headers().get("set-cookie").is_none());
    assert!(wrong
        .text()
        .await
        .unwrap()
        .contains("unknown or revoked token"));

    let task = {
        let response = http
            .post(format!("{}/v1/tasks", server.base))
            .bearer_auth(&admin)
            .json(&common::raw_task())
            .send()
            .await
            .unwrap();
        response.json::<Value>().await.unwrap()["id"]
            .as_i64()
            .unwrap()
    };
    let run = http
        .post(format!("{}/v1/tasks/{task}/runs", server.base))
        .bearer_auth(&admin)
        .json(&json!({"optimizer": {"kind": "random"}}))
        .send()
        .await
        .unwrap()
        .json::<Value>()
        .await
        .unwrap()["id"]
        .as_i64()
        .unwrap();
    let (_, scoped) = create_token(&server.db, &["--role", "worker", "--run", &run.to_string()]);
    let refused = login(scoped.clone()).await.unwrap();
    assert_eq!(refused.status(), 403);
    assert!(refused.headers().get("set-cookie").is_none());

    let signed_in = login(worker.clone()).await.unwrap();
    assert_eq!(signed_in.status(), 303);
    let set_cookie = signed_in.headers()["set-cookie"]
        .to_str()
        .unwrap()
        .to_owned();
    for attribute in ["HttpOnly", "SameSite=Strict", "Path=/ui"] {
        assert!(set_cookie.contains(attribute), "{set_cookie}");
    }
    assert!(
        !set_cookie.contains(&worker[4..]),
        "the token is in the cookie"
    );
    let cookie = set_cookie.split(';').next().unwrap().to_owned();
    let tasks = get("/ui", Some(&cookie)).await.unwrap();
    assert_eq!(tasks.status(), 200);
    let html = tasks.text().await.unwrap();
    assert!(
        html.contains(&format!("signed in with worker token #{worker_id}")),
        "{html}"
    );
    assert!(!html.contains("authentication is off"));
    assert_eq!(
        get("/ui/api/runs", Some(&cookie)).await.unwrap().status(),
        200
    );
    // A made-up session is no session.
    let forged = get("/ui", Some("apprentice_session=00ff")).await.unwrap();
    assert_eq!(forged.status(), 303);

    // Revoking the token ends its sessions.
    let revoked = cli(&[
        "token",
        "revoke",
        "--db",
        server.db.to_str().unwrap(),
        &worker_id.to_string(),
    ]);
    assert!(revoked.status.success(), "{revoked:?}");
    assert_eq!(get("/ui", Some(&cookie)).await.unwrap().status(), 303);

    // Logging out ends a session too.
    let admin_cookie = login(admin.clone()).await.unwrap().headers()["set-cookie"]
        .to_str()
        .unwrap()
        .split(';')
        .next()
        .unwrap()
        .to_owned();
    assert_eq!(get("/ui", Some(&admin_cookie)).await.unwrap().status(), 200);
    let logout = http
        .post(format!("{}/ui/logout", server.base))
        .header("cookie", &admin_cookie)
        .send()
        .await
        .unwrap();
    assert_eq!(logout.status(), 303);
    assert_eq!(get("/ui", Some(&admin_cookie)).await.unwrap().status(), 303);

    // No token reached the log.
    let log = server.log();
    for token in [&admin, &worker, &scoped] {
        assert!(!log.contains(&token[4..]), "a token is in the log");
    }
}

#[tokio::test]
async fn bo_ucb_telemetry_over_refits_shows_the_kernel_lml_and_n() {
    let server = Server::start();
    let task = create_task(&server, common::raw_task()).await;
    let run = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "bo-ucb"}, "seed": 3}),
    )
    .await;
    for i in 0..8 {
        // Each ask waits for the refit of the tells before it.
        let trial = server
            .ask(run, json!({"context": [1.0 + i as f64 / 8.0]}))
            .await;
        let weights = trial["weights"].as_array().unwrap();
        let reward = -weights
            .iter()
            .map(|w| w.as_f64().unwrap().powi(2))
            .sum::<f64>();
        server
            .tell(run, trial["id"].as_i64().unwrap(), reward)
            .await;
    }
    server.ask(run, json!({"context": [1.5]})).await;
    let summary = server.get_json(&format!("/v1/runs/{run}")).await;
    let history = server
        .get_json(&format!("/ui/api/runs/{run}/telemetry"))
        .await;
    let series = &history["series"];
    let last = |name: &str| {
        series[name]
            .as_array()
            .unwrap_or_else(|| panic!("no {name} in {history}"))
            .last()
            .cloned()
            .unwrap()
    };
    assert_eq!(last("fitted_on").as_f64(), Some(8.0));
    assert_eq!(
        last("log_marginal_likelihood").as_f64(),
        summary["telemetry"]["log_marginal_likelihood"].as_f64()
    );
    let kernel: Vec<&String> = series
        .as_object()
        .unwrap()
        .keys()
        .filter(|k| k.starts_with("hyperparameters."))
        .collect();
    assert!(!kernel.is_empty(), "{history}");
    assert!(
        series.get("observations").is_none(),
        "a value of now, not of the snapshot"
    );
}
