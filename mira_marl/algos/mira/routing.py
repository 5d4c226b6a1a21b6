"""z routing: which z the actors, the critics and the Bellman target get in an update,
decided from the settings alone (``act_z``, ``critic_z``, ``target_z``, ``critic_grad``)
by one pure function, so that the update only applies the plan."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

#: What a consumer of z gets: a posterior sample (or the stored z of the noise control),
#: the posterior mean, or z = 0.
Pick = Literal["sample", "mean", "zero"]


@dataclass(frozen=True)
class ZRoute:
    """Where z goes in one update."""

    actor: Pick
    """z_pi: the z the actors train with (Eq. 13-14, detached there)."""
    critic: Pick
    """z_q: the z the critics see in Q(s, a, z) (Eq. 11)."""
    critic_grad: bool
    """The critic loss trains the encoder through z_q (Algorithm 1, line 19)."""
    target: Literal["current", "next", "zero"]
    """z in the Bellman target: z_q itself (detached), the z inferred at t+1 (kept as z_q
    where the episode ended), or 0."""
    next_sample: bool
    """With ``target="next"``: the z at t+1 is a posterior sample (else its mean)."""
    model_rows_critic: bool
    """Model rows (model data): the critics and the target see the z their rollout acted
    with (False: z = 0); the actors always do."""


def route_z(
    act_z: str,
    critic_z: str,
    target_z: str,
    critic_grad: bool,
    *,
    has_mean: bool = True,
    latent_on: bool = True,
) -> ZRoute:
    """The routing of z for these settings. ``has_mean``: the posterior has a mean (False
    for the noise control, whose z is a stored draw: ``mean`` then falls back to it);
    ``latent_on``: past the world-model warm-up (before it z is 0 for everyone)."""
    model_rows_critic = critic_z != "none"
    if not latent_on:
        return ZRoute("zero", "zero", False, "zero", False, model_rows_critic)
    actor: Pick = "mean" if act_z == "mean" and has_mean else "sample"
    if critic_z == "none":  # z for the actors only; a constant for the critics
        return ZRoute(actor, "zero", False, "zero", False, model_rows_critic)
    use_mean = critic_z == "mean" and has_mean
    critic: Pick = "mean" if use_mean else "sample"
    target: Literal["current", "next"] = "next" if target_z == "next" else "current"
    return ZRoute(actor, critic, critic_grad, target, not use_mean, model_rows_critic)
