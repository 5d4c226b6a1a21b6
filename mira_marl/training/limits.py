"""Sizes checked before a run starts.

A setting typed with a few zeros too many should fail in one line that names it, before
anything is allocated, not as an allocator traceback minutes later (or a machine that
swaps itself to a standstill). The bounds of the counts users type live in
``defaults``, below the config that checks them; ``check_run_memory`` adds up what a
training run will hold (the replay buffer from its exact tensor shapes, the networks
with their gradients and Adam moments, the training and evaluation env batches, an
update batch) and refuses a run that needs more than the machine has available. The estimate leaves out what the
process already holds and the short-lived activations of an update, so it is a lower
bound: a run that passes can still be tight, one that fails cannot fit.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import IO, Any

from mira_marl.algos.base import EnvSpec
from mira_marl.core.buffers import ReplayBuffer, storage_nbytes

# The bounds of typed counts (``defaults``), which the report and others import from here.
from mira_marl.core.defaults import (  # noqa: F401
    MAX_BOOTSTRAP,
    MAX_EPISODES,
    MAX_RENDER_STEPS,
    check_int_range,
)
from mira_marl.core.errors import UserError
from mira_marl.training.build import build_algorithm, build_envs, replay_capacity
from mira_marl.training.config import ALGORITHMS

#: An ETA longer than this gets a warning once it is measured.
ETA_WARN_S = 7 * 24 * 3600.0


def human_bytes(n: float) -> str:
    """``2.3 TB``, ``21 GB``: decimal units, two significant figures (an estimate)."""
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1000 or unit == "PB":
            return f"{n:.1f} {unit}" if abs(n) < 10 and unit != "B" else f"{n:.0f} {unit}"
        n /= 1000
    raise AssertionError("unreachable")


def human_duration(seconds: float) -> str:
    """``"3.2 days"``, ``"1.8 years"``: the unit that reads best for a long ETA."""
    for unit, size in (("years", 365.25 * 86400), ("days", 86400.0), ("hours", 3600.0)):
        if seconds >= size:
            return f"{seconds / size:,.1f} {unit}"
    return f"{seconds / 60:.0f} minutes"


def available_memory(device: str = "cpu") -> tuple[int, str] | None:
    """Bytes that new allocations on ``device`` can take, and what that number is (for
    the message); None where it cannot be read (then nothing is refused).

    CPU: ``MemAvailable`` of ``/proc/meminfo`` (Linux: free memory plus the page cache
    the kernel can drop); elsewhere the machine's physical memory, a looser bound that
    still catches sizes no machine holds. CUDA: the device's free memory."""
    if device.startswith("cuda"):
        try:
            import torch

            free, _ = torch.cuda.mem_get_info(torch.device(device))
            return int(free), f"free on {device}"
        except Exception:  # no driver, or no such device: the device check reports it
            return None
    if device != "cpu":  # MPS shares the machine's memory in ways torch does not report
        return None
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024, "available"
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"), "in all"
    except (AttributeError, OSError, ValueError):
        return None


@dataclass
class MemoryPart:
    """One thing a run holds: what it is, its bytes, the setting that sizes it and, where
    it grows linearly with that setting, the bytes per unit (to say what would fit)."""

    what: str
    nbytes: int
    setting: str
    """The setting as ``name=value``, e.g. ``schedule.buffer_size=1000000``."""
    detail: str = ""
    """How the bytes come about, e.g. ``1,000,000 transitions of 1,116 bytes``."""
    name: str = ""
    """The setting's name alone (for the allowed maximum), if it scales linearly."""
    per_unit: int = 0
    """Bytes per unit of the setting (0: not linear)."""


def check_memory(parts: Sequence[MemoryPart], available: tuple[int, str] | None) -> None:
    """Refuse, in one line, parts that together need more than ``available``: the line
    names the largest part's setting, its estimate, the total and what the machine has,
    and where the part scales with its setting, the largest value that would fit."""
    if available is None:
        return
    free, kind = available
    total = sum(p.nbytes for p in parts)
    if total <= free:
        return
    worst = max(parts, key=lambda p: p.nbytes)
    message = (
        f"{worst.setting} needs about {human_bytes(worst.nbytes)} for {worst.what}"
        + (f" ({worst.detail})" if worst.detail else "")
        + f"; the run needs about {human_bytes(total)} in all and this machine has "
        f"{human_bytes(free)} {kind}"
    )
    if worst.per_unit and worst.name:
        room = free - (total - worst.nbytes)
        fits = room // worst.per_unit if room > 0 else 0
        message += (
            f"; allowed here: {worst.name} up to about {fits:,}"
            if fits >= 1
            else f"; the rest of the run leaves no room for {worst.what}"
        )
    raise UserError(message)


class EtaWatch:
    """Warns once, on stderr, when the measured rate says the rest of the budget takes
    longer than ``limit_s``. No rate is known before training starts, and the random
    warm-up runs far faster than training, so the rate is measured over the first
    ``after_s`` seconds of learning (and at least one finished batch of episodes)."""

    after_s: float = 30.0

    def __init__(
        self,
        total_episodes: int,
        limit_s: float = ETA_WARN_S,
        stream: IO[str] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.total, self.limit_s = total_episodes, limit_s
        self.stream, self.clock = stream, clock
        self.start: tuple[float, int] | None = None
        self.done = False
        self.warning: str | None = None

    def update(self, episodes: int, warmup: bool) -> None:
        if self.done or warmup:
            return
        now = self.clock()
        if self.start is None:
            self.start = (now, episodes)
            return
        t0, ep0 = self.start
        if now - t0 < self.after_s or episodes <= ep0:
            return
        self.done = True  # one measurement, one warning at most
        rate = (episodes - ep0) / (now - t0)
        eta = max(self.total - episodes, 0) / rate
        if eta > self.limit_s:
            self.warning = (
                f"mira: warning: at the rate measured so far ({rate:.3g} episodes/s) the "
                f"remaining {self.total - episodes:,} of schedule.episodes={self.total} take "
                f"about {human_duration(eta)}, more than {human_duration(self.limit_s)}; "
                "stop it (Ctrl-C checkpoints) and lower schedule.episodes if that was not meant"
            )
            print(self.warning, file=self.stream or sys.stderr, flush=True)


# ------------------------------------------------------------------ a training run
def _deferred_build(build: Callable[[], Any], limit: int = 1 << 26) -> Any:
    """Call ``build`` with every tensor factory call of ``limit`` bytes or more made on
    the meta device (shape and dtype, no memory), and ``Tensor.to`` leaving such tensors
    where they are. A network of 10^10 parameters is then "built" in milliseconds, with
    its exact parameter count, and nothing of it allocated; everything small is built
    for real, so a normal-sized algorithm comes out complete."""
    import torch
    from torch.overrides import TorchFunctionMode

    factories = {torch.empty, torch.zeros, torch.ones, torch.full, torch.rand, torch.randn}

    class MetaAbove(TorchFunctionMode):
        def __torch_function__(self, func, types, args=(), kwargs=None):
            kwargs = kwargs or {}
            if func in factories:
                probe = func(*args, **{**kwargs, "device": "meta"})
                if probe.numel() * probe.element_size() >= limit:
                    return probe
            elif func is torch.Tensor.to and args and getattr(args[0], "is_meta", False):
                return args[0]
            return func(*args, **kwargs)

    with MetaAbove():
        return build()


def _width_settings(cfg: Any) -> str:
    """The network-width settings that differ from their defaults, e.g.
    ``masac.hidden=(100000, 100000)`` (or the algorithm's name where none do)."""
    groups = [ALGORITHMS[cfg.algo].config_field]
    if _batch_field(cfg).startswith("masac."):  # MASAC's actors and critics underneath
        groups = list(dict.fromkeys([*groups, "masac"]))
    out = []
    for g in groups:
        own = getattr(cfg, g)
        default = type(own)()
        for f in dataclasses.fields(own):
            if "hidden" in f.name and getattr(own, f.name) != getattr(default, f.name):
                out.append(f"{g}.{f.name}={getattr(own, f.name)}")
    return ", ".join(out) or f"the {cfg.algo} networks"


def run_memory_parts(cfg: Any, seeds_in_process: int = 1) -> tuple[list[MemoryPart], Any]:
    """What a training run of ``cfg`` will hold, part by part, without allocating it:
    one env (for the shapes) and the algorithm built with its large tensors deferred
    (``_deferred_build``); the global torch random state is left as it was, so the run
    that follows initialises exactly as it would have. ``seeds_in_process``: a
    seed-batched process holds that many runs and a stacked copy of their networks.
    Also returns the ``EnvSpec`` read from that env, which is the run's own (it does not
    depend on the number of envs), so the run need not derive it again."""
    import torch

    sched, s = cfg.schedule, seeds_in_process
    env = build_envs(cfg, 1, cfg.seed)  # the scenario's shapes (its counts are checked here)
    spec = EnvSpec.from_env(env)
    rng = torch.get_rng_state()
    try:
        algo = _deferred_build(lambda: build_algorithm(cfg, spec))
    finally:
        torch.set_rng_state(rng)
    params = sum(p.numel() * p.element_size() for p in algo.parameters())
    trainable = sum(p.numel() * p.element_size() for p in algo.parameters() if p.requires_grad)
    buffers = sum(b.numel() * b.element_size() for b in algo.buffers())
    count = sum(p.numel() for p in algo.parameters())
    networks = (2 * s if s > 1 else 1) * (params + buffers + 3 * trainable)

    capacity = replay_capacity(cfg, algo)
    model_spec = algo.model_data_spec() if algo.capabilities.model_data else None
    extras = dict(algo.replay_extras())
    if model_spec is not None:
        extras["episode_step"] = ((), torch.long)
    replay, row = _replay_part(cfg, env, capacity, extras, s)
    # One env's step: a row without the algorithm's extras (observations and states
    # before and after, actions, rewards), counted twice: the env's own tensors and the
    # policy's inputs and activations while it acts.
    per_env = 2 * ReplayBuffer.nbytes_for_env(env, 1, 1)
    parts = [
        replay,
        MemoryPart(
            "the networks, their gradients and Adam moments",
            # A seed batch also holds the stacked copy of its seeds' networks.
            networks,
            _width_settings(cfg),
            f"{count:,} parameters",
        ),
        MemoryPart(
            "the evaluation batch",
            s * cfg.logging.eval_episodes * per_env,
            f"logging.eval_episodes={cfg.logging.eval_episodes}",
            f"{cfg.logging.eval_episodes:,} envs stepped at once, about {per_env:,} bytes each",
            "logging.eval_episodes",
            s * per_env,
        ),
        MemoryPart(
            "the training envs",
            s * sched.num_envs * per_env,
            f"schedule.num_envs={sched.num_envs}",
            f"about {per_env:,} bytes each",
            "",  # num_envs also sizes the buffer: no single maximum to give
        ),
    ]
    batch = _update_batch_part(cfg, algo, capacity, row, s)
    if batch is not None:
        parts.append(batch)
    if model_spec is not None:
        parts.append(_model_buffer_part(cfg, env, model_spec, s))
    return parts, spec


def _replay_part(
    cfg: Any, env: Any, capacity: int, extras: dict[str, Any], s: int
) -> tuple[MemoryPart, int]:
    """The replay buffer of ``capacity`` transitions, and the bytes of one of them."""
    sched = cfg.schedule
    steps = -(-capacity // sched.num_envs)  # the buffer's own rounding to whole vector steps
    replay = ReplayBuffer.nbytes_for_env(env, capacity, sched.num_envs, extra=extras)
    row = replay // (steps * sched.num_envs)
    run_steps = (sched.rounded_episodes() + sched.num_envs) * sched.max_cycles
    capped = sched.buffer_size > run_steps and capacity < sched.buffer_size
    part = MemoryPart(
        "the replay buffer",
        s * replay,
        f"schedule.buffer_size={sched.buffer_size}",
        f"{steps * sched.num_envs:,} transitions of {row:,} bytes"
        + (f", capped at the run's {run_steps:,} env steps" if capped else ""),
        "schedule.buffer_size" if not capped else "",
        s * row,
    )
    return part, row


def _update_batch_part(cfg: Any, algo: Any, capacity: int, row: int, s: int) -> MemoryPart | None:
    """One update's batch of ``row``-byte transitions; None where none is ever drawn."""
    batch = getattr(algo, "batch_size", 0)
    if not batch or batch > capacity:  # a batch larger than the buffer is never drawn
        return None
    window = max(getattr(algo, "window_length", 0), 1)
    field = _batch_field(cfg)
    return MemoryPart(
        "an update batch",
        s * batch * window * row,
        f"{field}={batch}",
        f"{batch:,} transitions" + (f" x {window}-step windows" if window > 1 else ""),
        field,
        s * window * row,
    )


def _model_buffer_part(cfg: Any, env: Any, model_spec: Any, s: int) -> MemoryPart:
    """The model-data buffer of an algorithm that trains on model rollouts."""
    group = ALGORITHMS[cfg.algo].config_field
    model = storage_nbytes(
        (model_spec.buffer_size,),
        env.num_agents,
        env.obs_dim,
        env.state_dim,
        env.action_dim,
        env.continuous_actions,
        extra=model_spec.extra,
    )
    return MemoryPart(
        "the model buffer",
        s * model,
        f"{group}.model_buffer_size={model_spec.buffer_size}",
        f"{model_spec.buffer_size:,} model transitions",
        f"{group}.model_buffer_size",
        s * model // max(model_spec.buffer_size, 1),
    )


def check_run_memory(cfg: Any, seeds_in_process: int = 1) -> Any:
    """Refuse ``cfg`` in one line if its run cannot fit in the memory of its device
    (``run_memory_parts`` against ``available_memory``); returns the run's ``EnvSpec``."""
    parts, spec = run_memory_parts(cfg, seeds_in_process)
    check_memory(parts, available_memory(cfg.system.device))
    return spec


def _batch_field(cfg: Any) -> str:
    """The setting of the algorithm's batch size: its own group's, or masac's for the
    algorithms that train MASAC's losses (the MIRA variants, MAMBPO)."""
    group = ALGORITHMS[cfg.algo].config_field
    return f"{group if hasattr(getattr(cfg, group), 'batch_size') else 'masac'}.batch_size"


def batch_warning(cfg: Any, algo: Any, capacity: int) -> str | None:
    """The warning for a batch size the run can never draw: an off-policy update waits
    until the replay holds ``batch_size`` transitions, and it holds at most its capacity
    and at most the run's env steps (None when the batch can be drawn)."""
    batch = getattr(algo, "batch_size", 0)
    if not algo.capabilities.off_policy or not batch:
        return None
    sched = cfg.schedule
    steps = sched.rounded_episodes() * sched.max_cycles
    held = min(capacity, steps)
    if batch <= held:
        return None
    field = _batch_field(cfg)
    why = (
        f"schedule.buffer_size={sched.buffer_size}"
        if capacity <= steps
        else f"the run's {steps:,} env steps (schedule.episodes={sched.episodes})"
    )
    return (
        f"mira: warning: {field}={batch} is more than the {held:,} transitions this run "
        f"will ever hold ({why}): it will make no update; lower {field} or raise "
        + ("schedule.buffer_size" if capacity <= steps else "schedule.episodes")
    )
