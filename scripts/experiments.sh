#!/usr/bin/env bash
# Reproduces the latent-space experiments of docs/RESULTS.md against a release
# server on a free port with a fresh temporary database:
#   feeding   apprentice-sim adapt, the c-GPLVM paper's protocol: bo-ucb (SE-ARD,
#             κ = 1, the naive start at the latent origin) on a 2-D c-GPLVM with
#             the additive and the product kernel, searching the minimum box of
#             the latent points (model margin 0, --model-box); 100 demonstrations (the paper's,
#             two instructors × 50), and 40 and 200 (ours); against creps,
#             creps with 4 samples per update, creps-cma, ccmaes, bo-ucb and
#             random in weight space; 50 trials at each of 20 new contexts;
#             and the server's default box (ours, not the paper's): the latent
#             points' mean ± 1 standard deviation (no box flag; *_default)
#   shoe      the same on shoe fitting (105-D): 40 demonstrations (the paper's),
#             40 trials at each of 10 new leg poses
#   reaching  apprentice-sim experiment: bo-ucb (its defaults, not the bo-cps
#             preset), creps, ccmaes in a 2-D c-GPLVM, 250 episodes, seeds
#             1..SEEDS (default 10); mean ± standard error
# Usage: scripts/experiments.sh [feeding|shoe|reaching|all]. Plots and CSVs go to
# OUT (default docs/sim); the tables are printed as markdown. CONTEXTS, TRIALS
# and SEED (default 1: task, demonstrations, runs and contexts) override the
# feeding/shoe counts and seed.
set -euo pipefail
cd "$(dirname "$0")/.."
what="${1:-all}"
out="${OUT:-docs/sim}"
seeds="${SEEDS:-10}"
adapt_seed="${SEED:-1}"
mkdir -p "$out"

cargo build --release --locked -q -p apprentice -p apprentice-sim
sim=target/release/apprentice-sim
tmp="$(mktemp -d)"
source scripts/lib/server.sh
start_server "$tmp/experiments.db" --durability normal

# The paper's search region: the minimum box around the latent points (the
# model's latent_box with margin 0, passed as the run's search_box).
paper_box='"margin": 0'
# A C-REPS that updates within 12 trials: 4 samples per update, the last 12.
few_samples='{"samples_per_update": 4, "pool_size": 12}'

# adapt NAME TASK DEMOS CONTEXTS TRIALS OPTIMIZER [adapt flags...]: runs one
# study into $out/NAME/ and prints its row: median [quartiles] over the contexts
# of the best −log10(−R) so far and of the trial's own, at trials 1, 6, 12 and
# the last, and the contexts with a success after 12.
adapt() {
    local name=$1 task=$2 demos=$3 contexts=$4 trials=$5 optimizer=$6
    shift 6
    "$sim" adapt "$task" --optimizer "$optimizer" "$@" --demos "$demos" \
        --contexts "$contexts" --trials "$trials" --seed "$adapt_seed" --server "$url" \
        --out "$out/adapt/$name" >/dev/null 2>&1
    python3 - "$out/adapt/$name" "$name" "$demos" "$trials" <<'PY'
import csv, sys
from pathlib import Path
d, name, demos, trials = Path(sys.argv[1]), sys.argv[2], sys.argv[3], int(sys.argv[4])
rows = {int(r["trial"]): r for r in csv.DictReader(open(next(d.glob("*_adapt_summary.csv"))))}
q = lambda r, k: f"{float(r[k + '_median']):.2f} [{float(r[k + '_q1']):.2f}, {float(r[k + '_q3']):.2f}]"
cells = [f"{q(rows[t], 'best')} / {q(rows[t], 'trial')}" for t in (1, 6, 12, trials) if t in rows]
reached = rows[12]["reached"]
reached = f"{round(float(reached) * 100)} %" if reached else "–"
print(f"| {name} | {demos} | " + " | ".join(cells) + f" | {reached} |")
PY
}

header() {
    echo "### $1 (median [quartiles] over contexts: best so far / this trial)"
    echo "| study | demonstrations | trial 1 | trial 6 | trial 12 | trial $2 | success by 12 |"
    echo "|---|---:|---:|---:|---:|---:|---:|"
}

if [[ $what == feeding || $what == all ]]; then
    contexts="${CONTEXTS:-20}" trials="${TRIALS:-50}"
    header "feeding, $contexts new bowl positions" "$trials"
    for kernel in additive product; do
        for demos in 100 40 200; do
            adapt "feeding_cgplvm_${kernel}_$demos" feeding "$demos" "$contexts" "$trials" \
                bo-ucb --latent cgplvm:2 --latent-options "{\"kernel\": \"$kernel\", $paper_box}" \
                --model-box
            adapt "feeding_cgplvm_${kernel}_${demos}_default" feeding "$demos" "$contexts" \
                "$trials" bo-ucb --latent cgplvm:2 --latent-options "{\"kernel\": \"$kernel\"}"
        done
    done
    adapt feeding_creps feeding 100 "$contexts" "$trials" creps
    adapt feeding_creps_few feeding 100 "$contexts" "$trials" creps --settings "$few_samples"
    adapt feeding_creps-cma_few feeding 100 "$contexts" "$trials" creps-cma --settings "$few_samples"
    for optimizer in ccmaes bo-ucb random; do
        adapt "feeding_${optimizer}_weights" feeding 100 "$contexts" "$trials" "$optimizer"
    done
fi

if [[ $what == shoe || $what == all ]]; then
    contexts="${CONTEXTS:-10}" trials="${TRIALS:-40}"
    header "shoe, $contexts new leg poses" "$trials"
    for kernel in additive product; do
        adapt "shoe_cgplvm_$kernel" shoe 40 "$contexts" "$trials" bo-ucb --latent cgplvm:2 \
            --latent-options "{\"kernel\": \"$kernel\", $paper_box}" --model-box
        adapt "shoe_cgplvm_${kernel}_default" shoe 40 "$contexts" "$trials" \
            bo-ucb --latent cgplvm:2 --latent-options "{\"kernel\": \"$kernel\"}"
    done
    adapt shoe_creps shoe 40 "$contexts" "$trials" creps
    adapt shoe_creps_few shoe 40 "$contexts" "$trials" creps --settings "$few_samples"
    adapt shoe_creps-cma_few shoe 40 "$contexts" "$trials" creps-cma --settings "$few_samples"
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
