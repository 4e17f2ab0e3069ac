#!/usr/bin/env bash
# The GPU runs behind docs/physics.md, as one command on a machine with CUDA JAX but no mujoco.
# First, here: `bash benchmarks/gpu_wheels.sh` (fills .wheels/). Then on the GPU machine, with
# .wheels carried:
#   bash benchmarks/gpu_physics.sh studies   # the default study: plain, --success-weighted, and
#                                            # --movement truth --flip 0
#   bash benchmarks/gpu_physics.sh extra     # bench_physics.py (time per action and its split)
#   bash benchmarks/gpu_physics.sh push      # push_success.py: every row, 50 scenes x 6 pushes
#   bash benchmarks/gpu_physics.sh large     # the 1,000-trial study (2,000 scenes)
#   bash benchmarks/gpu_physics.sh careful   # push_success.py's main rows, then the default study
#   bash benchmarks/gpu_physics.sh studies physics physics-truth   # only the runs named
# Each part writes $OUT/<part>.tar (one folder per run) and $OUT/<part>.log. A run is skipped when
# the part has used more than BUDGET seconds (default 440), so a part fits a 10-minute call.
set -uo pipefail
cd "$(dirname "$0")/.."
part=${1:?usage: gpu_physics.sh studies|extra [RUN...]}
shift
only=" $* "
out=${OUT:-results/gpu}
budget=${BUDGET:-440}
mkdir -p "$out"
work=$(mktemp -d)
log="$out/$part.log"

python -m pip install -q --no-index --no-deps --target /tmp/pylib .wheels/*.whl
export PYTHONPATH=$PWD:/tmp/pylib MUJOCO_GL=disable PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax-cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
{ nvidia-smi --query-gpu=name,driver_version --format=csv,noheader; python -c \
  'import jax, mujoco; print("jax", jax.__version__, jax.devices(), "mujoco", mujoco.__version__)'; } \
  >"$log" 2>&1

step() {  # step NAME COMMAND...: run unless the budget is spent, then add NAME/ to the tar
  local name=$1; shift
  if [[ "$only" != "  " && "$only" != *" $name "* ]]; then return; fi
  if (( SECONDS > budget )); then echo "== $name: skipped at ${SECONDS} s" >>"$log"; return; fi
  echo "== $name: $* (start ${SECONDS} s)" >>"$log"
  local t0=$SECONDS
  "$@" >>"$log" 2>&1; echo "== $name: rc $? in $((SECONDS - t0)) s" >>"$log"
  rm -f "$work/$name/curves.csv"  # curves.npz holds the same arrays
  tar -C "$work" -rf "$out/$part.tar" "$name"
}
study() { local name=$1; shift
  step "$name" python -m studies.cli study --sim physics --frames 1 --no-progress \
    --out "$work/$name" "$@"
  if [[ -f "$work/$name/curves.npz" ]]; then  # where the pushes went (docs/physics.md)
    python -m studies.cli diagnose "$work/$name" --out "$work/$name/diagnosis.json" >>"$log" 2>&1
    tar -C "$work" -rf "$out/$part.tar" "$name/diagnosis.json"
  fi; }

case $part in
  studies)
    study physics --time-limit 240
    study physics-weighted --success-weighted --time-limit 150
    study physics-truth --movement truth --flip 0 --time-limit 150 ;;
  extra)
    mkdir -p "$work/bench"
    step bench python benchmarks/bench_physics.py --trials 100 --actions 2 --repeats 1 \
      --out "$work/bench/bench_physics.json" ;;
  push)
    mkdir -p "$work/push"
    step push python benchmarks/push_success.py --engine mjx --scenes ${SCENES:-50} --pushes 6 \
      --rows "${ROWS:-all}" --out "$work/push/push_success.json" ;;
  careful)  # issue 12 in one call: the push benchmark's main rows, then the default study
    mkdir -p "$work/push"
    step push python benchmarks/push_success.py --engine mjx --scenes ${SCENES:-50} --pushes 6 \
      --rows "${ROWS:-baseline,slow,firm,aimed-firm,aim-only}" --out "$work/push/push_success.json"
    study physics --time-limit 200 ;;
  large)
    study physics-1000 --trials 1000 --batch ${LARGE_BATCH:-2000} --time-limit 500 ;;
  *) echo "unknown part: $part" >&2; exit 2 ;;
esac
grep -v -e warp -e '^$' "$log" | tail -c 4000
