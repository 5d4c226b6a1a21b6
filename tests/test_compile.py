"""``compile=True`` (``--system.compile``) runs the whole update as one compiled graph
(``algos.compiled``): on the same batches and the same random stream it gives eager's
losses to float rounding and, after a few updates, eager's parameters and optimiser
state; the later updates reuse the first one's graph (no recompilation).

Each case compiles a graph (tens of seconds on a small CPU, less from torch's compile
cache), so the cases are few and small."""

from __future__ import annotations

import copy
from collections.abc import Callable

import pytest
import torch

from mira_marl.algos.base import Algorithm, EnvSpec
from mira_marl.algos.maddpg import MADDPG, MADDPGConfig
from mira_marl.algos.masac import MASAC, MASACConfig
from mira_marl.algos.mira import MIRA
from mira_marl.algos.mira.config import MIRAConfig
from mira_marl.core.buffers import Batch, ReplayBuffer
from mira_marl.core.nn import PARAMS_MARKER, params_marker
from mira_marl.envs import make_vec_env
from mira_marl.training.loop import all_finite, take_marker
from mira_marl.training.runner import fill_random

UPDATES = 3
SAC = MASACConfig(hidden=(32, 32), batch_size=32, max_grad_norm=1.0)


def replay(continuous: bool = True, extras=None) -> tuple[EnvSpec, ReplayBuffer]:
    env = make_vec_env("predator_prey", 4, seed=0, continuous_actions=continuous)
    buf = ReplayBuffer.for_env(env, 4 * 40, extra=extras)
    fill_random(env, buf, 40)
    return EnvSpec.from_env(env), buf


def pair(build: Callable[[bool], Algorithm]) -> tuple[Algorithm, Algorithm]:
    """Eager and compiled instances with the same initial weights."""
    torch.manual_seed(0)
    eager = build(False)
    torch.manual_seed(0)
    compiled = build(True)
    assert compiled._whole is not None and eager._whole is None  # type: ignore[attr-defined]
    return eager, compiled


def check_equivalent(
    eager: Algorithm, compiled: Algorithm, batches: list[tuple[Batch, Batch | None]]
) -> None:
    """Every update from the same random state: the first one's metrics to 1e-5, then
    the parameters and Adam moments to 1e-4 relative; no recompilation after the first
    (the second update checks every guard, the later ones skip them as training does).
    Then eager's state loaded into the compiled instance (a resume: new optimiser-state
    tensors) and one more update each: the compiled one steps the loaded state."""
    for k, (batch, windows) in enumerate(batches):
        if k == 1:
            for fn in compiled_fns(compiled):
                fn._last = None
        torch.manual_seed(100 + k)
        want = eager.update(batch, windows)
        torch.manual_seed(100 + k)
        with torch._dynamo.config.patch(error_on_recompile=k > 0):
            got = compiled.update(batch, windows)
        # The compiled update checks its parameters in its graph (``params_marker``,
        # finite here); the rest of its metrics are eager's.
        assert float(got.pop(PARAMS_MARKER)) == 0.0
        assert list(got) == list(want)
        if k == 0:
            for key in want:
                torch.testing.assert_close(got[key], want[key], rtol=1e-5, atol=1e-5, msg=key)
    check_state(eager, compiled, len(batches))
    compiled.load_train_state(copy.deepcopy(eager.train_state()))  # as if read from disk
    batch, windows = batches[0]
    for algo in (eager, compiled):
        torch.manual_seed(200)
        with torch._dynamo.config.patch(error_on_recompile=True):
            algo.update(batch, windows)
    check_state(eager, compiled, len(batches) + 1)


def compiled_fns(algo: Algorithm) -> list:
    return [f for f in (getattr(algo, "_whole", None), getattr(algo, "_whole_actor", None)) if f]


def check_state(eager: Algorithm, compiled: Algorithm, steps: int) -> None:
    """Parameters, buffers and Adam moments alike to 1e-4. (An absolute 1e-4 too: where a
    gradient element is a near-cancelling sum, of the size of Adam's eps, rounding sets
    the size of its step, up to the learning rate; MIRA's encoder has such an element.)"""
    for (name, p), q in zip(
        eager.state_dict().items(), compiled.state_dict().values(), strict=True
    ):
        if p.dtype.is_floating_point:
            torch.testing.assert_close(q, p, rtol=1e-4, atol=1e-4, msg=name)
    for name, opt in eager.optimizers().items():
        other = compiled.optimizers()[name].state_dict()["state"]
        for i, st in opt.state_dict()["state"].items():
            assert float(other[i]["step"]) == float(st["step"]) == steps
            assert other[i]["step"].dtype == st["step"].dtype
            for key in ("exp_avg", "exp_avg_sq"):
                torch.testing.assert_close(other[i][key], st[key], rtol=1e-4, atol=1e-6, msg=key)


def test_compiled_masac_update_matches_eager() -> None:
    spec, buf = replay()
    eager, compiled = pair(lambda c: MASAC(spec, SAC, compile=c))
    check_equivalent(eager, compiled, [(buf.sample(SAC.batch_size), None) for _ in range(UPDATES)])


def test_compiled_masac_is_eagers_arithmetic_in_float64() -> None:
    """In float64, where rounding is 1e-16, the compiled update is eager's to rounding
    over several updates: the same algorithm, not a close one. (torch's capturable Adam,
    which it ran before, formed the bias corrections ``1 - beta^t`` in its float32 step
    counter: every parameter's first step was then 6.6e-9 off, and the gap grew.)"""
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        spec, buf = replay()
        eager, compiled = pair(lambda c: MASAC(spec, SAC, compile=c))
        torch.manual_seed(5)
        f64 = [
            buf.sample(SAC.batch_size).map(lambda v: v.double() if v.is_floating_point() else v)
            for _ in range(5)
        ]
        for k, batch in enumerate(f64):
            torch.manual_seed(100 + k)
            eager.update(batch)
            torch.manual_seed(100 + k)
            compiled.update(batch)
            for (name, p), q in zip(eager.named_parameters(), compiled.parameters(), strict=True):
                assert p.dtype == torch.float64
                torch.testing.assert_close(q, p, rtol=0, atol=1e-13, msg=f"update {k}: {name}")
    finally:
        torch.set_default_dtype(default)


def test_a_compiled_update_checks_its_parameters_inside_its_graph() -> None:
    """The marker a compiled update hands back is NaN once a parameter is not finite (it
    is made after the update's last step), and the loop's check reads it in place of the
    parameters' norms, taking it out of the metrics it records."""
    spec, buf = replay()
    torch.manual_seed(0)
    algo = MASAC(spec, SAC, compile=True)
    batch = buf.sample(SAC.batch_size)
    metrics = algo.update(batch)
    params = [p.detach() for p in algo.parameters()]
    assert float(metrics[PARAMS_MARKER]) == 0.0 and all_finite(dict(metrics), params)
    with torch.no_grad():
        algo.critic_target.parameters().__next__().view(-1)[0] = float("inf")
    with torch._dynamo.config.patch(error_on_recompile=True):
        metrics = algo.update(batch)  # the same graph, now on a non-finite target critic
    marker = take_marker(metrics)
    assert marker is not None and PARAMS_MARKER not in metrics
    assert not all_finite(metrics, [], marker)
    # The marker stands for the parameters: with it, their norms are not read.
    assert all_finite({}, [torch.tensor([float("nan")])], torch.tensor(0.0))
    assert not all_finite({}, [torch.tensor([float("nan")])])
    for bad in (float("nan"), float("inf"), -float("inf")):
        assert torch.isnan(params_marker([torch.zeros(3), torch.tensor([1.0, bad])]))
    assert float(params_marker([torch.zeros(3), torch.ones(2, 2)])) == 0.0


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["masac", "maddpg"])
def test_compiled_seed_batched_update_matches_eager(algo: str) -> None:
    """Two seeds stacked: each seed's noise from its own generator, each seed's own
    gradient-norm clip (MADDPG: Discrete actions, its Gumbel draws per seed)."""
    spec, buf = replay(continuous=algo == "masac")
    maddpg = MADDPGConfig(hidden=(32, 32), batch_size=SAC.batch_size)

    def build(c: bool) -> Algorithm:
        made: Algorithm
        if algo == "masac":
            made = MASAC(spec, SAC, compile=c, seeds=2)
        else:
            made = MADDPG(spec, maddpg, compile=c, seeds=2)
        made.set_seed_generators([torch.Generator().manual_seed(s) for s in range(2)])
        return made

    eager, compiled = pair(build)
    batches = [
        (Batch.stack([buf.sample(SAC.batch_size) for _ in range(2)]), None) for _ in range(UPDATES)
    ]
    check_equivalent(eager, compiled, batches)


@pytest.mark.parametrize(
    "continuous", [True, pytest.param(False, marks=pytest.mark.slow)], ids=["box", "discrete"]
)
def test_compiled_maddpg_update_matches_eager(continuous: bool) -> None:
    spec, buf = replay(continuous)
    cfg = MADDPGConfig(hidden=(32, 32), batch_size=32)  # clips at 0.5 by default
    eager, compiled = pair(lambda c: MADDPG(spec, cfg, compile=c))
    check_equivalent(eager, compiled, [(buf.sample(cfg.batch_size), None) for _ in range(UPDATES)])


def test_compiled_masac_noise_update_matches_eager() -> None:
    """The noise control (MIRA's update, z an N(0, I) draw stored at act time): no
    gradient reaches an encoder, so its whole soft actor-critic update compiles."""
    cfg = MIRAConfig(
        encoder_input="noise",
        beta=0.0,
        target_z="current",
        critic_z="sample",
        decoder="none",
        latent_dim=4,
        diagnostics_every=0,
        model_warmup_updates=0,
    )
    spec, _ = replay()
    probe = MIRA(spec, SAC, cfg)
    spec, buf = replay(extras=probe.replay_extras())
    eager, compiled = pair(lambda c: MIRA(spec, SAC, cfg, compile=c))
    batches = []
    for _ in range(UPDATES):
        w = buf.sample_windows(
            SAC.batch_size,
            probe.window_back + probe.window_length,
            pad=True,
            back=probe.window_back,
        )
        batches.append((w.step(probe.window_back), w))
    check_equivalent(eager, compiled, batches)


@pytest.mark.slow
@pytest.mark.parametrize("seeds", [0, 2])
def test_compiled_mira_update_matches_eager(seeds: int) -> None:
    """MIRA's default reading, where the encoder trains: its posterior, routing, critic
    and encoder losses are one compiled function (forward and backward), the actor step
    and the Polyak average after it one graph; ordinary and seed-batched."""
    cfg = MIRAConfig(latent_dim=4, encoder_hidden=16, model_hidden=(32, 32), diagnostics_every=0)
    spec, _ = replay()
    probe = MIRA(spec, SAC, cfg)
    spec, buf = replay(extras=probe.replay_extras())

    def build(c: bool) -> MIRA:
        algo = MIRA(spec, SAC, cfg, compile=c, seeds=seeds)
        if seeds:
            algo.set_seed_generators([torch.Generator().manual_seed(s) for s in range(seeds)])
        return algo

    eager, compiled = pair(build)
    back, length = probe.window_back, probe.window_back + probe.window_length
    batches = []
    for _ in range(UPDATES):
        ws = [
            buf.sample_windows(SAC.batch_size, length, pad=True, back=back)
            for _ in range(max(seeds, 1))
        ]
        if seeds:
            batches.append((Batch.stack([w.step(back) for w in ws]), Batch.stack(ws)))
        else:
            batches.append((ws[0].step(back), ws[0]))
    check_equivalent(eager, compiled, batches)
