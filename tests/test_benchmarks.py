"""The benchmark scripts run, and name the device each table is for.

Benchmarks are measured by hand, never timed here; these tests only keep the scripts
from rotting: each one runs end to end on tiny budgets, on the CPU (the same code path a
GPU takes, with the device passed through and synchronised), and refuses a device it
cannot use with a one-line error before any work starts.
"""

from __future__ import annotations

import runpy
import subprocess
import sys
from pathlib import Path

import pytest
import torch

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def run_bench(script: str, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(BENCH / script), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=BENCH.parent,
    )


@pytest.mark.parametrize(
    "script",
    ["env_throughput.py", "mira_cost.py", "mambpo_cost.py", "seed_batch.py", "train_throughput.py"],
)
def test_unusable_device_is_refused_before_work(script, monkeypatch, capsys):
    # In this process (the scripts' imports are the suite's own), as `python SCRIPT ...`.
    monkeypatch.syspath_prepend(str(BENCH))
    bad = [["cpu", "tpu"]] + ([] if torch.cuda.is_available() else [["cuda"]])
    for devices in bad:
        monkeypatch.setattr(sys, "argv", [script, "--devices", *devices])
        with pytest.raises(SystemExit) as exit_:
            runpy.run_path(str(BENCH / script), run_name="__main__")
        assert exit_.value.code == 2
        last = capsys.readouterr().err.strip().splitlines()[-1]
        if devices[-1] == "tpu":
            assert "--devices: 'tpu' is not a device; allowed: cpu, cuda, cuda:N" in last
        else:
            assert "--devices: 'cuda' is not available here" in last


def test_env_throughput_times_each_named_device(monkeypatch, capsys):
    monkeypatch.syspath_prepend(str(BENCH))
    argv = ["env_throughput.py", "--seconds", "0.05", "--sizes", "1", "3"]
    monkeypatch.setattr(sys, "argv", argv)
    runpy.run_path(str(BENCH / "env_throughput.py"), run_name="__main__")
    rows = [line.split() for line in capsys.readouterr().out.splitlines() if " mira " in line]
    # Every scenario, every size, on the CPU by default (and the GPU where there is one).
    devices = ["cpu", *(["cuda"] if torch.cuda.is_available() else [])]
    got = {(r[0], r[2], r[3]) for r in rows}
    want = {
        (s, d, e)
        for s in ("predator_prey", "cooperative_navigation")
        for d in devices
        for e in ("1", "3")
    }
    assert got == want
    assert all(float(r[4].replace(",", "")) > 0 for r in rows)


@pytest.mark.slow
@pytest.mark.parametrize(
    "script, args, expect",
    [
        ("seed_batch.py", ["--steps", "2", "--rounds", "1", "--seeds", "2"], "batched S=2"),
        (
            "train_throughput.py",
            ["--no-compile", "--rounds", "1", "--updates", "2", "--episodes", "2"],
            "stacked",
        ),
        ("mira_cost.py", ["--episodes", "1", "--repeats", "1"], "(MIRA / MASAC)"),
        ("mira_cost.py", ["--seeds", "2", "--episodes", "1", "--rounds", "1"], "S=2, per seed"),
        ("mambpo_cost.py", ["--episodes", "1"], "per training episode"),
    ],
)
def test_benchmark_runs_on_the_cpu(script, args, expect):
    out = run_bench(script, *args, "--devices", "cpu", timeout=1800)
    assert out.returncode == 0, out.stderr[-2000:]
    assert expect in out.stdout and "cpu" in out.stdout
