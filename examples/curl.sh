#!/usr/bin/env bash
# The whole Apprentice loop with curl and jq: a 2-dof reaching task, demonstrations,
# a C-CMA-ES run started from them, 30 ask/tell trials, the summary, the learning
# curve and the learned policy.
#
#   examples/curl.sh [BASE_URL]        # default $APPRENTICE_URL, else http://127.0.0.1:8080
#
# Sends $APPRENTICE_TOKEN as a bearer token when it is set. Needs curl and jq.
set -euo pipefail
B="${1:-${APPRENTICE_URL:-http://127.0.0.1:8080}}"
B="${B%/}"
TRIALS="${TRIALS:-30}"
auth=()
if [ -n "${APPRENTICE_TOKEN:-}" ]; then auth=(-H "authorization: Bearer $APPRENTICE_TOKEN"); fi

# api METHOD PATH [JSON]: prints the response body; on an error status prints the
# problem+json body to stderr and exits.
api() {
    local out status
    out="$(mktemp)"
    status="$(curl -sS -o "$out" -w '%{http_code}' -X "$1" "${auth[@]}" \
        -H 'content-type: application/json' ${3:+--data-binary "$3"} "$B$2")"
    if [ "$status" -ge 400 ]; then
        echo "$1 $2 -> $status" >&2
        jq . "$out" >&2 || cat "$out" >&2
        rm -f "$out"
        exit 1
    fi
    cat "$out"
    rm -f "$out"
}

# 1. A task: 2 degrees of freedom, 20 steps of 50 ms, ProMP with 5 basis functions per
#    dof (D = 10 weights), one context variable: where the goal is.
task=$(api POST /v1/tasks '{
  "name": "reach (curl example)",
  "context": [{"name": "goal", "lower": 0, "upper": 1}],
  "trajectory": {"dof": 2, "steps": 20, "dt": 0.05},
  "encoding": {"kind": "promp", "basis": 5}}' | jq .id)
echo "task $task"

# 2. Five demonstrations: minimum-jerk paths from (0, 1) to the goal of their context,
#    (1 + c/2, c - 1). The server encodes each trajectory into weights.
demos=$(jq -n '
  def min_jerk($from; $to): [range(0; 20) | . / 19 | (10*pow(.;3) - 15*pow(.;4) + 6*pow(.;5)) as $s
    | [range(0; 2) as $i | $from[$i] + ($to[$i] - $from[$i]) * $s]];
  {demonstrations: [range(0; 5) | . / 4 | {context: [.], label: "teacher",
    trajectory: min_jerk([0, 1]; [1 + . / 2, . - 1])}]}')
api POST "/v1/tasks/$task/demonstrations" "$demos" | jq -c '{demonstration_ids: .ids}'
api GET "/v1/tasks/$task/demonstrations?limit=1" | jq -c '.items[0] | {id, context, weights}'

# 3. A run: contextual CMA-ES, its start mean fitted to the demonstrations (a regression
#    of their weights on the context), exploring with step size 0.1.
run=$(api POST "/v1/tasks/$task/runs" '{"optimizer": {"kind": "ccmaes", "sigma": 0.1}, "seed": 7}' | jq .id)
echo "run $run"

# 4. The loop. The "robot" must end its path at (1.2 + c/2, c - 1): a bit further than
#    the teacher showed. Reward: minus the squared distance of the last point to that;
#    success: within 10 cm.
for i in $(seq 1 "$TRIALS"); do
    context=$(printf '0.%04d' $((RANDOM % 10000)))
    trial=$(api POST "/v1/runs/$run/ask" "{\"context\": [$context], \"worker\": \"curl\", \"include_trajectory\": true}")
    read -r id reward success < <(jq -r --argjson c "$context" '
        .trajectory[-1] as $last
        | ((($last[0] - 1.2 - $c / 2) | . * .) + (($last[1] - $c + 1) | . * .)) as $d2
        | "\(.id) \(-$d2) \($d2 < 0.01)"' <<<"$trial")
    if [ "$i" -eq 1 ]; then
        # A long episode keeps its lease alive with heartbeats.
        api POST "/v1/runs/$run/trials/$id/heartbeat" | jq -c '{heartbeat: .lease_expires_at}'
    fi
    api POST "/v1/runs/$run/trials/$id/tell" "{\"reward\": $reward, \"success\": $success}" >/dev/null
done
# Tells are idempotent: repeating the last one is harmless (a different one would be a 409).
api POST "/v1/runs/$run/trials/$id/tell" "{\"reward\": $reward, \"success\": $success}" | jq -c '{repeated_tell: .state}'
# An episode that could not run is failed, and the optimiser skips it.
id=$(api POST "/v1/runs/$run/ask" '{"context": [0.5], "worker": "curl"}' | jq .id)
api POST "/v1/runs/$run/trials/$id/fail" '{"reason": "emergency stop pressed"}' | jq -c '{failed: .id, reason: .fail_reason}'

# 5. The run summary.
echo "summary:"
api GET "/v1/runs/$run" | jq '{state, generation, trials, best_reward, best_trial_id, success_rate,
  step_size: .telemetry.step_size}'

# 6. The learning curve: every completed trial's reward and the best so far.
echo "learning curve (trial, context, reward, best so far):"
api GET "/v1/runs/$run/trials?state=completed&limit=1000" | jq -r '
  reduce .items[] as $t ({best: null, rows: []};
    .best = ([.best, $t.reward] | map(select(. != null)) | max)
    | .rows += [[$t.number, ($t.context[0] * 1000 | round / 1000), ($t.reward * 1e4 | round / 1e4), (.best * 1e4 | round / 1e4)]])
  | .rows[] | @tsv'

# 7. The learned motion for the goal at 0.5: its last point should approach (1.45, -0.5).
api GET "/v1/runs/$run/policy?context=0.5" | jq -c '{context, end_point: .trajectory[-1]}'
