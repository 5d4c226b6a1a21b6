"""Refit a fresh centralised dynamics ensemble (MAMBPO's form, ``p(s' - s | s, a)``) on
fresh transitions of a trained run's policy, and score how well it predicts each
learner's own velocity and position change on held-out transitions: the controlled
experiment behind docs/research/model-data.md's account of MAMBPO's model error.

    python scripts/research/model_refit.py RUN_DIR [--transitions 49152] [--steps 4000]
        [--hidden 200 200 200 200] [--activation relu] [--loss nll] [--nll-beta 0]
        [--lr 0.01] [--weight-decay 0.001] [--members 3] [--seed 0]

Any run whose policy loads will do (MASAC's too: the model only needs its transitions).
Plays ``--transitions`` env steps of the policy (``model_error.play``; the last step of
an episode is left out), fits on 80% of them with batches of 256 and scores the
ensemble mean on the other 20% every quarter of ``--steps``: one JSON line each with
the R^2 of all state entries and, per learner, of its own velocity (entries 0-1) and
position change (2-3), all rows and the rows without contact (``.../no_contact``), beside
the linear yardstick of ``diagnostics.entry_model_errors``. ``--loss mse`` trains the
mean on the squared error alone (the variance head is then unused). Writes nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from mira_marl.analysis.diagnostics import entry_model_errors, r2
from mira_marl.core.models import DynamicsEnsemble
from mira_marl.core.nn import ACTIVATIONS
from mira_marl.training.evaluation import load_policy

# scripts/model_error.py, one folder up (only the script's own folder is on sys.path).
_SCRIPTS = str(Path(__file__).resolve().parents[1])
if _SCRIPTS not in sys.path:
    sys.path.insert(0, _SCRIPTS)
from model_error import play  # noqa: E402


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path)
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--transitions", type=int, default=49152)
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--hidden", type=int, nargs="+", default=[200, 200, 200, 200])
    p.add_argument("--activation", choices=sorted(ACTIVATIONS), default="relu")
    p.add_argument("--loss", choices=("nll", "mse"), default="nll")
    p.add_argument("--nll-beta", type=float, default=0.0)
    p.add_argument("--lr", type=float, default=0.01)
    p.add_argument("--weight-decay", type=float, default=0.001)
    p.add_argument("--members", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg, algo, _ = load_policy(args.run, args.checkpoint)
    torch.manual_seed(123)  # the policy's samples: the same transitions every time
    batch, contact = play(cfg, algo, args.transitions, 123)
    keep = batch.truncated == 0  # next_state of a truncated step is the episode's last
    state, action, next_state = batch.state[keep], batch.action[keep], batch.next_state[keep]
    contact = None if contact is None else contact[keep]
    x = torch.cat((state, action.flatten(1)), dim=-1)[None]  # [1, B, S + N*A]
    delta = (next_state - state)[None]  # [1, B, S]
    rows, s_dim = x.shape[1], state.shape[1]
    n_fit = int(0.8 * rows)
    torch.manual_seed(args.seed)
    model = DynamicsEnsemble(
        args.members,
        1,
        s_dim,
        x.shape[-1] - s_dim,
        args.hidden,
        torch.ones(1, s_dim),
        args.nll_beta,
        args.activation,
    )
    model.in_norm.update(x[:, :n_fit])
    model.out_norm.update(delta[:, :n_fit])
    opt = torch.optim.Adam(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    index = algo.spec.state_obs_index
    if index is None:
        raise SystemExit(f"model_refit: {cfg.env} maps no state entries to observations")
    test = slice(n_fit, None)
    out, start = [], time.perf_counter()
    report = {max(1, args.steps * q // 4) for q in range(1, 5)}
    for step in range(1, args.steps + 1):
        b = torch.randint(0, n_fit, (256,))
        if args.loss == "nll":
            loss, _ = model.loss(x[:, b], delta[:, b])
        else:
            mean, _ = model(x[:, b])
            loss = (mean - model.out_norm.normalize(delta[:, b])[None]).pow(2).sum(-1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step not in report:
            continue
        with torch.no_grad():
            mu, _ = model.predict_delta(x[:, test])
        pred, change = mu.mean(0)[0], delta[0, test]  # [B_test, S]
        res = {
            "step": step,
            "seconds": round(time.perf_counter() - start, 1),
            "state_change_r2": float(r2(pred, change)),
        }
        for i, name in enumerate(algo.spec.agents):
            idx = index[i][index[i] >= 0][:4]
            touch = None if contact is None else contact[test, i]
            errors = entry_model_errors(pred[:, idx], change[:, idx], x[0, test], touch)
            for key, values in errors.items():
                kind, _, split = key.partition("/")
                for part, sl in (("velocity", slice(0, 2)), ("position", slice(2, 4))):
                    label = f"{'r2' if kind == 'model' else 'linear_r2'}/{name}/{part}"
                    res[label + (f"/{split}" if split else "")] = round(float(values[sl].mean()), 4)
        print(json.dumps({"run": str(args.run), **vars_of(args), **res}), flush=True)
        out.append(res)
    return out


def vars_of(args: argparse.Namespace) -> dict:
    keys = ("hidden", "activation", "loss", "nll_beta", "lr", "weight_decay", "members")
    return {k: getattr(args, k) for k in keys}


if __name__ == "__main__":
    main()
