"""Our batched MPE and MASAC against peer libraries (mpe2, JaxMARL, VMAS, BenchMARL).

    python benchmarks/peers.py [--quick] [--only env|train] [--impls NAME ...]
        [--sizes E ...] [--seconds S] [--repeats 3] [--episodes N] [--last 500] [--core N]

The process pins itself to one core (``--core``, default the last one it may use; its
training subprocesses inherit it), runs torch with one thread and XLA with one thread
(``XLA_FLAGS``, set before jax is imported).

**Env part** (``--only env``): env steps/s of simple_tag (our ``predator_prey``) and
simple_spread (``cooperative_navigation``) at E = 1, 8, 32, 1024, 4096 parallel envs,
continuous actions drawn before timing; a vector step of E envs counts E env steps.

* ``mira``: ``make_vec_env(name, E)``, eager; ``mira-compiled``: ``compile=True``
  (``benchmarks/env_throughput.py`` times both the same way); ``mira-rollout``: the
  compiled env's ``rollout`` of 100 pre-drawn action steps per call, as JaxMARL's scan
  (compiled graphs of ``ROLLOUT_UNROLL`` steps, chained inside the call);
* ``mpe2``: E copies of the PettingZoo parallel env stepped in a Python loop, only up
  to ``--mpe2-max`` (32) copies: its rate per env does not change with E;
* ``jaxmarl``: ``jit(vmap(env.step))`` over E envs inside a ``jax.lax.scan`` of 100
  steps per call (MPE_simple_tag_v3 / MPE_simple_spread_v3, auto-reset inside ``step``);
  the scan sums the observations and rewards, so XLA cannot drop them as unused;
* ``vmas``: VMAS's ``simple_tag`` / ``simple_spread`` with E batched envs on CPU torch,
  reset every 25 steps (VMAS does not reset by itself).

Every implementation is built and warmed up (compiled) first; the time of its first
call is printed as its compile time. Then ``--repeats`` interleaved rounds time each one
for ``--seconds``; the table has the medians and ours / the best peer at each E.

**Training part** (``--only train``): ``mira train --algo masac --env
cooperative_navigation`` (our defaults) against BenchMARL's MASAC on PettingZoo's
simple_spread (mpe2) with BenchMARL's own defaults for that task, except ``max_cycles =
25`` (its task default is 100), a frame budget of ``--episodes`` x 25 and no loggers
(nor the evaluation videos they would be sent); one seed each,
run one after the other as subprocesses on the same core. Returns are per episode,
summed over time and over the three agents for both (BenchMARL logs the mean over
agents; here its per-agent episode rewards are summed instead); each agent's reward is
mpe2's, ``local_ratio = 0.5`` in both. Reported: training episodes/s (the training
loop's own wall time, evaluations included, without process start) and the mean return
of the last ``--last`` training episodes.

A peer that is not installed is skipped with a one-line message; the rest still runs.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.metadata
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

#: Our scenario name -> (mpe2 module, JaxMARL env id, VMAS scenario).
SCENARIOS = {
    "predator_prey": ("simple_tag_v3", "MPE_simple_tag_v3", "simple_tag"),
    "cooperative_navigation": ("simple_spread_v3", "MPE_simple_spread_v3", "simple_spread"),
}
SIZES = (1, 8, 32, 1024, 4096)
QUICK_SIZES = (1, 32, 1024)
OURS = ("mira", "mira-compiled", "mira-rollout")
RATIO = {"mira": "eager/best", "mira-compiled": "compiled/best", "mira-rollout": "rollout/best"}
ROLLOUT_STEPS = 100  # steps per ``rollout`` call, as JaxMARL's scan
ROLLOUT_UNROLL = 10  # steps per compiled graph of ``rollout`` (its compile time grows with it)
PEERS = ("mpe2", "jaxmarl", "vmas")
EPISODE = 25  # steps per episode everywhere (mpe2's max_cycles)
XLA_ONE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"

#: Peer -> (modules it needs, install hint).
NEEDS = {
    "mpe2": (("mpe2",), "pip install 'mira-marl[mpe2]'"),
    "jaxmarl": (("jax", "jaxmarl"), "pip install jaxmarl"),
    "vmas": (("vmas",), "pip install vmas"),
    "benchmarl": (("benchmarl", "mpe2"), "pip install benchmarl 'mira-marl[mpe2]'"),
}


def missing(peer: str) -> str | None:
    """A one-line message when ``peer`` cannot be imported here, else None."""
    modules, hint = NEEDS[peer]
    absent = [m for m in modules if importlib.util.find_spec(m) is None]
    if not absent:
        return None
    return f"{peer} not installed ({', '.join(absent)} missing): {hint} (see docs/environments.md)"


def version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "-"


def pin_to_one_core(core: int | None) -> str:
    """Pin this process (and the subprocesses it starts) to one core, where it can."""
    if not hasattr(os, "sched_setaffinity"):
        return "not pinned (no sched_setaffinity here)"
    allowed = sorted(os.sched_getaffinity(0))
    core = allowed[-1] if core is None else core
    if core not in allowed:
        raise SystemExit(f"--core {core}: not one of this process's cores {allowed}")
    os.sched_setaffinity(0, {core})
    return f"pinned to core {core}"


# -- env steppers: build(scenario, E) -> (run, compile_s); run() steps and returns env steps


def build_mira(scenario: str, num_envs: int, compiled: bool) -> tuple[Callable[[], int], float]:
    from mira_marl.envs import make_vec_env

    env = make_vec_env(scenario, num_envs, seed=0, compile=compiled)
    env.reset()
    gen = torch.Generator().manual_seed(0)
    acts = torch.rand((16, num_envs, env.num_agents, env.action_dim), generator=gen)
    t0 = time.perf_counter()
    env.step(acts[0])  # a compiled env compiles its graph here
    first = time.perf_counter() - t0
    for i in range(30):  # warm-up, includes auto-resets
        env.step(acts[i % 16])

    def run() -> int:
        for i in range(16):
            env.step(acts[i])
        return 16 * num_envs

    return run, first


def build_mira_rollout(scenario: str, num_envs: int) -> tuple[Callable[[], int], float]:
    """The compiled env's ``rollout`` of ``ROLLOUT_STEPS`` pre-drawn steps per call."""
    from mira_marl.envs import make_vec_env

    env = make_vec_env(scenario, num_envs, seed=0, compile=True)
    env.reset()
    gen = torch.Generator().manual_seed(0)
    shape = (ROLLOUT_STEPS, num_envs, env.num_agents, env.action_dim)
    acts = torch.rand(shape, generator=gen)  # [K, E, N, 5]
    t0 = time.perf_counter()
    out = env.rollout(acts, unroll=ROLLOUT_UNROLL)  # compiles its graph here
    first = time.perf_counter() - t0
    if not out.fused:
        raise RuntimeError(f"{scenario}: rollout did not run as compiled graphs")

    def run() -> int:
        env.rollout(acts, unroll=ROLLOUT_UNROLL)
        return ROLLOUT_STEPS * num_envs

    run()  # warm-up
    return run, first


def build_mpe2(scenario: str, num_envs: int) -> tuple[Callable[[], int], float]:
    module = importlib.import_module(f"mpe2.{SCENARIOS[scenario][0]}")
    envs = [module.parallel_env(continuous_actions=True) for _ in range(num_envs)]
    for i, env in enumerate(envs):
        env.reset(seed=i)
    agents = list(envs[0].possible_agents)
    rng = np.random.default_rng(0)
    acts = [
        {
            ag: a
            for ag, a in zip(agents, rng.random((len(agents), 5), dtype=np.float32), strict=True)
        }
        for _ in range(EPISODE)
    ]

    def run() -> int:
        for t in range(EPISODE):
            for env in envs:
                env.step(acts[t])
        for env in envs:
            env.reset()
        return EPISODE * num_envs

    run()
    return run, 0.0


@contextlib.contextmanager
def quiet_stdout():
    """Send what is written to file descriptor 1 meanwhile to /dev/null."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            yield
            sys.stdout.flush()
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def build_jaxmarl(
    scenario: str, num_envs: int, steps: int = 100
) -> tuple[Callable[[], int], float]:
    import jax
    import jax.numpy as jnp

    with quiet_stdout():  # importing its envs prints a banner
        import jaxmarl

        env = jaxmarl.make(SCENARIOS[scenario][1], action_type="Continuous")
    agents = list(env.agents)
    dims = [env.action_space(ag).shape[0] for ag in agents]
    key = jax.random.PRNGKey(0)
    key, k_reset, k_act = jax.random.split(key, 3)
    _, state = jax.jit(jax.vmap(env.reset))(jax.random.split(k_reset, num_envs))
    acts = [
        jax.random.uniform(k, (steps, num_envs, d))
        for k, d in zip(jax.random.split(k_act, len(agents)), dims, strict=True)
    ]

    @jax.jit
    def rollout(key, state, acc, acts):
        def body(carry, a):
            key, state, acc = carry
            key, sub = jax.random.split(key)
            actions = dict(zip(agents, a, strict=True))
            obs, state, rew, _, _ = jax.vmap(env.step)(
                jax.random.split(sub, num_envs), state, actions
            )
            acc = (
                acc + sum(jnp.sum(o) for o in obs.values()) + sum(jnp.sum(r) for r in rew.values())
            )
            return (key, state, acc), None

        (key, state, acc), _ = jax.lax.scan(body, (key, state, acc), acts)
        return key, state, acc

    carry = [key, state, jnp.float32(0.0)]
    t0 = time.perf_counter()
    jax.block_until_ready(rollout(*carry, acts))
    first = time.perf_counter() - t0

    def run() -> int:
        carry[:] = rollout(*carry, acts)
        jax.block_until_ready(carry)
        return steps * num_envs

    run()
    return run, first


def build_vmas(scenario: str, num_envs: int) -> tuple[Callable[[], int], float]:
    import vmas

    env = vmas.make_env(
        SCENARIOS[scenario][2],
        num_envs=num_envs,
        device="cpu",
        continuous_actions=True,
        max_steps=EPISODE,
        seed=0,
    )
    env.reset()
    gen = torch.Generator().manual_seed(0)
    acts = [
        [
            (torch.rand((num_envs, env.get_agent_action_size(ag)), generator=gen) * 2 - 1)
            * ag.action.u_range
            for ag in env.agents
        ]
        for _ in range(EPISODE)
    ]

    def run() -> int:
        for t in range(EPISODE):
            env.step(acts[t])
        env.reset()
        return EPISODE * num_envs

    run()
    return run, 0.0


def build(impl: str, scenario: str, num_envs: int) -> tuple[Callable[[], int], float]:
    if impl == "mira-rollout":
        return build_mira_rollout(scenario, num_envs)
    if impl in OURS:
        return build_mira(scenario, num_envs, compiled=impl == "mira-compiled")
    return {"mpe2": build_mpe2, "jaxmarl": build_jaxmarl, "vmas": build_vmas}[impl](
        scenario, num_envs
    )


def rate(run: Callable[[], int], seconds: float) -> float:
    steps, start = 0, time.perf_counter()
    while True:
        steps += run()
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return steps / elapsed


def env_part(
    impls: list[str], sizes: list[int], seconds: float, repeats: int, mpe2_max: int
) -> None:
    print(
        f"\nenv steps/s, continuous actions, medians of {repeats} interleaved repeats of "
        f"{seconds:g} s (a vector step of E envs counts E env steps)"
    )
    cols = [*impls, "best peer", *(RATIO[o] for o in OURS if o in impls)]
    peers = [i for i in impls if i in PEERS]
    head = f"{'scenario':<24}{'E':>6}" + "".join(f"{c:>15}" for c in cols)
    print(head)
    compile_s: dict[tuple[str, int], dict[str, float]] = {}
    for scenario in SCENARIOS:
        for e in sizes:
            runs = {}
            for impl in impls:
                if impl == "mpe2" and e > mpe2_max:
                    continue
                runs[impl], compile_s.setdefault((scenario, e), {})[impl] = build(impl, scenario, e)
            got: dict[str, list[float]] = {impl: [] for impl in runs}
            for _ in range(repeats):
                for impl, run in runs.items():
                    got[impl].append(rate(run, seconds))
            med = {impl: statistics.median(r) for impl, r in got.items()}
            best = max((med[p] for p in peers if p in med), default=None)
            cells = [f"{med[i]:,.0f}" if i in med else "-" for i in impls]
            cells.append(f"{best:,.0f}" if best else "-")
            for o in OURS:
                if o in impls:
                    cells.append(f"{med[o] / best:.2f}x" if best else "-")
            print(f"{scenario:<24}{e:>6}" + "".join(f"{c:>15}" for c in cells), flush=True)
    if "mpe2" in impls and any(e > mpe2_max for e in sizes):
        print(
            f"mpe2 is stepped as a Python loop over E copies, run up to E = {mpe2_max} only "
            f"(its steps/s does not grow with E); '-' above E = {mpe2_max}"
        )
    timed = [i for i in ("mira-compiled", "mira-rollout", "jaxmarl") if i in impls]
    if timed:
        print(
            "\ncompile time, s (first call: TorchInductor graph of one step / of "
            f"{ROLLOUT_UNROLL} steps / jax.jit of the 100-step scan)"
        )
        print(f"{'scenario':<24}{'E':>6}" + "".join(f"{i:>15}" for i in timed))
        for (scenario, e), times in compile_s.items():
            cells = [f"{times[i]:.1f}" if i in times else "-" for i in timed]
            print(f"{scenario:<24}{e:>6}" + "".join(f"{c:>15}" for c in cells))


# -- training part


def train_ours(episodes: int, workdir: Path) -> dict:
    run_dir = workdir / "mira-masac"
    cmd = [
        sys.executable, "-m", "mira_marl.cli", "train", "--algo", "masac",
        "--env", "cooperative_navigation", "--seed", "0",
        "--schedule.episodes", str(episodes), "--run_dir", str(run_dir),
        "--logging.progress", "off",
    ]  # fmt: skip
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise RuntimeError(f"mira train failed:\n{out.stderr[-2000:]}")
    summary = json.loads((run_dir / "summary.json").read_text())
    lines = (run_dir / "episodes.csv").read_text().splitlines()[1:]
    returns = [float(line.split(",")[2]) for line in lines]
    return {
        "episodes": len(returns),
        "train_s": summary["wall_time_s"],
        "process_s": wall,
        "updates": summary["updates"],
        "returns": returns,
    }


def train_benchmarl(episodes: int, workdir: Path) -> dict:
    out_file = workdir / "benchmarl.json"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--benchmarl-child", str(episodes),
           str(out_file)]  # fmt: skip
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=workdir)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise RuntimeError(f"BenchMARL run failed:\n{out.stderr[-2000:]}")
    result = json.loads(out_file.read_text())
    result["process_s"] = wall
    return result


def benchmarl_child(episodes: int, out_file: str) -> None:
    """BenchMARL MASAC on mpe2's simple_spread; writes each episode's return summed over
    the agents, the training time and the number of updates to ``out_file``."""
    torch.set_num_threads(1)
    import mpe2
    import mpe2.all_modules

    # torchrl looks the task up in pettingzoo.mpe, which PettingZoo moved out to mpe2.
    sys.modules["pettingzoo.mpe"] = mpe2
    sys.modules["pettingzoo.mpe.all_modules"] = mpe2.all_modules
    for name in mpe2.all_modules.mpe_environments:
        sys.modules[f"pettingzoo.{name.replace('/', '.')}"] = importlib.import_module(
            f"mpe2.{name.split('/')[1]}"
        )

    from benchmarl.algorithms import MasacConfig
    from benchmarl.environments import PettingZooTask
    from benchmarl.experiment import Callback, Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    class EpisodeReturns(Callback):
        def __init__(self):
            super().__init__()
            self.returns: list[float] = []

        def on_batch_collected(self, batch):
            done = batch.get(("next", "done")).squeeze(-1)
            total = torch.zeros(done.shape)
            for group in self.experiment.group_map:
                # [..., n_agents, 1] -> summed over the group's agents
                total += batch.get(("next", group, "episode_reward")).sum((-2, -1))
            self.returns.extend(total[done].tolist())

    # BenchMARL pickles its callbacks by name: make this one findable at module level.
    EpisodeReturns.__qualname__ = "EpisodeReturns"
    globals()["EpisodeReturns"] = EpisodeReturns
    callback = EpisodeReturns()

    task = PettingZooTask.SIMPLE_SPREAD.get_from_yaml()
    task.config["max_cycles"] = EPISODE
    config = ExperimentConfig.get_from_yaml()
    config.max_n_frames = episodes * EPISODE
    config.loggers = []
    config.render = False
    config.create_json = False
    config.checkpoint_at_end = False
    config.save_folder = str(Path(out_file).parent)
    experiment = Experiment(
        task=task,
        algorithm_config=MasacConfig.get_from_yaml(),
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=0,
        config=config,
        callbacks=[callback],
    )
    t0 = time.perf_counter()
    experiment.run()
    train_s = time.perf_counter() - t0
    updates = experiment.n_iters_performed * config.off_policy_n_optimizer_steps
    returns = callback.returns
    Path(out_file).write_text(
        json.dumps(
            {"episodes": len(returns), "train_s": train_s, "updates": updates, "returns": returns}
        )
    )


def train_part(impls: list[str], episodes: int, last: int) -> None:
    print(
        f"\ntraining: MASAC, cooperative_navigation / simple_spread, seed 0, {episodes:,} "
        f"episodes of {EPISODE} steps, one core; return = summed over the 3 agents"
    )
    print(
        f"{'trainer':<12}{'episodes':>10}{'updates':>10}{'train s':>10}{'process s':>11}"
        f"{'episodes/s':>12}{f'return (last {last})':>20}"
    )
    with tempfile.TemporaryDirectory(prefix="peers-") as tmp:
        for name, fn in (("mira", train_ours), ("benchmarl", train_benchmarl)):
            if name not in impls:
                continue
            r = fn(episodes, Path(tmp))
            tail = r["returns"][-last:]
            print(
                f"{name:<12}{r['episodes']:>10,}{r['updates']:>10,}{r['train_s']:>10.1f}"
                f"{r['process_s']:>11.1f}{r['episodes'] / r['train_s']:>12.2f}"
                f"{statistics.fmean(tail):>20.2f}",
                flush=True,
            )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sizes and budgets (minutes)")
    parser.add_argument("--only", choices=("env", "train"), help="run one part only")
    every = [*OURS, *PEERS, "benchmarl"]
    parser.add_argument(
        "--impls", nargs="+", choices=every, default=every, help="what to measure (default: all)"
    )
    parser.add_argument("--sizes", type=int, nargs="+", help=f"E values (default {SIZES})")
    parser.add_argument("--seconds", type=float, help="time per measurement (default 1, quick 0.3)")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved rounds (default 3)")
    parser.add_argument("--mpe2-max", type=int, default=32, help="largest E for mpe2's loop")
    parser.add_argument(
        "--episodes", type=int, help="training episodes each (default 5000, quick 240)"
    )
    parser.add_argument("--last", type=int, help="episodes the return is averaged over (500)")
    parser.add_argument("--core", type=int, help="the core to pin to (default: the last one)")
    parser.add_argument(
        "--benchmarl-child", nargs=2, metavar=("EPISODES", "OUT"), help=argparse.SUPPRESS
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    # Before anything imports jax (only the JaxMARL steppers do): one XLA thread.
    if XLA_ONE_THREAD not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {XLA_ONE_THREAD}".strip()
    if args.benchmarl_child:
        benchmarl_child(int(args.benchmarl_child[0]), args.benchmarl_child[1])
        return 0
    sizes = args.sizes or list(QUICK_SIZES if args.quick else SIZES)
    seconds = args.seconds or (0.3 if args.quick else 1.0)
    episodes = args.episodes or (240 if args.quick else 5000)
    last = min(args.last or (100 if args.quick else 500), episodes)

    pinned = pin_to_one_core(args.core)
    print(
        f"{pinned}; torch {torch.__version__} ({torch.get_num_threads()} thread), "
        f"XLA_FLAGS={os.environ['XLA_FLAGS']!r}"
    )
    impls = []
    for impl in dict.fromkeys(args.impls):
        why = missing(impl) if impl in NEEDS else None
        if why:
            print(why)
        else:
            impls.append(impl)
    versions = {"mira-marl": version("mira-marl")}
    versions.update({p: version(p) for p in (*PEERS, "benchmarl") if p in impls})
    if "mpe2" in impls or "benchmarl" in impls:
        versions["pettingzoo"] = version("pettingzoo")
    if "jaxmarl" in impls:
        versions.update(jax=version("jax"), jaxlib=version("jaxlib"))
    if "benchmarl" in impls:
        versions.update(torchrl=version("torchrl"), tensordict=version("tensordict"))
    print("versions: " + ", ".join(f"{k} {v}" for k, v in versions.items()))
    if args.only != "train":
        env_part(
            [i for i in impls if i in (*OURS, *PEERS)], sizes, seconds, args.repeats, args.mpe2_max
        )
    if args.only != "env":
        train_part([i for i in impls if i in ("mira", "benchmarl")], episodes, last)
    return 0


if __name__ == "__main__":
    sys.exit(main())
