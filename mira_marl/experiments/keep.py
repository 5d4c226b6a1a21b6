"""Keep a sweep's finished runs: each run's ``episodes.csv``, ``metrics.csv``,
``summary.json`` and ``config.json`` (without its run paths), and its stored crossplay,
adaptation and random-reference evaluations where it has them, under a results directory,
without checkpoints, TensorBoard events or figures, under names made from a template.

Used by ``scripts/keep_runs.py`` (after a sweep) and by ``mira sweep --keep DIR`` (as each
trial finishes, so that a sweep on a machine whose run directories do not last loses no
finished run). Keeping is idempotent: a run already kept with the same files is left
alone, one kept with different files is refused unless forced, so nothing kept is lost.

Template fields: ``env``, ``algo``, ``seed``, ``label``, ``tag`` and any override of the
sweep by its flag name (``mira.rollout_horizon``); the default is the trial's own name.
"""

from __future__ import annotations

import json
import re
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

from mira_marl.experiments.sweep import Trial, is_finished, trial_dir
from mira_marl.training.io import atomic_write_bytes

TABLES = ("episodes.csv", "metrics.csv", "summary.json")
#: A run's own evaluations (``mira_marl.analysis.crossplay.evaluate_sweep`` stores them in
#: a run of a non-stationarity sweep): kept beside its tables where it has them, they
#: give the sweep's crossplay and adaptation again without the run's checkpoints.
RUN_CROSSPLAY = "eval_crossplay.json"
RUN_ADAPTATION = "eval_adaptation.json"
#: Random predators against a learning-prey run's trained prey (its random reference).
RUN_AGAINST_PREY = "eval_random_against_prey.json"
EVALUATIONS = (RUN_CROSSPLAY, RUN_ADAPTATION, RUN_AGAINST_PREY)
#: config.json entries that name this machine's run directories.
RUN_PATHS = ("run_dir", "resume")
FIELD = re.compile(r"\{([^{}]+)\}")


def run_name(template: str, trial: Trial) -> str:
    """The kept run's directory name: the template's fields filled from the trial."""
    fields = {
        "env": trial.env,
        "algo": trial.algo,
        "seed": trial.seed,
        "label": trial.label,
        "tag": trial.tag,
        **dict(trial.overrides),
    }

    def fill(m: re.Match) -> str:
        key = m.group(1)
        if key not in fields:
            raise ValueError(
                f"--name field {{{key}}} is not one of trial {trial.name}'s: "
                + ", ".join(sorted(fields))
            )
        return str(fields[key])

    name = FIELD.sub(fill, template)
    if not name or "/" in name or name in (".", ".."):
        raise ValueError(f"--name {template!r} gives {name!r} for {trial.name}, not a name")
    return name


def kept_names(trials: Sequence[Trial], template: str | None) -> dict[str, str]:
    """Trial name -> kept name; a template that gives two trials one name is refused."""
    names = {t.name: run_name(template, t) if template else t.name for t in trials}
    values = list(names.values())
    clash = {n for n in values if values.count(n) > 1}
    if clash:
        raise ValueError(
            f"--name {template!r} gives several trials one name ({', '.join(sorted(clash))}); "
            "add a field that tells them apart"
        )
    return names


def kept_files(run: Path) -> dict[str, bytes]:
    """What is kept of a finished run: its tables as they are, its config without paths."""
    files = {
        name: (run / name).read_bytes() for name in (*TABLES, *EVALUATIONS) if (run / name).exists()
    }
    config = json.loads((run / "config.json").read_text())
    for key in RUN_PATHS:  # absent reads as None, its default
        config.pop(key, None)
    files["config.json"] = (json.dumps(config, indent=2) + "\n").encode()
    return files


def keep(
    sweep: Path,
    trials: Sequence[Trial],
    out: Path,
    names: dict[str, str],
    force: bool = False,
) -> dict[str, list]:
    """Copy every finished trial of ``trials`` (of the sweep in ``sweep``) to
    ``out/<names[trial]>``. Returns the names kept, already there (same files) and the
    trials not finished. Every check is made before anything is written."""
    plan: dict[Path, tuple[dict[str, bytes], set[str]]] = {}
    result: dict[str, list] = {"kept": [], "same": [], "unfinished": []}
    for t in trials:
        run = trial_dir(sweep, t)
        if not is_finished(run):
            result["unfinished"].append(t.name)
            continue
        files, dst = kept_files(run), out / names[t.name]
        entries = list(dst.iterdir()) if dst.is_dir() else []
        if (dst.exists() and not dst.is_dir()) or any(not p.is_file() for p in entries):
            # A file, or a directory with folders in it (a whole run, with checkpoints?):
            # not a kept run, and never replaced.
            raise ValueError(f"{dst} exists and is not a kept run's directory; pick another --name")
        old = {p.name: p.read_bytes() for p in entries}
        if old == files:
            result["same"].append(names[t.name])
            continue
        if old and not force and not _adds_evaluations(old, files):
            raise ValueError(
                f"{dst} already holds a different run (not {t.name}'s files); "
                "pick another --name or replace it with --force"
            )
        plan[dst] = (files, set(old) - set(files))
    for dst, (files, stale) in plan.items():  # every check passed: write
        dst.mkdir(parents=True, exist_ok=True)
        for name, data in files.items():
            atomic_write_bytes(dst / name, data)
        for name in stale:  # force replaces the whole kept run
            (dst / name).unlink()
        result["kept"].append(dst.name)
    return result


def _adds_evaluations(old: dict[str, bytes], new: dict[str, bytes]) -> bool:
    """Whether ``new`` is the kept run ``old`` with its evaluations added (kept before they
    were made): the same files, and more only among ``EVALUATIONS``."""
    extra = set(new) - set(old)
    return (
        bool(extra) and extra <= set(EVALUATIONS) and all(new.get(k) == v for k, v in old.items())
    )


class Keeper:
    """``mira sweep --keep OUT``: keeps each trial as it finishes. The names are checked
    when it is made (before the sweep starts); ``keep`` may be called from the sweep's
    worker threads, one call at a time. A refused keep (a different run already under
    that name) is recorded, not raised: the sweep goes on, and says so at its end."""

    def __init__(
        self,
        sweep: Path,
        trials: Sequence[Trial],
        out: Path,
        template: str | None,
        evaluate: Callable[[Trial, Path], object] | None = None,
    ) -> None:
        """``evaluate(trial, run_dir)``: stores a finished run's own evaluations in it
        before it is kept (``crossplay.evaluate_run``: they need its checkpoints, which
        are not kept), so they are kept with its tables."""
        self.sweep, self.out, self.trials = Path(sweep), Path(out), list(trials)
        self.names = kept_names(trials, template)
        self.evaluate = evaluate
        self.kept: list[str] = []
        self.errors: dict[str, str] = {}
        self._lock = threading.Lock()

    def keep(self, trials: Sequence[Trial] | None = None) -> list[str]:
        """Keep the finished ones of ``trials`` (default: the sweep's), each on its own (one refused run does not
        hold back the others); returns the names newly kept."""
        new: list[str] = []
        with self._lock:
            for t in self.trials if trials is None else trials:
                unevaluated = self._evaluate(t)
                try:
                    result = keep(self.sweep, [t], self.out, self.names)
                except (OSError, ValueError) as exc:
                    self.errors[t.name] = str(exc)
                    continue
                self.errors.pop(t.name, None)
                if unevaluated:  # its tables are kept, its evaluations are not
                    self.errors[t.name] = unevaluated
                new += result["kept"]
            self.kept += new
        return new

    def _evaluate(self, trial: Trial) -> str:
        """Store a finished trial's evaluations in its run; why they could not be made, or
        "" (done, or nothing to do: not finished, or kept whole already)."""
        run = trial_dir(self.sweep, trial)
        done = self.names[trial.name] in self.kept and trial.name not in self.errors
        if self.evaluate is None or done or not is_finished(run):
            return ""
        try:
            self.evaluate(trial, run)
        except (OSError, ValueError) as exc:
            return f"kept without its evaluations, which could not be made: {exc}"
        return ""
