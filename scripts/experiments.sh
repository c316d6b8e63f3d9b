#!/usr/bin/env bash
# Reproduces the latent-space experiments of docs/RESULTS.md against a release
# server on a free port with a fresh temporary database:
#   feeding   apprentice-sim adapt: bo-ucb on a 2-D c-GPLVM vs creps, ccmaes,
#             bo-ucb and random in weight space; 12 trials at 10 new contexts
#   shoe      the same protocol on shoe fitting (105-D), 5 new contexts
#   reaching  apprentice-sim experiment: bo-ucb, creps, ccmaes in a 2-D c-GPLVM,
#             250 episodes, seeds 1..SEEDS (default 10); mean ± standard error
# Usage: scripts/experiments.sh [feeding|shoe|reaching|all]. Plots and CSVs go to
# OUT (default docs/sim); the tables are printed as markdown.
set -euo pipefail
cd "$(dirname "$0")/.."
what="${1:-all}"
out="${OUT:-docs/sim}"
seeds="${SEEDS:-10}"
mkdir -p "$out"

cargo build --release --locked -q -p apprentice -p apprentice-sim
sim=target/release/apprentice-sim
tmp="$(mktemp -d)"
source scripts/lib/server.sh
start_server "$tmp/experiments.db" --durability normal

# adapt DIR TASK DEMOS CONTEXTS OPTIMIZER [--latent ...]: prints the per-trial
# table; the CSV and plot go to DIR.
adapt() {
    local dir=$1 task=$2 demos=$3 contexts=$4 optimizer=$5
    shift 5
    echo "### $task: $optimizer $* ($demos demonstrations, $contexts new contexts)"
    "$sim" adapt "$task" --optimizer "$optimizer" "$@" --demos "$demos" \
        --contexts "$contexts" --trials 12 --seed 1 --server "$url" --out "$dir" 2>/dev/null
    echo
}

if [[ $what == feeding || $what == all ]]; then
    adapt "$out" feeding 40 10 bo-ucb --latent cgplvm:2
    for optimizer in creps ccmaes bo-ucb random; do
        adapt "$out" feeding 40 10 "$optimizer"
    done
fi

if [[ $what == shoe || $what == all ]]; then
    # The plots are of the 80-demonstration runs.
    for demos in 40 80; do
        dir="$tmp/shoe$demos"
        [ "$demos" = 80 ] && dir="$out"
        adapt "$dir" shoe "$demos" 5 bo-ucb --latent cgplvm:2
        adapt "$dir" shoe "$demos" 5 creps
    done
fi

if [[ $what == reaching || $what == all ]]; then
    for optimizer in bo-ucb creps ccmaes; do
        for seed in $(seq "$seeds"); do
            dir="$tmp/reaching/$optimizer/$seed"
            mkdir -p "$dir"
            "$sim" experiment reaching --optimizer "$optimizer" --latent cgplvm:2 \
                --demos 20 --episodes 250 --bin 25 --eval 100 --seed "$seed" \
                --context-seed "$seed" --concurrency 1 --server "$url" --out "$dir" --quiet \
                >"$dir.txt" 2>/dev/null
        done
    done
    cp "$tmp/reaching/bo-ucb/1/"*.svg "$tmp/reaching/creps/1/"*.svg \
        "$tmp/reaching/ccmaes/1/"*.svg "$out/"
    python3 - "$tmp/reaching" "$seeds" <<'PY'
import csv, math, re, sys
from pathlib import Path

root, seeds = Path(sys.argv[1]), int(sys.argv[2])

def mean_se(values):
    m = sum(values) / len(values)
    var = sum((v - m) ** 2 for v in values) / max(len(values) - 1, 1)
    return m, math.sqrt(var / len(values))

def mm(pair):
    return f"{1e3 * pair[0]:.3f} ± {1e3 * pair[1]:.3f}"

print(f"### reaching: 2-D c-GPLVM, 250 episodes, {seeds} seeds (mean ± s.e., mm)")
print("| optimiser | episodes 1-25 | 101-125 | 226-250 | greedy policy, 100 held-out goals |")
print("|---|---:|---:|---:|---:|")
for optimizer in ("bo-ucb", "creps", "ccmaes"):
    bins, greedy = {}, []
    for seed in range(1, seeds + 1):
        curve = next((root / optimizer / str(seed)).glob("*_curve.csv"))
        for row in csv.DictReader(open(curve)):
            bins.setdefault(int(row["episodes"]), []).append(float(row["mean_reward"]))
        text = (root / optimizer / f"{seed}.txt").read_text()
        greedy.append(float(re.search(r"held-out contexts: mean reward (\S+)", text).group(1)))
    print(f"| `{optimizer}` | {mm(mean_se(bins[25]))} | {mm(mean_se(bins[125]))} "
          f"| {mm(mean_se(bins[250]))} | {mm(mean_se(greedy))} |")
PY
fi
