"""The latent model's forward recurrence as one autograd node, with a hand-written backward.

For t = 1..T, with h, c = h_{t-1}, c_{t-1} (``common/model.py``: LatentModel.forward has the
same maths as a plain autograd loop, the reference this is tested against)::

    from_h = h @ W_h^T                      W_h = [post_h.weight; cell.weight_hh]  (mlp + 4H, H)
    hidden = leaky_relu(from_h[:, :mlp] + b_t @ W_pb^T + bias_post)        posterior layer 1
    mean, lv = (hidden @ W_out^T + b_out).chunk(2); lv = clamp(lv, -8, 8)
    z      = mean + exp(lv / 2) * eps_t                                     reparameterised sample
    gates  = G_t + from_h[:, mlp:] + z @ W_lat^T     G = embed(o_t) @ W_embed^T + b_ih + b_hh
    c' = sigmoid(f) c + sigmoid(i) tanh(g);  h' = sigmoid(o) tanh(c')

Outputs: h_{t-1} for every step, z (twice: ``z`` for the ELBO, ``z_aux`` for the auxiliary
head), the posterior's mean and clamped log-variance, and the final (h_T, c_T).

The forward runs without autograd into preallocated time-major buffers; the backward is one
reverse loop of small matrix products (the per-step work), and every weight gradient is one
matrix product over all B*T rows after the loop, as cuDNN does.

The auxiliary-gradient cut (Ke et al. 2019, section 2.4: the auxiliary cost must not train the
backward network). As an autograd function the node is exact: every input gets the gradient of
everything. :func:`aux_cut_nodes` finds, for a backward pass, the nodes whose ``z_aux`` output
carries all of the auxiliary cost's way to the backward network; set ``cut_aux`` on them and
their backward runs two channels stacked along the batch -- A: the gradients of all outputs but
``z_aux``, B: ``z_aux``'s -- gives every input A + B except the backward states ``b``, which get
A only. One backward pass then equals the two passes of ``learner/elbo.py``'s reference.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch.autograd.function import once_differentiable

LOG_VAR_CLAMP = 8.0
LEAKY_SLOPE = 0.01  # nn.LeakyReLU / F.leaky_relu default

# Output positions (see PosteriorRecurrence.forward).
OUT_H_PREV, OUT_Z, OUT_Z_AUX, OUT_MEAN, OUT_LOG_VAR, OUT_H_LAST, OUT_C_LAST = range(7)


class PosteriorRecurrence(torch.autograd.Function):
    """(h0, c0, b, W_pb, bias_post, W_h, W_out, b_out, W_lat, G, eps) ->
    (h_prev, z, z_aux, mean, log_var, h_T, c_T); shapes in :func:`posterior_recurrence`."""

    @staticmethod
    def forward(ctx, h0, c0, b, w_pb, bias_post, w_h, w_out, b_out, w_lat, gates_in, eps):
        batch, steps, hidden = b.shape
        mlp = w_pb.shape[0]
        latent = w_lat.shape[1]
        four_h = 4 * hidden
        dtype, device = h0.dtype, h0.device
        new = dict(dtype=dtype, device=device)
        # Per-step input parts, time-major: [posterior layer-1 b_t part | LSTM gates' o_t part].
        # The per-step product with h_{t-1} is then added in place: fh[t] += h_{t-1} @ W_h^T.
        fh = torch.empty(steps, batch, mlp + four_h, **new)
        fh_batch_first = fh.transpose(0, 1)
        fh_batch_first[:, :, :mlp] = torch.nn.functional.linear(b, w_pb, bias_post)
        fh_batch_first[:, :, mlp:] = gates_in
        hs = torch.empty(steps + 1, batch, hidden, **new)   # h_0 .. h_T
        cs = torch.empty(steps + 1, batch, hidden, **new)   # c_0 .. c_T
        tanh_c = torch.empty(steps, batch, hidden, **new)   # tanh(c_t), t = 1..T
        post = torch.empty(steps, batch, 2 * latent, **new)  # posterior [mean | raw log-variance]
        log_var = torch.empty(steps, batch, latent, **new)
        std = torch.empty(steps, batch, latent, **new)
        zs = torch.empty(steps, batch, latent, **new)
        eps_t = eps.transpose(0, 1)
        hs[0] = h0
        cs[0] = c0
        w_h_t, w_out_t, w_lat_t = w_h.t(), w_out.t(), w_lat.t()
        h2 = 2 * hidden
        h3 = 3 * hidden
        leaky = torch.nn.functional.leaky_relu_
        for t, (fh_t, post_t, lv_t, std_t, z_t, eps_s, h_prev, c_prev, h_next, c_next, tc_t) in enumerate(zip(
                fh.unbind(0), post.unbind(0), log_var.unbind(0), std.unbind(0), zs.unbind(0), eps_t.unbind(0),
                hs[:-1].unbind(0), cs[:-1].unbind(0), hs[1:].unbind(0), cs[1:].unbind(0), tanh_c.unbind(0))):
            fh_t.addmm_(h_prev, w_h_t)
            hid = fh_t[:, :mlp]
            leaky(hid, LEAKY_SLOPE)
            torch.addmm(b_out, hid, w_out_t, out=post_t)
            torch.clamp(post_t[:, latent:], -LOG_VAR_CLAMP, LOG_VAR_CLAMP, out=lv_t)
            torch.mul(lv_t, 0.5, out=std_t).exp_()
            torch.addcmul(post_t[:, :latent], std_t, eps_s, out=z_t)
            gates = fh_t[:, mlp:]
            gates.addmm_(z_t, w_lat_t)
            gates[:, :h2].sigmoid_()
            gates[:, h2:h3].tanh_()
            gates[:, h3:].sigmoid_()
            torch.mul(gates[:, hidden:h2], c_prev, out=c_next).addcmul_(gates[:, :hidden], gates[:, h2:h3])
            torch.mul(gates[:, h3:], torch.tanh(c_next, out=tc_t), out=h_next)
        ctx.save_for_backward(b, w_pb, w_h, w_out, w_lat, eps, fh, hs, cs, tanh_c, post, std, zs)
        ctx.cut_aux = False  # set by aux_cut_nodes' caller for one backward pass
        z_out = zs.transpose(0, 1)
        return (hs[:-1].transpose(0, 1), z_out, z_out.clone(), post[:, :, :latent].transpose(0, 1),
                log_var.transpose(0, 1), hs[-1].clone(), cs[-1].clone())

    @staticmethod
    @once_differentiable
    def backward(ctx, g_h_prev, g_z, g_z_aux, g_mean, g_log_var, g_h_last, g_c_last):
        b, w_pb, w_h, w_out, w_lat, eps, fh, hs, cs, tanh_c, post, std, zs = ctx.saved_tensors
        steps, batch, width = fh.shape
        hidden = hs.shape[-1]
        latent = zs.shape[-1]
        mlp = width - 4 * hidden
        channels = 2 if ctx.cut_aux else 1
        rows = channels * batch
        new = dict(dtype=fh.dtype, device=fh.device)

        # Every per-step derivative factor at once, before the loop.
        acts = fh[:, :, mlp:].unflatten(-1, (4, hidden))          # (T, B, 4, H): sigmoid i, f, tanh g, sigmoid o
        i, f, g, o = acts.unbind(2)
        d_act = torch.empty_like(acts)                             # d gate pre-activation per unit dc (i, f, g) / dh (o)
        torch.mul(g, i * (1 - i), out=d_act[:, :, 0])
        torch.mul(cs[:-1], f * (1 - f), out=d_act[:, :, 1])
        torch.mul(i, 1 - g * g, out=d_act[:, :, 2])
        torch.mul(tanh_c, o * (1 - o), out=d_act[:, :, 3])
        dc_from_dh = o * (1 - tanh_c * tanh_c)                     # (T, B, H)
        hid = fh[:, :, :mlp]
        leaky_grad = torch.where(hid > 0, 1.0, LEAKY_SLOPE).to(fh.dtype)  # (T, B, mlp)
        raw_lv = post[:, :, latent:]
        clamp_pass = ((raw_lv >= -LOG_VAR_CLAMP) & (raw_lv <= LOG_VAR_CLAMP)).to(fh.dtype)
        dlv_from_dz = eps.transpose(0, 1) * std * 0.5 * clamp_pass  # (T, B, Z)

        # Incoming gradients, time-major, channel-stacked: (T, C, B, .). Channel B (the
        # auxiliary cost) gets only z_aux's gradient.
        def stacked(a_part, b_part, size):
            out = torch.zeros(steps, channels, batch, size, **new)
            if a_part is not None:
                out[:, 0] = a_part.transpose(0, 1)
            if b_part is not None:
                out[:, channels - 1] += b_part.transpose(0, 1)
            return out

        g_z_st = stacked(g_z, g_z_aux, latent)
        g_post_st = torch.zeros(steps, channels, batch, 2 * latent, **new)
        g_post_st[:, 0, :, :latent] = g_mean.transpose(0, 1)
        g_post_st[:, 0, :, latent:] = g_log_var.transpose(0, 1) * clamp_pass
        g_h_st = stacked(g_h_prev, None, hidden)

        d_fh = torch.empty(steps, channels, batch, width, **new)   # d [pre-activation of hidden | gates]
        d_post = torch.empty(steps, channels, batch, 2 * latent, **new)
        dh = torch.zeros(channels, batch, hidden, **new)
        dc = torch.zeros(channels, batch, hidden, **new)
        dh[0] = g_h_last
        dc[0] = g_c_last
        d_hid = torch.empty(rows, mlp, **new)
        d_z = torch.empty(rows, latent, **new)
        dct = torch.empty(channels, batch, hidden, **new)
        d_fh_4 = d_fh[:, :, :, mlp:].unflatten(-1, (4, hidden))    # (T, C, B, 4, H)
        for t in range(steps - 1, -1, -1):
            dfh_t = d_fh[t]
            dgates = d_fh_4[t]
            dact_t = d_act[t]
            torch.addcmul(dc, dh, dc_from_dh[t], out=dct)
            torch.mul(dct.unsqueeze(2), dact_t[:, :3], out=dgates[:, :, :3])
            torch.mul(dh, dact_t[:, 3], out=dgates[:, :, 3])
            torch.mul(dct, f[t], out=dc)
            dg2 = dfh_t[:, :, mlp:].reshape(rows, 4 * hidden)
            torch.addmm(g_z_st[t].view(rows, latent), dg2, w_lat, out=d_z)
            dpost_t = d_post[t]
            dz3 = d_z.view(channels, batch, latent)
            torch.add(g_post_st[t, :, :, :latent], dz3, out=dpost_t[:, :, :latent])
            torch.addcmul(g_post_st[t, :, :, latent:], dz3, dlv_from_dz[t], out=dpost_t[:, :, latent:])
            torch.mm(dpost_t.view(rows, 2 * latent), w_out, out=d_hid)
            torch.mul(d_hid.view(channels, batch, mlp), leaky_grad[t], out=dfh_t[:, :, :mlp])
            torch.addmm(g_h_st[t].view(rows, hidden), dfh_t.view(rows, width), w_h, out=dh.view(rows, hidden))

        # Sum the channels for everything but the backward states, then the weight gradients
        # as products over all B*T rows.
        d_fh_all = d_fh.sum(1) if channels == 2 else d_fh[:, 0]    # (T, B, width)
        d_post_all = d_post.sum(1) if channels == 2 else d_post[:, 0]
        flat = steps * batch
        d_fh_flat = d_fh_all.reshape(flat, width)
        d_pre_a = d_fh[:, 0, :, :mlp]                               # channel A: the ELBO only
        grad = [None] * 11
        needs = ctx.needs_input_grad
        if needs[0]:
            grad[0] = dh.sum(0) if channels == 2 else dh[0]
        if needs[1]:
            grad[1] = dc.sum(0) if channels == 2 else dc[0]
        if needs[2]:
            grad[2] = torch.matmul(d_pre_a, w_pb).transpose(0, 1)
        if needs[3]:
            grad[3] = d_fh_flat[:, :mlp].t().mm(b.transpose(0, 1).reshape(flat, hidden))
        if needs[4]:
            grad[4] = d_fh_flat[:, :mlp].sum(0)
        if needs[5]:
            grad[5] = d_fh_flat.t().mm(hs[:-1].reshape(flat, hidden))
        d_post_flat = d_post_all.reshape(flat, 2 * latent)
        if needs[6]:
            grad[6] = d_post_flat.t().mm(fh[:, :, :mlp].reshape(flat, mlp))
        if needs[7]:
            grad[7] = d_post_flat.sum(0)
        if needs[8]:
            grad[8] = d_fh_flat[:, mlp:].t().mm(zs.reshape(flat, latent))
        if needs[9]:
            grad[9] = d_fh_all[:, :, mlp:].transpose(0, 1)
        return tuple(grad)


def posterior_recurrence(h0, c0, b, w_pb, bias_post, w_h, w_out, b_out, w_lat, gates_in, eps):
    """h0, c0 (B, H); b (B, T, H) backward states; w_pb (mlp, H), bias_post (mlp); w_h
    (mlp + 4H, H); w_out (2Z, mlp), b_out (2Z); w_lat (4H, Z); gates_in (B, T, 4H); eps (B, T, Z).
    Returns h_prev (B, T, H), z (B, T, Z), z_aux (B, T, Z: the same values, for the auxiliary
    head), mean (B, T, Z), log_var (B, T, Z), h_T (B, H), c_T (B, H)."""
    return PosteriorRecurrence.apply(h0, c0, b, w_pb, bias_post, w_h, w_out, b_out, w_lat, gates_in, eps)


def _is_recurrence(node) -> bool:
    return getattr(node, "_forward_cls", None) is PosteriorRecurrence


def aux_cut_nodes(elbo_loss: torch.Tensor, aux_loss: torch.Tensor, backward_net: Iterable[torch.Tensor]):
    """The recurrence nodes to cut so that one backward pass of ``elbo_loss + aux_loss`` gives the
    backward network only the ELBO's gradient, or None when the graph does not allow it.

    It allows it when every way from ``aux_loss`` to a backward-network parameter enters a
    recurrence node through its ``z_aux`` output, and no way from ``elbo_loss`` enters one
    through ``z_aux``. (The walks stop at recurrence nodes: what lies above them is theirs.)"""
    backward_ids = {id(p) for p in backward_net}
    cut = []

    def walk(root, from_aux: bool) -> bool:
        if root.grad_fn is None:
            return True
        stack, seen = [root.grad_fn], set()
        while stack:
            node = stack.pop()
            if node in seen:
                continue
            seen.add(node)
            for nxt, index in node.next_functions:
                if nxt is None:
                    continue
                if _is_recurrence(nxt):
                    if from_aux:
                        if index != OUT_Z_AUX:
                            return False
                        if nxt not in cut:
                            cut.append(nxt)
                    elif index == OUT_Z_AUX:
                        return False
                    continue
                variable = getattr(nxt, "variable", None)
                if variable is not None:
                    if from_aux and id(variable) in backward_ids:
                        return False
                    continue
                stack.append(nxt)
        return True

    if not walk(aux_loss, True) or not walk(elbo_loss, False):
        return None
    return cut
