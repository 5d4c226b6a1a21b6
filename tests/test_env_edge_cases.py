"""Edge cases of the batched env and its PettingZoo adapter, checked against mpe2.

* Coincident entities: mpe2's contact force is ``delta / dist = 0 / 0`` there, so the
  movable entities of that pair get a NaN velocity, which spreads to others only through
  later contacts; immovable obstacles never move. Ours must reproduce that pattern element by
  element, not turn the whole world to NaN.
* Bad discrete actions in the ``ParallelEnv`` adapter, a bad ``scripted`` option and
  ill-shaped action batches are one-line ``ValueError``s.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest
import torch

from mira_marl.envs import PettingZooVecEnv, make_parallel_env, make_vec_env
from tests.mpe2_reference import mpe2_env

pytest.importorskip("mpe2")

STEPS = 5
# mpe2 returns float32 observations; float32 worlds drift further over the steps.
TOLERANCE = {torch.float64: 1e-6, torch.float32: 1e-3}


def _mpe2_world(env) -> tuple[np.ndarray, np.ndarray]:
    """``(pos, vel)``, each ``[K, 2]``, of an mpe2 parallel env."""
    ents = env.unwrapped.world.entities
    return (
        np.stack([e.state.p_pos.copy() for e in ents]),
        np.stack([e.state.p_vel.copy() for e in ents]),
    )


def _set_mpe2_world(env, pos: np.ndarray, vel: np.ndarray) -> None:
    for e, p, v in zip(env.unwrapped.world.entities, pos, vel, strict=True):
        e.state.p_pos = p.copy()
        e.state.p_vel = v.copy()


def _assert_same(ours: np.ndarray, ref: np.ndarray, tol: float, where: str) -> None:
    """Equal within ``tol`` where finite, NaN exactly where mpe2 has NaN."""
    np.testing.assert_array_equal(np.isnan(ours), np.isnan(ref), err_msg=f"NaN pattern, {where}")
    np.testing.assert_allclose(ours, ref, atol=tol, rtol=0, err_msg=where)


# (scenario, options, pairs of entity indices (a, b): a is placed exactly on b)
COINCIDENT = {
    "tag_two_predators": ("predator_prey", {}, [(0, 1)]),
    "tag_predator_on_obstacle": ("predator_prey", {}, [(0, 4)]),
    "tag_prey_on_predator_and_on_obstacle": (
        "predator_prey",
        {"num_prey": 2, "num_obstacles": 2},
        [(4, 1), (3, 5)],
    ),
    "spread_first_two_agents": ("cooperative_navigation", {}, [(0, 1)]),
    # Agent 0 stays finite for the first steps: the nearest-agent term of the reward must
    # skip the NaN distances of agents 1 and 2 as mpe2's ``min`` over a list does.
    "spread_last_two_agents": ("cooperative_navigation", {}, [(2, 1)]),
    # Landmarks do not collide in cooperative navigation: nothing turns NaN.
    "spread_agent_on_landmark": ("cooperative_navigation", {}, [(0, 3)]),
}


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("continuous", [False, True], ids=["discrete", "continuous"])
@pytest.mark.parametrize("case", list(COINCIDENT))
def test_coincident_entities_match_mpe2(case: str, continuous: bool, dtype: torch.dtype) -> None:
    scenario, options, pairs = COINCIDENT[case]
    tol = TOLERANCE[dtype]
    # Env 0 holds the coincident entities, env 1 an ordinary world beside it in the batch.
    refs = [mpe2_env(scenario, continuous, max_cycles=STEPS + 1, **options)[1] for _ in range(2)]
    rng = np.random.default_rng(0)
    pos0, vel0 = [], []
    for i, ref in enumerate(refs):
        ref.reset(seed=10 + i)
        pos, vel = _mpe2_world(ref)
        k = len(pos)
        n = len(ref.possible_agents)
        # Agents start fast so that speed clipping acts on the finite ones from step 1.
        angle = rng.uniform(0, 2 * np.pi, n)
        vel[:n] = 1.3 * np.stack((np.cos(angle), np.sin(angle)), axis=1)
        if i == 0:
            for a, b in pairs:
                pos[a] = pos[b]
        _set_mpe2_world(ref, pos, vel)
        pos0.append(pos)
        vel0.append(vel)
    env = make_vec_env(
        scenario,
        2,
        seed=0,
        dtype=dtype,
        continuous_actions=continuous,
        scripted={},
        max_cycles=STEPS + 1,
        **options,
    )
    env.set_world(torch.from_numpy(np.stack(pos0)), torch.from_numpy(np.stack(vel0)))
    agents = refs[0].possible_agents
    obs_dims = [refs[0].observation_space(a).shape[0] for a in agents]
    immovable = [i for i in range(k) if not env.physics.entities[i].movable]
    landmarks0 = env.pos[:, immovable].clone()
    saw_nan = False
    for t in range(STEPS):
        act = rng.random((2, n, 5), dtype=np.float32) if continuous else rng.integers(0, 5, (2, n))
        out = env.step(torch.from_numpy(act))
        for i, ref in enumerate(refs):
            with np.errstate(invalid="ignore", divide="ignore"):
                obs, rew, *_ = ref.step({a: act[i, j] for j, a in enumerate(agents)})
            pos, vel = _mpe2_world(ref)
            where = f"env {i}, step {t + 1}"
            _assert_same(env.pos[i].double().numpy(), pos, tol, f"pos, {where}")
            _assert_same(env.vel[i].double().numpy(), vel, tol, f"vel, {where}")
            for j, a in enumerate(agents):
                ours = out.final_obs[i, j, : obs_dims[j]].double().numpy()
                _assert_same(ours, obs[a], tol, f"obs of {a}, {where}")
            want = np.array([rew[a] for a in agents], dtype=np.float64)
            _assert_same(out.reward[i].double().numpy(), want, tol, f"reward, {where}")
            saw_nan |= bool(np.isnan(pos).any() or np.isnan(vel).any())
        # Obstacles never move, whatever hits them.
        assert torch.equal(env.pos[:, immovable], landmarks0)
    assert saw_nan == (case != "spread_agent_on_landmark")
    assert not bool(env.pos[1].isnan().any() or env.vel[1].isnan().any())


@pytest.mark.parametrize(
    ("scenario", "options"),
    [("predator_prey", {"num_prey": 2, "num_obstacles": 3}), ("cooperative_navigation", {})],
)
def test_pairwise_contacts_equal_the_matmul_path(scenario: str, options: dict) -> None:
    """The pair-by-pair path (used on steps with a non-finite contact) agrees with the
    fast matmul path wherever both are finite, including close and overlapping pairs."""
    env = make_vec_env(scenario, 64, seed=0, dtype=torch.float64, **options)
    gen = torch.Generator().manual_seed(0)
    pos = 0.3 * torch.randn(env.pos.shape, generator=gen, dtype=torch.float64)
    physics = env.physics
    dense = physics._contact_forces_dense(pos)
    assert bool(dense.abs().gt(1e-3).any())  # some pairs overlap
    torch.testing.assert_close(physics._contact_forces_pairwise(pos), dense, atol=1e-12, rtol=0)
    torch.testing.assert_close(physics.contact_forces(pos), dense, atol=0, rtol=0)


# ----------------------------------------------------------------------------- PettingZoo

DISCRETE_ACTIONS = {
    "2.7": 2.7,
    "'2'": "2",
    "3.0": 3.0,
    "np.float64(2.0)": np.float64(2.0),
    "np.array(2.0)": np.array(2.0),
    "np.array([2])": np.array([2]),
    "np.array([[2]])": np.array([[2]]),
    "np.bool_(True)": np.bool_(True),
    "np.uint64(2)": np.uint64(2),
    "torch.tensor(2)": torch.tensor(2),
    "None": None,
    "[2]": [2],
    "-1": -1,
    "5": 5,
    "2**70": 2**70,
    # Accepted by mpe2 (gymnasium's Discrete.contains), so by us too.
    "2": 2,
    "4": 4,
    "True": True,
    "np.int64(2)": np.int64(2),
    "np.int8(2)": np.int8(2),
    "np.array(2)": np.array(2),
}


def _step_raises(env, agent: str, value: object) -> BaseException | None:
    env.reset(seed=0)
    actions: dict[str, object] = {a: 0 for a in env.agents}
    actions[agent] = value
    try:
        with np.errstate(all="ignore"):
            env.step(actions)
    except Exception as exc:
        return exc
    return None


@pytest.mark.parametrize("value", list(DISCRETE_ACTIONS.values()), ids=list(DISCRETE_ACTIONS))
def test_parallel_env_discrete_actions_as_strict_as_mpe2(value: object) -> None:
    _sc, ref = mpe2_env("cooperative_navigation", False)
    ours = make_parallel_env("cooperative_navigation", seed=0, continuous_actions=False)
    ref_error = _step_raises(ref, "agent_1", value)
    our_error = _step_raises(ours, "agent_1", value)
    assert (our_error is None) == (ref_error is None), (ref_error, our_error)
    if our_error is not None:
        assert isinstance(our_error, ValueError), repr(our_error)
        message = str(our_error)
        assert "\n" not in message
        assert "'agent_1'" in message and "[0, 4]" in message
        assert repr(value).splitlines()[0] in message


# ----------------------------------------------------------------------------- scripted


# (scripted value, what the message must quote)
BAD_SCRIPTED = {
    "str": ("random", "'random'"),
    "list": (["agent_0"], "['agent_0']"),
    "int": (3, "got 3"),
    "value_int": ({"agent_0": 3}, "got 3"),
    "value_list": ({"agent_0": ["random"]}, "got ['random']"),
}


@pytest.mark.parametrize("case", list(BAD_SCRIPTED))
def test_bad_scripted_option(case: str) -> None:
    scripted, quoted = BAD_SCRIPTED[case]
    for build in (
        lambda: make_vec_env("predator_prey", 2, scripted=scripted),
        lambda: make_parallel_env("cooperative_navigation", scripted=scripted),
    ):
        with pytest.raises(ValueError, match="option 'scripted'") as info:
            build()
        message = str(info.value)
        assert "\n" not in message and quoted in message, message
        assert "'random'" in message and "callable" in message, message


@pytest.mark.parametrize("case", ["str", "int", "value_int", "value_list"])
def test_bad_scripted_option_of_wrapped_pettingzoo(case: str) -> None:
    from mpe2 import simple_spread_v3

    scripted, quoted = BAD_SCRIPTED[case]
    with pytest.raises(ValueError, match="scripted") as info:
        PettingZooVecEnv(simple_spread_v3.parallel_env, 1, scripted=scripted)
    message = str(info.value)
    assert "\n" not in message and quoted in message and "'random'" in message, message


# ----------------------------------------------------------------------------- action shapes


def _bad_batches(e: int, agents: Sequence[str], continuous: bool) -> dict[str, object]:
    width = (5,) if continuous else ()
    zeros = torch.zeros if continuous else (lambda *s: torch.zeros(*s, dtype=torch.long))
    return {
        "python_int": 2,
        "0d_tensor": torch.tensor(2),
        "wrong_shape": zeros(e, len(agents) - 1, *width),
        "missing_action_dim": zeros(e, len(agents)) if continuous else zeros(e, len(agents), 1),
        "per_agent_int": dict.fromkeys(agents, 2),
        "per_agent_0d": {a: torch.tensor(1) for a in agents},
        "per_agent_wrong_envs": {a: zeros(e + 1, *width) for a in agents},
        "per_agent_one_bad": {
            a: zeros(e, *width) if i else zeros(e, 2, *width) for i, a in enumerate(agents)
        },
    }


@pytest.mark.parametrize("continuous", [False, True], ids=["discrete", "continuous"])
@pytest.mark.parametrize(
    "case",
    [
        "python_int",
        "0d_tensor",
        "wrong_shape",
        "missing_action_dim",
        "per_agent_int",
        "per_agent_0d",
        "per_agent_wrong_envs",
        "per_agent_one_bad",
    ],
)
def test_ill_shaped_actions(case: str, continuous: bool) -> None:
    e = 4
    env = make_vec_env("predator_prey", e, seed=0, continuous_actions=continuous)
    n = env.num_agents
    bad = _bad_batches(e, env.agents, continuous)[case]
    with pytest.raises(ValueError) as info:
        env.step(bad)
    message = str(info.value)
    assert "\n" not in message
    if case.startswith("per_agent"):
        want = [e, 5] if continuous else [e]
        assert f"= {want}" in message and "'adversary_" in message, message
    else:
        want = [e, n, 5] if continuous else [e, n]
        assert f"= {want}" in message, message
    assert "got [" in message
    # The env still steps with well-formed actions afterwards.
    good = torch.rand(e, n, 5) if continuous else torch.zeros(e, n, dtype=torch.long)
    env.step(good)
    env.step({a: good[:, i] for i, a in enumerate(env.agents)})


# ------------------------------------------------------------------ the compiled step
def _random_actions(env, steps: int, seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    if env.continuous_actions:
        return [torch.rand((env.num_envs, env.num_agents, 5), generator=g) for _ in range(steps)]
    return [torch.randint(0, 5, (env.num_envs, env.num_agents), generator=g) for _ in range(steps)]


def test_compiled_step_redoes_a_non_finite_world_eagerly(monkeypatch):
    """The compiled step leaves out the physics' NaN confinement; a world whose next
    state is non-finite is stepped again by the eager code, which gives mpe2's answer
    (here: a fake compiled step, the fused graph's code run eagerly, that always returns
    a NaN world, so every step takes that path; the scripted prey's draw is not redone)."""
    env = make_vec_env("predator_prey", 4, seed=0, compile=True)
    ref = make_vec_env("predator_prey", 4, seed=0)
    calls = []

    def nan_step(pos, vel, t, actions, *scripted):
        calls.append(1)
        out, flags = env._fused_step(pos, vel, t, actions, scripted)
        assert not flags[2]  # the world itself is finite ...
        flags = flags.clone()
        flags[2] = True  # ... but the step is told otherwise
        return (out[0] * float("nan"), *out[1:], flags)

    monkeypatch.setattr(env, "_compiled_step", nan_step)
    for a in _random_actions(env, 30):
        got, want = env.step(a), ref.step(a)
        assert torch.equal(got.obs, want.obs) and torch.equal(got.reward, want.reward)
    assert len(calls) == 30


@pytest.mark.parametrize("continuous", [True, False])
def test_compiled_step_checks_action_values_in_its_graph(monkeypatch, continuous):
    """The compiled step checks the actions' values inside its graph (one flag read per
    step) and reports what eager reports: NaN and out-of-range discrete actions are an
    error before the world changes, out-of-range continuous ones are clipped with one
    warning (the fused graph run eagerly stands in for the compiled one)."""
    env = make_vec_env("predator_prey", 4, seed=0, continuous_actions=continuous, compile=True)
    ref = make_vec_env("predator_prey", 4, seed=0, continuous_actions=continuous)

    def fused(pos, vel, t, actions, *scripted):
        out, flags = env._fused_step(pos, vel, t, actions, scripted)
        return (*out, flags)

    monkeypatch.setattr(env, "_compiled_step", fused)
    n = env.num_agents
    if continuous:
        bad = torch.rand(4, n, 5)
        bad[1, 0, 2] = float("nan")
        before = env.pos.clone()
        with pytest.raises(ValueError, match="contain NaN"):
            env.step(bad)
        assert torch.equal(env.pos, before)
        wide = torch.rand(4, n, 5) * 3 - 1
        with pytest.warns(UserWarning, match="clipped"):
            got = env.step(wide)
        with pytest.warns(UserWarning, match="clipped"):
            want = ref.step(wide)
        torch.testing.assert_close(got.obs, want.obs)
    else:
        bad = torch.zeros(4, n, dtype=torch.long)
        bad[2, 1] = 7
        with pytest.raises(ValueError, match=r"must be in \[0, 4\], got values in \[0, 7\]"):
            env.step(bad)
        with pytest.raises(ValueError, match=r"must be in \[0, 4\]"):
            ref.step(bad)
    # A refused step changed nothing, the scripted prey's random stream included.
    good = _random_actions(env, 3, seed=5)
    for a in good:
        got, want = env.step(a), ref.step(a)
        torch.testing.assert_close(got.obs, want.obs)


def test_compile_env_is_refused_for_pettingzoo_envs():
    from mira_marl.training.config import TrainConfig

    cfg = TrainConfig.from_settings(
        {"env": "mpe2.simple_spread_v3:parallel_env", "system.compile_env": True}
    )
    with pytest.raises(ValueError, match=r"system\.compile_env"):
        cfg.validate()


@pytest.mark.slow
@pytest.mark.parametrize(
    "scenario, continuous", [("predator_prey", True), ("cooperative_navigation", False)]
)
def test_compiled_step_matches_eager(scenario, continuous):
    """The compiled step (one TorchInductor graph): the same trajectories, resets and
    rewards as eager to float rounding, over 60 steps (two resets)."""
    eager = make_vec_env(scenario, 8, seed=3, continuous_actions=continuous)
    comp = make_vec_env(scenario, 8, seed=3, continuous_actions=continuous, compile=True)
    for i, a in enumerate(_random_actions(eager, 60, seed=1)):
        # Every other step the actions come as a strided view (as the runner's do).
        b = a.transpose(0, 1).contiguous().transpose(0, 1) if i % 2 else a
        want, got = eager.step(a), comp.step(b)
        torch.testing.assert_close(got.obs, want.obs, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(got.reward, want.reward, rtol=1e-5, atol=1e-5)
        assert torch.equal(got.truncated, want.truncated)
