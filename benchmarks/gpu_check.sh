#!/usr/bin/env bash
# The prepared GPU check (issue 13, item 5): on a CUDA machine, within 8 minutes, the CUDA-marked tests, a short
# POMP training on Hopper-v5 and the speed benchmarks (POMP vs SAC per env step, eager and compile_updates=True;
# D3P decision latency, eager, compiled and compiled with CUDA graphs), everything written under one folder.
#
#   benchmarks/gpu_check.sh                   # into $OUT if set, else benchmarks/results/gpu_check/
#   benchmarks/gpu_check.sh --out DIR --budget 300
#   benchmarks/gpu_check.sh --smoke           # minimal budgets (what tests/test_gpu_check.py runs, on CPU)
#
# Without a CUDA device every stage still runs as a tiny CPU smoke run (--smoke is implied) and says what it
# skipped. Each stage has its own time limit (and all of them one deadline, --budget seconds); a stage that
# fails or runs out of time is recorded and the next one runs. The exit status is 0 when no stage failed.
#
# What it writes (DIR):
#   summary.csv                          stage, status, rc, seconds, note: one row per stage, as each ends
#   gpu_check_machine.json, nvidia_smi.txt
#   tests_junit.xml, tests.log           python -m pytest -m cuda tests
#   train_episodes.csv, train_summary.csv, train.log          python -m benchmarks.gpu_check train
#   speed_Hopper-v5.csv (.png), speed_machine.json, speed.log  python -m benchmarks.speed
#   d3p_compile_latency.csv, d3p_compile_latency_machine.json, latency.log  python -m benchmarks.d3p_compile
set -euo pipefail

usage() {
    sed -n '2,/^set -euo/p' "$0" | sed '$d' | sed 's/^# \{0,1\}//'
    cat <<'EOF'
Options:
  --out DIR          where everything goes (default: $OUT, else benchmarks/results/gpu_check)
  --device DEV       auto (default: cuda if torch sees one, else cpu), cuda or cpu
  --smoke            minimal budgets and no compiled rows (implied on CPU)
  --budget S         deadline of the whole check in seconds (default 470)
  --tests-s S --train-s S --speed-s S --latency-s S   time limit of each stage (defaults 140, 60, 130, 120)
  --python EXE       the interpreter (default: $PYTHON, else python)
EOF
}

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
OUT_DIR=${OUT:-$ROOT/benchmarks/results/gpu_check}
DEVICE=auto
SMOKE=0
BUDGET=470
TESTS_S=140
TRAIN_S=60
SPEED_S=130
LATENCY_S=120
PY=${PYTHON:-python}
while [[ $# -gt 0 ]]; do
    case $1 in
        --out) OUT_DIR=$2; shift 2 ;;
        --device) DEVICE=$2; shift 2 ;;
        --smoke) SMOKE=1; shift ;;
        --budget) BUDGET=$2; shift 2 ;;
        --tests-s) TESTS_S=$2; shift 2 ;;
        --train-s) TRAIN_S=$2; shift 2 ;;
        --speed-s) SPEED_S=$2; shift 2 ;;
        --latency-s) LATENCY_S=$2; shift 2 ;;
        --python) PY=$2; shift 2 ;;
        -h|--help) usage; exit 0 ;;
        *) echo "gpu_check: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
done

cd "$ROOT"
mkdir -p "$OUT_DIR"
OUT_DIR=$(cd "$OUT_DIR" && pwd)
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
export SB3_POMP_RESULTS=$OUT_DIR  # where the benchmarks write their CSVs and machine files
START=$SECONDS
SUMMARY=$OUT_DIR/summary.csv
echo "stage,status,rc,seconds,note" > "$SUMMARY"
NOTES=()

note() {  # a message for the log and the final summary
    echo "gpu_check: $*"
    NOTES+=("$*")
}

record() {  # stage status rc seconds note
    echo "$1,$2,$3,$4,\"${5//\"/\'}\"" >> "$SUMMARY"
}

# run_stage NAME LIMIT LOG COMMAND...: runs COMMAND under `timeout` (LIMIT, cut to the time left before the
# deadline), its output into LOG and on the console; a failure is recorded, never fatal.
run_stage() {
    local name=$1 limit=$2 log=$3
    shift 3
    local left=$((BUDGET - (SECONDS - START) - 5))
    if ((left < 15)); then
        note "$name: out of time (${left}s left of the ${BUDGET}s budget): skipped"
        record "$name" skipped "" 0 "out of time"
        return 0
    fi
    ((limit > left)) && limit=$left
    echo "=== $name (limit ${limit}s): $*"
    local begin=$SECONDS rc=0
    set +e
    timeout --kill-after=10 "$limit" "$@" 2>&1 | tee "$log"
    rc=${PIPESTATUS[0]}
    set -e
    local took=$((SECONDS - begin)) status=ok detail=""
    if ((rc == 124 || rc == 137)); then
        status=timeout detail="stopped at its ${limit}s limit"
    elif ((rc != 0)); then
        status=failed detail="exit status $rc, see $(basename "$log")"
    fi
    [[ $status != ok ]] && note "$name: $status ($detail)"
    record "$name" "$status" "$rc" "$took" "$detail"
    return 0
}

# ------------------------------------------------------------------------------------------------ the machine
HAS_CUDA=$("$PY" -m benchmarks.gpu_check device 2> "$OUT_DIR/device.log" || echo "error")
if [[ $HAS_CUDA == error ]]; then
    echo "gpu_check: could not import torch with $PY (see $OUT_DIR/device.log)" >&2
    exit 1
fi
if [[ $DEVICE == auto ]]; then
    DEVICE=$HAS_CUDA
elif [[ $DEVICE == cuda* && $HAS_CUDA != cuda ]]; then
    echo "gpu_check: --device $DEVICE asked for, but torch sees no CUDA device" >&2
    exit 1
fi
if [[ $DEVICE == cpu ]]; then
    SMOKE=1
    note "no CUDA device: skipped the CUDA runs (tests collected and skipped, tiny CPU smoke runs of the other stages)"
fi
echo "gpu_check: device $DEVICE, smoke $SMOKE, budget ${BUDGET}s, writing into $OUT_DIR"

if command -v nvidia-smi > /dev/null; then
    nvidia-smi > "$OUT_DIR/nvidia_smi.txt" 2>&1 || true
else
    echo "nvidia-smi: not found on this machine" > "$OUT_DIR/nvidia_smi.txt"
fi
run_stage machine 60 "$OUT_DIR/machine.log" "$PY" -m benchmarks.gpu_check machine

# ------------------------------------------------------------------------------------------------ the stages
# The CUDA-marked tests (on CPU: collected and skipped, which checks the marker and the junit file; the smoke
# run collects tests/test_cuda.py only).
[[ $DEVICE == cpu ]] && note "no CUDA device: skipped the CUDA-marked tests (collected only)"
TESTS=tests
((SMOKE)) && TESTS=tests/test_cuda.py
run_stage tests "$TESTS_S" "$OUT_DIR/tests.log" \
    "$PY" -m pytest -m cuda -q -p no:cacheprovider --junitxml="$OUT_DIR/tests_junit.xml" "$TESTS"

# A short POMP training on Hopper-v5 (it stops itself before its stage's limit, keeping time to evaluate).
if ((SMOKE)); then
    TRAIN_ARGS=(--steps 150 --learning-starts 100 --tiny --eval-episodes 1 --max-seconds 20 --min-eval-seconds 2)
else
    TRAIN_ARGS=(--steps 3000 --learning-starts 1000 --eval-episodes 2 --max-seconds $((TRAIN_S * 2 / 3)))
fi
run_stage train "$TRAIN_S" "$OUT_DIR/train.log" "$PY" -m benchmarks.gpu_check train --device "$DEVICE" "${TRAIN_ARGS[@]}"

# POMP vs SAC per env step (eager and compile_updates=True; the smoke run leaves the compile out).
if ((SMOKE)); then
    SPEED_ARGS=(--real-transitions 200 --window 5 --repeats 1 --rollout-batch-size 500 --model-max-epochs 5 --no-compiled)
    note "smoke run: skipped the compiled POMP row of the speed benchmark (compiling takes minutes on CPU)"
else
    SPEED_ARGS=(--real-transitions 5000 --window 50 --repeats 2)
fi
run_stage speed "$SPEED_S" "$OUT_DIR/speed.log" \
    "$PY" -m benchmarks.speed --device "$DEVICE" --threads 1 "${SPEED_ARGS[@]}"

# D3P decision latency: eager, compiled and (on CUDA) compiled with CUDA graphs.
if ((SMOKE)); then
    LATENCY_ARGS=(--rounds 1 --repeats 2 --settings default --modes "eager autograd,eager func")
    note "smoke run: skipped the compiled D3P rows of the latency benchmark"
else
    LATENCY_ARGS=(--rounds 3 --repeats 6 --settings default,paper)
fi
[[ $DEVICE == cpu ]] && note "no CUDA device: skipped the CUDA-graphs D3P row (compile_mode='reduce-overhead')"
run_stage latency "$LATENCY_S" "$OUT_DIR/latency.log" \
    "$PY" -m benchmarks.d3p_compile --device "$DEVICE" --threads 1 "${LATENCY_ARGS[@]}"

# ------------------------------------------------------------------------------------------------ summary
echo
echo "=== gpu_check summary ($DEVICE, $((SECONDS - START)) s, $OUT_DIR)"
column -s, -t < "$SUMMARY" 2> /dev/null || cat "$SUMMARY"
for line in "${NOTES[@]}"; do
    echo "  - $line"
done
if [[ -f $OUT_DIR/tests_junit.xml ]]; then
    "$PY" - "$OUT_DIR/tests_junit.xml" <<'EOF' || true
import sys
import xml.etree.ElementTree as ET

suite = ET.parse(sys.argv[1]).getroot()
suite = suite if suite.tag == "testsuite" else suite.find("testsuite")
print("  tests: {tests} collected, {failures} failed, {errors} errors, {skipped} skipped".format(**suite.attrib))
EOF
fi
if grep -q ',\(failed\|timeout\),' "$SUMMARY"; then
    exit 1
fi
exit 0
