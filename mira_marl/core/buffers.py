"""Replay buffer of joint transitions with a leading time and env dimension.

Storage is ``[T, E, ...]``: slot ``t`` holds the transition every env made at the same
vector step, so an env's consecutive steps sit in consecutive slots and an H-step
window is a strided gather, never a copy of the buffer.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any

import torch

from mira_marl.envs.vec_env import VecEnv, VecStep


@dataclass
class Batch:
    """Sampled transitions; leading dims ``[B]`` (or ``[B, H]`` for windows)."""

    obs: torch.Tensor  # [..., N, D]
    state: torch.Tensor  # [..., S]
    action: torch.Tensor  # [..., N, A] float (Box) or [..., N] long (Discrete)
    reward: torch.Tensor  # [..., N]
    next_obs: torch.Tensor  # [..., N, D]
    next_state: torch.Tensor  # [..., S]
    terminated: torch.Tensor  # [...] float, 1 where the episode ended in a terminal state
    truncated: torch.Tensor  # [...] float, 1 where it hit the step limit
    valid: torch.Tensor | None = (
        None  # [B, H] bool for padded windows: step k belongs to the episode
    )
    extra: dict[str, torch.Tensor] = field(default_factory=dict)
    """Per-transition values an algorithm stored with each step (``ReplayBuffer(extra=...)``),
    e.g. the latent an action was taken with; same leading dims as the rest."""

    def map(self, fn) -> Batch:
        """Apply ``fn`` to every tensor (``valid`` and the extras included)."""
        out: dict[str, Any] = {
            f.name: None if (v := getattr(self, f.name)) is None else fn(v)
            for f in fields(self)
            if f.name != "extra"
        }
        return Batch(**out, extra={k: fn(v) for k, v in self.extra.items()})

    def valid_steps(self) -> torch.Tensor:
        """``valid`` of padded windows (``[B, H]``); flat transitions have none."""
        if self.valid is None:
            raise ValueError("these transitions carry no valid mask (padded replay windows do)")
        return self.valid

    def to(self, device: torch.device) -> Batch:
        return self.map(lambda v: v.to(device))

    @staticmethod
    def stack(batches: list[Batch]) -> Batch:
        """Batches of the same shapes (one per seed of a seed-batched run) -> one batch
        with a new leading dimension, ``[S, B, ...]``."""
        first = batches[0]
        if len(batches) == 1:
            # One run's batch (an ordinary run in the loop): a view with the new leading
            # dimension, not a copy of every field.
            return first.map(lambda v: v.unsqueeze(0))
        out: dict[str, Any] = {
            f.name: None
            if getattr(first, f.name) is None
            else torch.stack([getattr(b, f.name) for b in batches])
            for f in fields(first)
            if f.name != "extra"
        }
        extra = {k: torch.stack([b.extra[k] for b in batches]) for k in first.extra}
        return Batch(**out, extra=extra)

    def chunks(self, k: int) -> list[Batch]:
        """Split the leading ``[k * B]`` dim into ``k`` batches of ``[B]``."""
        return [self.map(lambda v, i=i: v.chunk(k)[i]) for i in range(k)]

    def step(self, k: int, lead: int = 1) -> Batch:
        """Step ``k`` of every window of ``[..., B, L, ...]`` windows, as a ``[..., B]``
        batch (no ``valid`` mask). ``lead``: the dims before ``L`` (1: ``[B, L, ...]``;
        2: seed-batched ``[S, B, L, ...]``)."""
        out = self.map(lambda v: v.select(lead, k))
        out.valid = None
        return out

    def first(self) -> Batch:
        """The first step of every window, as a ``[B]`` batch."""
        return self.step(0)


_FIELDS = tuple(f.name for f in fields(Batch) if f.name not in ("valid", "extra"))
#: The tensor fields of one transition (``Batch`` without ``valid`` and ``extra``).
TRANSITION_FIELDS = _FIELDS


def transition_storage(
    lead: tuple[int, ...],
    num_agents: int,
    obs_dim: int,
    state_dim: int,
    action_dim: int,
    continuous_actions: bool,
    device: torch.device,
    dtype: torch.dtype,
) -> dict[str, torch.Tensor]:
    """Zeroed storage for every ``Batch`` field with leading dims ``lead`` (``[T, E]`` for
    the replay, ``[C]`` for the model buffer); Box actions as floats, Discrete as longs."""
    n = num_agents
    kw: dict[str, Any] = {"device": device, "dtype": dtype}
    act_shape = (*lead, n, action_dim) if continuous_actions else (*lead, n)
    act_dtype = dtype if continuous_actions else torch.long
    return {
        "obs": torch.zeros((*lead, n, obs_dim), **kw),
        "state": torch.zeros((*lead, state_dim), **kw),
        "action": torch.zeros(act_shape, device=device, dtype=act_dtype),
        "reward": torch.zeros((*lead, n), **kw),
        "next_obs": torch.zeros((*lead, n, obs_dim), **kw),
        "next_state": torch.zeros((*lead, state_dim), **kw),
        "terminated": torch.zeros(lead, **kw),
        "truncated": torch.zeros(lead, **kw),
    }


def extra_storage(
    lead: tuple[int, ...],
    extra: dict[str, tuple[tuple[int, ...], torch.dtype]] | None,
    device: torch.device,
) -> dict[str, torch.Tensor]:
    """Zeroed storage for per-transition extras (name -> (shape, dtype)) with leading dims
    ``lead``, as ``transition_storage`` for the transition fields."""
    return {
        name: torch.zeros((*lead, *shape), device=device, dtype=dt)
        for name, (shape, dt) in (extra or {}).items()
    }


def storage_nbytes(
    lead: tuple[int, ...],
    num_agents: int,
    obs_dim: int,
    state_dim: int,
    action_dim: int,
    continuous_actions: bool,
    dtype: torch.dtype = torch.float32,
    extra: dict[str, tuple[tuple[int, ...], torch.dtype]] | None = None,
) -> int:
    """Bytes that ``transition_storage`` and ``extra_storage`` allocate for ``lead``:
    the same functions laid out on the meta device (shapes and dtypes, no memory), so
    the size check before a run (``mira_marl.training.limits``) cannot drift from the storage."""
    meta = torch.device("meta")
    tensors = [
        *transition_storage(
            lead, num_agents, obs_dim, state_dim, action_dim, continuous_actions, meta, dtype
        ).values(),
        *extra_storage(lead, extra, meta).values(),
    ]
    return sum(t.numel() * t.element_size() for t in tensors)


def restore_rows(
    what: str,
    data: dict[str, torch.Tensor],
    extra: dict[str, torch.Tensor],
    state: dict[str, Any],
    filled: int,
) -> None:
    """Copy a checkpoint's first ``filled`` rows into ``data`` and ``extra`` (a buffer's
    storage), after checking that it holds the same extras and shapes; ``what`` names
    the buffer in the errors."""
    saved_extra = state.get("extra", {})
    if set(saved_extra) != set(extra):
        raise ValueError(
            f"saved {what} has extras {sorted(saved_extra)}, this one declares {sorted(extra)}"
        )
    for store, saved in ((data, state["data"]), (extra, saved_extra)):
        for k, v in saved.items():
            if tuple(v.shape[1:]) != tuple(store[k].shape[1:]):
                raise ValueError(
                    f"saved {what} field {k!r} has shape {tuple(v.shape)}, expected [*, {tuple(store[k].shape[1:])}]"
                )
            store[k][:filled] = v.to(store[k])


def rows_state(
    data: dict[str, torch.Tensor],
    extra: dict[str, torch.Tensor],
    ptr: int,
    filled: int,
    generator: torch.Generator,
    **counters: int,
) -> dict[str, Any]:
    """A buffer's checkpoint: the first ``filled`` rows of its storage ``data`` and
    ``extra`` (only the written rows: a fresh 1e6 buffer does not cost 1e6 rows on
    disk), its write position, ``counters`` (integers of its own) and its sampling
    generator's state. ``load_rows`` reads it back."""
    return {
        "data": {k: v[:filled].clone() for k, v in data.items()},
        "extra": {k: v[:filled].clone() for k, v in extra.items()},
        "ptr": ptr,
        "filled": filled,
        **counters,
        "generator": generator.get_state(),
    }


def load_rows(
    what: str,
    unit: str,
    rows: int,
    data: dict[str, torch.Tensor],
    extra: dict[str, torch.Tensor],
    generator: torch.Generator,
    state: dict[str, Any],
) -> tuple[int, int]:
    """Restore a ``rows_state`` checkpoint into a buffer of ``rows`` ``unit`` (its
    capacity along the leading dimension of ``data`` and ``extra``) and ``generator``;
    returns the saved ``(ptr, filled)``. ``what`` names the buffer in the errors."""
    filled = int(state["filled"])
    if filled > rows:
        raise ValueError(f"saved {what} has {filled} {unit}, more than capacity {rows}")
    restore_rows(what, data, extra, state, filled)
    generator.set_state(state["generator"])
    return int(state["ptr"]), filled


class ReplayBuffer:
    """Circular buffer of ``capacity`` transitions from ``num_envs`` parallel envs.

    Args:
        capacity: transitions kept (rounded up to a multiple of ``num_envs``).
        num_envs, num_agents, obs_dim, state_dim, action_dim: layout.
        continuous_actions: Box actions stored as floats, Discrete as longs.
        seed: seeds the buffer's own sampling generator (saved with the buffer).
        extra: per-transition extras to store, name -> (shape after ``[E]``, dtype); they
            come back in ``Batch.extra`` (zeros where a step stored none).
    """

    def __init__(
        self,
        capacity: int,
        num_envs: int,
        num_agents: int,
        obs_dim: int,
        state_dim: int,
        action_dim: int,
        *,
        continuous_actions: bool = True,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        seed: int = 0,
        extra: dict[str, tuple[tuple[int, ...], torch.dtype]] | None = None,
    ) -> None:
        if capacity < num_envs:
            raise ValueError(f"buffer capacity {capacity} must be >= num_envs {num_envs}")
        self.num_envs = num_envs
        self.steps = -(-capacity // num_envs)  # T, slots along time
        self.capacity = self.steps * num_envs
        self.device = torch.device(device)
        t, e = self.steps, num_envs
        self.data = transition_storage(
            (t, e),
            num_agents,
            obs_dim,
            state_dim,
            action_dim,
            continuous_actions,
            self.device,
            dtype,
        )
        self.extra = extra_storage((t, e), extra, self.device)
        self.ptr = 0  # next slot to write
        self.filled = 0  # slots written, <= T
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed)

    @classmethod
    def for_env(
        cls,
        env: VecEnv,
        capacity: int,
        seed: int = 0,
        extra: dict[str, tuple[tuple[int, ...], torch.dtype]] | None = None,
    ) -> ReplayBuffer:
        """A buffer laid out for ``env``'s agents, observations, state and actions, plus
        the env's ``info`` entries (hidden types, for analysis) and ``extra``."""
        declared = cls._declared_extras(env, extra)
        return cls(
            capacity,
            env.num_envs,
            env.num_agents,
            env.obs_dim,
            env.state_dim,
            env.action_dim,
            continuous_actions=env.continuous_actions,
            device=env.device,
            seed=seed,
            extra=declared or None,
        )

    @staticmethod
    def _declared_extras(
        env: VecEnv, extra: dict[str, tuple[tuple[int, ...], torch.dtype]] | None
    ) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
        """The env's ``info`` entries and ``extra``, which must not share a name."""
        declared = dict(env.info_spec())
        clash = sorted(set(declared) & set(extra or {}))
        if clash:
            raise ValueError(f"replay extras {clash} clash with the env's info entries")
        declared.update(extra or {})
        return declared

    @classmethod
    def nbytes_for_env(
        cls,
        env: VecEnv,
        capacity: int,
        num_envs: int,
        extra: dict[str, tuple[tuple[int, ...], torch.dtype]] | None = None,
    ) -> int:
        """Bytes of the storage ``for_env(env, capacity, extra=extra)`` allocates with
        ``num_envs`` envs of ``env``'s layout (``env`` itself may have fewer), computed
        without allocating it (``storage_nbytes``)."""
        steps = -(-capacity // num_envs)  # T, as __init__ rounds it
        return storage_nbytes(
            (steps, num_envs),
            env.num_agents,
            env.obs_dim,
            env.state_dim,
            env.action_dim,
            env.continuous_actions,
            extra=cls._declared_extras(env, extra) or None,
        )

    def __len__(self) -> int:
        return self.filled * self.num_envs

    def add(self, extra: dict[str, torch.Tensor] | None = None, **transition: torch.Tensor) -> None:
        """Store one vector step: every ``Batch`` field with a leading ``[E]`` dim, and the
        declared extras (a missing extra is stored as zeros)."""
        missing = set(_FIELDS) - set(transition)
        if missing:
            raise ValueError(f"transition is missing fields {sorted(missing)}")
        unknown = set(extra or {}) - set(self.extra)
        if unknown:
            raise ValueError(
                f"extras {sorted(unknown)} were not declared; declared: {sorted(self.extra)}"
            )
        for name, value in transition.items():
            self.data[name][self.ptr] = value
        for name, buf in self.extra.items():
            given = (extra or {}).get(name)
            if given is None:
                buf[self.ptr] = 0
            else:
                buf[self.ptr] = given
        self.ptr = (self.ptr + 1) % self.steps
        self.filled = min(self.filled + 1, self.steps)

    def add_step(
        self,
        obs: torch.Tensor,
        state: torch.Tensor,
        action: torch.Tensor,
        step: VecStep,
        extra: dict[str, torch.Tensor] | None = None,
    ) -> None:
        """Store the transition of one ``VecEnv.step`` taken from ``obs, state`` with ``action``;
        the next observation is the one the step reached (before any automatic reset).
        The step's declared ``info`` entries are stored alongside ``extra``."""
        if step.info:
            info = {k: v for k, v in step.info.items() if k in self.extra}
            extra = {**info, **(extra or {})}
        self.add(
            extra,
            obs=obs,
            state=state,
            action=action,
            reward=step.reward,
            next_obs=step.final_obs,
            next_state=step.final_state,
            terminated=step.terminated.float(),
            truncated=step.truncated.float(),
        )

    def latest(self, steps: int) -> Batch:
        """The last ``steps`` vector steps stored, oldest first, as ``[T, E, ...]``."""
        if not 0 < steps <= self.filled:
            raise ValueError(
                f"buffer holds {self.filled} steps per env, asked for the last {steps}"
            )
        t = (self.ptr - steps + torch.arange(steps, device=self.device)) % self.steps
        return Batch(
            **{name: buf[t] for name, buf in self.data.items()},
            extra={name: buf[t] for name, buf in self.extra.items()},
        )

    def _gather(self, t: torch.Tensor, e: torch.Tensor) -> Batch:
        return Batch(
            **{name: buf[t, e] for name, buf in self.data.items()},
            extra={name: buf[t, e] for name, buf in self.extra.items()},
        )

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        """``batch_size`` transitions uniformly from everything stored (drawn with the
        buffer's own generator unless ``generator`` is given)."""
        if self.filled == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        flat = torch.randint(
            0,
            self.filled * self.num_envs,
            (batch_size,),
            generator=self.generator if generator is None else generator,
            device=self.device,
        )
        return self._gather_flat(flat)

    def _gather_flat(self, flat: torch.Tensor) -> Batch:
        """The transitions at ``flat = t * num_envs + e``: the same rows as
        ``_gather(flat // num_envs, flat % num_envs)``, read as one ``index_select`` per
        field from its ``[T * E, ...]`` view (the storage is contiguous: ``view`` never
        copies), which is about half the cost of the two-index gather at a batch's size."""

        def rows(buf: torch.Tensor) -> torch.Tensor:
            return buf.view(-1, *buf.shape[2:]).index_select(0, flat)

        return Batch(
            **{name: rows(buf) for name, buf in self.data.items()},
            extra={name: rows(buf) for name, buf in self.extra.items()},
        )

    def sample_windows(
        self,
        batch_size: int,
        length: int,
        *,
        pad: bool = False,
        back: int = 0,
        max_tries: int = 64,
        generator: torch.Generator | None = None,
    ) -> Batch:
        """``batch_size`` windows of ``length`` consecutive steps of one env each, ``[B, L, ...]``.

        ``pad=False``: whole windows only; no window crosses an episode end (a done flag
        may only be on its last step) or the write pointer.

        ``pad=True``: the sampled transitions are uniform over all stored ones (exactly
        like ``sample``) and sit at step ``back`` of their window: the window starts
        ``back`` steps before them (the history) and runs forward to ``length`` steps.
        ``valid [B, L]`` marks the steps of the sampled transition's own episode; steps
        of an earlier or later episode, and slots never written, are padding to be masked.
        This keeps the first and last steps of every episode in the training distribution.
        ``generator`` (pad=True): draw with it instead of the buffer's own, so that
        diagnostics do not shift the training batches.
        """
        if length < 1:
            raise ValueError(f"window length must be >= 1, got {length}")
        if not 0 <= back < length:
            raise ValueError(f"back must be in [0, length), got back={back}, length={length}")
        if back and not pad:
            raise ValueError("back > 0 needs pad=True (history windows are masked, not rejected)")
        if self.filled == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        oldest = self.ptr if self.filled == self.steps else 0

        def done(t: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
            # Episode ends at the gathered slots only (not a pass over the whole buffer).
            return (self.data["terminated"][t, e] + self.data["truncated"][t, e]) > 0

        offsets = torch.arange(length, device=self.device)
        if pad:
            flat = torch.randint(
                0,
                self.filled * self.num_envs,
                (batch_size,),
                generator=self.generator if generator is None else generator,
                device=self.device,
            )
            rel, e = flat // self.num_envs, flat % self.num_envs
            rel_k = rel[:, None] + offsets[None, :] - back  # [B, L] age order, 0 = oldest
            steps = (oldest + rel_k) % self.steps  # [B, L]
            env = e[:, None].expand(-1, length)
            written = (rel_k >= 0) & (rel_k < self.filled)
            # Step k shares the anchor's episode iff no episode ended between them: the
            # done flags before k (exclusive cumulative sum) match those before the anchor.
            d = done(steps, env).int()  # [B, L]
            ended_before = torch.cumsum(d, dim=1) - d
            batch = self._gather(steps, env)
            batch.valid = written & (ended_before == ended_before[:, back : back + 1])
            return batch
        starts = self.filled - length + 1
        if starts < 1:
            raise RuntimeError(
                f"buffer holds {self.filled} steps per env, fewer than a window of {length}"
            )
        t = torch.empty(batch_size, dtype=torch.long, device=self.device)
        e = torch.empty(batch_size, dtype=torch.long, device=self.device)
        todo = torch.arange(batch_size, device=self.device)
        for _ in range(max_tries):
            k = todo.numel()
            rel = torch.randint(0, starts, (k,), generator=self.generator, device=self.device)
            env = torch.randint(
                0, self.num_envs, (k,), generator=self.generator, device=self.device
            )
            start = (oldest + rel) % self.steps
            if length > 1:
                inner = (start[:, None] + offsets[None, :-1]) % self.steps  # [k, L-1]
                ok = ~done(inner, env[:, None]).any(dim=1)
            else:
                ok = torch.ones(k, dtype=torch.bool, device=self.device)
            t[todo[ok]], e[todo[ok]] = start[ok], env[ok]
            todo = todo[~ok]
            if todo.numel() == 0:
                break
        else:
            raise RuntimeError(
                f"could not draw {batch_size} windows of {length} steps inside episodes; "
                "are episodes shorter than the window?"
            )
        steps = (t[:, None] + offsets[None, :]) % self.steps  # [B, L]
        return self._gather(steps, e[:, None].expand(-1, length))

    # ---------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        return rows_state(self.data, self.extra, self.ptr, self.filled, self.generator)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.ptr, self.filled = load_rows(
            "buffer", "slots", self.steps, self.data, self.extra, self.generator, state
        )


class ModelBuffer:
    """First-in first-out store of model-generated transitions, ``[capacity]`` flat rows.

    Branched rollouts arrive as flat batches of any size (``add``); the oldest rows are
    overwritten first, so the store holds the most recent ``capacity`` model transitions,
    made by recent policies and a recent model (MBPO's and MAMBPO's model buffer).
    """

    def __init__(
        self,
        capacity: int,
        num_agents: int,
        obs_dim: int,
        state_dim: int,
        action_dim: int,
        *,
        continuous_actions: bool = True,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        seed: int = 0,
        extra: dict[str, tuple[tuple[int, ...], torch.dtype]] | None = None,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"model buffer capacity must be >= 1, got {capacity}")
        self.capacity, self.device = capacity, torch.device(device)
        self.data = transition_storage(
            (capacity,),
            num_agents,
            obs_dim,
            state_dim,
            action_dim,
            continuous_actions,
            self.device,
            dtype,
        )
        # Per-row values the algorithm makes with each model transition (``extra``: name ->
        # (per-row shape, dtype)), e.g. MIRA's z of the rollout; [C, *shape].
        self.extra = extra_storage((capacity,), extra, self.device)
        self.ptr = self.filled = 0
        self.added = 0  # rows ever added (a diagnostic)
        self.generator = torch.Generator(device=self.device).manual_seed(seed)

    def __len__(self) -> int:
        return self.filled

    def add(self, batch: Batch) -> None:
        """Store the ``[B]`` rows of ``batch`` (of its extras, those named at construction)."""
        missing = sorted(set(self.extra) - set(batch.extra))
        if missing:
            raise KeyError(f"model transitions lack the extra field(s) {missing}")
        b = batch.obs.shape[0]
        if b > self.capacity:  # only the newest rows fit
            batch = batch.map(lambda v: v[b - self.capacity :])
            b = self.capacity
        slots = (self.ptr + torch.arange(b, device=self.device)) % self.capacity
        for name in _FIELDS:
            self.data[name][slots] = getattr(batch, name).to(self.data[name])
        for name, store in self.extra.items():
            store[slots] = batch.extra[name].to(store)
        self.ptr = (self.ptr + b) % self.capacity
        self.filled = min(self.filled + b, self.capacity)
        self.added += b

    def sample(self, batch_size: int) -> Batch:
        """``batch_size`` rows uniformly from everything stored."""
        if self.filled == 0:
            raise RuntimeError("cannot sample from an empty model buffer")
        i = torch.randint(
            0, self.filled, (batch_size,), generator=self.generator, device=self.device
        )
        return Batch(
            **{name: self.data[name][i] for name in _FIELDS},
            extra={k: v[i] for k, v in self.extra.items()},
        )

    def state_dict(self) -> dict[str, Any]:
        return rows_state(
            self.data, self.extra, self.ptr, self.filled, self.generator, added=self.added
        )

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.ptr, self.filled = load_rows(
            "model buffer", "rows", self.capacity, self.data, self.extra, self.generator, state
        )
        self.added = int(state["added"])


def rollout_step(
    obs: torch.Tensor,
    state: torch.Tensor,
    action: torch.Tensor,
    reward: torch.Tensor,
    next_obs: torch.Tensor,
    next_state: torch.Tensor,
    step: torch.Tensor,
    limit: int,
    extra: dict[str, torch.Tensor] | None = None,
) -> Batch:
    """One step of branched model rollouts as ``[B]`` transitions. ``step [B]`` is the env
    step each row would be in its episode: rows past the step limit ``limit`` are dropped
    (0: no limit) and the limit's last step is marked truncated; nothing terminates (MPE)."""
    keep = step < limit if limit else torch.ones_like(step, dtype=torch.bool)
    truncated = (step == limit - 1).float() if limit else torch.zeros_like(reward[:, 0])
    return Batch(
        obs=obs,
        state=state,
        action=action,
        reward=reward,
        next_obs=next_obs,
        next_state=next_state,
        terminated=torch.zeros_like(truncated),
        truncated=truncated,
        extra=dict(extra or {}),
    ).map(lambda v: v[keep])


def split_rows(batch: Batch, key: str, count: int) -> list[Batch]:
    """``batch``'s rows by their integer tag ``extra[key]`` in ``0 .. count - 1``: one batch
    per tag, rows in their order, without the tag (seed-batched rollouts: a batch per seed)."""
    extra = dict(batch.extra)
    tag = extra.pop(key)
    rows = replace(batch, extra=extra)
    return [rows.map(lambda v, i=i: v[tag == i]) for i in range(count)]


def cat_batches(batches: list[Batch]) -> Batch:
    """``[B_1] ... [B_k]`` batches -> one ``[B_1 + ... + B_k]`` batch (extras all share)."""
    if len(batches) == 1:
        return batches[0]
    return Batch(
        **{f: torch.cat([getattr(b, f) for b in batches]) for f in _FIELDS},
        extra={k: torch.cat([b.extra[k] for b in batches]) for k in batches[0].extra},
    )


def mix_batches(real: Batch, model: Batch) -> Batch:
    """One update batch: the ``real`` rows, then the ``model`` rows. The extras both carry
    are kept, and ``extra["from_model"]`` (``[B]`` bool) marks the model rows."""
    b_real, b_model = real.obs.shape[0], model.obs.shape[0]
    extra = {k: torch.cat((v, model.extra[k])) for k, v in real.extra.items() if k in model.extra}
    flag = torch.zeros(b_real + b_model, dtype=torch.bool, device=real.obs.device)
    flag[b_real:] = True
    return Batch(
        **{name: torch.cat((getattr(real, name), getattr(model, name))) for name in _FIELDS},
        extra={**extra, "from_model": flag},
    )
