#!/usr/bin/env python
"""Golden files: what every algorithm does in a short run, pinned bit for bit.

For every name ``mira train --algo`` accepts, a short predator-prey run (past the random
warm-up, so that the updates shape what is pinned) is trained with the ordinary loop
(``--seed 0``) and, where the config can be seed-batched, with the seed-batched loop
(``--seeds 0``). Its record: every episode's return, the ``losses/*`` columns of
metrics.csv, and the name, shape, dtype and sha256 of every final weight tensor.
tests/test_golden.py trains the same runs and compares them exactly.

Float kernels differ between CPU models, so a file holds one machine's numbers:
``tests/golden/<fingerprint>.json``, the fingerprint made of the CPU model, torch's CPU
capability and the torch version.

    python scripts/make_golden.py                # from the working tree as it is
    python scripts/make_golden.py --commit REV   # from REV (a temporary git worktree)

Generation trains every run twice, the second time in the reverse order in the same
process, and writes nothing where the two differ: a record that does not replay would
only ever fail.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
GOLDEN_DIR = ROOT / "tests" / "golden"
#: Bumped when the record's layout changes (not when the numbers do).
FORMAT = 1
EPISODES = 64

#: Every run's schedule: 64 episodes of 8 envs x 25 steps = 1,600 env steps, the first
#: 200 random, then one gradient update per vector step: 176 updates (the default, two,
#: made the test about 1.4 times as long for the same code paths). The final evaluation
#: is kept (one batch of 8 envs) because a run always makes it; one checkpoint, at the end.
COMMON = [
    "--env", "predator_prey",
    "--schedule.episodes", str(EPISODES),
    "--schedule.num_envs", "8",
    "--schedule.warmup_steps", "200",
    "--schedule.updates_per_step", "1.0",
    "--logging.log_every", "8",
    "--logging.eval_every", "0",
    "--logging.eval_episodes", "8",
    "--logging.checkpoint_every", str(EPISODES),
    "--logging.progress", "off",
    "--system.threads", "1",
]  # fmt: skip

#: Test-sized networks per setting group; a run gets only the groups its algorithm reads
#: (others would only print a warning that they change nothing).
GROUP_ARGS = {
    "masac": ["--masac.hidden", "32", "32", "--masac.batch_size", "32"],
    "mira": [
        "--mira.encoder_hidden", "16",
        "--mira.model_hidden", "32", "32",
        "--mira.rollout_horizon", "3",
        # One probe of the latent in the run: its code path (and whatever randomness it
        # draws) is pinned too, at a fraction of the default's cost.
        "--mira.probe_every", "200",
        "--mira.probe_samples", "256",
    ],
    "maddpg": ["--maddpg.hidden", "32", "32", "--maddpg.batch_size", "32"],
    "vdn": ["--vdn.hidden", "32", "32", "--vdn.batch_size", "32"],
    # COMA's default actor warm-up (1,000 episodes) would outlast the run.
    "coma": [
        "--coma.hidden", "32", "32",
        "--coma.batch_size", "32",
        "--coma.actor_warmup_steps", "0",
        "--coma.epsilon_steps", "500",
    ],
    "maac": ["--maac.hidden", "32", "--maac.batch_size", "32"],
    "mambpo": [
        "--mambpo.ensemble_size", "3",
        "--mambpo.model_hidden", "32", "32",
        "--mambpo.reward_hidden", "16",
        "--mambpo.model_train_every", "8",
        "--mambpo.model_train_steps", "4",
        "--mambpo.model_batch", "64",
        "--mambpo.rollout_batch", "64",
        "--mambpo.rollout_length", "2",
    ],
    "rnn": ["--rnn.hidden", "16"],
}  # fmt: skip

#: What an algorithm needs of the env beyond the defaults.
ALGO_ARGS = {"masac-oracle": ["--env_option", "prey_policy=mixture"]}

#: The loops, and the flags that pick them.
LOOPS = {"ordinary": ["--seed", "0"], "seed_batched": ["--seeds", "0"]}


# ------------------------------------------------------------------------ the machine
def fingerprint_parts() -> dict[str, str]:
    """What decides the float results on this machine besides the code."""
    # The model name alone can be generic on a VM ("AMD EPYC" for several generations):
    # the family and model numbers tell those apart.
    info: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() in ("model name", "cpu family", "model"):
                info.setdefault(key.strip(), value.strip())
            if not line.strip() and info:  # the first processor's block is enough
                break
    except OSError:
        pass
    cpu = info.get("model name", "")
    if cpu and "cpu family" in info:
        cpu += f" family {info['cpu family']} model {info.get('model', '?')}"
    return {
        "cpu": cpu or platform.processor() or platform.machine() or "unknown-cpu",
        "capability": str(torch.backends.cpu.get_cpu_capability()),
        "torch": torch.__version__,
    }


def fingerprint(parts: dict[str, str] | None = None) -> str:
    """The parts as a file name: ``amd-epyc_avx512_torch-2.13.0-cpu``."""
    parts = parts or fingerprint_parts()
    words = [parts["cpu"], parts["capability"], f"torch {parts['torch']}"]
    return "_".join(re.sub(r"[^a-z0-9.]+", "-", w.lower()).strip("-.") or "x" for w in words)


def golden_path(fp: str | None = None) -> Path:
    return GOLDEN_DIR / f"{fp or fingerprint()}.json"


# ------------------------------------------------------------------------ the runs
def algorithms() -> list[str]:
    """Every name ``--algo`` accepts (the presets are entries of the same table)."""
    from mira_marl.training.config import ALGORITHMS

    return list(ALGORITHMS)


def settings(algo: str) -> list[str]:
    """``algo``'s arguments to ``mira train``, without the seed and run directory."""
    from mira_marl.training.config import algo_groups

    groups = algo_groups(algo)
    unknown = sorted(groups - set(GROUP_ARGS))
    if unknown:  # a new group would train at its default (large) sizes: say so
        raise SystemExit(f"make_golden: no test sizes for setting group(s) {unknown} ({algo})")
    extra = [arg for group in sorted(groups) for arg in GROUP_ARGS[group]]
    return ["--algo", algo, *COMMON, *extra, *ALGO_ARGS.get(algo, [])]


def batch_refusal(args: Sequence[str]) -> str | None:
    """Why the run of ``args`` cannot be seed-batched, or None where it can."""
    from mira_marl.core.errors import UserError
    from mira_marl.training.config import seed_batch_refusal
    from mira_marl.training.train_args import parse_train_args

    parse_train_args([*args, *LOOPS["ordinary"]], quiet=True).validate()  # must train at all
    cfg = parse_train_args([*args, *LOOPS["seed_batched"]], quiet=True)
    reason = seed_batch_refusal(cfg)
    if reason is not None:
        return reason
    try:  # the algorithm's capability, checked where the command line is
        cfg.validate()
    except UserError as exc:
        return str(exc)
    return None


def tensor_sha256(t: torch.Tensor) -> str:
    """The sha256 of the tensor's elements as contiguous bytes (every dtype, bf16 too)."""
    flat = t.detach().cpu().contiguous().reshape(-1)
    return hashlib.sha256(flat.view(torch.uint8).numpy().tobytes()).hexdigest()


def _csv_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def record_run(run: Path) -> dict[str, Any]:
    """What a finished run directory pins."""
    from mira_marl.training.io import load_checkpoint

    _, state = load_checkpoint(run, None)
    # The checkpoint keeps the returns at full precision (episodes.csv has 6 digits).
    log = state.get("episode_log")
    if log is not None:
        returns = [float(r) for _, _, r in log]
        source = "checkpoint"
    else:
        returns = [float(row["return"]) for row in _csv_rows(run / "episodes.csv")]
        source = "episodes.csv"
    metrics = _csv_rows(run / "metrics.csv")
    columns = [c for c in (metrics[0] if metrics else {}) if c.startswith("losses/")]
    summary = json.loads((run / "summary.json").read_text(encoding="utf-8"))
    module = state["algo"]["module"]
    tensors = [
        [name, list(t.shape), str(t.dtype).removeprefix("torch."), tensor_sha256(t)]
        for name, t in module.items()
    ]
    return {
        "returns": [r.hex() for r in returns[:EPISODES]],
        "returns_source": source,
        "updates": summary.get("updates"),
        "final_eval_return": summary.get("final_eval_return"),
        "metrics_episodes": [row["episodes"] for row in metrics],
        # As written (6 significant digits): a cheap second signal, compared as text.
        "losses": {c: [row[c] for row in metrics] for c in columns},
        "tensors": tensors,
    }


def train_once(args: Sequence[str], loop: str, workdir: Path) -> dict[str, Any]:
    """Train ``args`` with ``loop`` in this process under ``workdir``; its record."""
    from mira_marl.cli import main

    run = workdir / loop
    main(["train", *args, *LOOPS[loop], "--run-dir", str(run)])
    # The seed-batched loop writes each seed's ordinary run directory under s<seed>/.
    return record_run(run / "s0" if loop == "seed_batched" else run)


def plan(algos: Sequence[str] | None = None) -> dict[str, dict[str, Any]]:
    """Per algorithm: its arguments, and the loops it trains with (why not batched)."""
    out = {}
    for algo in algos or algorithms():
        args = settings(algo)
        refusal = batch_refusal(args)
        # An ordinary run is the seed-batched loop's one-seed case (training.loop): where
        # the settings can be seed-batched, one record serves both flags (the test checks
        # --seed 0 and --seeds 0 against it); otherwise the ordinary loop has its own.
        loops = ["ordinary"] if refusal else ["seed_batched"]
        out[algo] = {"args": args, "seed_batch_refusal": refusal, "loops": loops}
    return out


def generate(
    algos: Sequence[str] | None = None, *, reverse: bool = False, log: bool = True
) -> dict[str, dict[str, Any]]:
    """Every algorithm's entry: ``{algo: {args, seed_batch_refusal, loops: {loop: record}}}``."""
    torch.set_num_threads(1)  # as the runs themselves (--system.threads 1), and cheap
    planned = plan(algos)
    jobs = [(a, loop) for a, p in planned.items() for loop in p["loops"]]
    records: dict[tuple[str, str], dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="mira-golden-runs-") as tmp:
        for i, (algo, loop) in enumerate(reversed(jobs) if reverse else jobs):
            if log:
                print(f"[{i + 1}/{len(jobs)}] {algo} {loop}", file=sys.stderr, flush=True)
            work = Path(tmp) / f"{i:02d}-{algo}"
            records[algo, loop] = train_once(planned[algo]["args"], loop, work)
            shutil.rmtree(work, ignore_errors=True)
    return {
        algo: {
            "args": p["args"],
            "seed_batch_refusal": p["seed_batch_refusal"],
            "loops": {loop: records[algo, loop] for loop in p["loops"]},
        }
        for algo, p in planned.items()
    }


# ------------------------------------------------------------------------ comparing
def first_differences(algo: str, loop: str, want: dict[str, Any], got: dict[str, Any]) -> list[str]:
    """One line per kind of difference between two records (empty: identical)."""
    where = f"{algo} ({loop} loop)"
    lines = []
    w_ret, g_ret = want["returns"], got["returns"]
    if want["returns_source"] != got["returns_source"]:
        # One side has only episodes.csv's 6 digits: compare at those.
        w_ret = [f"{float.fromhex(r):.6g}" for r in w_ret]
        g_ret = [f"{float.fromhex(r):.6g}" for r in g_ret]
    for i, (w, g) in enumerate(zip(w_ret, g_ret, strict=False)):
        if w != g:
            same = f"episodes 1-{i} equal" if i else "the first episode"
            lines.append(
                f"{where}: episode {i + 1}'s return is {_num(g)}, golden {_num(w)} ({same})"
            )
            break
    else:
        if len(w_ret) != len(g_ret):
            lines.append(f"{where}: {len(g_ret)} episodes' returns, golden {len(w_ret)}")
    if want["updates"] != got["updates"]:
        lines.append(f"{where}: {got['updates']} gradient updates, golden {want['updates']}")
    if want["final_eval_return"] != got["final_eval_return"]:
        lines.append(
            f"{where}: final evaluation return {got['final_eval_return']!r}, "
            f"golden {want['final_eval_return']!r}"
        )
    for col in sorted(set(want["losses"]) | set(got["losses"])):
        w_col, g_col = want["losses"].get(col), got["losses"].get(col)
        if w_col is None or g_col is None:
            lines.append(f"{where}: metrics.csv {'lacks' if g_col is None else 'adds'} {col}")
            continue
        for i, (w, g) in enumerate(zip(w_col, g_col, strict=False)):
            if w != g:
                at = want["metrics_episodes"][i] if i < len(want["metrics_episodes"]) else "?"
                lines.append(
                    f"{where}: {col} at episode {at} (metrics row {i + 1}) is {g!r}, golden {w!r}"
                )
                break
        else:
            if len(w_col) != len(g_col):
                lines.append(f"{where}: {col} has {len(g_col)} rows, golden {len(w_col)}")
    lines.extend(_tensor_differences(where, want["tensors"], got["tensors"]))
    return lines


def _num(hex_or_text: str) -> str:
    try:
        return repr(float.fromhex(hex_or_text))
    except ValueError:
        return hex_or_text


def _tensor_differences(where: str, want: list[list[Any]], got: list[list[Any]]) -> list[str]:
    w = {t[0]: t[1:] for t in want}
    g = {t[0]: t[1:] for t in got}
    lines = []
    missing = [n for n in w if n not in g]
    if missing:
        # A renamed tensor (a module moved or split) keeps its bytes: say where they went.
        by_sha = {spec[2]: name for name, spec in g.items() if name not in w}
        moved = [f"{n} -> {by_sha[w[n][2]]}" for n in missing if w[n][2] in by_sha]
        lines.append(
            f"{where}: {len(missing)} golden weight tensor(s) missing, first {missing[0]!r}"
            + (f"; same bytes under a new name: {', '.join(moved[:5])}" if moved else "")
        )
    extra = [n for n in g if n not in w]
    if extra:
        lines.append(f"{where}: {len(extra)} weight tensor(s) not in golden, first {extra[0]!r}")
    differ = [n for n in w if n in g and w[n] != g[n]]
    if differ:
        n = differ[0]
        (ws, wd, wh), (gs, gd, gh) = w[n], g[n]
        what = (
            f"shape {gs}, golden {ws}"
            if ws != gs
            else f"dtype {gd}, golden {wd}"
            if wd != gd
            else f"sha256 {gh[:12]}..., golden {wh[:12]}..."
        )
        lines.append(
            f"{where}: {len(differ)} of {len(w)} final weight tensors differ, first {n!r}: {what}"
        )
    return lines


# ------------------------------------------------------------------------ the file
def git(*args: str, cwd: Path) -> str:
    return subprocess.run(
        ["git", *args], cwd=cwd, check=True, capture_output=True, text=True
    ).stdout.strip()


def source_commit(package_root: Path) -> dict[str, Any]:
    """The commit the package was imported from, and whether its files differ from it."""
    try:
        commit = git("rev-parse", "HEAD", cwd=package_root)
        dirty = bool(git("status", "--porcelain", "--", "mira_marl", cwd=package_root))
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit, "dirty": dirty}


def build_file(twice: bool) -> dict[str, Any]:
    import mira_marl

    package_root = Path(mira_marl.__file__).resolve().parents[1]
    parts = fingerprint_parts()
    entries = generate()
    if twice:
        again = generate(reverse=True)
        diffs = [
            line
            for algo, entry in entries.items()
            for loop, rec in entry["loops"].items()
            for line in first_differences(algo, loop, rec, again[algo]["loops"][loop])
        ]
        if diffs:
            raise SystemExit(
                "make_golden: two runs of the same settings differ in this process, so no "
                "golden file can pin them:\n  " + "\n  ".join(diffs)
            )
    return {
        "format": FORMAT,
        "fingerprint": fingerprint(parts),
        "machine": parts,
        **source_commit(package_root),
        "episodes": EPISODES,
        "algorithms": entries,
    }


def dump(obj: Any, indent: int = 0) -> str:
    """JSON with each list of scalars on one line (a tensor's entry, a column): a diff of
    a deliberate change stays readable, at a fraction of ``indent=1``'s lines."""
    pad = " " * indent
    if isinstance(obj, dict) and obj:
        items = [f"{pad} {json.dumps(k)}: {dump(v, indent + 1)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    if isinstance(obj, list) and not _flat(obj):
        items = [f"{pad} {dump(v, indent + 1)}" for v in obj]
        return "[\n" + ",\n".join(items) + f"\n{pad}]"
    return json.dumps(obj)


def _flat(items: list[Any]) -> bool:
    """Scalars, or lists of scalars (a tensor's shape in its entry): one line."""
    return all(
        not isinstance(v, dict)
        and (not isinstance(v, list) or not any(isinstance(x, dict | list) for x in v))
        for v in items
    )


def write(data: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(dump(data) + "\n", encoding="utf-8")
    tmp.replace(path)


def load(path: Path | None = None) -> dict[str, Any] | None:
    """This machine's golden file (or ``path``), None where there is none."""
    path = path or golden_path()
    return json.loads(path.read_text(encoding="utf-8")) if path.exists() else None


def from_commit(rev: str, out: Path, twice: bool) -> None:
    """Generate in a temporary worktree of ``rev`` (this script, that commit's package)."""
    commit = git("rev-parse", "--verify", f"{rev}^{{commit}}", cwd=ROOT)
    tmp = Path(tempfile.mkdtemp(prefix="mira-golden-"))
    tree = tmp / "tree"
    try:
        git("worktree", "add", "--detach", "--quiet", str(tree), commit, cwd=ROOT)
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(tree), *filter(None, [env.get("PYTHONPATH")])])
        cmd = [sys.executable, str(Path(__file__).resolve()), "--output", str(tmp / "out.json")]
        cmd += ["--expect-package", str(tree / "mira_marl")]
        if not twice:
            cmd.append("--once")
        subprocess.run(cmd, cwd=tree, env=env, check=True)
        data = json.loads((tmp / "out.json").read_text(encoding="utf-8"))
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT, check=False)
        shutil.rmtree(tmp, ignore_errors=True)
        subprocess.run(["git", "worktree", "prune"], cwd=ROOT, check=False)
    if data.get("commit") != commit:
        raise SystemExit(
            f"make_golden: the worktree's run reports {data.get('commit')}, not {commit}"
        )
    write(data, out)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument(
        "--commit",
        metavar="REV",
        help="generate from this commit (a temporary detached git worktree) instead of the "
        "working tree; the file is written into this checkout",
    )
    parser.add_argument(
        "--output", type=Path, help="write here instead of tests/golden/<fingerprint>.json"
    )
    parser.add_argument(
        "--once", action="store_true", help="train each run once (skip the determinism check)"
    )
    # Internal, for --commit: the package must come from the worktree, not this checkout.
    parser.add_argument("--expect-package", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    out = args.output or golden_path()
    if args.commit:
        from_commit(args.commit, out, twice=not args.once)
    else:
        if args.expect_package is not None:
            import mira_marl

            where = Path(mira_marl.__file__).resolve().parent
            if where != args.expect_package.resolve():
                raise SystemExit(f"make_golden: mira_marl imported from {where}, not the worktree")
        write(build_file(twice=not args.once), out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
