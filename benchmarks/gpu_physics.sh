#!/usr/bin/env bash
# The GPU runs behind docs/physics.md and docs/benchmarks.md, as one command on a machine with CUDA
# JAX but no mujoco. First, here: `bash benchmarks/gpu_wheels.sh` (fills .wheels/). Then on the GPU
# machine, with .wheels carried:
#   bash benchmarks/gpu_physics.sh studies   # the default study: plain, --success-weighted, and
#                                            # --movement truth --flip 0
#   bash benchmarks/gpu_physics.sh extra     # bench_physics.py (time per action and its split)
#   bash benchmarks/gpu_physics.sh push      # push_success.py: every row, 50 scenes x 6 pushes
#   bash benchmarks/gpu_physics.sh large     # the 1,000-trial study (2,000 scenes)
#   bash benchmarks/gpu_physics.sh careful   # issue 39 (a): the default study plain (PLAIN_MARGIN s
#                                            # left for the rest, default 200) and
#                                            # --movement truth --flip 0 (each with miil diagnose),
#                                            # then push_success.py's main rows, one process a row
#   bash benchmarks/gpu_physics.sh compare   # the same pushes on native MuJoCo and MJX (60 x 6)
#   bash benchmarks/gpu_physics.sh core      # bench_core.py --sizes 1024 4096 16384; the planner
#                                            # step at 10,000 trials
#   bash benchmarks/gpu_physics.sh q1        # docs/sweeps.md question 1 at K = 480 and 1,024 (the
#                                            # cells of sweeps/q1-dimension.toml as plain studies)
#   bash benchmarks/gpu_physics.sh compare,core,large   # several parts in one call, in this order
#   bash benchmarks/gpu_physics.sh studies physics physics-truth   # only the runs named
# Each part writes $OUT/<part>.tar (one folder per run) and $OUT/<part>.log. A run is skipped when
# the call has used more than BUDGET seconds (default 440), so a call fits a 10-minute device
# call; a run still going at HARD seconds (default BUDGET + 130) is stopped (SIGINT, then KILL).
# DEADLINE (epoch seconds) instead sets HARD to the seconds left until then and BUDGET to MARGIN
# (default 130) before it, for several invocations in one device call.
# WHEELS names the wheel folder (default .wheels), for a copy of the tree run from elsewhere.
set -uo pipefail
cd "$(dirname "$0")/.."
parts=${1:?usage: gpu_physics.sh PART[,PART...] [RUN...]}
shift
only=" $* "
out=${OUT:-results/gpu}
budget=${BUDGET:-440}
hard=${HARD:-$((budget + 130))}
if [[ -n "${DEADLINE:-}" ]]; then  # an absolute end (epoch seconds) shared by several invocations
  hard=$((DEADLINE - $(date +%s))); budget=$((hard - ${MARGIN:-130})); fi
mkdir -p "$out"
work=$(mktemp -d)

python -m pip install -q --no-index --no-deps --target /tmp/pylib "${WHEELS:-.wheels}"/*.whl
export PYTHONPATH=$PWD:/tmp/pylib MUJOCO_GL=disable PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax-cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
header=$( { nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader; python -c \
  'import jax, mujoco; print("jax", jax.__version__, jax.devices(), "mujoco", mujoco.__version__)'; \
  cat COMMIT 2>/dev/null || git -C "$PWD" log -1 --format='commit %H'; } 2>&1)

step() {  # step NAME COMMAND...: run unless the budget is spent, then add NAME/ to the tar
  local name=$1; shift
  if [[ "$only" != "  " && "$only" != *" $name "* ]]; then return; fi
  if (( SECONDS > budget || hard - SECONDS < 45 )); then
    echo "== $name: skipped at ${SECONDS} s" >>"$log"; return; fi
  echo "== $name: $* (start ${SECONDS} s)" >>"$log"
  local t0=$SECONDS
  mkdir -p "$work/$name"
  timeout -s INT -k 15 $((hard - SECONDS - 15)) "$@" >>"$log" 2>&1
  echo "== $name: rc $? in $((SECONDS - t0)) s" >>"$log"
  rm -f "$work/$name/curves.csv"  # curves.npz holds the same arrays
  tar -C "$work" -rf "$out/$part.tar" "$name"
}
study() { local name=$1; shift
  step "$name" python -m studies.cli study --sim physics --engine mjx --frames 1 --no-progress \
    --overwrite --out "$work/$name" "$@"
  if [[ -f "$work/$name/curves.npz" ]] && (( hard - SECONDS > 20 )); then  # where the pushes went
    timeout -s INT -k 5 $((hard - SECONDS)) python -m studies.cli diagnose "$work/$name" \
      --out "$work/$name/diagnosis.json" >>"$log" 2>&1
    echo "== $name: diagnose rc $? at ${SECONDS} s" >>"$log"
    [[ -f "$work/$name/diagnosis.json" ]] && tar -C "$work" -rf "$out/$part.tar" "$name/diagnosis.json"
  fi; }
push() {  # push NAME ROWS [OPTIONS...]: push_success.py on MJX, 60 scenes x 6 pushes
  local name=$1 rows=$2; shift 2
  step "$name" python benchmarks/push_success.py --engine mjx --scenes "${SCENES:-60}" --pushes 6 \
    --rows "$rows" --out "$work/$name/push_success.json" "$@"; }
left() { local s=$((hard - SECONDS - ${1:-0})); echo $((s > 10 ? s : 10)); }  # to HARD, less a margin

for part in ${parts//,/ }; do
  log="$out/$part.log"
  echo "$header" >"$log"
  case $part in
    studies)
      study physics --time-limit 240
      study physics-weighted --success-weighted --time-limit 150
      study physics-truth --movement truth --flip 0 --time-limit 150 ;;
    extra)
      step bench python benchmarks/bench_physics.py --trials "${TRIALS:-100}" --actions 2 --repeats 1 \
        --out "$work/bench/bench_physics.json" ;;
    push)
      push push "${ROWS:-all}" ;;
    careful)  # issue 39 (a): the default study plain and truth, then the push benchmark's main rows
      study physics --time-limit "$(left "${PLAIN_MARGIN:-200}")"
      study physics-truth --movement truth --flip 0 --time-limit "$(left 60)"
      for row in ${ROWS:-aimed-vertical baseline firm aimed-firm}; do push "push-$row" "$row"; done ;;
    compare)  # the same pushes on both engines (first states from the native engine)
      step compare python benchmarks/push_success.py --compare --scenes "${SCENES:-60}" --pushes 6 \
        --rows "${ROWS:-aimed-vertical}" --out "$work/compare/push_compare.json" ;;
    core)
      step core python benchmarks/bench_core.py --sizes 1024 4096 16384 \
        --out "$work/core/bench_core.json"
      step core-10000 python benchmarks/bench_core.py --step-sizes 60 --step-trials 10000 --step-actions 30 --step-single 1 \
        --gain-sizes 60 --gain-trials 10000 --skip-study \
        --out "$work/core-10000/bench_core_step10000.json" ;;
    large)
      study physics-1000 --trials 1000 --batch "${LARGE_BATCH:-2000}" --time-limit "$(left 90)" ;;
    q1)  # sweeps/q1-dimension.toml's K = 480 and 1,024 cells (20 paired trials, flip 0.1)
      step q1-k480 python -m studies.cli study --sim abstract --trials 20 --segments 480 --objects 64 \
        --actions 240 --no-progress --overwrite --out "$work/q1-k480"
      step q1-k1024 python -m studies.cli study --sim abstract --trials 20 --segments 1024 \
        --objects 136 --actions 512 --no-progress --overwrite --out "$work/q1-k1024" ;;
    *) echo "unknown part: $part" >&2; exit 2 ;;
  esac
  grep -v -e warp -e '^$' "$log" | tail -c 2500
done
