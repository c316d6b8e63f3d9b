#!/usr/bin/env bash
# The VTAE paper's reaching comparison (its Appendix A.3/A.4) through the HTTP
# API: one reaching task with DEMOS demonstrations, one latent model per KINDS
# entry, then BO-CPS (bo-ucb, preset bo-cps, search box [-3, 3]^2), C-REPS and
# C-CMA-ES with the paper's settings in each latent space, seeds 1..SEEDS x
# EPISODES episodes, the greedy policy on 100 held-out goals, and the 12 x 12
# latent-grid check (smoothness and distance to the data) of every model.
#
# Defaults are the paper's protocol (249 demonstrations, 20 seeds, 250
# episodes, kinds vtae vae pca cgplvm). Usage:
#   [SEEDS=20] [EPISODES=250] [DEMOS=249] [KINDS="vtae vae pca cgplvm"] \
#   [OPTIMIZERS="bo-ucb creps ccmaes"] [OUT=docs/sim/vtae] [VTAE_OPTIONS='{"beta": 0.01}'] \
#   scripts/vtae_reaching.sh
# Kinds: pca:Q, cgplvm:Q, vtae:Q (the VTAE) and vae:Q (the `vtae` kind without
# its trajectory layer); Q = 2 unless given; VTAE_OPTIONS (a JSON object) adds
# settings to the vtae and vae models (default none: the kind's defaults). Tables are printed as markdown;
# curves (mean ± standard error, SVG) and CSVs go to OUT.
set -euo pipefail
cd "$(dirname "$0")/.."
seeds="${SEEDS:-20}"
episodes="${EPISODES:-250}"
demos="${DEMOS:-249}"
kinds="${KINDS:-vtae vae pca cgplvm}"
optimizers="${OPTIMIZERS:-bo-ucb creps ccmaes}"
out="${OUT:-docs/sim/vtae}"
profile="${PROFILE:-debug}"
mkdir -p "$out"

if [ "$profile" = release ]; then
    cargo build --release --locked -q -p apprentice -p apprentice-sim
else
    cargo build --locked -q -p apprentice -p apprentice-sim
fi
sim="target/$profile/apprentice-sim"
export APPRENTICE_BIN="target/$profile/apprentice"
tmp="$(mktemp -d)"
source scripts/lib/server.sh
start_server "$tmp/vtae.db" --durability normal --concurrent-fits 1

task=$("$sim" setup reaching --demos "$demos" --seed 1 --server "$url")
echo "task $task: reaching with $demos demonstrations (seed 1)" >&2

# The paper's optimiser settings (Appendix A.4): sigma = sqrt(5), mean 0,
# quadratic upper-level policy; C-REPS updates every 20 episodes from the last
# 100 samples; BO-CPS in [-3, 3]^Q.
settings() {
    local optimizer=$1 q=$2
    python3 - "$optimizer" "$q" <<'PY'
import json, math, sys
optimizer, q = sys.argv[1], int(sys.argv[2])
quadratic = {"kind": "quadratic"}
if optimizer == "bo-ucb":
    s = {"preset": "bo-cps", "search_box": {"lower": [-3.0] * q, "upper": [3.0] * q}}
elif optimizer == "creps":
    s = {"samples_per_update": 20, "pool_size": 100, "sigma": math.sqrt(5.0),
         "mean": [0.0] * q, "policy_features": quadratic}
elif optimizer == "ccmaes":
    s = {"sigma": math.sqrt(5.0), "mean": [0.0] * q, "policy_features": quadratic}
else:
    s = {}
print(json.dumps(s))
PY
}

# The vtae body of variant $2 with latent dimension $1 and VTAE_OPTIONS merged in.
vtae_body() {
    python3 -c 'import json, sys; print(json.dumps({"kind": "vtae", "latent_dim": int(sys.argv[1]), "variant": sys.argv[2], **json.loads(sys.argv[3])}))' \
        "$1" "$2" "${VTAE_OPTIONS:-"{}"}"
}

# Fits every model once (one fitting slot, so one at a time) and records the ids.
declare -A model_of
for spec in $kinds; do
    kind="${spec%%:*}"
    q="${spec#*:}"
    [ "$q" = "$spec" ] && q=2
    case "$kind" in
        vtae) body=$(vtae_body "$q" vtae) ;;
        vae) body=$(vtae_body "$q" vae) ;;
        *) body="{\"kind\": \"$kind\", \"latent_dim\": $q}" ;;
    esac
    model_of[$spec]=$(python3 scripts/lib/vtae_grid.py fit "$url" "$task" "$body")
    echo "model ${model_of[$spec]}: $spec ($body)" >&2
done

for spec in $kinds; do
    kind="${spec%%:*}"
    q="${spec#*:}"
    [ "$q" = "$spec" ] && q=2
    for optimizer in $optimizers; do
        run_settings=$(settings "$optimizer" "$q")
        for seed in $(seq "$seeds"); do
            dir="$tmp/runs/$kind/$optimizer/$seed"
            mkdir -p "$dir"
            "$sim" experiment reaching --task-id "$task" --model-id "${model_of[$spec]}" \
                --latent "${kind/#vae/vtae}:$q" --optimizer "$optimizer" --settings "$run_settings" \
                --demos "$demos" --episodes "$episodes" --bin 25 --eval 100 \
                --seed "$seed" --context-seed "$seed" --concurrency 1 \
                --server "$url" --out "$dir" --quiet >"$dir.txt" 2>"$dir.err" || {
                cat "$dir.err" >&2
                exit 1
            }
        done
    done
done

python3 scripts/lib/vtae_grid.py report "$url" "$task" "$tmp/runs" "$out" "$seeds" \
    "$optimizers" $(for spec in $kinds; do echo "${spec%%:*}=${model_of[$spec]}"; done)
