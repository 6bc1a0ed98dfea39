"""The latent model's forward recurrence as one autograd node, with a hand-written backward.

For t = 1..T, with h, c = h_{t-1}, c_{t-1} (``common/model.py``: LatentModel.forward(fused=False)
runs the same maths as a plain autograd loop, the reference this is tested against)::

    hidden = leaky_relu(h @ W_post^T + b_t @ W_pb^T + bias_post)      posterior, first layer
    mean, lv = (hidden @ W_out^T + b_out).chunk(2); lv = clamp(lv, -8, 8)
    z      = mean + exp(lv / 2) * eps_t                               reparameterised sample
    gates  = G_t + [h, z] @ [W_hh, W_lat]^T        G = embed(o_t) @ W_embed^T + b_ih + b_hh
    c' = sigmoid(f) c + sigmoid(i) tanh(g);  h' = sigmoid(o) tanh(c')

Outputs: h_{t-1} and [h_{t-1}, z_t] for every step (the prior's and the decoders' inputs), z_t
again as ``z_aux`` (the auxiliary head's input), the posterior's mean and clamped log-variance,
and the final (h_T, c_T).

The forward runs without autograd into preallocated time-major buffers (h_{t-1} and z_t side
by side, so that the gates are one product) and also writes the LSTM cell's derivative
factors while a step is in cache; the backward is one reverse loop of three small products per
step, and every weight gradient is one product over all B*T rows after the loop, as cuDNN does.

The auxiliary-gradient cut (Ke et al. 2019, section 2.4: the auxiliary cost must not train the
backward network). As an autograd function the node is exact: every input gets the gradient of
all its outputs. Set ``cut_aux`` on the node (learner/elbo.py: backpropagate, after
:func:`aux_cut_nodes` has checked that the auxiliary cost reaches the backward network only
through ``z_aux``, and the ELBO never through it) and the backward runs a second channel
stacked along the batch that carries ``z_aux``'s gradient alone: every input gets the total,
the backward states ``b`` get the total less that channel, i.e. the ELBO's gradient only. One
backward pass then equals the reference's two (the auxiliary cost's gradient taken apart).

bf16 (``matmul_dtype``, set by :func:`posterior_recurrence` under autocast): the operands of the
node's large products -- the gates' product in both loops and the products over all B*T rows
(b's projection, the weight gradients, b's gradient) -- round to bf16 and the results land in
fp32; everything else, h and the cell state included, stays fp32. The posterior's per-step
products (B x H x mlp) are no faster in bf16 at the batch sizes used (measured), so they do not.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch.autograd.function import once_differentiable

LOG_VAR_CLAMP = 8.0  # as in the authors' code: log-variances clamped to [-8, 8]
LEAKY_SLOPE = 0.01  # nn.LeakyReLU / F.leaky_relu default

# Output positions, and the position of the backward states among the inputs.
OUT_H_PREV, OUT_HZ, OUT_Z_AUX, OUT_MEAN, OUT_LOG_VAR, OUT_H_LAST, OUT_C_LAST = range(7)
IN_B = 2


class PosteriorRecurrence(torch.autograd.Function):
    """(h0, c0, b, W_pb, W_post, bias_post, W_hh, W_lat, W_out, b_out, G, eps) ->
    (h_prev, hz, z_aux, mean, log_var, h_T, c_T); shapes in :func:`posterior_recurrence`."""

    @staticmethod
    def forward(ctx, h0, c0, b, w_pb, w_post, bias_post, w_hh, w_lat, w_out, b_out, gates_in, eps,
                matmul_dtype=None):
        batch, steps, hidden = b.shape
        mlp, latent = w_pb.shape[0], w_lat.shape[1]
        new = dict(dtype=h0.dtype, device=h0.device)
        training = any(ctx.needs_input_grad)
        low = ctx.matmul_dtype = matmul_dtype
        if low is None:
            post_in = torch.nn.functional.linear(b, w_pb, bias_post)   # b_t part, (B, T, mlp)
        else:
            post_in = torch.nn.functional.linear(b.to(low), w_pb.to(low)).float().add_(bias_post)
        hzs = torch.empty(steps + 1, batch, hidden + latent, **new)  # [h_{t-1}, z_t]; h_T last
        hid = torch.empty(steps, batch, mlp, **new)           # posterior hidden layer
        act = torch.empty(steps, batch, 4 * hidden, **new)    # gate activations i, f, g, o
        post = torch.empty(steps, batch, 2 * latent, **new)   # [mean | raw log-variance]
        log_var = torch.empty(steps, batch, latent, **new)    # clamped
        std = torch.empty(steps, batch, latent, **new)
        c = c0.clone()
        tanh_c = torch.empty(batch, hidden, **new)
        hzs[0, :, :hidden] = h0
        hs, zs = hzs[:, :, :hidden], hzs[:, :, hidden:]
        w_post_t, w_out_t = w_post.t(), w_out.t()
        w_hz_t = torch.cat([w_hh, w_lat], 1).t()
        if low is not None:
            # The gates' product is the loop's largest; its operands round to ``low`` and the
            # sum with G lands in fp32 (the smaller posterior products gain nothing from bf16).
            w_hz_t, gates_low = w_hz_t.to(low), torch.empty(batch, 4 * hidden, dtype=low, device=h0.device)
        gate_i, gate_f, gate_g, gate_o = act.unflatten(-1, (4, hidden)).unbind(2)
        step_lists = [post_in.unbind(1), gates_in.unbind(1), eps.unbind(1), hid.unbind(0), act.unbind(0),
                      act[:, :, :2 * hidden].unbind(0), post.unbind(0), post[:, :, :latent].unbind(0),
                      post[:, :, latent:].unbind(0), log_var.unbind(0), std.unbind(0), hzs.unbind(0),
                      hs.unbind(0), zs.unbind(0), hs[1:].unbind(0),
                      gate_i.unbind(0), gate_f.unbind(0), gate_g.unbind(0), gate_o.unbind(0)]
        if training:
            # Backward factors: d gate pre-activation = dc_total * d_act[:, :3] (i, f, g) and
            # dh * d_act[:, 3] (o), where dc_total = dc + dh * dc_dh.
            d_act = torch.empty(steps, batch, 4, hidden, **new)
            dc_dh = torch.empty(steps, batch, hidden, **new)
            tmp = torch.empty(batch, hidden, **new)
            step_lists += [d_act.view(steps, batch, 4 * hidden).unbind(0), d_act[:, :, 0].unbind(0),
                           d_act[:, :, 1].unbind(0), d_act[:, :, 2].unbind(0), d_act[:, :, 3].unbind(0),
                           dc_dh.unbind(0)]
        leaky = torch.nn.functional.leaky_relu_
        addmm, mul, addcmul = torch.addmm, torch.mul, torch.addcmul
        for (p_t, g_in_t, eps_t, hid_t, act_t, if_t, post_t, mean_t, raw_lv_t, lv_t, std_t, hz_t, h, z_t,
             h_next, i, f, g, o, *factors) in zip(*step_lists):
            addmm(p_t, h, w_post_t, out=hid_t)
            leaky(hid_t, LEAKY_SLOPE)
            addmm(b_out, hid_t, w_out_t, out=post_t)
            torch.clamp(raw_lv_t, -LOG_VAR_CLAMP, LOG_VAR_CLAMP, out=lv_t)
            mul(lv_t, 0.5, out=std_t).exp_()
            addcmul(mean_t, std_t, eps_t, out=z_t)
            if low is None:
                addmm(g_in_t, hz_t, w_hz_t, out=act_t)
            else:
                torch.add(g_in_t, torch.mm(hz_t.to(low), w_hz_t, out=gates_low), out=act_t)
            if_t.sigmoid_()
            g.tanh_()
            o.sigmoid_()
            if training:
                d_t, d_i, d_f, d_g, d_o, dc_dh_t = factors
                addcmul(act_t, act_t, act_t, value=-1, out=d_t)          # a (1 - a)
                d_i.mul_(g)                                              # g i (1 - i)
                d_f.mul_(c)                                              # c_{t-1} f (1 - f)
                addcmul(i, mul(i, g, out=tmp), g, value=-1, out=d_g)     # i (1 - g^2)
            c.mul_(f).addcmul_(i, g)
            mul(o, torch.tanh(c, out=tanh_c), out=h_next)
            if training:
                d_o.mul_(tanh_c)                                         # tanh(c_t) o (1 - o)
                addcmul(o, mul(o, tanh_c, out=tmp), tanh_c, value=-1, out=dc_dh_t)  # o (1 - tanh^2 c_t)
        if training:
            ctx.save_for_backward(b, w_pb, w_post, w_hh, w_lat, w_out, eps, hid, act, hzs, post, std, d_act, dc_dh)
        ctx.cut_aux = False  # set by backpropagate (learner/elbo.py) for one backward pass
        return (hs[:-1].transpose(0, 1), hzs[:-1].transpose(0, 1), zs[:-1].transpose(0, 1).clone(),
                post[:, :, :latent].transpose(0, 1), log_var.transpose(0, 1), hs[-1].clone(), c)

    @staticmethod
    @once_differentiable
    def backward(ctx, g_h_prev, g_hz, g_z_aux, g_mean, g_log_var, g_h_last, g_c_last):
        b, w_pb, w_post, w_hh, w_lat, w_out, eps, hid, act, hzs, post, std, d_act, dc_dh = ctx.saved_tensors
        steps, batch, mlp = hid.shape
        hidden, latent = w_hh.shape[1], w_lat.shape[1]
        # Channels, stacked along the batch: with the cut, [aux, total] -- aux: z_aux's gradient
        # alone; total: every output's -- without it, [total] alone. Everything but b takes the
        # total; b takes total - aux: the gradient of every output but z_aux.
        channels = 2 if ctx.cut_aux else 1
        total = channels - 1
        rows = channels * batch
        new = dict(dtype=hid.dtype, device=hid.device)

        raw_lv = post[:, :, latent:]
        clamp_pass = ((raw_lv >= -LOG_VAR_CLAMP) & (raw_lv <= LOG_VAR_CLAMP)).to(hid.dtype)
        dlv_dz = eps.transpose(0, 1) * std * 0.5 * clamp_pass        # d raw log-variance / d z
        # Incoming gradients, time-major, per channel: of [h_{t-1}, z_t] (T, C, B, H + Z), and of
        # the posterior's [mean, raw log-variance] (T, C, B, 2Z).
        g_in = torch.empty(steps, channels, batch, hidden + latent, **new)
        torch.add(g_hz[:, :, :hidden], g_h_prev, out=g_in[:, total, :, :hidden].transpose(0, 1))
        torch.add(g_hz[:, :, hidden:], g_z_aux, out=g_in[:, total, :, hidden:].transpose(0, 1))
        if channels == 2:
            g_in[:, 0, :, :hidden] = 0
            g_in[:, 0, :, hidden:] = g_z_aux.transpose(0, 1)
        g_post = torch.zeros(steps, channels, batch, 2 * latent, **new)
        g_post[:, total, :, :latent] = g_mean.transpose(0, 1)
        torch.mul(g_log_var.transpose(0, 1), clamp_pass, out=g_post[:, total, :, latent:])

        # Gradients of the posterior pre-activation and of the gates for step t, both channels,
        # as rows t B .. (t + C) B: step t's aux rows are step t - 1's total rows, written after
        # them, so the total rows of all steps end up in order from row (C - 1) B on.
        d_pre_rows = torch.empty((steps + channels - 1) * batch, mlp, **new)
        d_gate_rows = torch.empty((steps + channels - 1) * batch, 4 * hidden, **new)
        d_pre = d_pre_rows[total * batch:].view(steps, batch, mlp)             # total channel
        d_gates = d_gate_rows[total * batch:].view(steps, batch, 4 * hidden)
        d_pre_aux = torch.empty(steps, batch, mlp, **new) if channels == 2 else None
        d_post = torch.empty(steps, channels, batch, 2 * latent, **new)
        dh = torch.zeros(channels, batch, hidden, **new)
        dc = torch.zeros(channels, batch, hidden, **new)
        dh[total] = g_h_last
        dc[total] = g_c_last
        dct = torch.empty(channels, batch, hidden, **new)
        dct_wide = dct.unsqueeze(2)
        d_hz = torch.empty(rows, hidden + latent, **new)
        d_hid = torch.empty(rows, mlp, **new)
        d_hid_3 = d_hid.view(channels, batch, mlp)
        d_z_3 = d_hz[:, hidden:].view(channels, batch, latent)
        dh_from_gates, dh_2d = d_hz[:, :hidden], dh.view(rows, hidden)
        w_hz = torch.cat([w_hh, w_lat], 1)                            # (4H, H + Z)
        low = ctx.matmul_dtype
        if low is not None:
            w_hz, d_hz_low = w_hz.to(low), torch.empty(rows, hidden + latent, dtype=low, device=hid.device)
        pre_steps = [d_pre_rows[t * batch:(t + channels) * batch] for t in range(steps)]
        gate_steps = [d_gate_rows[t * batch:(t + channels) * batch] for t in range(steps)]
        step_lists = [pre_steps, gate_steps, d_act[:, :, :3].unbind(0), d_act[:, :, 3].unbind(0),
                      dc_dh.unbind(0), act.unflatten(-1, (4, hidden))[:, :, 1].unbind(0), g_in.unbind(0),
                      d_post.unbind(0), g_post.unbind(0), dlv_dz.unbind(0), hid.unbind(0)]
        leaky_backward = torch.ops.aten.leaky_relu_backward.grad_input
        addmm, mm, mul, addcmul = torch.addmm, torch.mm, torch.mul, torch.addcmul
        for t in range(steps - 1, -1, -1):
            pre_t, gates_t, d_ifg, d_o, dc_dh_t, f, g_in_t, post_t, g_post_t, dlv_dz_t, hid_t = (
                lst[t] for lst in step_lists)
            gates4 = gates_t.view(channels, batch, 4, hidden)
            addcmul(dc, dh, dc_dh_t, out=dct)
            mul(dct_wide, d_ifg, out=gates4[:, :, :3])
            mul(dh, d_o, out=gates4[:, :, 3])
            mul(dct, f, out=dc)
            if low is None:
                addmm(g_in_t.view(rows, hidden + latent), gates_t, w_hz, out=d_hz)   # [dh, dz]
            else:
                torch.add(g_in_t.view(rows, hidden + latent), mm(gates_t.to(low), w_hz, out=d_hz_low), out=d_hz)
            torch.add(g_post_t[:, :, :latent], d_z_3, out=post_t[:, :, :latent])
            addcmul(g_post_t[:, :, latent:], d_z_3, dlv_dz_t, out=post_t[:, :, latent:])
            mm(post_t.view(rows, 2 * latent), w_out, out=d_hid)
            leaky_backward(d_hid_3, hid_t, LEAKY_SLOPE, True, grad_input=pre_t.view(channels, batch, mlp))
            addmm(dh_from_gates, pre_t, w_post, out=dh_2d)
            if d_pre_aux is not None:
                d_pre_aux[t] = pre_t[:batch]   # before step t - 1 overwrites it
        d_pre_elbo = d_pre if d_pre_aux is None else d_pre - d_pre_aux

        # Every weight gradient as one product over all B*T rows.
        flat = steps * batch
        d_pre_flat, d_gates_flat = d_pre.view(flat, mlp), d_gates.view(flat, 4 * hidden)
        d_post_flat = d_post[:, total].reshape(flat, 2 * latent)
        needs = ctx.needs_input_grad

        def product(x, y):
            """x @ y: the products over all B*T rows, in ``low`` when set (8x faster in bf16
            on AMX), the result in fp32."""
            return torch.matmul(x, y) if low is None else torch.matmul(x.to(low), y.to(low)).float()

        grad = [None] * 13
        if needs[0]:
            grad[0] = dh[total]
        if needs[1]:
            grad[1] = dc[total]
        if needs[2]:
            grad[2] = product(d_pre_elbo, w_pb).transpose(0, 1)
        if needs[3]:
            grad[3] = product(d_pre_flat.t(), b.transpose(0, 1).reshape(flat, hidden))
        if needs[4]:
            grad[4] = product(d_pre_flat.t(), hzs[:-1, :, :hidden].reshape(flat, hidden))
        if needs[5]:
            grad[5] = d_pre_flat.sum(0)
        if needs[6] or needs[7]:
            d_w_hz = product(d_gates_flat.t(), hzs[:-1].reshape(flat, hidden + latent))
            grad[6], grad[7] = d_w_hz[:, :hidden], d_w_hz[:, hidden:]
        if needs[8]:
            grad[8] = product(d_post_flat.t(), hid.view(flat, mlp))
        if needs[9]:
            grad[9] = d_post_flat.sum(0)
        if needs[10]:
            grad[10] = d_gates.transpose(0, 1)
        return tuple(grad)


def posterior_recurrence(h0, c0, b, w_pb, w_post, bias_post, w_hh, w_lat, w_out, b_out, gates_in, eps):
    """h0, c0 (B, H); b (B, T, H) backward states; w_pb, w_post (mlp, H), bias_post (mlp): the
    posterior's first layer on [h, b]; w_hh (4H, H), w_lat (4H, Z): the LSTM cell's weights on
    h and z; w_out (2Z, mlp), b_out (2Z): the posterior's output layer; gates_in (B, T, 4H): the
    gates' o_t part with both biases; eps (B, T, Z) standard normal noise. Returns h_prev (B, T, H),
    hz = [h_prev, z] (B, T, H + Z), z_aux (B, T, Z: z again, for the auxiliary head), mean and
    log_var (B, T, Z), h_T and c_T (B, H)."""
    args = (h0, c0, b, w_pb, w_post, bias_post, w_hh, w_lat, w_out, b_out, gates_in, eps)
    device = h0.device.type
    if torch.is_autocast_enabled(device):
        # Under autocast (learner/elbo.py: precision_context) the inputs arrive mixed (b and
        # gates_in in bf16 from the batched products, the weights fp32), and autocast does not
        # reach the loop's out= products. So the node takes everything in fp32 and rounds to
        # autocast's dtype only the operands of its large products (the gates' product in the
        # loop, the products over all B*T rows); the cell state, h, the posterior sample and
        # every sum stay fp32. The casts are autograd ops: each input's gradient returns in
        # its own dtype.
        low = torch.get_autocast_dtype(device)
        with torch.autocast(device, enabled=False):
            return PosteriorRecurrence.apply(*(a.float() for a in args), low)
    return PosteriorRecurrence.apply(*args)


def _is_recurrence(node) -> bool:
    return getattr(node, "_forward_cls", None) is PosteriorRecurrence


def aux_cut_nodes(elbo_loss: torch.Tensor, aux_loss: torch.Tensor, backward_net: Iterable[torch.Tensor]):
    """The recurrence nodes to cut so that one backward pass of ``elbo_loss + aux_loss`` gives the
    backward network the ELBO's gradient only (and everything else both), or None when the graph
    does not allow it: then the auxiliary gradient needs a pass of its own.

    It allows it when the auxiliary cost enters recurrence nodes through their ``z_aux`` output
    only and, following it on through their inputs but ``b`` (where a cut node sends it),
    reaches no backward-network parameter; and the ELBO enters no recurrence node through
    ``z_aux`` (that channel is the auxiliary cost's alone)."""
    backward_ids = {id(p) for p in backward_net}
    cut = []

    def walk(root: torch.Tensor, from_aux: bool) -> bool:
        stack, seen = [root.grad_fn], set()
        while stack:
            node = stack.pop()
            if node is None or node in seen:
                continue
            seen.add(node)
            edges = node.next_functions
            if from_aux and _is_recurrence(node):
                edges = [edge for position, edge in enumerate(edges) if position != IN_B]
            for nxt, output in edges:
                if nxt is None:
                    continue
                if _is_recurrence(nxt):
                    if (output == OUT_Z_AUX) != from_aux:
                        return False
                    if from_aux and nxt not in cut:
                        cut.append(nxt)
                variable = getattr(nxt, "variable", None)
                if variable is not None:   # a leaf
                    if from_aux and id(variable) in backward_ids:
                        return False
                    continue
                stack.append(nxt)
        return True

    if not walk(aux_loss, True) or not walk(elbo_loss, False):
        return None
    return cut
