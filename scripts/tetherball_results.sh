#!/usr/bin/env bash
# Reproduces the tetherball experiment of docs/RESULTS.md at the CPS thesis'
# protocol (its §5.2.3): 10 programmed-player demonstrations, 250 samples per
# iteration, ITERATIONS iterations (default 100; the thesis does not print its
# count), seeds FIRST_SEED..SEEDS (default 1..3, the thesis' 3 trials), weight space:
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
# markdown table (scripts/tetherball_summary.py) of the hit rate and mean reward
# per iteration (mean ± s.e. over seeds) beside the best iteration so far, and
# the greedy policy on 100 held-out contexts; writes
# OUT/tetherball_thesis_<optimiser>.csv (per-iteration mean, s.e., best so far),
# every run's curve and summary line and the plots of seed 1 to OUT (default
# docs/sim).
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
    for seed in $(seq "${FIRST_SEED:-1}" "$seeds"); do
        dir="$tmp/$optimizer/$seed"
        mkdir -p "$dir"
        "$SIM_BIN" experiment "$(task_of "$optimizer")" --optimizer "$optimizer" \
            --settings "$(settings_of "$optimizer")" --episodes $((iterations * 250)) \
            --demos 10 --seed "$seed" --context-seed "$seed" --bin 250 \
            --local-decode --quiet --out "$dir" --server "$url" >"$dir.txt" 2>"$dir.err" ||
            { cp "$dir.err" "$out/tetherball_thesis_${optimizer}_seed${seed}.err"; return 1; }
        echo "$optimizer seed $seed: $(grep -o 'held-out contexts.*' "$dir.txt")" >&2
        cp "$dir/"*_curve.csv "$out/tetherball_thesis_${optimizer}_seed${seed}_curve.csv"
        cp "$dir.txt" "$out/tetherball_thesis_${optimizer}_seed${seed}.txt"
    done
}
pids=()
for optimizer in "${optimizers[@]}"; do
    run_optimizer "$optimizer" &
    pids+=($!)
done
for pid in "${pids[@]}"; do wait "$pid"; done
for optimizer in "${optimizers[@]}"; do
    [ -d "$tmp/$optimizer/1" ] && cp "$tmp/$optimizer/1/"*.svg "$out/tetherball_thesis_${optimizer}_seed1.svg"
done

python3 scripts/tetherball_summary.py "$out" "$seeds" "$iterations" "${optimizers[@]}"
