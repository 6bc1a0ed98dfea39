"""The latent model and its objective: the maths checked against torch, gradients, overfitting."""

from __future__ import annotations

import pytest
import torch

from common.model import LatentModel, ModelConfig, build_model, gaussian_kl, gaussian_nll
from common.weights import bytes_to_state, state_to_bytes
from learner.elbo import ElboConfig, backpropagate, kl_weight, objective, train_on_sequences

SMALL = dict(obs_dim=5, act_dim=2, embed=16, hidden=24, latent=4, mlp=32)


def test_kl_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    mq, mp = torch.randn(7, 3, 6, generator=g), torch.randn(7, 3, 6, generator=g)
    lq, lp = torch.randn(7, 3, 6, generator=g), torch.randn(7, 3, 6, generator=g)
    q = torch.distributions.Normal(mq, torch.exp(0.5 * lq))
    p = torch.distributions.Normal(mp, torch.exp(0.5 * lp))
    expected = torch.distributions.kl_divergence(q, p).sum(-1)
    torch.testing.assert_close(gaussian_kl(mq, lq, mp, lp), expected, rtol=1e-5, atol=1e-5)


def test_nll_matches_torch_distributions():
    g = torch.Generator().manual_seed(1)
    x, mean, log_var = (torch.randn(4, 5, generator=g) for _ in range(3))
    expected = -torch.distributions.Normal(mean, torch.exp(0.5 * log_var)).log_prob(x).sum(-1)
    torch.testing.assert_close(gaussian_nll(x, mean, log_var), expected, rtol=1e-5, atol=1e-5)


def test_kl_schedule_follows_its_formula():
    config = ElboConfig(kl_start=0.2, kl_step=0.0005)
    assert kl_weight(config, 0) == pytest.approx(0.2)
    assert kl_weight(config, 100) == pytest.approx(0.25)
    assert kl_weight(config, 1599) == pytest.approx(0.9995)
    assert kl_weight(config, 1600) == pytest.approx(1.0)
    assert kl_weight(config, 10**6) == 1.0


def _batch(seed=0, batch=3, steps=9):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, steps + 1, SMALL["obs_dim"], generator=g), torch.randn(batch, steps, SMALL["act_dim"], generator=g)


def _backward_grads(model: LatentModel, loss: torch.Tensor) -> list[torch.Tensor]:
    model.zero_grad(set_to_none=True)
    loss.backward(retain_graph=True)
    params = list(model.backward_lstm.parameters()) + list(model.backward_embed.parameters())
    return [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]


def test_auxiliary_cost_sends_no_gradient_to_the_backward_lstm():
    torch.manual_seed(0)
    model = LatentModel(ModelConfig(**SMALL))
    obs, actions = _batch()
    backward_net = model.backward_parameters()

    def grads_after(elbo_terms, with_aux: bool):
        """Gradients from backpropagate() on a fresh forward pass (same noise each time)."""
        out = model(obs, actions, generator=torch.Generator().manual_seed(0))
        elbo = sum(getattr(out, term).sum() for term in elbo_terms) if elbo_terms else out.kl.sum() * 0
        aux = out.aux_nll.sum() if with_aux else out.aux_nll.sum() * 0
        model.zero_grad(set_to_none=True)
        backpropagate(model, elbo, aux)
        return {name: (p.grad.clone() if p.grad is not None else torch.zeros_like(p))
                for name, p in model.named_parameters()}

    aux_only = grads_after([], with_aux=True)
    for name, param in model.named_parameters():
        if any(param is q for q in backward_net):
            assert torch.count_nonzero(aux_only[name]) == 0, name
    assert torch.count_nonzero(aux_only["post_out.weight"]) > 0  # it does train the posterior
    assert torch.count_nonzero(aux_only["aux.net.0.weight"]) > 0
    # Without the cut, the auxiliary cost would reach the backward LSTM through z_t.
    out = model(obs, actions, generator=torch.Generator().manual_seed(0))
    model.zero_grad(set_to_none=True)
    out.aux_nll.sum().backward()
    assert torch.count_nonzero(model.backward_lstm.weight_ih_l0.grad) > 0
    for term in ("obs_nll", "act_nll", "kl"):  # each ELBO term reaches the backward net
        assert torch.count_nonzero(grads_after([term], with_aux=False)["backward_lstm.weight_ih_l0"]) > 0
    # Together: the backward net's gradient is exactly the ELBO's.
    both = grads_after(["obs_nll", "act_nll", "kl"], with_aux=True)
    elbo_only = grads_after(["obs_nll", "act_nll", "kl"], with_aux=False)
    torch.testing.assert_close(both["backward_lstm.weight_hh_l0"], elbo_only["backward_lstm.weight_hh_l0"])
    assert not torch.allclose(both["post_out.weight"], elbo_only["post_out.weight"])


def test_carried_state_is_used_and_chunks_train_in_sequence():
    torch.manual_seed(0)
    model = LatentModel(ModelConfig(**SMALL))
    obs, actions = _batch(steps=10)
    first = model(obs[:, :6], actions[:, :5], generator=torch.Generator().manual_seed(1))
    carried = model(obs[:, 5:], actions[:, 5:], state=first.state, generator=torch.Generator().manual_seed(2))
    fresh = model(obs[:, 5:], actions[:, 5:], generator=torch.Generator().manual_seed(2))
    assert not torch.allclose(carried.obs_nll, fresh.obs_nll)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    iteration, history = train_on_sequences(model, optimizer, obs, actions, ElboConfig(chunk_length=4), 7)
    assert iteration == 10 and len(history) == 3  # chunks of 4, 4, 2 steps
    assert [m["schedule/kl_weight"] for m in history] == pytest.approx([0.2035, 0.204, 0.2045])


@pytest.mark.parametrize("kind,factor", [("latent", 2.0), ("recurrent-policy", 2.0), ("recurrent-decoder", 2.0)])
def test_each_method_overfits_a_tiny_dataset(kind, factor):
    """Loss falls by at least ``factor`` (measured from its first value; the loss can go
    negative for Gaussian NLLs, so compare the drop against its initial magnitude)."""
    torch.manual_seed(0)
    model = build_model(ModelConfig(**SMALL, kind=kind))
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    t = torch.linspace(0, 3, 13)
    obs = torch.stack([torch.stack([torch.sin(t + k), torch.cos(t + k), t, -t, t * k], -1) for k in range(4)])
    actions = obs[:, 1:, :2] - obs[:, :-1, :2]
    config = ElboConfig(chunk_length=6, kl_start=1.0)
    iteration, first = train_on_sequences(model, optimizer, obs, actions, config, 0,
                                          generator=torch.Generator().manual_seed(0))
    for _ in range(150):
        iteration, history = train_on_sequences(model, optimizer, obs, actions, config, iteration,
                                                generator=torch.Generator().manual_seed(iteration))
    start = sum(m["loss/total"] for m in first)
    end = sum(m["loss/total"] for m in history)
    assert start - end > (factor - 1) * abs(start), (kind, start, end)


def test_saved_and_loaded_model_gives_identical_outputs():
    torch.manual_seed(0)
    model = LatentModel(ModelConfig(**SMALL))
    restored = LatentModel(ModelConfig(**SMALL))
    restored.load_state_dict(bytes_to_state(state_to_bytes(model.state_dict())))
    obs, actions = _batch()
    a = model(obs, actions, generator=torch.Generator().manual_seed(5))
    b = restored(obs, actions, generator=torch.Generator().manual_seed(5))
    for field in ("obs_nll", "act_nll", "kl", "aux_nll"):
        torch.testing.assert_close(getattr(a, field), getattr(b, field), rtol=0, atol=0)


def test_objective_masks_padding():
    torch.manual_seed(0)
    model = LatentModel(ModelConfig(**SMALL))
    obs, actions = _batch(steps=6)
    out = model(obs, actions, generator=torch.Generator().manual_seed(0))
    mask = torch.ones(3, 6)
    mask[0, 4:] = 0
    elbo_loss, aux_loss, metrics = objective(out, ElboConfig(), 0, mask)
    w = kl_weight(ElboConfig(), 0)
    expected = ((out.obs_nll + out.act_nll + w * out.kl + 0.0005 * out.aux_nll) * mask).sum() / 3
    torch.testing.assert_close(elbo_loss + aux_loss, expected)
    assert metrics["schedule/kl_weight"] == pytest.approx(0.2)
