"""MIRA's small parts on their own: the z routing table, the context sources'
declarations, and the length of the update."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from mira_marl.algos.mira import ENCODER_INPUTS, SOURCES, MIRAConfig, ZRoute, route_z

PACKAGE_DIR = Path(__file__).resolve().parents[1] / "mira_marl" / "algos" / "mira"

# (act_z, critic_z, target_z, critic_grad, has_mean, latent_on) -> ZRoute(actor, critic,
# critic_grad, target, next_sample, model_rows_critic)
ROUTES = [
    # The default: z for the actors only, the critics and the target get 0.
    (("sample", "none", "next", True, True, True), ZRoute("sample", "zero", False, "zero", False, False)),
    (("mean", "none", "next", True, True, True), ZRoute("mean", "zero", False, "zero", False, False)),
    # Algorithm 1 as written (mira-literal): a sample everywhere, the transition's own z.
    (("sample", "sample", "current", True, True, True), ZRoute("sample", "sample", True, "current", True, True)),
    (("sample", "sample", "next", True, True, True), ZRoute("sample", "sample", True, "next", True, True)),
    (("sample", "sample", "next", False, True, True), ZRoute("sample", "sample", False, "next", True, True)),
    # The critics see the posterior mean; the next step's z is its mean too.
    (("sample", "mean", "next", True, True, True), ZRoute("sample", "mean", True, "next", False, True)),
    (("mean", "mean", "current", False, True, True), ZRoute("mean", "mean", False, "current", False, True)),
    # The noise control has no posterior mean: "mean" falls back to the stored draw.
    (("mean", "mean", "next", True, False, True), ZRoute("sample", "sample", True, "next", True, True)),
    (("sample", "sample", "current", True, False, True), ZRoute("sample", "sample", True, "current", True, True)),
    # World-model warm-up: z = 0 for everyone; model rows still follow critic_z.
    (("sample", "sample", "next", True, True, False), ZRoute("zero", "zero", False, "zero", False, True)),
    (("mean", "none", "next", True, True, False), ZRoute("zero", "zero", False, "zero", False, False)),
]  # fmt: skip


@pytest.mark.parametrize(("settings", "expected"), ROUTES)
def test_route_z_table(settings: tuple, expected: ZRoute) -> None:
    act_z, critic_z, target_z, critic_grad, has_mean, latent_on = settings
    got = route_z(act_z, critic_z, target_z, critic_grad, has_mean=has_mean, latent_on=latent_on)
    assert got == expected


# name -> (encodes, reads_history, imagines, looks_ahead)
DECLARED = {
    "imagined": (True, False, True, False),
    "real": (True, False, True, True),
    "history": (True, True, False, False),
    "history+imagined": (True, True, True, False),
    "noise": (False, False, False, False),
}


def test_every_encoder_input_has_a_source_in_order() -> None:
    assert tuple(SOURCES) == ENCODER_INPUTS == tuple(DECLARED)


@pytest.mark.parametrize("name", ENCODER_INPUTS)
def test_context_source_declarations(name: str) -> None:
    src = SOURCES[name]
    encodes, reads_history, imagines, looks_ahead = DECLARED[name]
    assert src.name == name
    assert (src.encodes, src.reads_history, src.imagines, src.looks_ahead) == DECLARED[name]
    assert src.has_world_model == encodes
    assert (src.act_input is None) == (not encodes)
    horizon, age = 5, 3
    assert src.steps_back(horizon) == (horizon if reads_history else 0)
    assert src.steps_ahead(horizon) == (horizon if looks_ahead else 0)
    expected_back = age + (horizon if reads_history else 0) if encodes else 0
    assert src.window_back(horizon, age) == expected_back
    assert src.trains_world_model("always", False) == encodes
    assert src.trains_world_model("auto", True) == encodes
    assert src.trains_world_model("auto", False) == (encodes and imagines)


@pytest.mark.parametrize("name", ENCODER_INPUTS)
def test_config_validation_asks_the_source(name: str) -> None:
    decoder = "others_action" if SOURCES[name].encodes else "none"
    auto = MIRAConfig(encoder_input=name, rollout_horizon="auto", decoder=decoder)
    if SOURCES[name].imagines:
        auto.validate()
    else:
        with pytest.raises(ValueError, match="imagines nothing"):
            auto.validate()
    if not SOURCES[name].encodes:
        with pytest.raises(ValueError, match="needs a world model"):
            MIRAConfig(encoder_input=name, decoder="none", model_data=True).validate()
        with pytest.raises(ValueError, match="decoder must be 'none'"):
            MIRAConfig(encoder_input=name).validate()


def _function_lengths() -> dict[str, int]:
    out = {}
    for path in sorted(PACKAGE_DIR.glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                assert node.end_lineno is not None
                out[f"{path.name}:{node.name}"] = node.end_lineno - node.lineno + 1
    return out


def test_update_reads_in_at_most_60_lines() -> None:
    # (The 100-line limit on every function: tests/test_layers.py.)
    assert _function_lengths()["algorithm.py:update"] <= 60
