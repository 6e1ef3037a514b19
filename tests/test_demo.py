"""The main job (README command 1): its compile choice and a short real run of ``python -m sb3_pomp.demo``."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from sb3_pomp.demo import resolve_compile


def _fake_compiler(folder: Path, name: str) -> Path:
    path = folder / name
    path.write_text("#!/bin/sh\nexit 0\n")
    path.chmod(0o755)
    return path


def test_compile_auto_follows_the_compiler_on_the_path(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    compile_updates, message = resolve_compile("auto", {"PATH": str(empty)})
    assert compile_updates is False
    assert "no C++ compiler found" in message and "apt install g++" in message

    with_gxx = tmp_path / "bin"
    with_gxx.mkdir()
    gxx = _fake_compiler(with_gxx, "clang++")
    compile_updates, message = resolve_compile("auto", {"PATH": str(with_gxx)})
    assert compile_updates is True
    assert str(gxx) in message


def test_compile_auto_prefers_cxx(tmp_path):
    _fake_compiler(tmp_path, "g++")
    mine = _fake_compiler(tmp_path, "my-cxx")
    compile_updates, message = resolve_compile("auto", {"PATH": str(tmp_path), "CXX": "my-cxx"})
    assert compile_updates is True and str(mine) in message


def test_compile_on_and_off_ignore_the_path(tmp_path):
    assert resolve_compile("on", {"PATH": str(tmp_path)})[0] is True
    _fake_compiler(tmp_path, "g++")
    assert resolve_compile("off", {"PATH": str(tmp_path)})[0] is False
    with pytest.raises(ValueError, match="auto, on or off"):
        resolve_compile("yes")


def test_demo_runs_end_to_end(tmp_path):
    """A few hundred real InvertedPendulum steps: training, a refit, the printed evaluation and the saved file."""
    save = tmp_path / "demo_agent.zip"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    args = ["--steps", "300", "--learning-starts", "250", "--updates", "1", "--eval-episodes", "1"]
    args += ["--eval-max-steps", "5", "--compile", "off", "--save", str(save)]
    proc = subprocess.run(
        [sys.executable, "-m", "sb3_pomp.demo", *args],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = proc.stdout
    assert "updates run eagerly (--compile off)" in out
    assert "dynamics model refit 1 times" in out
    assert "policy only (MAAC)" in out and "planner (d3p)" in out
    assert save.exists()
