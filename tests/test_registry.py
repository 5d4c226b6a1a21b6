"""Algorithms register themselves: one declared here, in this module only, is taken by
the config, the ``mira train`` parser and the help like a built-in one.

This module imports nothing that imports ``mira_marl.training.config`` at its head, so that a fresh
process can declare a config group of its own here before ``TrainConfig`` is built
(``test_a_new_config_group_becomes_flags_and_a_config_section``)."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import pytest
import torch

from mira_marl.algos import registry
from mira_marl.algos.base import Algorithm, Capabilities
from mira_marl.algos.masac import MASACConfig
from mira_marl.core.buffers import Batch
from mira_marl.core.validation import check_ints

ROOT = Path(__file__).resolve().parent.parent


class Toy(Algorithm):
    """Acts with zeros and learns nothing: enough for the settings to be checked."""

    name: ClassVar[str] = "toy"
    capabilities: ClassVar[Capabilities] = Capabilities(
        continuous_actions=True, discrete_actions=True
    )
    config_cls: ClassVar[type] = MASACConfig

    def act(
        self, obs: torch.Tensor, state: torch.Tensor, deterministic: bool = False
    ) -> torch.Tensor:
        return torch.zeros(*obs.shape[:-1], self.spec.action_dim)

    def update(self, batch: Batch, windows: Batch | None = None) -> dict[str, torch.Tensor]:
        return {}


@dataclass
class ToyConfig:
    """The toy's own settings."""

    width: int = 4
    """Hidden width."""

    def validate(self) -> None:
        check_ints(self, "toy.", {"width": 1})


class ToyWithGroup(Toy):
    config_cls: ClassVar[type] = ToyConfig


def register_toy_with_group() -> None:
    """A toy with a config group of its own (before ``mira_marl.training.config`` is imported)."""
    registry.config_group("toy", ToyConfig, "The toy's settings.")
    registry.register("toy", ToyWithGroup, group="toy", summary="a toy with its own group")


@pytest.fixture
def toy():
    """``--algo toy`` (masac's settings) and ``--algo toy-fast`` (a preset of them), for
    one test."""
    names = ["toy", "toy-fast"]
    registry.register("toy", Toy, group="masac", summary="a toy")
    registry.register(
        "toy-fast", Toy, group="masac", preset=(("lr_actor", 0.01),), summary="a faster toy"
    )
    yield names
    for name in names:
        del registry.ALGORITHMS[name]


def test_a_registered_algorithm_is_a_valid_run(toy):
    from mira_marl.training.config import TrainConfig, algo_groups, group_readers, unread_settings

    cfg = TrainConfig.from_settings({"algo": "toy", "masac.lr_actor": 3e-4, "seed": 2})
    cfg.validate()
    assert cfg.algo_config().lr_actor == 3e-4
    assert algo_groups("toy") == {"masac"} and "toy" in group_readers("masac")
    assert unread_settings(["mira.beta", "masac.gamma"], ["toy"]) == ["mira.beta"]
    preset = TrainConfig.from_settings({"algo": "toy-fast"})
    preset.validate()
    assert preset.algo_config().lr_actor == 0.01
    contradicted = TrainConfig.from_settings({"algo": "toy-fast", "masac.lr_actor": 0.5})
    with pytest.raises(ValueError, match=r"--algo toy-fast fixes lr_actor=0.01"):
        contradicted.validate()


def test_the_train_parser_and_help_take_a_registered_algorithm(toy, capsys):
    from mira_marl.training.config import setting_applies
    from mira_marl.training.train_args import parse_train_args, train_help

    cfg = parse_train_args(["--algo", "toy", "--masac.lr_actor", "0.002"])
    cfg.validate()
    assert (cfg.algo, cfg.algo_config().lr_actor) == ("toy", 0.002)
    parse_train_args(["--algo", "toy", "--mira.beta", "0.5"])
    assert "--mira.beta, but --algo toy does not read it" in capsys.readouterr().err
    assert "masac-rnn, toy, toy-fast. Algorithm to train" in " ".join(train_help().split())
    assert not setting_applies("masac.lr_actor", "toy-fast")
    assert setting_applies("masac.gamma", "toy-fast")


def test_registrations_that_cannot_work_are_refused(toy):
    with pytest.raises(ValueError, match="registered twice"):
        registry.register("toy", Toy, group="masac")
    with pytest.raises(ValueError, match="no config group 'nope'"):
        registry.register("toy-2", Toy, group="nope")
    with pytest.raises(TypeError, match="group 'mira' holds MIRAConfig"):
        registry.register("toy-2", Toy, group="mira")
    with pytest.raises(ValueError, match=r"preset fields \['widht'\]"):
        registry.register("toy-2", Toy, group="masac", preset=(("widht", 3),))
    import mira_marl.training.config  # noqa: F401  (TrainConfig is built: its groups are fixed)

    with pytest.raises(RuntimeError, match=r"after mira_marl\.training\.config built"):
        registry.config_group("toy-group", ToyConfig, "too late")
    assert "toy-2" not in registry.ALGORITHMS and "toy-group" not in registry.GROUPS


def test_the_reports_ablation_table_and_figures_take_a_registered_row(tmp_path, monkeypatch):
    """An algorithm registered with an ``Ablation`` row is a row of the report's Table 4,
    at its declared place, and drawn with the ablations only; report.py names none."""
    from types import SimpleNamespace

    import numpy as np

    from mira_marl.analysis import report

    before = list(report.ablation_rows())
    assert before == ["mira-w", "masac", "mira-q", "mira-i", "mira"]
    row = registry.Ablation(
        order=2, world_model=True, latent="toy | z", kl="0.5", ablation_only=True
    )
    registry.register("toy-ablated", Toy, group="masac", summary="a toy", ablation=row)
    try:
        # Order 2 as masac: after it, in the order of registration.
        assert list(report.ablation_rows()) == [*before[:2], "toy-ablated", *before[2:]]
        runs, numbers = [], {}
        for algo, cr in (("mira", 3.0), ("toy-ablated", 2.0), ("masac", 1.0), ("vdn", 0.0)):
            for seed in (0, 1):
                trial = SimpleNamespace(
                    algo=algo, label=algo, env="predator_prey", name=f"{algo}-{seed}"
                )
                config = {"mira": {"beta": 0.25}}
                runs.append(
                    SimpleNamespace(trial=trial, config=config, returns=np.zeros(4), gridded=False)
                )
                numbers[trial.name] = {"cr": cr + seed}
        rep = report.Report(
            SimpleNamespace(runs=runs), report.ReportOptions(bootstrap=100), tmp_path, numbers
        )
        table = report.ablation_section(rep)
        assert table[4:7] == [
            "| masac | no | none | - | 1.5 +- 0.5 |",
            "| toy-ablated | yes | toy \\| z | 0.5 | 2.5 +- 0.5 |",
            "| mira | yes | Gaussian q(z \\| tau) | 0.25 | 3.5 +- 0.5 |",
        ]
        drawn = {}
        monkeypatch.setattr(
            report, "plot_curves", lambda p, curves, *a, **k: drawn.update({p.name: list(curves)})
        )
        monkeypatch.setattr(
            report, "_boxplot", lambda p, data, t: drawn.update({p.name: list(data)})
        )
        report.curve_figures(rep, "predator_prey", runs, {})
        assert drawn == {
            "curves_predator_prey.png": ["mira", "masac", "vdn"],
            "ablation_curves_predator_prey.png": ["mira", "toy-ablated", "masac"],
            "box_predator_prey.png": ["mira", "toy-ablated", "masac", "vdn"],
        }
    finally:
        del registry.ALGORITHMS["toy-ablated"]
    assert list(report.ablation_rows()) == before


def test_a_new_config_group_becomes_flags_and_a_config_section():
    code = "\n".join(
        [
            "import tests.test_registry as t",
            "t.register_toy_with_group()",
            "from mira_marl.training.train_args import parse_train_args, train_help",
            "cfg = parse_train_args(['--algo', 'toy', '--toy.width', '7'], quiet=True)",
            "cfg.validate()",
            "print(cfg.algo, cfg.algo_config().width, list(cfg.to_dict())[-1])",
            "print('toy.* (1 settings): The toy' in train_help())",
            "try:",
            "    parse_train_args(['--algo', 'toy', '--toy.width', '0'], quiet=True).validate()",
            "except ValueError as exc:",
            "    print(exc)",
        ]
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    )
    assert out.stdout.splitlines() == [
        "toy 7 toy",
        "True",
        "toy.width must be an integer >= 1, got 0",
    ]


def test_the_built_in_algorithms_keep_their_names_groups_and_order():
    import dataclasses

    from mira_marl.training.config import TrainConfig

    assert list(registry.ALGORITHMS) == [
        "masac",
        "mira-w",
        "maddpg",
        "coma",
        "maac",
        "vdn",
        "mambpo",
        "mira",
        "mira-literal",
        "mira-i",
        "mira-q",
        "masac-noise",
        "masac-oracle",
        "masac-rnn",
    ]
    groups = ["masac", "mira", "maddpg", "vdn", "coma", "maac", "mambpo", "rnn"]
    assert [f.name for f in dataclasses.fields(TrainConfig)][-len(groups) :] == groups
    for entry in registry.ALGORITHMS.values():
        assert entry.algorithm.config_cls is registry.GROUPS[entry.config_field].config_cls


def test_the_profiles_name_registered_algorithms():
    from mira_marl.experiments.profiles import MODEL_VARIANTS, PROFILES

    assert MODEL_VARIANTS == ["mira", "mira-q", "mira-i"]
    for name, make in PROFILES.items():
        for group in make():
            assert set(group.algos) <= set(registry.ALGORITHMS), name
