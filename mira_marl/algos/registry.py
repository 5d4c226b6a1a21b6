"""The algorithms ``--algo`` names and the config groups their settings live in, each
declared by its own module next to its class.

An algorithm's module declares its config group (``config_group``: the group's name, the
settings dataclass and its one-line description) and registers the algorithm
(``register``: its name, its class, the group it reads, a preset of that group's fields,
the further groups it reads, a one-line summary); the capabilities are the class's own.
The paper's ablations and controls are presets: ``mira-literal`` is ``MIRA`` with some
``mira.*`` fields fixed; an algorithm in the paper's ablation table (Table 4) declares
its row there (``Ablation``). Everything that checks an algorithm's name, groups,
capabilities or ablation row reads these tables, and ``TrainConfig`` has one field per
group.

Importing ``mira_marl.algos`` (any of its modules) registers the built-in algorithms. A
group must be declared before ``mira_marl.training.config`` is imported, since ``TrainConfig`` is
built from the groups then; an algorithm of an existing group can be registered later.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from mira_marl.algos.base import Algorithm, Capabilities


@dataclass(frozen=True)
class ConfigGroup:
    """One ``TrainConfig`` field of algorithm settings, e.g. ``masac`` (``--masac.*``)."""

    name: str
    config_cls: type
    #: What ``mira train --help`` says of the group.
    doc: str
    #: Checked on every run, whichever algorithm it trains: algorithms of other groups
    #: build from it too (``AlgoEntry.reads``).
    shared: bool = False


@dataclass(frozen=True)
class Ablation:
    """An algorithm's row of the paper's ablation table (Table 4): what it keeps of MIRA.
    The report gives every algorithm registered with one that a sweep ran its row there,
    and draws their learning curves together (Figure 6a-b)."""

    #: Where the row stands in the table: rows are listed by ``order``, smallest first.
    order: int
    #: Whether the algorithm learns a world model.
    world_model: bool
    #: Its latent z, as the table's cell reads (``"none"``: no z).
    latent: str = "none"
    #: Its KL weight, as the table's cell reads; ``"beta"``: the run's own ``beta`` of the
    #: algorithm's config group (``mira.beta`` for MIRA).
    kl: str = "-"
    #: Drawn only with the ablations (Figure 6), not among the learning curves of
    #: Figures 4-5.
    ablation_only: bool = False


@dataclass(frozen=True)
class AlgoEntry:
    """What ``--algo NAME`` builds."""

    name: str
    algorithm: type[Algorithm]
    #: The TrainConfig field holding the algorithm's own settings.
    config_field: str
    #: Settings the preset fixes on top of that config (the paper's ablations).
    preset: tuple[tuple[str, Any], ...] = ()
    summary: str = ""
    #: Further config groups the algorithm reads (MIRA's variants, MAMBPO and masac-rnn
    #: train masac's soft actor-critic besides their own group).
    reads: tuple[str, ...] = ()
    #: Its row of the ablation table (Table 4), or None where it has none.
    ablation: Ablation | None = None
    #: ``system.compile="auto"`` may compile its update: the compiled path has its
    #: equivalence test against eager and a 3-seed, 5,000-episode learning check not
    #: distinguishable from eager (results/compile-check/). Give it only with both.
    compile_checked: bool = False

    @property
    def module(self) -> str:
        """The module that defines the algorithm's class."""
        return self.algorithm.__module__

    @property
    def cls(self) -> str:
        """The class's name in ``module``."""
        return self.algorithm.__name__

    @property
    def capabilities(self) -> Capabilities:
        return self.algorithm.capabilities

    @property
    def groups(self) -> tuple[str, ...]:
        """Every config group the algorithm reads, its own first."""
        return (self.config_field, *self.reads)


#: Algorithm name -> entry, in the order ``--algo`` lists them.
ALGORITHMS: dict[str, AlgoEntry] = {}
#: Group name -> group, in the order of ``TrainConfig``'s fields.
GROUPS: dict[str, ConfigGroup] = {}

#: Set once ``TrainConfig`` has been built from ``GROUPS`` (``config_groups``).
_groups_taken = False


def config_group(name: str, config_cls: type, doc: str, *, shared: bool = False) -> ConfigGroup:
    """Declare the config group ``name`` of settings ``config_cls`` (a dataclass with a
    ``validate`` method); ``doc`` is its line in ``mira train --help``."""
    if name in GROUPS:
        raise ValueError(f"config group {name!r} is declared twice")
    if _groups_taken:
        raise RuntimeError(
            f"config group {name!r} is declared after mira_marl.training.config built TrainConfig's "
            "groups; declare it in a module imported before mira_marl.training.config"
        )
    if not dataclasses.is_dataclass(config_cls):
        raise TypeError(f"config group {name!r}: {config_cls!r} is not a dataclass")
    group = ConfigGroup(name, config_cls, doc, shared)
    GROUPS[name] = group
    return group


def register(
    name: str,
    algorithm: type[Algorithm],
    *,
    group: str,
    preset: Iterable[tuple[str, Any]] = (),
    reads: Sequence[str] = (),
    summary: str = "",
    ablation: Ablation | None = None,
    compile_checked: bool = False,
) -> AlgoEntry:
    """Make ``--algo name`` build ``algorithm`` from the config group ``group`` (its
    ``config_cls``), with ``preset``'s fields fixed; ``reads``: the further groups it
    builds from; ``ablation``: its row of the ablation table (Table 4), if it has one;
    ``compile_checked``: its compiled update is checked against eager
    (``AlgoEntry.compile_checked``)."""
    if name in ALGORITHMS:
        raise ValueError(f"algorithm {name!r} is registered twice")
    for g in (group, *reads):
        if g not in GROUPS:
            raise ValueError(f"algorithm {name!r}: no config group {g!r} (config_group)")
    own = GROUPS[group].config_cls
    if algorithm.config_cls is not own:
        raise TypeError(
            f"algorithm {name!r}: {algorithm.__name__}.config_cls is "
            f"{algorithm.config_cls.__name__}, but group {group!r} holds {own.__name__}"
        )
    fields = {f.name for f in dataclasses.fields(own)}
    preset = tuple(preset)
    unknown = sorted(k for k, _ in preset if k not in fields)
    if unknown:
        raise ValueError(f"algorithm {name!r}: preset fields {unknown} are not {group}'s")
    entry = AlgoEntry(
        name, algorithm, group, preset, summary, tuple(reads), ablation, compile_checked
    )
    ALGORITHMS[name] = entry
    return entry


def put_in_order(algorithms: Sequence[str], groups: Sequence[str]) -> None:
    """List the named algorithms and groups first, in the order given, the others after
    them in the order they were registered."""
    for table, names in ((ALGORITHMS, algorithms), (GROUPS, groups)):
        missing = [n for n in names if n not in table]
        if missing:
            raise ValueError(f"put_in_order names {missing}, which are not registered")
        ordered: dict[str, Any] = {n: table[n] for n in names}
        ordered.update(table)
        table.clear()  # in place: every module holds these very dicts
        table.update(ordered)


def config_groups() -> tuple[ConfigGroup, ...]:
    """The groups ``TrainConfig`` is built with; none can be declared after this."""
    global _groups_taken
    _groups_taken = True
    return tuple(GROUPS.values())
