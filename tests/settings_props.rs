//! Property test against the real server: random `optimizer` objects for every
//! kind — the kind's own keys with values of any type and size, and unknown
//! keys — are either accepted (and then ask and tell work) or refused with 422
//! naming a field; never a 5xx, never a dropped connection, and the server
//! caught no panic.

mod common;

use apprentice::core::optimizer::{optimizer_kind_names, OptimizerSettings};
use common::{create_task, Server};
use proptest::prelude::*;
use proptest::test_runner::{Config, TestRunner};
use serde_json::{json, Map, Value};

/// Every key a kind's settings have (its resolved defaults), by kind.
fn kind_keys() -> Vec<(&'static str, Vec<String>)> {
    optimizer_kind_names()
        .into_iter()
        .map(|kind| {
            let settings = OptimizerSettings::parse(&json!({ "kind": kind }))
                .expect("every kind has defaults");
            let Value::Object(fields) = settings.to_json() else {
                unreachable!("settings serialize to an object")
            };
            let mut keys: Vec<String> = fields.keys().filter(|k| *k != "kind").cloned().collect();
            // Optional keys without a default value.
            keys.extend(["mean", "sigma", "population", "start", "preset"].map(String::from));
            (kind, keys)
        })
        .collect()
}

/// A setting value: numbers from tiny to huge and of both signs, the other
/// JSON types, feature specs of every kind and size, short arrays.
fn setting_value() -> impl Strategy<Value = Value> {
    let number = prop_oneof![
        Just(json!(0)),
        Just(json!(1)),
        Just(json!(2)),
        (-5i64..100_000).prop_map(Value::from),
        prop::sample::select(vec![
            1e-300,
            -1.0,
            0.5,
            1e6,
            1e9,
            1e12,
            1e18,
            1.7e308,
            -1e300,
            4_294_967_296.0,
        ])
        .prop_map(Value::from),
        any::<u64>().prop_map(Value::from),
    ];
    let features = prop_oneof![
        Just(json!({"kind": "linear"})),
        Just(json!({"kind": "quadratic"})),
        (number.clone(), number.clone())
            .prop_map(|(count, lengthscale)| json!({"kind": "random-fourier", "count": count, "lengthscale": lengthscale})),
        Just(json!({"kind": "cubic"})),
    ];
    prop_oneof![
        4 => number.clone(),
        1 => Just(Value::Null),
        1 => any::<bool>().prop_map(Value::from),
        1 => prop::sample::select(vec!["", "bo-cps", "se", "matern32", "gp-ucb", "fixed", "best", "x"]).prop_map(Value::from),
        2 => features,
        1 => prop::collection::vec(number, 0..5).prop_map(Value::from),
    ]
}

/// A random `optimizer` object: a kind, some of its keys, maybe an unknown one.
fn optimizer_object(kinds: Vec<(&'static str, Vec<String>)>) -> impl Strategy<Value = Value> {
    prop::sample::select(kinds).prop_flat_map(|(kind, keys)| {
        let entry = (prop::sample::select(keys), setting_value());
        (
            prop::collection::vec(entry, 0..4),
            prop::option::weighted(0.1, setting_value()),
        )
            .prop_map(move |(entries, unknown)| {
                let mut object = Map::new();
                object.insert("kind".into(), Value::from(kind));
                object.extend(entries);
                if let Some(value) = unknown {
                    object.insert("no_such_setting".into(), value);
                }
                Value::Object(object)
            })
    })
}

#[test]
fn random_settings_for_every_optimiser_never_panic_the_server() {
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let server = Server::start();
    let task = runtime.block_on(create_task(
        &server,
        json!({
            "name": "fuzzed",
            "context": [{"name": "s", "lower": 0.0, "upper": 1.0}],
            "encoding": {"kind": "raw", "dim": 4},
            "bounds": {"lower": [-1.0, -1.0, -1.0, -1.0], "upper": [1.0, 1.0, 1.0, 1.0]},
        }),
    ));
    let mut runner = TestRunner::new(Config {
        cases: 160,
        failure_persistence: None,
        ..Config::default()
    });
    let (accepted, refused) = (std::cell::Cell::new(0), std::cell::Cell::new(0));
    runner
        .run(&optimizer_object(kind_keys()), |optimizer| {
            runtime.block_on(async {
                let response = server
                    .post(
                        &format!("/v1/tasks/{task}/runs"),
                        json!({"optimizer": optimizer, "seed": 3}),
                    )
                    .await;
                match response.status {
                    201 => {
                        accepted.set(accepted.get() + 1);
                        let run = response.json["id"].as_i64().unwrap();
                        let trial = server.ask(run, json!({"context": [0.5]})).await;
                        server.tell(run, trial["id"].as_i64().unwrap(), -1.0).await;
                    }
                    422 => {
                        refused.set(refused.get() + 1);
                        let fields = response.expect_problem(422);
                        prop_assert!(!fields.is_empty(), "a 422 names a field");
                    }
                    status => prop_assert!(false, "{optimizer}: status {status}"),
                }
                Ok(())
            })
        })
        .unwrap();
    let (accepted, refused) = (accepted.get(), refused.get());
    assert!(
        accepted > 0 && refused > 0,
        "accepted {accepted}, refused {refused}"
    );
    let panics = runtime.block_on(async {
        server
            .metric("apprentice_panics_total{site=\"handler\"}")
            .await
            + server
                .metric("apprentice_panics_total{site=\"blocking\"}")
                .await
    });
    assert_eq!(panics, 0.0);
}
