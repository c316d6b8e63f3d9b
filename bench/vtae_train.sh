#!/usr/bin/env bash
# Training time of the `vtae` latent kind against a PyTorch implementation of
# the same network, on the same data, settings and epochs, same machine, same
# run: reaching trajectories N = 249 × T = 76 × 3 at 60 Hz (the paper's size),
# β = 0.1, batch 16, Adam lr 1e-3 betas 0.5/0.999. Ours single-threaded in f64;
# PyTorch on 2 threads (torch.set_num_threads(2)) in float32 (its default) and,
# with VTAE_TORCH_DTYPES="float32 float64", also in float64.
# Prints the time each side needs to bring the 10-epoch running mean of the
# epoch loss to the level both reach (the larger of the two final running
# means) and the ratio.
# Usage: bench/vtae_train.sh   (env: VTAE_N=249, VTAE_T=76, VTAE_EPOCHS=500;
#   creates bench/.venv-torch with torch + numpy from PyPI on first use)
set -euo pipefail
cd "$(dirname "$0")/.."
venv=bench/.venv-torch
source scripts/lib/venv.sh
ensure_venv "$venv" torch numpy
n="${VTAE_N:-249}"
t="${VTAE_T:-76}"
epochs="${VTAE_EPOCHS:-500}"
dtypes="${VTAE_TORCH_DTYPES:-float32}"
data=/tmp/apprentice_vtae_data.json
"$venv/bin/python" bench/vtae_train.py data "$data" "$n" "$t" 7
# The machine may be shared: the 1-minute load average before each side is printed.
cut -d' ' -f1 /proc/loadavg >/tmp/apprentice_vtae_load
VTAE_DATA="$data" VTAE_EPOCHS="$epochs" BENCH_JSON=/tmp/apprentice_vtae_train.json \
  CARGO_BUILD_JOBS="${CARGO_BUILD_JOBS:-1}" cargo bench --quiet -p apprentice-core --bench vtae_train
for dtype in $dtypes; do
  cut -d' ' -f1 /proc/loadavg >"/tmp/torch_vtae_load_$dtype"
  "$venv/bin/python" bench/vtae_train.py torch "$data" "/tmp/torch_vtae_train_$dtype.json" "$epochs" 7 "$dtype"
done
"$venv/bin/python" - "$dtypes" "$n" "$t" "$epochs" <<'PY'
import json, sys
ours = json.load(open("/tmp/apprentice_vtae_train.json"))["trace"]

def smoothed(trace, k=10):
    """(seconds, mean loss of the last k epochs) from epoch k on."""
    return [(trace[i][0], sum(l for _, l in trace[i - k + 1 : i + 1]) / k) for i in range(k - 1, len(trace))]

def reached(trace, target):
    return next((s for s, l in smoothed(trace) if l <= target), None)

dtypes, n, t, epochs = sys.argv[1].split(), sys.argv[2], sys.argv[3], sys.argv[4]
print()
print(f"N = {n}, T = {t}, D = 3, {epochs} epochs")
print("| peer | peer s (all epochs) | ours s (all epochs) | loss level | peer s to it | ours s to it | speed-up at equal loss | load before peer / ours |")
print("|---|---:|---:|---:|---:|---:|---:|---:|")
ours_load = open("/tmp/apprentice_vtae_load").read().strip()
for dtype in dtypes:
    peer = json.load(open(f"/tmp/torch_vtae_train_{dtype}.json"))
    trace = peer["trace"]
    target = max(smoothed(trace)[-1][1], smoothed(ours)[-1][1])
    tp, to = reached(trace, target), reached(ours, target)
    print(f"| PyTorch {peer['torch']} {dtype}, 2 threads | {trace[-1][0]:.2f} | {ours[-1][0]:.2f} | "
          f"{target:.1f} | {tp:.2f} | {to:.2f} | {tp / to:.1f}x | "
          f"{open(f'/tmp/torch_vtae_load_{dtype}').read().strip()} / {ours_load} |")
PY
