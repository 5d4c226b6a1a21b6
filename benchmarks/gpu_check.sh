#!/usr/bin/env bash
# The GPU measurements in one time-capped script, for a machine with a GPU that may be
# lent only for minutes: every algorithm trains a few episodes on the device, the
# benchmarks print their CPU and GPU tables side by side, and a paper-budget MASAC run
# (50,000 predator-prey episodes) and a seed-batched MIRA run (5 seeds, 50,000 episodes)
# are timed for a while each and extrapolated from their steady rate.
#
#   bash benchmarks/gpu_check.sh [OUT_DIR]     (default: $OUT, else gpu-check/)
#
# Each part has a time cap (seconds, from the environment: SMOKE_S, BENCH_S, RUN_S); the
# defaults add up to about 6 minutes. Each part's output is OUT_DIR/<part>.txt and a
# digest goes to OUT_DIR/gpu_check.log. Packages the GPU machine lacks (tyro, gymnasium,
# pettingzoo and their needs) come from .whl/ when it exists (scripts/gpu_wheels.sh makes
# it); PYTHON picks the interpreter (default python3) and DEVICE the device (default
# cuda; `DEVICE=cpu` runs the same script on a machine without one, as its test does).
set -u
cd "$(dirname "$0")/.."
OUT_DIR=${1:-${OUT:-gpu-check}}
mkdir -p "$OUT_DIR"
LOG="$OUT_DIR/gpu_check.log"
: > "$LOG"
export PYTHONUNBUFFERED=1
PY=${PYTHON:-python3}
DEVICE=${DEVICE:-cuda}
SMOKE_S=${SMOKE_S:-90}
BENCH_S=${BENCH_S:-45}
RUN_S=${RUN_S:-75}
RUNS=$(mktemp -d)

if [ -d .whl ] && ls .whl/*.whl > /dev/null 2>&1; then
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
        --target /tmp/gpu-check-site .whl/*.whl || exit 1
    export PYTHONPATH=/tmp/gpu-check-site${PYTHONPATH:+:$PYTHONPATH}
fi
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}

log() { echo "$*" | tee -a "$LOG"; }

# part NAME SECONDS CMD...: run CMD for at most SECONDS, keep its output, digest its end.
part() {
    local name=$1 secs=$2 start rc
    shift 2
    local cmd="$*"
    log "== $name (at most $secs s): ${cmd%%$'\n'*}"
    start=$(date +%s)
    timeout --signal=TERM --kill-after=15 "$secs" "$@" > "$OUT_DIR/$name.txt" 2>&1
    rc=$?
    log "== $name: exit $rc after $(($(date +%s) - start)) s$([ $rc = 124 ] && echo ' (time cap)')"
    tail -n 25 "$OUT_DIR/$name.txt" | tee -a "$LOG"
}

# rate NAME EPISODES [LABEL]: the capped run's steady rate and the time EPISODES would take.
rate() {
    "$PY" benchmarks/progress_rate.py "$OUT_DIR/$1.txt" "$2" --label "${3:-}" 2>&1 | tee -a "$LOG"
}

log "gpu_check on $(hostname) at $(date -u +%FT%TZ), device $DEVICE, commit $(git rev-parse --short HEAD 2>/dev/null || echo unknown)"
part environment 60 "$PY" -c "
import torch, mira_marl, platform
from mira_marl.core.provenance import provenance
print('python', platform.python_version(), 'torch', torch.__version__, provenance())
print('cuda available:', torch.cuda.is_available())
if torch.cuda.is_available():
    print('device:', torch.cuda.get_device_name(0))
"
command -v nvidia-smi > /dev/null && nvidia-smi -L | tee -a "$LOG"

# Every algorithm, end to end on the device: acting, env, replay, updates, evaluation.
part smoke "$SMOKE_S" "$PY" - "$DEVICE" "$RUNS" <<'PYEOF'
import sys, time, traceback
from mira_marl.cli import main
from mira_marl.training.config import ALGORITHMS
device, runs = sys.argv[1], sys.argv[2]
failed = []
for algo in ALGORITHMS:
    start = time.perf_counter()
    try:
        main(["train", "--algo", algo, "--system.device", device,
              "--schedule.episodes", "16", "--schedule.warmup_steps", "100",
              "--logging.eval_episodes", "4", "--logging.progress", "off",
              "--run_dir", f"{runs}/smoke-{algo}"])
        print(f"ok {algo} ({time.perf_counter() - start:.1f} s)")
    except BaseException as e:  # SystemExit included: report it and go on
        failed.append(algo)
        print(f"FAILED {algo}: {type(e).__name__}: {e}")
        traceback.print_exc()
print("smoke:", "every algorithm trained" if not failed else f"failed: {failed}")
sys.exit(1 if failed else 0)
PYEOF

devices=(--devices cpu "$DEVICE")
[ "$DEVICE" = cpu ] && devices=(--devices cpu)
part env_throughput "$BENCH_S" "$PY" benchmarks/env_throughput.py --seconds 0.5 "${devices[@]}"
part train_throughput "$BENCH_S" "$PY" benchmarks/train_throughput.py --rounds 1 --updates 50 --episodes 40 --no-compile "${devices[@]}"
part seed_batch "$BENCH_S" "$PY" benchmarks/seed_batch.py --seeds 1 5 --steps 30 --rounds 1 "${devices[@]}"
part mira_cost "$BENCH_S" "$PY" benchmarks/mira_cost.py --episodes 2 --repeats 10 "${devices[@]}"

# The paper's budget, timed for RUN_S each and extrapolated (the Done-when's 10 min / 2 h).
part masac_50k "$RUN_S" "$PY" -m mira_marl.cli train --algo masac --system.device "$DEVICE" \
    --schedule.episodes 50000 --logging.progress lines --run_dir "$RUNS/masac-50k"
rate masac_50k 50000
part mira_5seeds_50k "$RUN_S" "$PY" -m mira_marl.cli train --algo mira --system.device "$DEVICE" \
    --seeds 0 1 2 3 4 --schedule.episodes 50000 --logging.progress lines \
    --run_dir "$RUNS/mira-50k"
rate mira_5seeds_50k 50000 "per seed (5 seeds)"

rm -rf "$RUNS"
log "gpu_check done at $(date -u +%FT%TZ); outputs in $OUT_DIR"
