"""``benchmarks/gpu_check.sh`` on the CPU: the smoke run of every stage finishes and writes the expected files."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from benchmarks.gpu_check import EPISODE_FIELDS, SUMMARY_FIELDS

ROOT = Path(__file__).resolve().parents[1]
STAGES = ["machine", "tests", "train", "speed", "latency"]


def read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        return list(reader.fieldnames or []), rows


@pytest.fixture(scope="module")
def cpu_run(tmp_path_factory) -> tuple[subprocess.CompletedProcess, Path]:
    out = tmp_path_factory.mktemp("gpu_check")
    env = dict(os.environ, PYTHON=sys.executable, OMP_NUM_THREADS="1")
    env.pop("OUT", None)
    result = subprocess.run(
        ["bash", str(ROOT / "benchmarks" / "gpu_check.sh"), "--out", str(out), "--device", "cpu", "--budget", "400"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=500,
    )  # fmt: skip
    return result, out


def test_cpu_smoke_run_finishes_every_stage(cpu_run) -> None:
    result, out = cpu_run
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "no CUDA device: skipped the CUDA runs" in result.stdout
    assert "no CUDA device: skipped the CUDA-graphs D3P row" in result.stdout
    assert "=== gpu_check summary (cpu" in result.stdout
    fields, rows = read_csv(out / "summary.csv")
    assert fields == ["stage", "status", "rc", "seconds", "note"]
    assert [(r["stage"], r["status"], r["rc"]) for r in rows] == [(s, "ok", "0") for s in STAGES]


def test_cpu_smoke_run_writes_the_expected_files(cpu_run) -> None:
    _, out = cpu_run
    machine = json.loads((out / "gpu_check_machine.json").read_text())
    assert {"cpu", "gpu", "torch", "commit"} <= set(machine)
    assert (out / "nvidia_smi.txt").read_text().strip()

    suite = ET.parse(out / "tests_junit.xml").getroot()
    suite = suite if suite.tag == "testsuite" else suite.find("testsuite")
    assert int(suite.get("tests")) >= 10 and suite.get("skipped") == suite.get("tests")  # no CUDA: all skipped
    assert int(suite.get("failures")) == int(suite.get("errors")) == 0

    fields, episodes = read_csv(out / "train_episodes.csv")
    assert fields == EPISODE_FIELDS and episodes
    fields, summary = read_csv(out / "train_summary.csv")
    assert fields == SUMMARY_FIELDS and len(summary) == 1
    assert summary[0]["device"] == "cpu" and int(summary[0]["steps_done"]) == 150
    assert int(summary[0]["n_updates"]) > 0 and int(summary[0]["eval_episodes"]) == 1

    fields, speed = read_csv(out / "speed_Hopper-v5.csv")
    assert fields[:4] == ["repeat", "sac_step_ms", "pomp_step_ms", "sac_train_ms"] and "ratio" in fields
    assert len(speed) == 1 and float(speed[0]["pomp_step_ms"]) > 0
    assert (out / "speed_Hopper-v5.png").stat().st_size > 0

    fields, latency = read_csv(out / "d3p_compile_latency.csv")
    assert fields[:4] == ["settings", "mode", "device", "ms"] and "speedup_vs_eager_autograd" in fields
    modes = [(r["settings"], r["mode"], r["device"]) for r in latency]
    assert modes[:2] == [("default", "eager autograd", "cpu"), ("default", "eager func", "cpu")]
    for name in ("tests", "train", "speed", "latency"):
        assert (out / f"{name}.log").stat().st_size > 0
