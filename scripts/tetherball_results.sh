#!/usr/bin/env bash
# Reproduces the tetherball experiment of docs/RESULTS.md at the CPS thesis'
# protocol (its §5.2.3): 10 programmed-player demonstrations, 250 samples per
# iteration, ITERATIONS iterations (default 100; the thesis does not print its
# count), seeds 1..SEEDS (default 3, the thesis' 3 trials), weight space:
#   creps, creps-cma: ε = 0.5, pool 250, Σ₀ and K₀ from the demonstrations,
#                     policy φ(s) = [1, s], baseline 50 random Fourier features
#   cmore:            4 DMP basis functions (tetherball:4), ε = 0.5, γ = 0.99,
#                     H₀ = −75, pool 4500, Σ₀ = 10 I, K₀ from the demonstrations,
#                     policy and model features 60 random Fourier features
#   ccmaes:           λ = 250, Σ₀ = 100 I (σ₀ = 10, C = I), K₀ from the
#                     demonstrations, policy φ(s) = [1, s], quadratic baseline
# The Fourier length-scale LENGTHSCALE (default 0.25 rad, rad/s; the thesis gives
# none) is ours. The four optimisers run side by side against one server
# (APPRENTICE_BIN, default target/release/apprentice) with a fresh temporary
# database; apprentice-sim is built (release) unless SIM_BIN is given. Prints a
# markdown table of the hit rate per iteration (mean ± s.e. over seeds) beside
# the best iteration so far, and the greedy policy on 100 held-out contexts;
# writes OUT/tetherball_thesis_<optimiser>.csv (per-iteration mean, s.e., best
# so far), every run's curve and the plots of seed 1 to OUT (default docs/sim).
# Usage: scripts/tetherball_results.sh [OPTIMIZER...]
set -euo pipefail
cd "$(dirname "$0")/.."
out="${OUT:-docs/sim}"
seeds="${SEEDS:-3}"
iterations="${ITERATIONS:-100}"
lengthscale="${LENGTHSCALE:-0.25}"
optimizers=("$@")
[ ${#optimizers[@]} -gt 0 ] || optimizers=(creps creps-cma cmore ccmaes)
mkdir -p "$out"

if [ -z "${SIM_BIN:-}" ]; then
    cargo build --release --locked -q -p apprentice-sim
    SIM_BIN=target/release/apprentice-sim
fi
tmp="$(mktemp -d)"
source scripts/lib/server.sh
# C-MORE's thesis settings (4500 samples, 60 features, 16 parameters) cost
# ~5·10¹⁰ operations per update, over the server's default 10 s step limit.
start_server "$tmp/tetherball.db" --durability normal --max-step-seconds 600

fourier() { echo "{\"kind\":\"random-fourier\",\"count\":$1,\"lengthscale\":$lengthscale}"; }
task_of() { [ "$1" = cmore ] && echo tetherball:4 || echo tetherball; }
settings_of() {
    case "$1" in
    creps | creps-cma)
        echo "{\"epsilon\":0.5,\"samples_per_update\":250,\"pool_size\":250,\"baseline_features\":$(fourier 50)}" ;;
    cmore)
        echo "{\"epsilon\":0.5,\"gamma\":0.99,\"min_entropy\":-75,\"samples_per_update\":250,\"pool_size\":4500,\"sigma\":3.1622776601683795,\"policy_features\":$(fourier 60)}" ;;
    ccmaes)
        echo "{\"population\":250,\"sigma\":10,\"baseline_features\":{\"kind\":\"quadratic\"}}" ;;
    *) echo "{}" ;;
    esac
}

run_optimizer() {
    local optimizer=$1 seed dir
    for seed in $(seq "$seeds"); do
        dir="$tmp/$optimizer/$seed"
        mkdir -p "$dir"
        "$SIM_BIN" experiment "$(task_of "$optimizer")" --optimizer "$optimizer" \
            --settings "$(settings_of "$optimizer")" --episodes $((iterations * 250)) \
            --demos 10 --seed "$seed" --context-seed "$seed" --bin 250 \
            --local-decode --quiet --out "$dir" --server "$url" >"$dir.txt" 2>"$dir.err"
        echo "$optimizer seed $seed: $(grep -o 'held-out contexts.*' "$dir.txt")" >&2
        cp "$dir/"*_curve.csv "$out/tetherball_thesis_${optimizer}_seed${seed}_curve.csv"
    done
}
pids=()
for optimizer in "${optimizers[@]}"; do
    run_optimizer "$optimizer" &
    pids+=($!)
done
for pid in "${pids[@]}"; do wait "$pid"; done
for optimizer in "${optimizers[@]}"; do
    cp "$tmp/$optimizer/1/"*.svg "$out/tetherball_thesis_${optimizer}_seed1.svg"
done

python3 - "$tmp" "$seeds" "$iterations" "$out" "${optimizers[@]}" <<'PY'
import csv, math, re, sys
from pathlib import Path

root, seeds, iterations, out = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), Path(sys.argv[4])
optimizers = sys.argv[5:]
thesis = {"creps": 80, "creps-cma": 80, "cmore": 75, "ccmaes": 62}

def mean_se(values):
    m = sum(values) / len(values)
    var = sum((v - m) ** 2 for v in values) / max(len(values) - 1, 1)
    return m, math.sqrt(var / len(values))

rates, greedy = {}, {}
for optimizer in optimizers:
    runs, finals = [], []
    for seed in range(1, seeds + 1):
        curve = next((root / optimizer / str(seed)).glob("*_curve.csv"))
        runs.append([100 * float(r["success_rate"]) for r in csv.DictReader(open(curve))])
        text = (root / optimizer / f"{seed}.txt").read_text()
        finals.append(float(re.search(r"held-out contexts: .*success (\S+) %", text).group(1)))
    rates[optimizer], greedy[optimizer] = runs, mean_se(finals)
    with open(out / f"tetherball_thesis_{optimizer}.csv", "w") as f:
        f.write("iteration,hit_rate_mean,hit_rate_se,best_so_far_mean\n")
        for i in range(iterations):
            m, se = mean_se([r[i] for r in runs])
            best = sum(max(r[: i + 1]) for r in runs) / len(runs)
            f.write(f"{i + 1},{m:.2f},{se:.2f},{best:.2f}\n")

shown = sorted({1, 2, 5, 10, 20, 30, 50, 75, 100, iterations} & set(range(1, iterations + 1)))
print(f"### tetherball, thesis protocol: 250 samples per iteration, {iterations} iterations, "
      f"{seeds} seeds (hit rate of the iteration's samples, mean ± s.e.; best iteration so far in brackets)")
print("| iteration | " + " | ".join(f"`{o}`" for o in optimizers) + " |")
print("|---:|" + "---:|" * len(optimizers))
for i in shown:
    cells = []
    for o in optimizers:
        m, se = mean_se([r[i - 1] for r in rates[o]])
        best = sum(max(r[:i]) for r in rates[o]) / len(rates[o])
        cells.append(f"{m:.1f} ± {se:.1f} % ({best:.1f})")
    print(f"| {i} | " + " | ".join(cells) + " |")
print("| greedy policy, 100 held-out contexts | " + " | ".join(
    f"{greedy[o][0]:.1f} ± {greedy[o][1]:.1f} %" for o in optimizers) + " |")
print("| thesis, converged (Fig. 5.15) | " + " | ".join(
    f"{thesis[o]} %" if o in thesis else "—" for o in optimizers) + " |")
PY
