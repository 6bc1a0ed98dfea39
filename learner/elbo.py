"""The training objective of the latent model (Ke et al. 2019, eq. 4), in one place.

    loss = sum_t [ -log p(o_t | a_{t-1}, h_{t-1}, z_t) - log p(a_{t-1} | h_{t-1}, z_t)
                   [ - log p(r_t | h_{t-1}, z_t)     with a reward head (issue 9) ]
                   + beta * (-log p(b_t | z_t))
                   + w_kl(i) * KL(q(z_t | h_{t-1}, b_t) || p(z_t | h_{t-1})) ]

averaged over the batch, with w_kl(i) = min(1, kl_start + kl_step * i) at iteration i (paper,
appendix: start 0.15-0.25, step 0.0005; beta 0.0005).

"We don't account for the gradients of the auxiliary cost with respect to the backward
network" (section 2.4). Detaching the target b_t is not enough: the cost also reaches b_t
through z_t ~ q(z_t | h_{t-1}, b_t). So :func:`backpropagate` gives the auxiliary cost's
gradient to every parameter except the backward network's and adds it to the ELBO's: in the
same backward pass when the latent model's fused recurrence carries the cut (the default), else
in one extra pass (the reference). The baselines have no KL or auxiliary term; the same
function trains them. Long episodes train as consecutive chunks with the forward state
carried across and detached (truncated backpropagation; one optimiser step per chunk).
"""

from __future__ import annotations

import contextlib

import torch

from zforce.common.config import ElboConfig
from zforce.common.model import ModelOutput
from zforce.common.recurrence import aux_cut_nodes


PRECISIONS = ("float32", "bfloat16")


def precision_context(precision: str, device="cpu") -> contextlib.AbstractContextManager:
    """The context to run a model's forward and :func:`objective` in (not the backward, not the
    optimiser step): ``"float32"`` -> nothing; ``"bfloat16"`` -> ``torch.autocast`` to bf16
    on ``device``'s type, so that the batched products (both LSTMs' input projections, the
    backward LSTM, every MLP head) run in bf16 (AMX on CPUs that have it) while the weights,
    their gradients and the optimiser state stay fp32 (autocast casts per use; the casts'
    backward returns fp32 gradients). The fused recurrence's time loop and every loss term
    stay fp32 (common/recurrence.py: posterior_recurrence; common/model.py: full_precision)."""
    if precision == "float32":
        return contextlib.nullcontext()
    if precision == "bfloat16":
        return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)
    raise ValueError(f"precision {precision!r}: expected one of {PRECISIONS}")


def kl_weight(config: ElboConfig, iteration: int) -> float:
    return min(1.0, config.kl_start + config.kl_step * iteration)


def objective(out: ModelOutput, config: ElboConfig, iteration: int,
              mask: torch.Tensor | None = None, batch: int | None = None) -> tuple[torch.Tensor, torch.Tensor, dict[str, float]]:
    """(ELBO part of the loss, weighted auxiliary part, metrics): per step summed over time,
    mean over the batch; their sum is the loss. ``mask`` (B, T) marks real steps; ``batch``:
    the whole batch's size when ``out`` holds only some of its rows (the others ended)."""
    weight = kl_weight(config, iteration)
    if mask is None:
        mask = torch.ones_like(out.act_nll)
    batch = batch or out.act_nll.shape[0]
    # The reward head's term (zeros without one) is part of the likelihood, weight 1.
    elbo_loss = ((out.obs_nll + out.act_nll + out.reward_nll + weight * out.kl) * mask).sum() / batch
    aux_loss = config.aux_weight * (out.aux_nll * mask).sum() / batch
    loss = elbo_loss + aux_loss
    steps = mask.sum().clamp(min=1)
    with torch.no_grad():
        metrics = {
            "loss/total": loss.item(),
            "loss/obs_nll": ((out.obs_nll * mask).sum() / steps).item(),
            "loss/act_nll": ((out.act_nll * mask).sum() / steps).item(),
            "loss/kl": ((out.kl * mask).sum() / steps).item(),
            "loss/aux_nll": ((out.aux_nll * mask).sum() / steps).item(),
            "loss/reward_nll": ((out.reward_nll * mask).sum() / steps).item(),
            # The negative ELBO per step (no auxiliary term, full KL weight).
            "loss/neg_elbo_per_step": (((out.obs_nll + out.act_nll + out.kl) * mask).sum() / steps).item(),
            "schedule/kl_weight": weight,
        }
    return elbo_loss, aux_loss, metrics


def backpropagate(model: torch.nn.Module, elbo_loss: torch.Tensor, aux_loss: torch.Tensor,
                  two_pass: bool = False) -> None:
    """Accumulate d(elbo)/d(all) + d(aux)/d(all but the backward network) into ``.grad``.

    One backward pass where the graph allows it: the latent model's fused recurrence
    (common/recurrence.py) gives the auxiliary cost's gradient to its z_aux output only and,
    told to cut, keeps it from the backward states b_t while passing it to everything else.
    Otherwise (the reference loop, or ``two_pass``), the auxiliary gradient is taken in a
    separate pass over every parameter but the backward network's."""
    backward_net = set(model.backward_parameters()) if hasattr(model, "backward_parameters") else set()
    if aux_loss.requires_grad and backward_net:
        cut = None if two_pass else aux_cut_nodes(elbo_loss, aux_loss, backward_net)
        if cut is not None:
            for node in cut:
                node.cut_aux = True
            try:
                (elbo_loss + aux_loss).backward()
            finally:
                for node in cut:
                    node.cut_aux = False
            return
        others = [p for p in model.parameters() if p.requires_grad and p not in backward_net]
        aux_grads = torch.autograd.grad(aux_loss, others, retain_graph=True, allow_unused=True)
        elbo_loss.backward()
        for param, grad in zip(others, aux_grads):
            if grad is not None:
                param.grad = grad if param.grad is None else param.grad + grad
    else:
        (elbo_loss + aux_loss).backward()


def train_on_sequences(model: torch.nn.Module, optimizer: torch.optim.Optimizer, obs: torch.Tensor,
                       actions: torch.Tensor, config: ElboConfig, iteration: int,
                       mask: torch.Tensor | None = None, generator: torch.Generator | None = None,
                       rewards: torch.Tensor | None = None) -> tuple[int, list[dict]]:
    """Train on a batch of whole sequences, obs (B, T+1, ...), actions (B, T, ...), rewards
    (B, T) or None (for a model with a reward head), as consecutive chunks of
    ``config.chunk_length`` with the forward state carried, detached.
    Sequences shorter than the batch's longest are padded at their end (``mask`` 0 there): a
    chunk leaves out the rows whose sequences ended before it (the loss is still the mean over
    the whole batch), so one long episode does not make every row compute its padding.
    Returns (iterations after, metrics per chunk)."""
    steps, batch = actions.shape[1], actions.shape[0]
    state = None
    history = []
    rows = None  # the rows still running (None: all of them)
    # Rows drop out only where the mask is a prefix (padding at the end); a step masked out
    # mid-sequence keeps every row in every chunk.
    mask_prefix = mask is not None and bool((mask[:, 1:] <= mask[:, :-1]).all())
    for start in range(0, steps, config.chunk_length):
        end = min(start + config.chunk_length, steps)
        if mask_prefix:
            running = mask[:, start:end].any(1) if rows is None else mask[rows, start:end].any(1)
            if not bool(running.all()):
                kept = running.nonzero().squeeze(1)
                rows = kept if rows is None else rows[kept]
                state = None if state is None else tuple(s[kept] for s in state)
        pick = (lambda t: t) if rows is None else (lambda t: t[rows])
        chunk_rewards = None if rewards is None else pick(rewards[:, start:end])
        chunk_mask = None if mask is None else pick(mask[:, start:end])
        out = model(pick(obs[:, start: end + 1]), pick(actions[:, start:end]), state=state, generator=generator,
                    rewards=chunk_rewards, mask=chunk_mask)
        elbo_loss, aux_loss, metrics = objective(out, config, iteration, chunk_mask, batch=batch)
        optimizer.zero_grad(set_to_none=True)
        backpropagate(model, elbo_loss, aux_loss)
        metrics["grad/norm"] = float(torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip))
        optimizer.step()
        state = tuple(s.detach() for s in out.state)
        iteration += 1
        history.append(metrics)
    return iteration, history
