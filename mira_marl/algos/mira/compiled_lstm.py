"""The encoder's LSTM in a form torch.compile traces, for compiled MIRA updates.

``models.lstm_final_state`` runs the stacked LSTM over a masked sequence with a
hand-written backward (``models._LSTMFinalState``: one ``dW_hh`` matmul over all steps
rather than one per step). That backward writes each step's gate gradients through
``out=`` into slices of one buffer, which Dynamo does not trace. ``lstm_final_state``
here is the same function, forward and backward, with the gate gradients concatenated
instead: the same math to float rounding.
"""

from __future__ import annotations

from typing import Any

import torch

from mira_marl.core.models import StackedLSTMCell


class _LSTMFinalState(torch.autograd.Function):
    """``models._LSTMFinalState`` with an ``out=``-free backward."""

    @staticmethod
    def forward(
        ctx: Any, x_proj: torch.Tensor, w_hh: torch.Tensor, mask: torch.Tensor | None
    ) -> torch.Tensor:
        g_, steps, b, four_h = x_proj.shape
        hid = four_h // 4
        h = x_proj.new_zeros(g_, b, hid)
        c = torch.zeros_like(h)
        saved: list[torch.Tensor] = []
        hs = [h]
        for k in range(steps):
            pre = x_proj[:, k] if k == 0 else torch.baddbmm(x_proj[:, k], h, w_hh)
            a = torch.sigmoid(pre)
            g = torch.tanh(pre[..., 3 * hid :])
            i, f, o = a[..., :hid], a[..., hid : 2 * hid], a[..., 2 * hid : 3 * hid]
            c_new = torch.addcmul(i * g, f, c)
            tc = torch.tanh(c_new)
            h_new = o * tc
            saved += [a, g, c, tc]
            if mask is None:
                h, c = h_new, c_new
            else:
                m = mask[:, k, :, None]
                h, c = torch.where(m, h_new, h), torch.where(m, c_new, c)
            hs.append(h)
        ctx.steps = steps
        h_prev = torch.stack(hs[1:steps], dim=1) if steps > 1 else h.new_zeros(g_, 0, b, hid)
        if mask is None:
            ctx.save_for_backward(w_hh, h_prev, *saved)
        else:
            ctx.save_for_backward(w_hh, h_prev, *saved, mask)
        ctx.masked = mask is not None
        return h

    @staticmethod
    def backward(ctx: Any, dh: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, None]:
        w_hh, h_prev, *saved = ctx.saved_tensors
        mask = saved.pop() if ctx.masked else None
        steps = ctx.steps
        g_, _, hid = dh.shape
        w_t = w_hh.transpose(1, 2)
        maskf = None if mask is None else mask.to(dh.dtype)
        dc = torch.zeros_like(dh)
        dgates: list[torch.Tensor] = []
        for k in range(steps - 1, -1, -1):
            a, g, c_prev, tc = saved[4 * k : 4 * k + 4]
            i, f, o = a[..., :hid], a[..., hid : 2 * hid], a[..., 2 * hid : 3 * hid]
            if maskf is None:
                dh_v, dc_v = dh, dc
            else:
                m = maskf[:, k, :, None]
                dh_v, dc_v = dh * m, dc * m
                dh_skip, dc_skip = dh - dh_v, dc - dc_v
            dct = torch.addcmul(dc_v, dh_v * o, 1.0 - tc * tc)
            a3 = a[..., : 3 * hid]
            d_ifo = torch.cat((dct * g, dct * c_prev, dh_v * tc), dim=-1) * (a3 * (1.0 - a3))
            dpre = torch.cat((d_ifo, (dct * i) * (1.0 - g * g)), dim=-1)  # [G, B, 4H]
            dgates.append(dpre)
            dc = dct * f
            if k > 0:
                dh = torch.bmm(dpre, w_t)
            if maskf is not None:
                dc = dc + dc_skip
                dh = dh + dh_skip
        grads = torch.stack(dgates[::-1], dim=1)  # [G, L, B, 4H] = d x_proj
        dw = torch.bmm(
            h_prev.reshape(g_, -1, hid).transpose(1, 2), grads[:, 1:].reshape(g_, -1, 4 * hid)
        )
        return grads, dw, None


def lstm_final_state(
    cell: StackedLSTMCell, x: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """``models.lstm_final_state``: ``x [G, B, L, in]`` -> the final hidden state ``[G, B,
    H]`` from a zero state, ``mask [G or 1, B, L]`` marking the valid steps."""
    g_, b, steps, _ = x.shape
    x_proj = cell.ih(x.transpose(1, 2).reshape(g_, steps * b, -1)).view(g_, steps, b, -1)
    if mask is not None:
        mask = mask.expand(g_, b, steps).transpose(1, 2).contiguous()  # [G, L, B]
    return _LSTMFinalState.apply(x_proj, cell.hh_weight, mask)
