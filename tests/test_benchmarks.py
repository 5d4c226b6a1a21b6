"""The benchmark scripts run, and name the device each table is for.

Benchmarks are measured by hand, never timed here; these tests only keep the scripts
from rotting: each one runs end to end on tiny budgets, on the CPU (the same code path a
GPU takes, with the device passed through and synchronised), and refuses a device it
cannot use with a one-line error before any work starts.
"""

from __future__ import annotations

import os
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


def test_checkpoint_memory_measures_both_saves(capsys):
    bench = runpy.run_path(str(BENCH / "checkpoint_memory.py"))
    assert bench["main"](["--transitions", "2000", "--rounds", "1"]) == 0
    out = capsys.readouterr().out
    assert "predator_prey replay of 2,000 transitions" in out
    assert "in memory" in out and "streaming" in out and "in memory / streaming" in out


def test_progress_rate_skips_the_start_and_extrapolates(tmp_path, capsys):
    rate = runpy.run_path(str(BENCH / "progress_rate.py"))
    log = "\n".join(
        [
            "episodes 0/50000 ( 0.0%)  return -- 43 env-steps/s  elapsed 00:00  eta --:--",
            "episodes 8/50000 ( 0.0%)  return -- 43 env-steps/s  elapsed 00:10  eta --:--",
            "episodes 100/50000 ( 0.2%)  return 1.0 43 env-steps/s  elapsed 00:20  eta 1:00:00",
            "episodes 300/50000 ( 0.6%)  return 1.0 43 env-steps/s  elapsed 00:40  eta 1:00:00",
            "episodes 500/50000 ( 1.0%)  return 1.0 43 env-steps/s  elapsed 1:00:00  eta 1:00:00",
        ]
    )
    points = rate["progress_points"](log)
    assert points == [(0, 0), (10, 8), (20, 100), (40, 300), (3600, 500)]
    # From the line a third of the way in (episode 8 at 10 s) to the last.
    per_s, e0, e1, span = rate["steady_rate"](points)
    assert (e0, e1, span) == (8, 500, 3590) and per_s == pytest.approx(492 / 3590)
    with pytest.raises(ValueError, match="too few progress lines"):
        rate["steady_rate"](points[:2])
    (tmp_path / "run.txt").write_text(log)
    assert rate["main"]([str(tmp_path / "run.txt"), "1000", "--label", "per seed"]) == 0
    out = capsys.readouterr().out
    assert "episodes/s per seed over episodes 8-500" in out
    assert f"would take {1000 / per_s / 60:.1f} min" in out


def test_progress_overhead_times_each_mode_against_a_step(monkeypatch, capsys):
    monkeypatch.syspath_prepend(str(BENCH))
    bench = runpy.run_path(str(BENCH / "progress_overhead.py"))
    bench["main"](["--calls", "2000", "--train-steps", "2"])
    out = capsys.readouterr().out
    for row in ("Progress bar", "Progress lines", "Progress off", "Progress redraw", "tqdm"):
        assert row in out, row
    assert "training vector step (masac, 8 envs, 1 thread(s)):" in out


@pytest.mark.slow
def test_gpu_check_script_runs_every_part_on_the_cpu(tmp_path):
    """The device check's flow (install, parts with their caps, the rate lines) on the CPU;
    each part may stop at its cap, which the log says."""
    env = {**os.environ, "PYTHON": sys.executable, "DEVICE": "cpu",
           "SMOKE_S": "40", "BENCH_S": "25", "RUN_S": "90"}  # fmt: skip
    out = subprocess.run(
        ["bash", str(BENCH / "gpu_check.sh"), str(tmp_path / "out")],
        capture_output=True, text=True, timeout=900, env=env, cwd=BENCH.parent,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    log = (tmp_path / "out" / "gpu_check.log").read_text()
    for part in ("environment", "smoke", "env_throughput", "train_throughput", "seed_batch",
                 "mira_cost", "masac_50k", "mira_5seeds_50k"):  # fmt: skip
        assert f"== {part}: exit " in log, part
        assert (tmp_path / "out" / f"{part}.txt").exists()
    assert "cuda available: False" in log and "gpu_check done" in log
    assert "50,000 episodes would take" in log  # MASAC's rate line


def peers_missing_here() -> list[str]:
    """The peer libraries peers.py would skip in this interpreter."""
    import importlib.util

    needs = {"jaxmarl": ("jax", "jaxmarl"), "vmas": ("vmas",), "benchmarl": ("benchmarl",)}
    return [
        p for p, mods in needs.items() if any(importlib.util.find_spec(m) is None for m in mods)
    ]


def test_peers_times_ours_and_names_each_missing_peer():
    # Ours only (eager), plus whichever peers are absent here: each gets its line.
    absent = peers_missing_here()
    args = ["--only", "env", "--impls", "mira", *absent, "--sizes", "1", "3"]
    out = run_bench("peers.py", *args, "--seconds", "0.02", "--repeats", "1", timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    assert "torch" in lines[0] and "1 thread" in lines[0]
    for peer in absent:
        assert sum(line.startswith(f"{peer} not installed") for line in lines) == 1, peer
    assert any(line.startswith("versions: mira-marl ") for line in lines)
    header = next(line.split() for line in lines if line.startswith("scenario"))
    assert header == ["scenario", "E", "mira", "best", "peer", "eager/best"]
    rows = [
        line.split()
        for line in lines
        if line.split()[:1] in (["predator_prey"], ["cooperative_navigation"])
    ]
    assert {(r[0], r[1]) for r in rows} == {
        (s, e) for s in ("predator_prey", "cooperative_navigation") for e in ("1", "3")
    }
    # No peer ran, so no best peer and no ratio; ours is a positive rate.
    assert all(float(r[2].replace(",", "")) > 0 and r[3:] == ["-", "-"] for r in rows)


@pytest.mark.slow
def test_peers_trains_ours_and_reports_its_return():
    out = run_bench(
        "peers.py", "--only", "train", "--impls", "mira", "--episodes", "16", "--last", "8"
    )
    assert out.returncode == 0, out.stderr[-2000:]
    row = next(line.split() for line in out.stdout.splitlines() if line.startswith("mira "))
    assert row[1] == "16" and float(row[5]) > 0  # episodes, episodes/s
    assert "return (last 8)" in out.stdout


@pytest.mark.slow
def test_compile_speedup_ends_with_the_ratio():
    # Compiling the update takes most of it (tens of seconds without torch's cache).
    out = run_bench("compile_speedup.py", "--quick", "--steps", "2", "--repeats", "1", timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.strip().splitlines()
    assert "masac on predator_prey, cpu" in lines[0] and "matmul floor" in out.stdout
    name, ratio = lines[-1].split(" ")
    assert name == "compiled/eager" and float(ratio) > 0
