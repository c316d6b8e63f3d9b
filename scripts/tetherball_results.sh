#!/usr/bin/env bash
# Reproduces the tetherball experiment of docs/RESULTS.md (the CPS thesis'
# protocol): 3000 episodes from 10 programmed-player demonstrations, weight
# space, for creps, creps-cma, cmore (pool_size 600) and ccmaes, seeds 1..SEEDS
# (default 5). Starts the server binary APPRENTICE_BIN (default
# target/release/apprentice) on a free port with a fresh temporary database,
# builds apprentice-sim (release) unless SIM_BIN is given, and prints a markdown
# table of mean ± standard error over seeds: hit rate of the first and last 100
# trials and of the greedy policy on 100 held-out contexts. The plots and
# curves of seed 1 go to OUT (default docs/sim).
# Usage: scripts/tetherball_results.sh [OPTIMIZER...]
set -euo pipefail
cd "$(dirname "$0")/.."
out="${OUT:-docs/sim}"
seeds="${SEEDS:-5}"
optimizers=("$@")
[ ${#optimizers[@]} -gt 0 ] || optimizers=(creps creps-cma cmore ccmaes)
mkdir -p "$out"

if [ -z "${SIM_BIN:-}" ]; then
    cargo build --release --locked -q -p apprentice-sim
    SIM_BIN=target/release/apprentice-sim
fi
tmp="$(mktemp -d)"
source scripts/lib/server.sh
start_server "$tmp/tetherball.db" --durability normal

for optimizer in "${optimizers[@]}"; do
    settings=()
    [ "$optimizer" = cmore ] && settings=(--settings '{"pool_size":600}')
    for seed in $(seq "$seeds"); do
        dir="$tmp/$optimizer/$seed"
        mkdir -p "$dir"
        "$SIM_BIN" experiment tetherball --optimizer "$optimizer" "${settings[@]}" \
            --episodes 3000 --demos 10 --seed "$seed" --context-seed "$seed" --bin 100 \
            --local-decode --quiet --out "$dir" --server "$url" >"$dir.txt" 2>"$dir.err"
        echo "$optimizer seed $seed: $(grep -o 'held-out contexts.*' "$dir.txt")" >&2
    done
    cp "$tmp/$optimizer/1/"*.svg "$tmp/$optimizer/1/"*_curve.csv "$out/"
done

python3 - "$tmp" "$seeds" "${optimizers[@]}" <<'PY'
import csv, math, re, sys
from pathlib import Path

root, seeds, optimizers = Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3:]

def mean_se(values):
    m = sum(values) / len(values)
    var = sum((v - m) ** 2 for v in values) / max(len(values) - 1, 1)
    return f"{m:.1f} ± {math.sqrt(var / len(values)):.1f} %"

print(f"### tetherball: 3000 episodes, 10 demonstrations, {seeds} seeds "
      "(hit rate, mean ± s.e.)")
print("| optimiser | first 100 trials | last 100 trials | greedy policy, 100 held-out contexts |")
print("|---|---:|---:|---:|")
for optimizer in optimizers:
    first, last, greedy = [], [], []
    for seed in range(1, seeds + 1):
        curve = next((root / optimizer / str(seed)).glob("*_curve.csv"))
        rows = list(csv.DictReader(open(curve)))
        first.append(100 * float(rows[0]["success_rate"]))
        last.append(100 * float(rows[-1]["success_rate"]))
        text = (root / optimizer / f"{seed}.txt").read_text()
        greedy.append(float(re.search(r"held-out contexts: .*success (\S+) %", text).group(1)))
    print(f"| `{optimizer}` | {mean_se(first)} | {mean_se(last)} | {mean_se(greedy)} |")
PY
