"""How well a trained run's world model predicts fresh real transitions of its own
policy: MAMBPO's centralised state model (``diagnostics.state_model_errors``: the R^2 of
the ensemble-mean one-step state change, per agent's block of the state, and of the
rewards) or MIRA's per-agent observation models (the R^2 of each agent's ``delta o_i``).

    python scripts/model_error.py RUN_DIR [RUN_DIR ...] [--transitions 4096] [--checkpoint NAME]
        [--per-entry K] [--out FILE]

Plays ``--transitions`` env steps with the run's stochastic policy (as in training) in
fresh envs of the run's scenario, then scores the checkpoint's model on them. Prints one
line per run; ``--out FILE`` also writes them as JSON with the command and provenance. ``--per-entry K`` adds, for each of the first K entries
of every learner's observation (in MPE entries 0-1 are the agent's own velocity, 2-3 its
own position; ``diagnostics.entry_model_errors``), on half of the transitions:
``entry_r2/<agent>/<k>`` the model's R^2, ``linear_r2/<agent>/<k>`` that of a
least-squares linear map of the model's own inputs fitted on the other half (a yardstick:
what a linear model gets), and both again on the rows where the agent touches no other
entity (``.../no_contact``; MPE envs only, ``MPEVecEnv.learner_contacts``), with
``contact_fraction/<agent>``. For MAMBPO, ``state_change_r2/<agent>/<k>`` is the R^2 on
all transitions, as before, and ``predicted_std``, ``change_rms`` and ``residual_rms``
(on the contact-free rows, and with ``/contact`` on the others) compare the ensemble's
predicted standard deviation of each entry with the entry's own RMS and the mean's
residual.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import torch

from mira_marl.analysis.diagnostics import entry_model_errors, r2, state_model_errors
from mira_marl.core.buffers import Batch
from mira_marl.core.provenance import provenance
from mira_marl.training.build import build_envs
from mira_marl.training.evaluation import load_policy

FIELDS = (
    "obs",
    "state",
    "action",
    "reward",
    "next_obs",
    "next_state",
    "terminated",
    "truncated",
)


def play(cfg, algo, transitions: int, seed: int) -> tuple[Batch, torch.Tensor | None]:
    """``transitions`` env steps (rounded up to 256 envs' worth) of ``algo``'s policy, and
    ``[B, N]`` whether each learner touched another entity before its step (None where
    the env cannot tell)."""
    envs = 256
    env = build_envs(cfg, envs, seed)
    obs, state = env.reset(seed=seed)
    rows, contacts = [], []
    touching = getattr(env, "learner_contacts", None)
    with torch.no_grad():
        for _ in range(-(-transitions // envs)):
            action = algo.act(obs, state)
            if touching is not None:
                contacts.append(touching())
            out = env.step(action)
            rows.append(
                Batch(
                    obs,
                    state,
                    action,
                    out.reward,
                    out.final_obs,
                    out.final_state,
                    out.terminated.float(),
                    out.truncated.float(),
                )
            )
            obs, state = out.obs, out.state
    columns: dict[str, Any] = {k: torch.cat([getattr(r, k) for r in rows]) for k in FIELDS}
    batch = Batch(**columns)
    return batch, (torch.cat(contacts) if contacts else None)


def _entries(out: dict, name: str, k: int, errors: dict[str, torch.Tensor]) -> None:
    for key, values in errors.items():
        kind, _, rows = key.partition("/")
        suffix = f"/{rows}" if rows else ""
        for j in range(k):
            out[f"{'entry' if kind == 'model' else 'linear'}_r2/{name}/{j}{suffix}"] = float(
                values[j]
            )


def mambpo_errors(algo, batch: Batch, contact, per_entry: int) -> dict:
    index = algo.spec.state_obs_index
    blocks = {name: index[i][index[i] >= 0] for i, name in enumerate(algo.spec.agents)}
    covered = torch.zeros(algo.spec.state_dim, dtype=torch.bool)
    for idx in blocks.values():
        covered[idx] = True
    if not bool(covered.all()):  # e.g. the scripted prey's observation
        blocks["not a learner's"] = torch.nonzero(~covered)[:, 0]
    for i, name in enumerate(algo.spec.agents):
        for k in range(min(per_entry, int((index[i] >= 0).sum()))):
            blocks[f"{name}/{k}"] = index[i][k : k + 1]
    out = state_model_errors(algo, batch, blocks)
    if per_entry:
        x = algo._model_input(batch.state, batch.action)  # [1, B, S + N*A]
        with torch.no_grad():
            mu, std = algo.dynamics.predict_delta(x)
        pred, change = mu.mean(0)[0], batch.next_state - batch.state  # [B, S]
        sigma = std.mean(0)[0]  # [B, S] the members' mean predicted std
        for i, name in enumerate(algo.spec.agents):
            idx = index[i][index[i] >= 0][:per_entry]
            rows = None if contact is None else contact[:, i]
            errors = entry_model_errors(pred[:, idx], change[:, idx], x[0], rows)
            _entries(out, name, len(idx), errors)
            # How much of each entry the predicted variance claims, beside the change's own
            # RMS and the mean's residual (where the variance absorbs an entry, all three
            # are alike), on the contact-free rows and on the rows with a contact: a
            # variance that tells them apart is small on the first and large on the second.
            subsets = [("", slice(None))] if rows is None else [("/no_contact", ~rows)]
            if rows is not None and bool(rows.any()):
                subsets.append(("/contact", rows))
            for suffix, sel in subsets:
                for j, k in enumerate(idx.tolist()):
                    c, r = change[sel, k], (pred[sel, k] - change[sel, k])
                    tag = f"{name}/{j}{suffix}"
                    out[f"predicted_std/{tag}"] = float(sigma[sel, k].mean())
                    out[f"change_rms/{tag}"] = float(c.pow(2).mean().sqrt())
                    out[f"residual_rms/{tag}"] = float(r.pow(2).mean().sqrt())
    return out


def mira_errors(algo, batch: Batch, contact, per_entry: int) -> dict:
    """MIRA's per-agent models: ``delta o_i`` from ``o_i`` and the joint action."""
    o = batch.obs.transpose(0, 1)  # [N, B, D]
    x = algo.model_input(batch.obs, batch.action)  # [N, B, D + N*A]
    with torch.no_grad():
        mu, _ = algo.dynamics.predict_delta(x)  # [M, N, B, D]
    pred, change = mu.mean(0), batch.next_obs.transpose(0, 1) - o  # [N, B, D]
    out: dict = {}
    for i, (name, width) in enumerate(zip(algo.spec.agents, algo.spec.obs_dims, strict=True)):
        out[f"obs_change_r2/{name}"] = float(r2(pred[i, :, :width], change[i, :, :width]))
        if per_entry:
            k = min(per_entry, width)
            rows = None if contact is None else contact[:, i]
            errors = entry_model_errors(pred[i, :, :k], change[i, :, :k], x[i], rows)
            _entries(out, name, k, errors)
    return out


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--transitions", type=int, default=4096)
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--seed", type=int, default=123)
    p.add_argument("--per-entry", type=int, default=0, metavar="K")
    p.add_argument("--out", type=Path, default=None, help="write the results here as JSON")
    args = p.parse_args(argv)
    if args.out is not None and args.out.exists():
        p.error(f"--out {args.out} exists; pick a new file (nothing is overwritten)")
    torch.set_num_threads(1)
    out = []
    for run in args.runs:
        cfg, algo, path = load_policy(run, args.checkpoint)
        if getattr(algo, "dynamics", None) is None:
            p.error(
                f"{run}: its algorithm trains no dynamics ensemble (mambpo does; mira where "
                "its encoder_input imagines, with --mira.model_data or --mira.world_model always)"
            )
        torch.manual_seed(args.seed)  # the policy's samples: the same transitions every time
        batch, contact = play(cfg, algo, args.transitions, args.seed)
        score = mambpo_errors if hasattr(algo, "rewards") else mira_errors
        res: dict[str, Any] = {"run": str(run), "checkpoint": path.name}
        res.update(score(algo, batch, contact, args.per_entry))
        if contact is not None:
            for i, name in enumerate(algo.spec.agents):
                res[f"contact_fraction/{name}"] = float(contact[:, i].float().mean())
        print(json.dumps(res))
        out.append(res)
    if args.out is not None:
        what = {
            "what": "scripts/model_error.py "
            + " ".join([*map(str, args.runs), f"--transitions {args.transitions}"])
            + f" --per-entry {args.per_entry} --seed {args.seed}"
            + (f" --checkpoint {args.checkpoint}" if args.checkpoint else ""),
            "provenance": provenance(),
            "runs": out,
        }
        args.out.write_text(json.dumps(what, indent=2) + "\n")
    return out


if __name__ == "__main__":
    main()
