#!/usr/bin/env bash
# Reproduces the motion-library experiments of docs/RESULTS.md (the thesis'
# "dynamic motion library" chapter) through the HTTP API with apprentice-sim,
# against a server on a free port with a fresh temporary database:
#   variance  explained variance of the first 10 components of an eigenforce
#             library of `strokes` (VARIANCE_DEMOS demonstrations, T = 100,
#             joint, centred and uncentred)
#   kernels   PoWER on an eigenforce library (n per dof, independent) vs PoWER
#             on n RBF kernels per dof (task strokes:n), n in NS
#   joint     PoWER on joint vs independent libraries at equal weight count
#             (2n weights: joint 2n components, independent n per dof)
#   fullbody  PoWER on full-body, both-arms + both-legs and per-limb libraries
#             of `fullbody` at FULLBODY_NS total weights
# Every PoWER run is the thesis' per-target protocol: one fresh run per target
# (context) and initialisation, `power` with best = 10, one rollout per update,
# fixed exploration; its start mean is a random demonstration's point in the
# run's space (library weights or DMP weights) and its σ START_SCALE times the
# demonstrations' spread there (apprentice-sim adapt --random-start).
#
# The defaults are the thesis' protocol: TARGETS=100 target strokes x INITS=10
# initialisations x ITERS=500 iterations (fullbody: FULLBODY_TARGETS=1 target x
# FULLBODY_INITS=INITS). START_SCALE (0.5), POWER_SETTINGS (JSON), DEMOS (1000),
# FULLBODY_DEMOS (400), NS, FULLBODY_NS and JOBS (parallel runs, 2) are ours.
# docs/RESULTS.md says which reduced settings its tables used.
# Usage: scripts/eigenforce_results.sh [variance|kernels|joint|fullbody|all]
# Tables are printed as markdown; curves (SVG, CSV) go to OUT (default docs/sim).
# APPRENTICE_BIN / SIM_BIN select prebuilt binaries (default: build release).
set -euo pipefail
cd "$(dirname "$0")/.."
what="${1:-all}"
out="${OUT:-docs/sim}"
targets="${TARGETS:-100}"
inits="${INITS:-10}"
iters="${ITERS:-500}"
ns="${NS:-2 4 8 16}"
demos="${DEMOS:-1000}"
variance_demos="${VARIANCE_DEMOS:-5921}"
fullbody_targets="${FULLBODY_TARGETS:-1}"
fullbody_inits="${FULLBODY_INITS:-$inits}"
fullbody_ns="${FULLBODY_NS:-4 8 12}"
fullbody_demos="${FULLBODY_DEMOS:-400}"
scale="${START_SCALE:-0.5}"
jobs="${JOBS:-2}"
mkdir -p "$out"

if [ -z "${APPRENTICE_BIN:-}" ] || [ -z "${SIM_BIN:-}" ]; then
    cargo build --release --locked -q -p apprentice -p apprentice-sim
fi
export APPRENTICE_BIN="${APPRENTICE_BIN:-target/release/apprentice}"
sim="${SIM_BIN:-target/release/apprentice-sim}"
tmp="$(mktemp -d)"
source scripts/lib/server.sh
start_server "$tmp/eigenforce.db" --durability normal

power="${POWER_SETTINGS:-{\"best\": 10, \"samples_per_update\": 1\}}"

# power_runs NAME TASK CONTEXTS RUNS DEMOS [adapt flags...]: CONTEXTS targets x
# RUNS initialisations of ITERS iterations into $tmp/NAME (CSV per trial and
# greedy).
power_runs() {
    local name=$1 task=$2 contexts=$3 runs=$4 n_demos=$5
    shift 5
    mkdir -p "$tmp/$name"
    "$sim" adapt "$task" --optimizer power --settings "$power" "$@" \
        --demos "$n_demos" --contexts "$contexts" --inits "$runs" --trials "$iters" \
        --random-start "$scale" --local-decode --seed 1 --server "$url" \
        --out "$tmp/$name" >"$tmp/$name.txt" 2>"$tmp/$name.err" ||
        { tail -5 "$tmp/$name.err" >&2; return 1; }
    echo "$name done" >&2
}

# parallel: runs the queued `power_runs` lines JOBS at a time.
queue=()
parallel() {
    printf '%s\n' "${queue[@]}" | xargs -d '\n' -P "$jobs" -I{} bash -c '{}'
    queue=()
}
export -f power_runs
export sim url tmp inits iters scale power

summary() { # summary TITLE NAME...
    python3 scripts/eigenforce_summary.py "$tmp" "$out" "$iters" "$@"
}

if [[ $what == variance || $what == all ]]; then
    task_id=$("$sim" setup strokes --demos "$variance_demos" --seed 1 --server "$url")
    python3 - "$url" "$task_id" "$variance_demos" <<'PY'
import json, sys, time, urllib.request
url, task, n = sys.argv[1], sys.argv[2], sys.argv[3]
def call(method, path, body=None):
    req = urllib.request.Request(url + path, method=method,
                                 data=json.dumps(body).encode() if body else None,
                                 headers={"content-type": "application/json"})
    return json.load(urllib.request.urlopen(req))
print(f"### strokes: eigenforce library spectrum ({n} demonstrations, 2 dof, T = 100, joint)")
print("| library | σ₁²/Σσ² | first 5 | first 10 | first 20 | components for 95 % |")
print("|---|---:|---:|---:|---:|---:|")
for center in (True, False):
    model = call("POST", f"/v1/tasks/{task}/models",
                 {"kind": "eigenforce", "latent_dim": 10, "center": center})
    while model["status"] not in ("ready", "failed"):
        time.sleep(0.2)
        model = call("GET", f"/v1/tasks/{task}/models/{model['id']}")
    assert model["status"] == "ready", model
    ratio = model["summary"]["spectra"][0]["explained_variance_ratio"]
    cum = [sum(ratio[:k]) for k in range(1, len(ratio) + 1)]
    k95 = next(k + 1 for k, c in enumerate(cum) if c >= 0.95)
    label = "centred" if center else "uncentred (the thesis' X as written)"
    print(f"| {label} | {100 * cum[0]:.1f} % | {100 * cum[4]:.1f} % | {100 * cum[9]:.1f} % "
          f"| {100 * cum[19]:.1f} % | {k95} |")
PY
    echo
fi

if [[ $what == kernels || $what == joint || $what == all ]]; then
    for n in $ns; do
        queue+=("power_runs eigen_ind_$n strokes $targets $inits $demos --latent eigenforce:$((2 * n)) --latent-options '{\"structure\": \"independent\"}'")
        if [[ $what != joint ]]; then
            queue+=("power_runs rbf_$n strokes:$n $targets $inits $demos")
        fi
        if [[ $what != kernels ]]; then
            queue+=("power_runs eigen_joint_$n strokes $targets $inits $demos --latent eigenforce:$((2 * n))")
        fi
    done
    parallel
fi

if [[ $what == kernels || $what == all ]]; then
    names=()
    for n in $ns; do names+=("eigen_ind_$n=eigenforces, $n per dof" "rbf_$n=RBF, $n kernels per dof"); done
    summary "strokes: PoWER on eigenforces vs RBF kernels ($targets targets × $inits inits)" kernels "${names[@]}"
fi

if [[ $what == joint || $what == all ]]; then
    names=()
    for n in $ns; do names+=("eigen_joint_$n=joint, $((2 * n)) weights" "eigen_ind_$n=independent, $n + $n weights"); done
    summary "strokes: PoWER on joint vs independent libraries ($targets targets × $inits inits)" joint "${names[@]}"
fi

if [[ $what == fullbody || $what == all ]]; then
    arms_legs='{"structure": {"groups": [[0,1,2,3,4,5],[6,7,8,9,10,11]]}}'
    limbs='{"structure": {"groups": [[0,1,2],[3,4,5],[6,7,8],[9,10,11]]}}'
    names=()
    for n in $fullbody_ns; do
        queue+=("power_runs fb_$n fullbody $fullbody_targets $fullbody_inits $fullbody_demos --latent eigenforce:$n")
        queue+=("power_runs babl_$n fullbody $fullbody_targets $fullbody_inits $fullbody_demos --latent eigenforce:$n --latent-options '$arms_legs'")
        queue+=("power_runs limbs_$n fullbody $fullbody_targets $fullbody_inits $fullbody_demos --latent eigenforce:$n --latent-options '$limbs'")
        names+=("fb_$n=full body, $n" "babl_$n=both arms + both legs, $n" "limbs_$n=per limb, $n")
    done
    parallel
    summary "fullbody: PoWER on libraries for clapping while walking ($fullbody_targets target(s) × $fullbody_inits inits)" fullbody "${names[@]}"
fi
