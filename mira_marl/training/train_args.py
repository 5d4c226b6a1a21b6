"""``mira train``'s arguments -> a ``TrainConfig``: below the command line, so that the
CLI, sweeps (which validate every trial exactly as ``mira train`` would) and the Python
API share one parser.

Every flag is a setting's dotted name (``--schedule.episodes``, ``--mira.rollout_horizon``,
``--masac.lr_actor``; hyphens work for underscores).
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import itertools
import sys
import textwrap
import types
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import tyro

from mira_marl.algos.registry import GROUPS
from mira_marl.core.config_options import (
    bool_flag_value_error,
    expand_choice_switches,
    expand_list_values,
)
from mira_marl.core.errors import UserError
from mira_marl.envs import SCENARIOS
from mira_marl.training.config import (
    ALGORITHMS,
    TrainConfig,
    _algo_class,
    changed_settings,
    group_readers,
    load_config_file,
    setting_group,
    setting_types,
    unread_message,
    unread_settings,
)
from mira_marl.training.evaluation import load_run_config
from mira_marl.training.resume import check_resume_identity
from mira_marl.training.seed_batch import is_seed_batch_dir, load_seed_batch_config

TRAIN_HELP = """Train one algorithm on one scenario.

Every option is a setting's dotted name, the same in a config file ([schedule]
episodes = 2000) and in a sweep (schedule.episodes = 2000); hyphens work for underscores.

Examples:
  mira train --algo masac --env predator_prey --seed 0
  mira train --env cooperative_navigation --schedule.episodes 20000 --masac.lr_actor 3e-4
  mira train --algo mira --mira.rollout_horizon 10
  mira train --config exp.toml --seed 3        # the file first, flags override it
  mira train --resume runs/RUN                 # continue an interrupted run
  mira train --resume runs/RUN --trust-env mymod:make_env  # a run on your own env
  mira train --seeds 0 1 2 3 4 --run-dir runs/B # 5 seeds in one process: runs/B/s0 ...
"""


def parse_train_args(argv: Sequence[str], *, quiet: bool = False):
    """``mira train`` arguments -> the ``TrainConfig`` they describe (not yet validated).

    ``--resume DIR`` starts from the run's saved config, ``--config FILE`` from the file;
    other flags override either. A saved config's ``MODULE:FACTORY`` env is refused
    unless a ``--trust-env`` names it; ``--env`` and a ``--config`` file are the user's own
    choice. ``--resume`` with another ``--algo``, ``--seed`` or ``--seeds`` than the run's
    is refused. Warnings about settings the run does not read go to stderr unless
    ``quiet``."""
    # Not a setting (config.json never records it, so a saved run cannot grant itself
    # trust): taken off before the settings are parsed.
    argv, trust_env = take_trust_env(argv)
    if any(a in ("--help-all", "--help_all") for a in argv):
        print(train_help(full=True), end="")
        raise SystemExit(0)
    if any(a in ("-h", "--help") for a in argv):
        print(train_help(), end="")
        raise SystemExit(0)
    # One value syntax: a list flag takes [64,64] as --set and config files do.
    argv = expand_list_values(argv, _is_list_setting)
    argv = expand_choice_switches(argv, _switch_choices)  # --system.compile, ... no_compile
    hint = bool_flag_value_error(argv, lambda name: setting_types().get(name) is bool)
    if hint is not None:  # tyro would say only "Unrecognized options: false"
        raise UserError(hint)
    resume = _flag_value(argv, "--resume")
    config = _flag_value(argv, "--config")
    base = TrainConfig()
    if resume is not None:
        if is_seed_batch_dir(Path(resume)):  # a seed-batched run: all its seeds
            base = load_seed_batch_config(Path(resume), trust_env)
        else:
            base = load_run_config(Path(resume), trust_env)
        base.resume = Path(resume)
    elif config is not None:
        base = load_config_file(Path(config))
        base.config = Path(config)
    cfg = tyro.cli(
        TrainConfig,
        default=base,
        args=list(argv),
        prog="mira train",
        description=TRAIN_HELP,
        use_underscores=True,
    )
    unread = unread_settings(given_settings(argv), run_algos(cfg))
    if unread and cfg.algo in ALGORITHMS and not quiet:
        # A warning, not an error: one flag set shared by runs of several algorithms (a
        # script's, a shell alias) is common, and the run is still the one asked for.
        note = unread_message(unread, _who(cfg), "the command line sets", flags=True)
        print(f"mira: warning: {note}", file=sys.stderr)
    check_team_settings_read(cfg)
    if config is not None and resume is None and not quiet:
        # The same for a config file's settings (those it changes from the defaults).
        unread = unread_settings(changed_settings(base), run_algos(cfg))
        if unread:
            note = unread_message(unread, _who(cfg), f"config file {str(config)!r} sets")
            print(f"mira: warning: {note}", file=sys.stderr)
    if cfg.resume is not None:
        if resume is not None:
            check_resume_identity(base, cfg, resume)
        cfg.run_dir = Path(cfg.resume)
    return cfg


def _switch_choices(name: str) -> tuple[str, ...] | None:
    """For a setting typed ``bool | Literal[...]`` (``system.compile``), its words besides
    true and false; None for every other name."""
    hint = setting_types().get(name)
    if typing.get_origin(hint) not in (typing.Union, types.UnionType):
        return None
    arms = typing.get_args(hint)
    if bool not in arms or not all(a is bool or typing.get_origin(a) is Literal for a in arms):
        return None
    return tuple(w for a in arms if a is not bool for w in typing.get_args(a))


def _is_list_setting(name: str) -> bool:
    """Whether the setting ``name`` is a list given as one flag with several values
    (``--masac.hidden 64 64``; not the repeatable ``--env_option``)."""
    hint = setting_types().get(name)
    return typing.get_origin(hint) in (list, tuple)


def given_settings(argv: Sequence[str]) -> list[str]:
    """The dotted settings ``argv``'s flags set (``--mira.no_bootstrap``:
    ``mira.bootstrap``), in order; other words are skipped."""
    known = setting_types()
    out = []
    for arg in argv:
        if arg == "--":
            break
        if not arg.startswith("--"):
            continue
        name = arg[2:].partition("=")[0].replace("-", "_")
        group, dot, leaf = name.rpartition(".")
        off = f"{group}{dot}{leaf.removeprefix('no_')}"
        if name in known:
            out.append(name)
        elif leaf.startswith("no_") and (known.get(off) is bool or _switch_choices(off)):
            out.append(off)
    return out


def run_algos(cfg) -> list[str]:
    """The algorithms a run trains with: ``--algo`` and each ``--team_algo``'s (the
    malformed ones left for ``validate`` to name)."""
    teams = [item.partition("=")[2] for item in cfg.team_algo]
    return [cfg.algo, *(a for a in teams if a)]


def _who(cfg) -> str:
    team = f" with --team_algo {', '.join(cfg.team_algo)}" if cfg.team_algo else ""
    return f"--algo {cfg.algo}{team}"


def check_team_settings_read(cfg) -> None:
    """Refuse, in one line, a ``--team_set`` for a setting group the team's algorithm
    does not read (``prey:masac.lr_actor=...`` for a maddpg team): it names one team's
    algorithm, so a group of another is a mistake, never a shared flag set."""
    teams = dict(item.partition("=")[::2] for item in cfg.team_algo)
    for item in cfg.team_set:
        team, _, assignment = item.partition(":")
        algo = teams.get(team, cfg.algo)
        group = setting_group(assignment.partition("=")[0].replace("-", "_"))
        if algo in ALGORITHMS and unread_settings([f"{group}.x"], [algo]):
            raise UserError(
                f"team_set {item!r}: team {team!r} learns with {algo}, which does not read "
                f"{group}.* (read by {', '.join(group_readers(group)) or 'no algorithm'}); "
                "drop it or give the team another --team_algo"
            )


#: ``mira train``'s one flag that is not a setting.
TRUST_ENV_FLAGS = ("--trust-env", "--trust_env")


def take_trust_env(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """``argv`` without its ``--trust-env MODULE:FACTORY`` (or ``--trust-env=...``)
    flags, and their values in order."""
    rest, trusted = [], []
    args = list(argv)
    i = 0
    while i < len(args):
        arg = args[i]
        flag, eq, value = arg.partition("=")
        if flag in TRUST_ENV_FLAGS:
            if not eq:
                if i + 1 >= len(args) or args[i + 1].startswith("--"):
                    raise UserError(
                        f"{flag} needs the factory it allows, as MODULE:FACTORY "
                        "(e.g. --trust-env mpe2.simple_spread_v3:parallel_env)"
                    )
                value = args[i + 1]
                i += 1
            trusted.append(value)
        else:
            rest.append(arg)
        i += 1
    return rest, trusted


def _flag_value(argv: Sequence[str], flag: str) -> str | None:
    alt = flag.replace("-", "_")
    for i, arg in enumerate(argv):
        if arg in (flag, alt) and i + 1 < len(argv):
            return argv[i + 1]
        for f in (flag, alt):
            if arg.startswith(f + "="):
                return arg.split("=", 1)[1]
    return None


# ------------------------------------------------------------------------ help text
def field_docs(cls: type) -> dict[str, str]:
    """A dataclass's attribute docstrings (the string literal under each field), as one
    plain-text paragraph each: single line breaks joined, RST double backticks dropped."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    node = tree.body[0]
    assert isinstance(node, ast.ClassDef)  # the source of a class
    body = node.body  # the class body
    docs = {}
    for stmt, nxt in itertools.pairwise(body):
        if (
            isinstance(stmt, ast.AnnAssign)
            and isinstance(stmt.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[stmt.target.id] = plain_text(nxt.value.value)
    return docs


def settings_docs(cls: type) -> dict[str, str]:
    """``field_docs``; for ``TrainConfig``, with its algorithm config groups' lines, which
    each algorithm's module declares with the group (``registry.config_group``) rather
    than ``TrainConfig``'s source."""
    docs = field_docs(cls)
    if cls is TrainConfig:
        docs.update({g.name: plain_text(g.doc) for g in GROUPS.values()})
    return docs


def plain_text(doc: str) -> str:
    """Docstring -> one plain paragraph (no RST markup, no hard line breaks)."""
    return " ".join(doc.replace("``", "").split())


def _metavar(hint) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Annotated:
        return _metavar(args[0])
    if origin in (typing.Union, types.UnionType):
        arms = [_metavar(a) for a in args if a is not type(None)]
        return "|".join(arms) + ("|None" if type(None) in args else "")
    if origin is Literal:
        return "{" + ",".join(str(a) for a in args) + "}"
    if origin in (tuple, list):
        item = _metavar(args[0]) if args else "VALUE"
        return f"{item} [{item} ...]"
    return {int: "INT", float: "FLOAT", str: "STR", Path: "PATH"}.get(hint, "VALUE")


#: ``mira train --help``'s settings (``--help-all`` lists every one): what a first run
#: and most later ones set; the rest are named by their groups.
COMMON_SETTINGS = (
    "algo",
    "env",
    "env_option",
    "seed",
    "seeds",
    "run_dir",
    "config",
    "resume",
    "schedule.episodes",
    "schedule.num_envs",
    "logging.eval_every",
    "logging.progress",
    "logging.wandb",
    "system.device",
    "system.threads",
)

#: ``--trust-env``'s help: a flag, not a setting, so it has no docstring of its own.
_TRUST_ENV_DOC = (
    "With --resume: let the run's saved config build this MODULE:FACTORY env, which "
    "imports and runs that module's code; a factory read from a saved run is refused "
    "without it, as the run directory may come from someone else. A factory you give "
    "yourself, with --env or in a --config file, needs no flag (repeatable)."
)


def _seed_batch_algos() -> list[str]:
    """The algorithms whose runs train seed-batched (``--seeds``), from the registry."""
    return [n for n, e in ALGORITHMS.items() if _algo_class(e).capabilities.seed_batch]


def train_help(width: int = 88, full: bool = False) -> str:
    """``mira train --help``: the common settings and the setting groups; with ``full``
    (``--help-all``) every setting by its dotted name, with its type or choices, its
    default and its docstring, in plain text."""
    choices = {
        "algo": "{" + ",".join(ALGORITHMS) + "}",
        "env": "{" + ",".join(SCENARIOS) + ",MODULE:FACTORY}",
    }
    # Docstrings the registry completes (a list of names that would go stale in text).
    extra = {"seeds": f" These are {', '.join(_seed_batch_algos())}."}
    lines = ["usage: mira train [OPTIONS]", "", TRAIN_HELP.rstrip(), ""]

    def wrap(text: str, indent: str) -> list[str]:
        return textwrap.wrap(text, width, initial_indent=indent, subsequent_indent=indent)

    def entry(name: str, leaf: str, hint, value, doc: str) -> None:
        """One setting's head line (its flag and type) and its wrapped docstring."""
        repeated = typing.get_origin(hint) is typing.Annotated and any(
            "UseAppendAction" in repr(m) for m in typing.get_args(hint)[1:]
        )
        doc += extra.get(name, "")
        prefix = name[: len(name) - len(leaf)]
        if hint is bool:
            head = f"--{name}, --{prefix}no_{leaf}"
        elif _switch_choices(name):  # a switch that also takes a word: --system.compile auto
            words = "|".join(("true", "false", *(_switch_choices(name) or ())))
            head = f"--{name} [{words}], --{prefix}no_{leaf}"
        elif repeated:  # one value per flag, the flag given once per value
            head = f"--{name} {_metavar(typing.get_args(typing.get_args(hint)[0])[0])}"
            if "(repeatable)" not in doc:
                doc += " (repeatable)"
        else:
            head = f"--{name} {choices.get(name, _metavar(hint))}"
            if len(head) + 2 > width and name in choices:  # too many to list in the head
                head = f"--{name} {leaf.upper()}"
                doc = f"One of {', '.join(choices[name].strip('{}').split(','))}. {doc}"
        if "(default" not in doc and not repeated:
            shown = value if not isinstance(value, Path) else str(value)
            doc += f" (default: {shown})"
        lines.append(f"  {head}")
        lines.extend(wrap(doc, "      "))

    def section(cls: type, obj, prefix: str, title: str, doc: str = "") -> None:
        hints = typing.get_type_hints(cls, include_extras=True)
        docs = settings_docs(cls)
        lines.append(title)
        if doc:
            lines.extend(wrap(doc, "  "))
        groups = []
        for f in dataclasses.fields(cls):
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(value):
                groups.append((f.name, value, docs.get(f.name, "")))
                continue
            entry(prefix + f.name, f.name, hints[f.name], value, docs.get(f.name, ""))
        lines.append("")
        for gname, gvalue, gdoc in groups:
            section(type(gvalue), gvalue, f"{prefix}{gname}.", f"{gname} options:", gdoc)

    if full:
        section(TrainConfig, TrainConfig(), "", "options:")
    else:
        lines.append("common options (mira train --help-all lists every setting):")
        defaults = TrainConfig()
        for name in COMMON_SETTINGS:
            group, _, leaf = name.rpartition(".")
            owner = getattr(defaults, group) if group else defaults
            hints = typing.get_type_hints(type(owner), include_extras=True)
            doc = field_docs(type(owner)).get(leaf, "")
            entry(name, leaf, hints[leaf], getattr(owner, leaf), doc)
        lines.append("")
        lines.append("setting groups (--GROUP.SETTING; mira train --help-all lists them):")
        docs = settings_docs(TrainConfig)
        for f in dataclasses.fields(TrainConfig):
            value = getattr(defaults, f.name)
            if dataclasses.is_dataclass(value):
                count = len(dataclasses.fields(value))
                text = f"{f.name}.* ({count} settings): {docs.get(f.name, '')}"
                lines.extend(
                    textwrap.wrap(text, width, initial_indent="  ", subsequent_indent="      ")
                )
        lines.append("")
    lines.append("  --trust-env MODULE:FACTORY")
    lines.extend(wrap(_TRUST_ENV_DOC, "      "))
    lines.append("  --debug")
    lines.append("      show the traceback of an error (or set MIRA_DEBUG=1)")
    lines.append("  -h, --help")
    lines.append("      show this help and exit")
    lines.append("  --help-all")
    lines.append("      show every setting and exit")
    return "\n".join(lines).rstrip() + "\n"
