"""The latent model and its objective: the maths checked against torch, gradients, overfitting."""

from __future__ import annotations

import math

import pytest
import torch

from zforce.common.model import LatentModel, ModelConfig, build_model, gaussian_kl, gaussian_nll
from zforce.common.weights import bytes_to_state, state_to_bytes
from zforce.common.config import ElboConfig
from zforce.learner.elbo import backpropagate, kl_weight, objective, train_on_sequences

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


@pytest.mark.parametrize("fused", [True, False])
def test_padding_reaches_no_real_step_when_the_mask_is_given(fused):
    """b_t = g(o_t, b_{t+1}) over a row's real future only: rows padded at their end (replay
    windows of short runs, episodes of a batch of several lengths) give, on their real steps,
    the same terms whatever the padding holds; without the mask the backward LSTM reads it."""
    torch.manual_seed(0)
    model = LatentModel(ModelConfig(**SMALL))
    obs, actions = _batch(steps=7)
    mask = torch.ones(3, 7)
    mask[0, 3:] = 0     # 3 real steps
    mask[2, 6:] = 0     # 6 real steps; row 1 whole
    other_obs, other_actions = obs.clone(), actions.clone()
    other_obs[0, 4:] += 5.0 * torch.randn(4, SMALL["obs_dim"])    # o_4.. of row 0 are padding
    other_obs[2, 7:] -= 3.0
    other_actions[0, 3:] = 7.0
    runs = {}
    for name, (o, a) in {"one": (obs, actions), "other": (other_obs, other_actions)}.items():
        for masked in (True, False):
            runs[name, masked] = model(o, a, generator=torch.Generator().manual_seed(1), fused=fused,
                                       mask=mask if masked else None)
    real = mask.bool()
    for term in ("obs_nll", "act_nll", "kl", "aux_nll"):
        torch.testing.assert_close(getattr(runs["one", True], term)[real], getattr(runs["other", True], term)[real])
        # Row 1 has no padding: the mask changes nothing there.
        torch.testing.assert_close(getattr(runs["one", True], term)[1], getattr(runs["one", False], term)[1])
    assert not torch.allclose(runs["one", False].kl[0, :3], runs["other", False].kl[0, :3])  # unmasked: it leaks
    # Against each row alone, unpadded: the backward states of the real steps are the same.
    for row, length in ((0, 3), (2, 6)):
        alone = model.backward_states(obs[row: row + 1, : length + 1])
        padded = model.backward_states(obs, mask)[row: row + 1, :length]
        torch.testing.assert_close(padded, alone)


# ------------------------------------------------------------ the fused recurrence (common/recurrence.py)
def _clamping(model: LatentModel) -> LatentModel:
    """Push two posterior log-variances past the clamp (one above, one below), so that both
    sides of the clamp's gradient are exercised."""
    with torch.no_grad():
        model.post_out.bias[SMALL["latent"]:SMALL["latent"] + 2] += torch.tensor([9.0, -9.0])
    return model


def test_fused_recurrence_outputs_equal_the_reference_loop():
    torch.manual_seed(0)
    model = _clamping(LatentModel(ModelConfig(**SMALL)))
    obs, actions = _batch(steps=9)
    state = (0.5 * torch.randn(3, SMALL["hidden"]), torch.randn(3, SMALL["hidden"]))
    for carried in (None, state):
        fused = model(obs, actions, state=carried, generator=torch.Generator().manual_seed(4))
        reference = model(obs, actions, state=carried, generator=torch.Generator().manual_seed(4), fused=False)
        for field in ("obs_nll", "act_nll", "kl", "aux_nll"):
            torch.testing.assert_close(getattr(fused, field), getattr(reference, field), rtol=1e-5, atol=1e-5)
        for a, b in zip(fused.state, reference.state):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    with torch.no_grad():  # acting-time evaluation: the same numbers without a graph
        quiet = model(obs, actions, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(quiet.obs_nll, model(obs, actions, generator=torch.Generator().manual_seed(4)).obs_nll)


def _all_grads(model, obs, actions, fused: bool, config: ElboConfig, state=None) -> dict[str, torch.Tensor]:
    out = model(obs, actions, state=state, generator=torch.Generator().manual_seed(3), fused=fused)
    elbo_loss, aux_loss, _ = objective(out, config, 5)
    model.zero_grad(set_to_none=True)
    backpropagate(model, elbo_loss, aux_loss)
    return {name: p.grad.clone() if p.grad is not None else torch.zeros_like(p) for name, p in model.named_parameters()}


def test_fused_single_pass_gradients_equal_the_reference_two_passes():
    """One backward pass through the fused node (the auxiliary cut inside it) gives every
    parameter the same gradient as the reference: the autograd loop, with the auxiliary cost's
    gradient taken in a second pass over all but the backward network."""
    torch.manual_seed(0)
    model = _clamping(LatentModel(ModelConfig(**SMALL))).double()
    obs, actions = (x.double() for x in _batch(steps=9))
    config = ElboConfig(aux_weight=0.3)  # large enough for the auxiliary part to matter
    state = tuple(torch.randn(3, SMALL["hidden"], dtype=torch.float64) for _ in range(2))
    for carried in (state, None):
        fused = _all_grads(model, obs, actions, True, config, carried)
        reference = _all_grads(model, obs, actions, False, config, carried)
        assert fused.keys() == reference.keys()
        for name in reference:
            torch.testing.assert_close(fused[name], reference[name], rtol=1e-9, atol=1e-11, msg=name)
    # The backward network's gradient is the ELBO's alone; the rest does get the auxiliary one.
    no_aux = _all_grads(model, obs, actions, True, ElboConfig(aux_weight=0.0))  # no state, as the last
    backward_names = {name for name, p in model.named_parameters() if any(p is q for q in model.backward_parameters())}
    assert backward_names and all(n.startswith("backward_") for n in backward_names)
    for name in reference:
        if name in backward_names:
            torch.testing.assert_close(reference[name], no_aux[name], rtol=1e-9, atol=1e-11, msg=name)
    assert not torch.allclose(reference["post_out.weight"], no_aux["post_out.weight"])


def test_backpropagate_takes_one_pass_only_where_the_cut_holds(monkeypatch):
    from zforce.common.recurrence import aux_cut_nodes

    torch.manual_seed(0)
    model = LatentModel(ModelConfig(**SMALL))
    obs, actions = _batch()
    backward_net = model.backward_parameters()
    out = model(obs, actions, generator=torch.Generator().manual_seed(0))
    elbo_loss, aux_loss, _ = objective(out, ElboConfig(), 0)
    assert len(aux_cut_nodes(elbo_loss, aux_loss, backward_net)) == 1
    # The ELBO reaching z through z_aux, or the auxiliary cost reaching the node any other
    # way, would put one cost's gradient in the other's channel: no cut, two passes.
    assert aux_cut_nodes(elbo_loss + out.aux_nll.sum(), aux_loss, backward_net) is None
    assert aux_cut_nodes(elbo_loss, aux_loss + out.kl.sum(), backward_net) is None
    reference = model(obs, actions, generator=torch.Generator().manual_seed(0), fused=False)
    ref_elbo, ref_aux, _ = objective(reference, ElboConfig(), 0)
    assert aux_cut_nodes(ref_elbo, ref_aux, backward_net) is None
    # A state carried without detaching: the auxiliary cost reaches the earlier chunk's node
    # through its final state, where no cut applies.
    later = model(obs, actions, state=out.state, generator=torch.Generator().manual_seed(1))
    later_elbo, later_aux, _ = objective(later, ElboConfig(), 0)
    assert aux_cut_nodes(later_elbo, later_aux, backward_net) is None
    # The default path runs no separate auxiliary pass.
    def no_second_pass(*args, **kwargs):
        raise AssertionError("backpropagate took the two-pass path")
    monkeypatch.setattr(torch.autograd, "grad", no_second_pass)
    model.zero_grad(set_to_none=True)
    backpropagate(model, elbo_loss, aux_loss)
    assert out.aux_nll.grad_fn is not None and model.post_out.weight.grad is not None


def _recurrence_inputs(seed=0, batch=2, steps=3, hidden=3, mlp=4, latent=2):
    g = torch.Generator().manual_seed(seed)
    shapes = [(batch, hidden), (batch, hidden), (batch, steps, hidden), (mlp, hidden), (mlp, hidden), (mlp,),
              (4 * hidden, hidden), (4 * hidden, latent), (2 * latent, mlp), (2 * latent,),
              (batch, steps, 4 * hidden), (batch, steps, latent)]
    inputs = [torch.randn(*shape, generator=g, dtype=torch.float64) for shape in shapes]
    inputs[9][latent:] += torch.tensor([9.0, -9.0], dtype=torch.float64)  # both sides of the clamp
    for x in inputs[:-1]:  # not the noise
        x.requires_grad_()
    return inputs


def test_recurrence_backward_passes_gradcheck():
    from zforce.common.recurrence import PosteriorRecurrence

    assert torch.autograd.gradcheck(PosteriorRecurrence.apply, _recurrence_inputs())


def test_recurrence_cut_gives_b_the_gradient_of_all_but_z_aux():
    from zforce.common.recurrence import OUT_Z_AUX, PosteriorRecurrence

    inputs = _recurrence_inputs(seed=1)
    g = torch.Generator().manual_seed(2)

    def grads(cut: bool, zero_aux: bool):
        outputs = PosteriorRecurrence.apply(*inputs)
        outputs[0].grad_fn.cut_aux = cut
        g.manual_seed(2)
        seeds = [torch.randn(o.shape, generator=g, dtype=o.dtype) for o in outputs]
        if zero_aux:
            seeds[OUT_Z_AUX].zero_()
        return torch.autograd.grad(outputs, inputs[:-1], seeds)

    cut, full, without_aux = grads(True, False), grads(False, False), grads(False, True)
    for index, (a, b, c) in enumerate(zip(cut, full, without_aux)):
        torch.testing.assert_close(a, c if index == 2 else b, rtol=1e-10, atol=1e-12, msg=str(index))
    assert not torch.allclose(full[2], without_aux[2])


# ------------------------------------------------------------------------------ pixels
PIXELS = dict(SMALL, obs="pixels", image_size=16, obs_dim=3 * 16 * 16, conv_channels=[4, 8])


def _frames(seed=0, batch=2, steps=5, size=16):
    """Normalised frames (B, T+1, S, S, 3) of a moving bright square, and actions."""
    g = torch.Generator().manual_seed(seed)
    frames = torch.full((batch, steps + 1, size, size, 3), -0.5)
    for b in range(batch):
        for t in range(steps + 1):
            x = (b * 3 + t) % (size - 4)
            frames[b, t, 4:8, x: x + 4] = 0.5
    return frames, torch.randn(batch, steps, SMALL["act_dim"], generator=g)


def test_conv_encoder_and_decoder_shapes_mirror_each_other():
    from zforce.common.model import ConvDecoder, ConvEncoder

    for size, channels in ((64, [32, 64, 128, 256]), (16, [4, 8]), (33, [4, 8, 16])):
        encoder = ConvEncoder(size, channels, embed=7)
        assert encoder(torch.zeros(2, 3, size, size, 3)).shape == (2, 3, 7)
        mean, log_var = ConvDecoder(5, size, channels)(torch.zeros(2, 3, 5))
        assert mean.shape == log_var.shape == (2, 3, size, size, 3)
    # The authors' encoder: 64x64 through four layers flattens to 1024.
    assert ConvEncoder(64, [32, 64, 128, 256], 512).out[0].in_features == 1024
    with pytest.raises(ValueError, match="do not fit"):
        ConvEncoder(16, [4, 8, 16], 7)


@pytest.mark.parametrize("kind", ["latent", "recurrent-policy", "recurrent-decoder"])
def test_pixel_path_trains_a_step(kind):
    """One training step on 16x16 frames: finite loss, every parameter of the conv encoder and
    decoder gets a gradient and moves, and the observation loss falls over a few steps."""
    torch.manual_seed(0)
    model = build_model(ModelConfig(**PIXELS, kind=kind))
    frames, actions = _frames()
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    config = ElboConfig(chunk_length=5)
    before = {name: p.detach().clone() for name, p in model.named_parameters()}
    _, history = train_on_sequences(model, optimizer, frames, actions, config, 0,
                                    generator=torch.Generator().manual_seed(0))
    assert all(torch.isfinite(torch.tensor(m["loss/total"])) for m in history)
    conv = [n for n in before if ("embed" in n or "obs_decoder" in n) and ("convs" in n or "deconvs" in n)]
    assert conv
    for name in conv:
        if kind == "recurrent-policy" and "obs_decoder" in name:
            continue
        assert not torch.equal(before[name], dict(model.named_parameters())[name]), name
    first = history[0]["loss/obs_nll"]
    for _ in range(15):
        _, history = train_on_sequences(model, optimizer, frames, actions, config, 0,
                                        generator=torch.Generator().manual_seed(0))
    if kind != "recurrent-policy":
        assert history[0]["loss/obs_nll"] < first


def test_pixel_auxiliary_cost_sends_no_gradient_to_the_backward_encoder():
    torch.manual_seed(0)
    model = LatentModel(ModelConfig(**PIXELS))
    frames, actions = _frames()
    out = model(frames, actions, generator=torch.Generator().manual_seed(0))
    model.zero_grad(set_to_none=True)
    backpropagate(model, out.kl.sum() * 0, out.aux_nll.sum())
    backward_net = {id(p) for p in model.backward_parameters()}
    assert any("convs" in n for n, p in model.named_parameters() if id(p) in backward_net)
    for name, param in model.named_parameters():
        if id(param) in backward_net:
            assert param.grad is None or torch.count_nonzero(param.grad) == 0, name
    assert torch.count_nonzero(model.embed.convs[0].weight.grad) > 0  # the forward encoder learns from it


def test_pixel_model_saved_and_loaded_gives_identical_outputs():
    torch.manual_seed(0)
    model = LatentModel(ModelConfig(**PIXELS))
    frames, actions = _frames()
    model(frames, actions)  # move the batch-norm running statistics off their initial values
    model.eval()
    restored = LatentModel(ModelConfig(**PIXELS)).eval()
    restored.load_state_dict(bytes_to_state(state_to_bytes(model.state_dict())))
    a = model(frames, actions, generator=torch.Generator().manual_seed(5))
    b = restored(frames, actions, generator=torch.Generator().manual_seed(5))
    for field in ("obs_nll", "act_nll", "kl", "aux_nll"):
        torch.testing.assert_close(getattr(a, field), getattr(b, field), rtol=0, atol=0)


# ------------------------------------------------------------------ imagine: the planner's step
class _Replay(torch.nn.Module):
    """Stands in for the observation decoder: answers each call with the next given o_t, and
    keeps the inputs it was called with."""

    def __init__(self, outputs: list[torch.Tensor]):
        super().__init__()
        self.outputs, self.inputs = list(outputs), []

    def forward(self, x):
        self.inputs.append(x)
        mean = self.outputs.pop(0)
        return mean, torch.zeros_like(mean)


def test_imagine_with_the_posterior_z_and_the_real_obs_follows_the_teacher_forced_path():
    torch.manual_seed(0)
    model = LatentModel(ModelConfig(**SMALL))
    obs, actions = _batch(steps=6)
    seen = []  # the decoders' input [h_{t-1}, z_t] of the teacher-forced pass, (B, T, H + Z)
    hook = model.action_decoder.register_forward_pre_hook(lambda module, args: seen.append(args[0].detach()))
    with torch.no_grad():
        out = model(obs, actions, generator=torch.Generator().manual_seed(3))
    hook.remove()
    hz = seen[0]
    h_prev, z = hz.split([SMALL["hidden"], SMALL["latent"]], -1)
    steps = actions.shape[1]
    model.obs_decoder = _Replay([obs[:, t] for t in range(1, steps + 1)])
    recurrent = model.start(obs[:, 0])
    for t in range(steps):
        torch.testing.assert_close(recurrent[0], h_prev[:, t], rtol=1e-5, atol=1e-5)
        step = model.imagine(recurrent, z=z[:, t])
        torch.testing.assert_close(step.action, model.action_decoder(hz[:, t])[0])
        torch.testing.assert_close(step.obs, obs[:, t + 1])
        # The observation decoder read (decoded action, h_{t-1}, z_t).
        torch.testing.assert_close(model.obs_decoder.inputs[-1], torch.cat([step.action, hz[:, t]], -1))
        recurrent = step.recurrent
    torch.testing.assert_close(recurrent[0], out.state[0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(recurrent[1], out.state[1], rtol=1e-5, atol=1e-5)


def test_imagine_samples_the_prior_per_row_and_takes_a_given_action():
    torch.manual_seed(0)
    model = LatentModel(ModelConfig(**SMALL))
    obs, _ = _batch(batch=6)
    recurrent = model.start(obs[:, 0])
    first = model.imagine(recurrent, generator=torch.Generator().manual_seed(7))
    again = model.imagine(recurrent, generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(first.z, again.z)
    torch.testing.assert_close(first.recurrent[0], again.recurrent[0])
    mean, log_var = model.prior(recurrent[0])
    noise = torch.randn(mean.shape, generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(first.z, mean + torch.exp(0.5 * log_var) * noise)
    assert first.z.shape == (6, SMALL["latent"]) and first.obs.shape == (6, SMALL["obs_dim"])
    # Rows are independent: one row imagined alone gives what it gave in the batch.
    alone = model.imagine(tuple(s[2:3] for s in recurrent), z=first.z[2:3])
    torch.testing.assert_close(alone.obs, first.obs[2:3], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(alone.recurrent[1], first.recurrent[1][2:3], rtol=1e-5, atol=1e-6)
    # A given action replaces the decoded one in the observation prediction only.
    action = torch.randn(6, SMALL["act_dim"])
    given = model.imagine(recurrent, z=first.z, action=action)
    torch.testing.assert_close(given.action, first.action)
    hz = torch.cat([recurrent[0], first.z], -1)
    torch.testing.assert_close(given.obs, model.obs_decoder(torch.cat([action, hz], -1))[0])
    assert not torch.allclose(given.obs, first.obs)


def test_recurrent_decoder_imagines_without_a_latent_and_the_policy_baseline_cannot():
    torch.manual_seed(0)
    decoder = build_model(ModelConfig(**SMALL, kind="recurrent-decoder"))
    obs, _ = _batch(batch=4)
    recurrent = decoder.start(obs[:, 0])
    step = decoder.imagine(recurrent)
    assert step.z is None and step.obs.shape == (4, SMALL["obs_dim"])
    torch.testing.assert_close(step.action, decoder.action_decoder(recurrent[0])[0])
    torch.testing.assert_close(step.recurrent[0], decoder.observe(recurrent, step.obs)[0])
    policy = build_model(ModelConfig(**SMALL, kind="recurrent-policy"))
    with pytest.raises(ValueError, match="predict observations"):
        policy.imagine(policy.start(obs[:, 0]))


def test_normalised_model_imagines_in_real_units():
    from zforce.common.imitation import NormalisedModel

    torch.manual_seed(0)
    wrapper = NormalisedModel(ModelConfig(**SMALL))
    g = torch.Generator().manual_seed(1)
    wrapper.set_statistics({"obs_mean": torch.randn(5, generator=g), "obs_std": torch.rand(5, generator=g) + 0.5,
                            "act_mean": torch.randn(2, generator=g), "act_std": torch.rand(2, generator=g) + 0.5})
    obs, _ = _batch(batch=3)
    recurrent = wrapper.start(obs[:, 0])
    action = torch.randn(3, 2, generator=g)
    real = wrapper.imagine(recurrent, action=action, generator=torch.Generator().manual_seed(2))
    inner = wrapper.model.imagine(recurrent, action=(action - wrapper.act_mean) / wrapper.act_std,
                                  generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(real.obs, inner.obs * wrapper.obs_std + wrapper.obs_mean)
    torch.testing.assert_close(real.action, inner.action * wrapper.act_std + wrapper.act_mean)
    torch.testing.assert_close(real.recurrent[0], inner.recurrent[0])


def test_model_sizes_come_from_the_run_configs_model_table():
    from zforce.common.config import ConfigError, resolve
    from zforce.deploy.configs import load

    config = resolve({"model": {"hidden": 12, "latent": 3}})
    built = ModelConfig.from_sizes(config.model, obs_dim=5, act_dim=2, kind="latent")
    assert (built.hidden, built.latent, built.embed) == (12, 3, 256)
    assert LatentModel(built).cell.hidden_size == 12
    # The old copies in [imitate] are gone: the loader refuses them as unknown keys.
    with pytest.raises(ConfigError, match="unknown key imitate.hidden"):
        resolve({"imitate": {"hidden": 12}})
    assert load("reacher-imitate-pixels").model.conv_channels == [32, 64, 128, 256]


# ------------------------------------------------------------------ the learned reward head
REWARD = dict(SMALL, reward_head=True)


def _reward_data(seed: int, batch: int = 16, steps: int = 12):
    """Random observations and actions; r_t (the reward of a_{t-1}, reaching o_t) a simple
    function of the observations: o_{t-1}[0] - 0.5 o_t[1]."""
    obs, actions = _batch(seed=seed, batch=batch, steps=steps)
    return obs, actions, obs[:, :-1, 0] - 0.5 * obs[:, 1:, 1]


def test_reward_head_learns_a_reward_of_the_observations():
    torch.manual_seed(0)
    model = LatentModel(ModelConfig(**REWARD))
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    config = ElboConfig(chunk_length=12)
    iteration = 0
    for i in range(300):
        obs, actions, rewards = _reward_data(seed=i)
        iteration, _ = train_on_sequences(model, optimizer, obs, actions, config, iteration,
                                          generator=torch.Generator().manual_seed(i), rewards=rewards)
    obs, actions, rewards = _reward_data(seed=10_000, batch=64)   # held out
    with torch.no_grad():
        out = model(obs, actions, generator=torch.Generator().manual_seed(0), rewards=rewards)
    learned = out.reward_nll.mean().item()
    # The best constant Gaussian predictor's NLL is 0.5 (log 2 pi var + 1).
    constant = 0.5 * (math.log(2 * math.pi * rewards.var().item()) + 1)
    assert learned < constant - 1.5, (learned, constant)   # measured: -1.23 vs 1.54


def test_reward_nll_is_the_heads_gaussian_nll_and_zero_without_rewards_or_head():
    torch.manual_seed(0)
    model = LatentModel(ModelConfig(**REWARD))
    obs, actions, rewards = _reward_data(seed=1, batch=3, steps=9)
    seen = []  # the action decoder's input [h_{t-1}, z_t], which the reward head reads too
    hook = model.action_decoder.register_forward_pre_hook(lambda module, args: seen.append(args[0].detach()))
    with torch.no_grad():
        out = model(obs, actions, generator=torch.Generator().manual_seed(3), rewards=rewards)
        mean, log_var = model.reward_head(seen[0])
        torch.testing.assert_close(out.reward_nll, gaussian_nll(rewards[..., None], mean, log_var))
        assert out.reward_nll.shape == (3, 9)
        assert not out.reward_nll.eq(0).any()
        no_rewards = model(obs, actions, generator=torch.Generator().manual_seed(3))
        assert no_rewards.reward_nll.eq(0).all() and no_rewards.reward_nll.shape == (3, 9)
        headless = LatentModel(ModelConfig(**SMALL))(obs, actions, rewards=rewards)
        assert headless.reward_nll.eq(0).all()
        for kind in ("recurrent-policy", "recurrent-decoder"):
            assert build_model(ModelConfig(**SMALL, kind=kind))(obs, actions, rewards=rewards).reward_nll.eq(0).all()
    hook.remove()


def test_weights_without_a_reward_head_load_into_a_config_without_one():
    torch.manual_seed(0)
    old_config = {k: v for k, v in ModelConfig(**SMALL).to_dict().items() if k != "reward_head"}
    model = LatentModel(ModelConfig(**old_config))   # a config written before the field existed
    assert model.reward_head is None
    assert not any(name.startswith("reward_head") for name in model.state_dict())
    again = LatentModel(ModelConfig(**SMALL))
    again.load_state_dict(bytes_to_state(state_to_bytes(model.state_dict())))   # strict
    with_head = LatentModel(ModelConfig(**REWARD))
    # A headed model's weights are the headless ones plus the head, and they do not load into
    # a headless config (nor the other way), so a config mismatch is never silent.
    extra = set(with_head.state_dict()) - set(model.state_dict())
    assert extra and all(name.startswith("reward_head.") for name in extra)
    with pytest.raises(RuntimeError, match="reward_head"):
        with_head.load_state_dict(model.state_dict())
    with pytest.raises(RuntimeError, match="reward_head"):
        model.load_state_dict(with_head.state_dict())


def test_imagine_returns_the_reward_heads_mean():
    from zforce.common.imitation import NormalisedModel

    torch.manual_seed(0)
    model = LatentModel(ModelConfig(**REWARD))
    obs, _ = _batch(batch=6)
    recurrent = model.start(obs[:, 0])
    step = model.imagine(recurrent, generator=torch.Generator().manual_seed(7))
    hz = torch.cat([recurrent[0], step.z], -1)
    assert step.reward.shape == (6,)
    torch.testing.assert_close(step.reward, model.reward_head(hz)[0][:, 0])
    assert LatentModel(ModelConfig(**SMALL)).imagine(recurrent).reward is None
    # NormalisedModel: rewards stay in real units both ways.
    wrapper = NormalisedModel(ModelConfig(**REWARD))
    g = torch.Generator().manual_seed(1)
    wrapper.set_statistics({"obs_mean": torch.randn(5, generator=g), "obs_std": torch.rand(5, generator=g) + 0.5,
                            "act_mean": torch.randn(2, generator=g), "act_std": torch.rand(2, generator=g) + 0.5})
    recurrent = wrapper.start(obs[:, 0])
    real = wrapper.imagine(recurrent, generator=torch.Generator().manual_seed(2))
    inner = wrapper.model.imagine(recurrent, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(real.reward, inner.reward)
    obs, actions, rewards = _reward_data(seed=2, batch=3, steps=9)
    with torch.no_grad():
        outer = wrapper(obs, actions, generator=torch.Generator().manual_seed(4), rewards=rewards)
        direct = wrapper.model(wrapper.normalise_obs(obs), wrapper.normalise_actions(actions),
                               generator=torch.Generator().manual_seed(4), rewards=rewards)
    torch.testing.assert_close(outer.reward_nll, direct.reward_nll)


def test_objective_counts_the_reward_term_once_in_the_elbo_part():
    from zforce.common.model import ModelOutput

    g = torch.Generator().manual_seed(0)
    terms = {name: torch.rand(4, 6, generator=g).requires_grad_()
             for name in ("obs_nll", "act_nll", "kl", "aux_nll", "reward_nll")}
    mask = (torch.rand(4, 6, generator=g) > 0.3).float()
    out = ModelOutput(**terms, state=(torch.zeros(4, 3), torch.zeros(4, 3)))
    config = ElboConfig()
    elbo_loss, aux_loss, metrics = objective(out, config, 0, mask)
    without = objective(ModelOutput(**{**terms, "reward_nll": None}, state=out.state), config, 0, mask)
    # Exactly once, weight 1, in the ELBO part, masked; none of it in the auxiliary part.
    torch.testing.assert_close(elbo_loss - without[0], (terms["reward_nll"] * mask).sum() / 4)
    torch.testing.assert_close(aux_loss, without[1])
    (elbo_loss + aux_loss).backward()
    torch.testing.assert_close(terms["reward_nll"].grad, mask / 4)
    assert metrics["loss/total"] == pytest.approx((elbo_loss + aux_loss).item())
    assert metrics["loss/reward_nll"] == pytest.approx(((terms["reward_nll"] * mask).sum() / mask.sum()).item())
    assert without[2]["loss/reward_nll"] == 0.0


def test_train_on_sequences_gives_each_chunk_its_rewards():
    torch.manual_seed(0)
    model = LatentModel(ModelConfig(**REWARD))
    optimizer = torch.optim.SGD(model.parameters(), lr=0.0)   # the weights stay: compare passes
    obs, actions, rewards = _reward_data(seed=3, batch=2, steps=10)
    calls = []
    original = model.forward
    model.forward = lambda *args, **kwargs: calls.append(kwargs.get("rewards")) or original(*args, **kwargs)
    _, history = train_on_sequences(model, optimizer, obs, actions, ElboConfig(chunk_length=4), 0,
                                    generator=torch.Generator().manual_seed(0), rewards=rewards)
    assert len(calls) == 3
    for got, (start, end) in zip(calls, [(0, 4), (4, 8), (8, 10)]):
        torch.testing.assert_close(got, rewards[:, start:end])
    assert all(m["loss/reward_nll"] != 0 for m in history)


# ------------------------------------------------------------------ bf16 training (autocast)
def _loss_and_grads(model, obs, actions, rewards, precision: str):
    from zforce.learner.elbo import precision_context

    model.zero_grad(set_to_none=True)
    with precision_context(precision):
        out = model(obs, actions, generator=torch.Generator().manual_seed(5), rewards=rewards)
        elbo_loss, aux_loss, metrics = objective(out, ElboConfig(), 0)
    backpropagate(model, elbo_loss, aux_loss)
    return out, metrics, {name: p.grad.clone() for name, p in model.named_parameters() if p.grad is not None}


def test_bf16_autocast_loss_and_gradients_match_fp32():
    """One batch through forward + objective under precision_context("bfloat16") and under
    "float32": the loss within 2 %, the gradient (all parameters as one vector, and each
    parameter group large enough to matter) close in direction, and the master weights, their
    gradients and the loss terms fp32."""
    torch.manual_seed(0)
    config = ModelConfig(obs_dim=7, act_dim=3, embed=64, hidden=64, latent=16, mlp=64, reward_head=True)
    model = LatentModel(config)
    g = torch.Generator().manual_seed(1)
    obs, actions = torch.randn(8, 41, 7, generator=g), torch.randn(8, 40, 3, generator=g)
    rewards = obs[:, 1:, 0]
    out32, m32, g32 = _loss_and_grads(model, obs, actions, rewards, "float32")
    out16, m16, g16 = _loss_and_grads(model, obs, actions, rewards, "bfloat16")
    assert m16["loss/total"] != m32["loss/total"]   # autocast did change the arithmetic
    assert abs(m16["loss/total"] - m32["loss/total"]) < 0.02 * abs(m32["loss/total"]), (m16, m32)
    assert all(t.dtype == torch.float32 for t in (out16.obs_nll, out16.kl, out16.aux_nll, out16.reward_nll,
                                                  *out16.state))
    assert g16.keys() == g32.keys()
    assert all(p.dtype == torch.float32 for p in model.parameters())
    assert all(grad.dtype == torch.float32 for grad in g16.values())
    flat = lambda grads: torch.cat([grads[name].flatten().double() for name in sorted(grads)])
    assert torch.nn.functional.cosine_similarity(flat(g16), flat(g32), 0).item() > 0.99
    for name in g32:   # every weight of the recurrence, the LSTMs and the heads
        if g32[name].numel() >= 256:
            cosine = torch.nn.functional.cosine_similarity(g16[name].flatten().double(),
                                                           g32[name].flatten().double(), 0).item()
            assert cosine > 0.98, (name, cosine)


def test_bf16_recurrence_rounds_only_its_products_and_keeps_the_cut():
    """The fused node under autocast: its outputs fp32 and close to the fp32 node's, and the
    one-pass auxiliary cut still equal to the two-pass reference (both under autocast)."""
    from zforce.learner.elbo import precision_context

    torch.manual_seed(0)
    model = LatentModel(ModelConfig(**{**SMALL, "hidden": 48, "mlp": 48}))
    obs, actions = _batch(batch=6, steps=20)
    grads = {}
    for two_pass in (False, True):
        model.zero_grad(set_to_none=True)
        with precision_context("bfloat16"):
            out = model(obs, actions, generator=torch.Generator().manual_seed(2), fused=not two_pass)
            elbo_loss, aux_loss, _ = objective(out, ElboConfig(), 0)
        if not two_pass:   # the casts around the node leave the one-pass cut possible
            from zforce.common.recurrence import aux_cut_nodes
            assert aux_cut_nodes(elbo_loss, aux_loss, model.backward_parameters())
        backpropagate(model, elbo_loss, aux_loss, two_pass=two_pass)
        grads[two_pass] = torch.cat([p.grad.flatten().double() for p in model.parameters()])
        assert out.state[0].dtype == torch.float32
    # The reference loop under autocast rounds every product, the node only its large ones.
    assert torch.nn.functional.cosine_similarity(grads[False], grads[True], 0).item() > 0.99
    with pytest.raises(ValueError, match="precision"):
        precision_context("float16")
    with precision_context("float32"):
        assert not torch.is_autocast_enabled("cpu")


def test_chunks_leave_out_finished_rows_and_train_exactly_as_the_whole_padded_batch():
    """train_on_sequences computes no padding of rows whose sequence ended (one long episode in
    a batch of short ones), and the update is the one the whole masked batch gives. The
    recurrent decoder draws no noise, so the two are comparable to the last bit."""
    torch.manual_seed(0)
    config = ElboConfig(chunk_length=4, grad_clip=1e9)
    lengths = [11, 3, 6]
    obs, actions = torch.randn(3, 12, 5), torch.randn(3, 11, 2)
    mask = torch.stack([(torch.arange(11) < n).float() for n in lengths])
    model = build_model(ModelConfig(kind="recurrent-decoder", **SMALL))
    reference = build_model(ModelConfig(kind="recurrent-decoder", **SMALL))
    reference.load_state_dict(model.state_dict())
    seen = []
    original_forward = model.forward
    model.forward = lambda o, a, **kw: (seen.append(o.shape[0]), original_forward(o, a, **kw))[1]
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
    train_on_sequences(model, optimizer, obs, actions, config, 0, mask)
    assert seen == [3, 2, 1]  # chunks [0, 4), [4, 8), [8, 11): row 1 ends at 3, row 2 at 6
    ref_optimizer = torch.optim.SGD(reference.parameters(), lr=0.1)
    state = None
    for start in range(0, 11, 4):   # the whole batch in every chunk, padding masked out
        end = min(start + 4, 11)
        out = reference(obs[:, start: end + 1], actions[:, start:end], state=state)
        elbo_loss, aux_loss, _ = objective(out, config, 0, mask[:, start:end])
        ref_optimizer.zero_grad()
        (elbo_loss + aux_loss).backward()
        ref_optimizer.step()
        state = tuple(s.detach() for s in out.state)
    for (name, got), want in zip(model.state_dict().items(), reference.state_dict().values()):
        torch.testing.assert_close(got, want, msg=name)


@pytest.mark.parametrize("kind", ["latent", "recurrent-decoder"])
def test_a_delta_decoder_scores_and_imagines_o_t_as_the_previous_observation_plus_its_mean(kind):
    """model.obs_residual: the observation decoder's mean is o_t - o_{t-1}. Its NLL is the
    Gaussian's at (o_{t-1} + mean, the same variance), on the teacher-forced o_{t-1}; imagine
    adds the given last_obs (and refuses to guess one); NormalisedModel's real units carry it."""
    from zforce.common.imitation import NormalisedModel

    torch.manual_seed(0)
    model = build_model(ModelConfig(**SMALL, kind=kind, obs_residual=True))
    obs, actions = _batch(batch=4, steps=6)
    seen = []  # the observation decoder's outputs (mean, log_var) in the teacher-forced pass
    hook = model.obs_decoder.register_forward_hook(lambda module, args, out: seen.append(out))
    with torch.no_grad():
        out = model(obs, actions, generator=torch.Generator().manual_seed(3))
    hook.remove()
    mean, log_var = seen[0]
    want = gaussian_nll(obs[:, 1:], obs[:, :-1] + mean, log_var)
    torch.testing.assert_close(out.obs_nll, want)
    assert not torch.allclose(out.obs_nll, gaussian_nll(obs[:, 1:], mean, log_var))
    recurrent = model.start(obs[:, 0])
    z = None if kind != "latent" else torch.randn(4, SMALL["latent"])
    with pytest.raises(ValueError, match="last_obs"):
        model.imagine(recurrent, z=z)
    with pytest.raises(ValueError, match="shape"):
        model.imagine(recurrent, z=z, last_obs=obs[:, 0, :3])
    step = model.imagine(recurrent, z=z, action=actions[:, 0], last_obs=obs[:, 0])
    hz = recurrent[0] if kind != "latent" else torch.cat([recurrent[0], z], -1)
    decoder_in = torch.cat([actions[:, 0], hz], -1) if kind == "latent" else torch.cat([hz, actions[:, 0]], -1)
    torch.testing.assert_close(step.obs, obs[:, 0] + model.obs_decoder(decoder_in)[0])
    torch.testing.assert_close(step.recurrent[0], model.observe(recurrent, step.obs, z)[0])
    # In real units: o_t = o_{t-1} + std x mean (the statistics' mean cancels in a delta).
    wrapper = NormalisedModel(ModelConfig(**SMALL, kind=kind, obs_residual=True))
    wrapper.model.load_state_dict(model.state_dict())
    wrapper.set_statistics({"obs_mean": torch.full((5,), 3.0), "obs_std": torch.full((5,), 0.5),
                            "act_mean": torch.zeros(2), "act_std": torch.ones(2)})
    real_last = obs[:, 0] * 0.5 + 3.0
    real = wrapper.imagine(wrapper.start(real_last), z=z, action=actions[:, 0], last_obs=real_last)
    torch.testing.assert_close(real.obs, real_last + 0.5 * model.obs_decoder(decoder_in)[0])


def test_a_delta_decoder_is_for_state_observations_only():
    with pytest.raises(ValueError, match="obs_residual"):
        ModelConfig(obs_dim=3 * 16 ** 2, act_dim=2, obs="pixels", image_size=16, obs_residual=True)
    with pytest.raises(ValueError, match="obs_residual"):
        ModelConfig(obs_dim=3 * 7 ** 2, act_dim=7, act_n=7, obs="grid", image_size=7, obs_residual=True)
