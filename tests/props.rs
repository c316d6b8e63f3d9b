//! Property tests (proptest): the strict JSON body parser never panics and
//! never accepts a non-finite number; the ES optimisers never panic on any
//! reward, and every state they produce that the service would store (one that
//! survives the JSON round trip, see `service::trials::finite_snapshot`)
//! decodes to the same state and still proposes finite weights.

use apprentice::api::{AskRequest, NewDemonstrations, TellRequest};
use apprentice::core::es::Sample;
use apprentice::core::optimizer::{
    Cancel, OptimizerSettings, OptimizerState, SearchBox, StartData,
};
use apprentice::http::extract::{find_non_finite, parse_json};
use proptest::prelude::*;
use serde_json::{json, Value};

/// Tokens that some JSON writers emit for non-finite numbers, or that overflow f64.
const NON_FINITE: [&str; 7] = [
    "NaN",
    "-NaN",
    "Infinity",
    "-Infinity",
    "inf",
    "1e999",
    "-2.5E+400",
];

/// A JSON text with finite leaves, as a tree of text fragments.
fn finite_json() -> impl Strategy<Value = String> {
    let leaf = prop_oneof![
        Just("null".to_owned()),
        any::<bool>().prop_map(|b| b.to_string()),
        any::<i64>().prop_map(|i| i.to_string()),
        any::<f64>()
            .prop_filter("finite", |f| f.is_finite())
            .prop_map(|f| format!("{f:e}")),
        "[a-zA-Z0-9 NaInfty\\\\\"]{0,8}".prop_map(|s| serde_json::to_string(&s).unwrap()),
    ];
    leaf.prop_recursive(6, 64, 6, |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..6).prop_map(|v| format!("[{}]", v.join(", "))),
            prop::collection::vec(("[a-z_]{1,8}", inner), 0..6).prop_map(|v| {
                let fields: Vec<String> = v
                    .into_iter()
                    .map(|(k, v)| format!("{}: {v}", serde_json::to_string(&k).unwrap()))
                    .collect();
                format!("{{{}}}", fields.join(", "))
            }),
        ]
    })
}

/// Replaces the `n`-th number of `text` (if any) with a non-finite token.
fn poison(text: &str, n: usize, token: &str) -> Option<String> {
    let bytes = text.as_bytes();
    let mut starts = Vec::new();
    let mut in_string = false;
    let mut i = 0;
    while i < bytes.len() {
        let b = bytes[i];
        if in_string {
            match b {
                b'\\' => i += 1,
                b'"' => in_string = false,
                _ => {}
            }
        } else if b == b'"' {
            in_string = true;
        } else if (b == b'-' || b.is_ascii_digit()) && (i == 0 || b" ,[:".contains(&bytes[i - 1])) {
            let end = bytes[i..]
                .iter()
                .position(|c| !(c.is_ascii_alphanumeric() || b"+-.".contains(c)))
                .map_or(bytes.len(), |p| i + p);
            starts.push((i, end));
            i = end;
            continue;
        }
        i += 1;
    }
    let &(start, end) = starts.get(n % starts.len().max(1))?;
    Some(format!("{}{token}{}", &text[..start], &text[end..]))
}

fn parses_to_value(text: &str) -> Result<Value, u16> {
    parse_json::<Value>(text.as_bytes()).map_err(|p| p.status.as_u16())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    /// Arbitrary bytes never panic the parser or the scanner.
    #[test]
    fn random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..256)) {
        let _ = parse_json::<TellRequest>(&bytes);
        let _ = parse_json::<AskRequest>(&bytes);
        let _ = parse_json::<NewDemonstrations>(&bytes);
        let _ = find_non_finite(&bytes);
    }

    /// Random strings, many of them JSON-like, never panic; an error is 400 or 422.
    #[test]
    fn random_strings_are_parsed_or_refused(text in r#"[\[\]{}",:0-9eE+\-. a-zNIfinity]{0,80}"#) {
        for status in [
            parse_json::<TellRequest>(text.as_bytes()).err().map(|p| p.status.as_u16()),
            parse_json::<Value>(text.as_bytes()).err().map(|p| p.status.as_u16()),
        ].into_iter().flatten() {
            prop_assert!(status == 400 || status == 422, "{status} for {text}");
        }
    }

    /// Finite JSON parses exactly as serde_json reads it, and the scanner finds nothing.
    #[test]
    fn finite_json_is_accepted(text in finite_json()) {
        let expected: Value = serde_json::from_str(&text).unwrap();
        prop_assert_eq!(parses_to_value(&text), Ok(expected));
        prop_assert_eq!(find_non_finite(text.as_bytes()), None);
    }

    /// A non-finite token anywhere is refused with 422 and a field path.
    #[test]
    fn non_finite_numbers_are_never_accepted(
        text in finite_json(),
        n in any::<usize>(),
        token in prop::sample::select(NON_FINITE.to_vec()),
    ) {
        if let Some(poisoned) = poison(&text, n, token) {
            let problem = parse_json::<Value>(poisoned.as_bytes()).unwrap_err();
            prop_assert_eq!(problem.status.as_u16(), 422, "{}", poisoned);
            prop_assert_eq!(problem.errors.len(), 1);
            prop_assert!(find_non_finite(poisoned.as_bytes()).is_some());
        }
    }

    /// A tell's reward is accepted exactly when it is a finite number.
    #[test]
    fn tell_rewards_are_finite_or_refused(
        reward in prop_oneof![
            any::<f64>().prop_map(|f| format!("{f:e}")),
            prop::sample::select(NON_FINITE.to_vec()).prop_map(str::to_owned),
        ],
        metadata in finite_json(),
    ) {
        let body = format!(r#"{{"reward": {reward}, "metadata": {{"m": {metadata}}}}}"#);
        match parse_json::<TellRequest>(body.as_bytes()) {
            Ok(tell) => {
                prop_assert!(tell.reward.is_finite());
                prop_assert_eq!(tell.reward, reward.parse::<f64>().unwrap());
            }
            Err(problem) => {
                prop_assert!(reward.parse::<f64>().map_or(true, |r| !r.is_finite()), "{}", body);
                prop_assert_eq!(problem.status.as_u16(), 422);
                prop_assert_eq!(problem.errors[0].field.as_str(), "reward");
            }
        }
    }

    /// Deep nesting is refused or parsed, never a stack overflow.
    #[test]
    fn deep_nesting_never_overflows(depth in 0usize..2000, token in prop::sample::select(NON_FINITE.to_vec())) {
        let text = format!("{}{token}{}", "[".repeat(depth), "]".repeat(depth));
        prop_assert!(parse_json::<Value>(text.as_bytes()).is_err());
    }
}

/// Rewards an update may be handed: ordinary, extreme, tiny and non-finite.
fn reward() -> impl Strategy<Value = f64> {
    prop_oneof![
        8 => -100.0..100.0f64,
        1 => prop::sample::select(vec![0.0, -0.0, 1e300, -1e300, 1e-300, f64::MAX, f64::MIN, f64::MIN_POSITIVE]),
        1 => any::<f64>(),
        1 => prop::sample::select(vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY]),
    ]
}

fn start(settings: Value) -> OptimizerState {
    let settings = OptimizerSettings::parse(&settings).expect("settings");
    let bounds = SearchBox {
        lower: vec![-5.0; 3],
        upper: vec![5.0; 3],
    };
    let context_box = SearchBox {
        lower: vec![-1.0],
        upper: vec![1.0],
    };
    OptimizerState::start(
        &settings,
        &StartData {
            parameter_dim: 3,
            context_dim: 1,
            bounds: Some(&bounds),
            context_box: &context_box,
            demonstrations: &[],
            start_from: None,
            seed: 1,
        },
    )
    .expect("start")
}

/// Runs `generations` updates of `state` with rewards drawn from `rewards`
/// (cycled), checking after each that a storable state decodes to itself and
/// proposes finite weights. `finite` says the rewards are all finite, in which
/// case the state must always be storable.
fn drive(
    mut state: OptimizerState,
    rewards: &[f64],
    generations: usize,
    finite: bool,
) -> Result<(), TestCaseError> {
    let mut number = 0u64;
    let mut drawn = rewards.iter().cycle();
    for _ in 0..generations {
        let rule = state.update_rule().expect("learning optimiser");
        let mut samples = Vec::new();
        for k in 0..rule.samples_needed {
            number += 1;
            let context = vec![-1.0 + 2.0 * (k as f64 / rule.samples_needed as f64)];
            let Ok(proposal) = state.ask(1, number, &context) else {
                prop_assert!(!finite, "a state reached with finite rewards cannot sample");
                return Ok(());
            };
            prop_assert!(proposal.weights.iter().all(|w| w.is_finite()));
            samples.push(Sample {
                context,
                theta: proposal.weights,
                reward: *drawn.next().unwrap(),
                generation: proposal.generation,
            });
        }
        let mut next = state.clone();
        let _ = next.update(&samples, &Cancel::new()).unwrap();
        let json = serde_json::to_string(&next).unwrap();
        match serde_json::from_str::<OptimizerState>(&json) {
            Ok(decoded) => {
                // What the service would store: the same state, finite proposals.
                prop_assert_eq!(&decoded, &next, "stored state differs: {}", json);
                for k in 0..4u64 {
                    let proposal = decoded.ask(1, 10_000 + k, &[0.5]);
                    prop_assert!(proposal.is_ok_and(|p| p.weights.iter().all(|w| w.is_finite())));
                }
                state = next;
            }
            Err(_) => {
                // Refused by `finite_snapshot`: the service keeps the old state.
                prop_assert!(!finite, "finite rewards gave an unstorable state: {}", json);
            }
        }
    }
    Ok(())
}

fn optimizer_settings() -> impl Strategy<Value = Value> {
    prop::sample::select(vec![
        json!({"kind": "ccmaes", "population": 6}),
        json!({"kind": "ccmaes"}),
        json!({"kind": "creps", "samples_per_update": 8, "pool_size": 16}),
        json!({"kind": "creps-cma", "samples_per_update": 8, "pool_size": 16}),
        json!({"kind": "cecer", "samples_per_update": 8, "pool_size": 16}),
        json!({"kind": "cmore", "samples_per_update": 20, "pool_size": 40}),
    ])
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Finite rewards (extreme ones included) never panic and always give a
    /// storable state.
    #[test]
    fn finite_rewards_keep_es_states_finite(
        settings in optimizer_settings(),
        rewards in prop::collection::vec(
            prop_oneof![9 => -100.0..100.0f64, 1 => prop::sample::select(vec![0.0, 1e300, -1e300, 1e-300, f64::MAX, f64::MIN])],
            1..40,
        ),
    ) {
        drive(start(settings), &rewards, 3, true)?;
    }

    /// Any rewards, non-finite included (which the HTTP edge refuses), never
    /// panic, and never give a state that is stored differently than it is.
    #[test]
    fn any_rewards_never_panic_or_store_non_finite_states(
        settings in optimizer_settings(),
        rewards in prop::collection::vec(reward(), 1..40),
    ) {
        drive(start(settings), &rewards, 3, false)?;
    }
}
