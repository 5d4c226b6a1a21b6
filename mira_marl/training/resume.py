"""What ``--resume`` must honour: the config a run's checkpoints were trained with.

Every checkpoint records the run's settings (``config_record``: the config as
config.json holds it, without the paths that only say where the run lives) and their
hash (``config_hash``). A resumed run compares the config it would continue with (its
config.json, plus any flags) against that record, and refuses every difference but the
few in ``RESUME_MAY_CHANGE``, which cannot change what the run learns; otherwise an edit
to config.json between two sessions would be trained with silently, and config.json
would then claim the whole run used the new values. docs/training.md lists the same
settings.

Also here: ``check_resume_identity`` (``--resume RUN`` with another ``--algo``, ``--seed``
or ``--seeds``) and ``load_algorithm_state``, which turns a checkpoint that does not fit
the algorithm (torch's ``size mismatch`` or missing keys) into one line naming the run
and the first parameter that differs.
"""

from __future__ import annotations

import copy
import hashlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from mira_marl.training import io
from mira_marl.training.config import ALGORITHMS, TrainConfig

#: Top-level settings that say where a run lives or how this session was started, not
#: how it trains: left out of the record (a resumed run has ``resume`` set, for one).
RUN_LOCAL_KEYS = ("run_dir", "resume", "checkpoint", "config")

#: Settings a resumed run may take with new values, and why that is safe. Each changes
#: how the run is shown or stored, or how far it goes, never what a step computes:
#: ``schedule.episodes`` only upwards (extending a run; the buffer keeps every row it
#: holds), ``system.threads`` because a sweep passes its own ``--threads`` to each
#: resumed trial (more threads may change float sums in their last bits).
RESUME_MAY_CHANGE: dict[str, str] = {
    "schedule.episodes": "only upwards: the run trains on to the new budget",
    "logging.progress": "the progress display",
    "logging.keep_checkpoints": "how many checkpoint files are kept",
    "logging.checkpoint_every": "when checkpoints are written",
    "logging.smoothing_sigma": "the smoothing of the summary's curve and CD",
    "logging.wandb": "whether the metrics rows also go to Weights & Biases",
    "logging.wandb_project": "the W&B project the rows go to",
    "logging.wandb_entity": "the W&B entity the rows go to",
    "system.threads": "torch threads: speed",
    # Taken from the resuming command line only (a run directory cannot opt itself in to
    # unpickling); off, the PettingZoo envs replay their episodes in progress instead.
    "system.pickle_env_state": "whether a PettingZoo env's pickled state is saved and unpickled",
}

_MISSING = object()


def config_record(cfg: TrainConfig) -> dict[str, Any]:
    """``cfg``'s settings as a checkpoint records them: plain JSON data (str, numbers,
    lists, dicts), the algorithm's preset applied (as config.json records it), without
    ``RUN_LOCAL_KEYS``."""
    record = copy.deepcopy(cfg)
    if record.algo in ALGORITHMS:
        field = ALGORITHMS[record.algo].config_field
        setattr(record, field, record.algo_config())
    out = record.to_dict()
    for key in RUN_LOCAL_KEYS:
        out.pop(key, None)
    # Through JSON, so that tuples and lists, and whatever a setting's type gives, compare
    # (and hash) the same way config.json writes them.
    return json.loads(json.dumps(out))


def config_hash(record: Mapping[str, Any]) -> str:
    """SHA-256 of the record's canonical JSON (sorted keys, no spaces)."""
    text = json.dumps(record, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, Mapping):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[prefix + str(key)] = value
    return out


def config_changes(
    recorded: Mapping[str, Any], current: Mapping[str, Any]
) -> dict[str, tuple[Any, Any]]:
    """Dotted setting -> (recorded value, current value), for every setting that differs.

    A setting the recorded config lacks was added to the code after the checkpoint was
    written: the run trained as its default says, so only another value is a change. A
    setting that only the record has no longer exists; there is nothing to compare."""
    old, new = _flatten(recorded), _flatten(current)
    defaults = _flatten(config_record(TrainConfig()))
    changes = {}
    for key, value in new.items():
        before = old.get(key, _MISSING)
        if before is _MISSING:
            if value != defaults.get(key, _MISSING):
                changes[key] = (_MISSING, value)
        elif before != value:
            changes[key] = (before, value)
    return changes


def _may_change(key: str, before: Any, after: Any) -> bool:
    if key not in RESUME_MAY_CHANGE:
        return False
    if key == "schedule.episodes":
        return isinstance(before, int) and isinstance(after, int) and after >= before
    return True


def _show(value: Any) -> str:
    text = "(unset)" if value is _MISSING else repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def adopt_recorded_compile(cfg: TrainConfig, recorded: Any) -> None:
    """A resume with ``system.compile="auto"`` keeps the choice the run made and recorded
    (``recorded``: the run's config record), whatever the rule would decide now: a run
    that trained eager goes on eager. ``true`` / ``false`` are left for the resume check,
    which refuses one that differs from the record."""
    if cfg.system.compile == "auto" and isinstance(recorded, Mapping):
        cfg.system.compile = recorded.get("system", {}).get("compile", "auto")


def check_resume_config(
    ck: Mapping[str, Any], cfg: TrainConfig, where: str
) -> dict[str, tuple[Any, Any]]:
    """Refuse, in one line, to resume with a config that differs from the one checkpoint
    ``ck`` records beyond ``RESUME_MAY_CHANGE``; returns the permitted changes (dotted
    setting -> (old, new)), which the run's config.json then records. A checkpoint
    without its config (an earlier format) is refused."""
    recorded = ck.get("config")
    if not isinstance(recorded, Mapping):
        raise ValueError(
            f"{where}: the checkpoint records no config: it was written in an earlier "
            "format, which this version does not resume"
        )
    current = config_record(cfg)
    if ck.get("config_hash") == config_hash(current):
        return {}
    changes = config_changes(recorded, current)
    refused = {k: v for k, v in changes.items() if not _may_change(k, *v)}
    if refused:
        listed = ", ".join(f"{k} {_show(a)} -> {_show(b)}" for k, (a, b) in refused.items())
        may = [k + (" (upwards)" if k == "schedule.episodes" else "") for k in RESUME_MAY_CHANGE]
        raise ValueError(
            f"{where}: the config differs from the one the run was trained with: {listed}; "
            f"a resumed run keeps its settings, except {', '.join(may)}: undo the change, "
            "or train it as a new run in another --run_dir"
        )
    return changes


def record_changes(
    path: Path, changes: Mapping[str, tuple[Any, Any]], under: str | None = None
) -> None:
    """Write the permitted changes of a resume into the run's config.json (or, with
    ``under="config"``, a seed batch's seed_batch.json), so that it records the values
    the run continues with and the next resume compares like with like. Everything else
    in the file (its provenance included) stays as it was."""
    if not changes:
        return
    data = json.loads(Path(path).read_text())
    root = data[under] if under else data
    for key, (_, value) in changes.items():
        *groups, leaf = key.split(".")
        node = root
        for g in groups:
            node = node.setdefault(g, {})
        node[leaf] = value
    io.write_json(Path(path), data)


def check_not_finished(cfg: TrainConfig, run_dirs: Sequence[Path]) -> None:
    """``mira train --resume`` of a run that has trained its whole budget (summary.json
    written, its checkpoint at ``schedule.episodes``): one line saying so, since there is
    nothing to continue; a larger ``--schedule.episodes`` extends it, and an earlier
    ``--checkpoint`` trains on from there. ``run_dirs``: the run, or a seed batch's seeds
    (finished when all are). Read from the checkpoints' names, before anything loads."""
    budget = cfg.schedule.rounded_episodes()
    done = []
    for run in map(Path, run_dirs):
        paths = io.checkpoint_paths(run)
        if cfg.checkpoint is not None:
            paths = [p for p in paths if cfg.checkpoint in (p.name, str(p))]
        if not paths or not (run / "summary.json").exists():
            return
        episode = io.checkpoint_episode(paths[-1])
        if episode < budget:
            return
        done.append(episode)
    if done:
        raise ValueError(
            f"run {str(cfg.run_dir)!r} is finished: {max(done)} episodes trained of "
            f"schedule.episodes={budget}; to train on, resume it with a larger "
            "--schedule.episodes"
        )


def check_resume_identity(base: TrainConfig, cfg: TrainConfig, resume: Path | str) -> None:
    """``--resume RUN`` continues RUN: an ``--algo``, ``--seed`` or ``--seeds`` other than
    the run's would load its checkpoint into another algorithm or seed, so it is refused
    in one line before anything is read beyond the run's config."""
    for key in ("algo", "seed", "seeds"):
        old, new = getattr(base, key), getattr(cfg, key)
        if old != new:
            given = " ".join(map(str, new)) if isinstance(new, list) else str(new)
            raise ValueError(
                f"--resume {str(resume)!r}: --{key} {given} differs from the run's {key} "
                f"{_show(old)}; a resumed run keeps its algorithm and seeds (train --{key} "
                f"{given} as a new run in another --run_dir)"
            )


# ------------------------------------------------------------------ state mismatch
def _module_shapes(state: Any, prefix: str = "") -> dict[str, tuple[int, ...]]:
    """Parameter and buffer name -> shape over a ``train_state``'s ``module`` parts (a
    team run's per member, prefixed with the team)."""
    out: dict[str, tuple[int, ...]] = {}
    if not isinstance(state, Mapping):
        return out
    module = state.get("module")
    if isinstance(module, Mapping):
        for name, value in module.items():
            if isinstance(value, torch.Tensor):
                out[prefix + str(name)] = tuple(value.shape)
    members = state.get("members")
    if isinstance(members, list):
        names = state.get("teams") or list(range(len(members)))
        for team, member in zip(names, members, strict=False):
            out.update(_module_shapes(member, f"{prefix}{team}:"))
    return out


def first_mismatch(current: Any, saved: Any) -> str | None:
    """The first parameter in which ``saved`` (a checkpoint's ``train_state``) does not
    fit ``current`` (the algorithm's own), in the algorithm's order, or None."""
    mine, theirs = _module_shapes(current), _module_shapes(saved)
    for name, shape in mine.items():
        if name not in theirs:
            return f"parameter {name!r} is missing from the checkpoint"
        if theirs[name] != shape:
            return (
                f"parameter {name!r} has shape {list(theirs[name])} in the checkpoint, "
                f"{list(shape)} in this run"
            )
    for name in theirs:
        if name not in mine:
            return f"the checkpoint's parameter {name!r} is not in this run's algorithm"
    return None


def load_algorithm_state(algo: Any, state: Any, where: str) -> None:
    """``algo.load_train_state(state)``; a checkpoint that does not fit (torch's ``size
    mismatch``, missing or unexpected keys, another optimiser layout) is one
    ``ValueError`` line naming ``where`` and the first parameter that differs."""
    try:
        algo.load_train_state(state)
    except (RuntimeError, KeyError, ValueError, IndexError, TypeError) as exc:
        what = first_mismatch(algo.train_state(), state)
        if what is None:
            lines = str(exc).strip().splitlines() or [type(exc).__name__]
            what = " ".join(line.strip() for line in lines[:2])
        raise ValueError(
            f"{where} does not fit {getattr(algo, 'name', type(algo).__name__)} as this "
            f"run builds it: {what}"
        ) from None
