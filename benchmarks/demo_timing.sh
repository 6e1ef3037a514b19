#!/bin/bash
# README command 1 (python -m sb3_pomp.demo) of two commits side by side: one core and one torch thread each.
# The old demo runs once on core 0; the new one repeats on core 1 (each time with an empty inductor cache, as on a
# newcomer's machine) until the old one ends, so both cores stay loaded the whole time. Only the new runs that
# ended before the old one count. Writes benchmarks/results/demo_timing.csv and demo_timing_machine.json.
#
#   git worktree add --detach /tmp/demo_old 2f06a42; git worktree add --detach /tmp/demo_new HEAD
#   bash benchmarks/demo_timing.sh /tmp/demo_old /tmp/demo_new
set -euo pipefail
OLD=$(realpath "$1"); NEW=$(realpath "$2")
REPO=$(cd "$(dirname "$0")/.." && pwd)
PY=${PYTHON:-python}
WORK=$(mktemp -d /tmp/demo_timing_XXXX)
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
cd "$WORK"  # python -m puts the working directory first on sys.path: never a checkout's, so PYTHONPATH decides
WHERE='import sb3_pomp; print("sb3_pomp from", sb3_pomp.__file__)'
( PYTHONPATH=$OLD "$PY" -c "$WHERE" > "$WORK/old.log"
  PYTHONPATH=$OLD taskset -c 0 "$PY" -m sb3_pomp.demo >> "$WORK/old.log" 2>&1; date +%s > "$WORK/old.end" ) &
i=0
while [ ! -e "$WORK/old.end" ]; do
  i=$((i + 1))
  PYTHONPATH=$NEW "$PY" -c "$WHERE" > "$WORK/new_$i.log"
  TORCHINDUCTOR_CACHE_DIR=$(mktemp -d "$WORK/inductor_XXXX") PYTHONPATH=$NEW taskset -c 1 "$PY" -m sb3_pomp.demo \
    >> "$WORK/new_$i.log" 2>&1
  date +%s > "$WORK/new_$i.end"
done
wait
cd "$REPO"  # machine_info reads the repository's git state
"$PY" - "$WORK" "$OLD" "$NEW" "$REPO" <<'PYEOF'
import csv, json, re, subprocess, sys
from pathlib import Path
work, old, new, repo = (Path(a) for a in sys.argv[1:5])
sys.path.insert(0, str(repo))
from benchmarks.common import machine_info
def commit(tree):
    return subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
def parse(log, tree):
    text = log.read_text().replace("\r", "\n")
    source = re.search(r"sb3_pomp from (\S+)", text).group(1)
    if not source.startswith(str(tree)):
        raise SystemExit(f"{log} imported sb3_pomp from {source}, not from {tree}")
    train = float(re.search(r"trained in (\d+) s", text).group(1))
    policy = float(re.search(r"policy only \(MAAC\)\s+([-\d.]+)", text).group(1))
    planner = float(re.search(r"planner \(\w+\)\s+([-\d.]+)", text).group(1))
    return train, policy, planner
old_end = int((work / "old.end").read_text())
train, policy, planner = parse(work / "old.log", old)
rows = [dict(demo="old", commit=commit(old), run=1, train_s=train, policy=policy, planner=planner, side_by_side=True)]
for log in sorted(work.glob("new_*.log"), key=lambda p: int(p.stem.split("_")[1])):
    i = int(log.stem.split("_")[1])
    train, policy, planner = parse(log, new)
    ended = int((work / f"new_{i}.end").read_text())
    rows.append(dict(demo="new", commit=commit(new), run=i, train_s=train, policy=policy, planner=planner,
                     side_by_side=ended <= old_end))
results = repo / "benchmarks" / "results"
with open(results / "demo_timing.csv", "w", newline="") as f:
    writer = csv.DictWriter(f, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
info = machine_info()
info["commit"] = f"old {rows[0]['commit']}, new {rows[1]['commit']}" if len(rows) > 1 else rows[0]["commit"]
(results / "demo_timing_machine.json").write_text(json.dumps(info, indent=2) + "\n")
for row in rows:
    print(row)
PYEOF
