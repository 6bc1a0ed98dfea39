"""The long-term-future latent dynamics model (Ke et al. 2019, section 2) and its baselines.

Generative model, for t = 1..T (o_0 given; the chunk's actions are a_0..a_{T-1})::

    h_0     = f(o_0, h_init, z_0 = 0)
    z_t     ~ p(z_t | h_{t-1})                        sequential prior
    a_{t-1} ~ p(a_{t-1} | h_{t-1}, z_t)               action decoder
    o_t     ~ p(o_t | a_{t-1}, h_{t-1}, z_t)          observation decoder
    h_t     = f(o_t, h_{t-1}, z_t)                    forward LSTM

Inference: b_t = g(o_t, b_{t+1}) runs backward over o_t..o_T, and
q(z_t | h_{t-1}, b_t) is the posterior; the auxiliary model p(b_t | z_t) forces z_t to carry
the summary of the future that b_t holds. All distributions are diagonal Gaussians from MLPs,
but for Discrete(n) actions (``act_n``): the action decoder is then a softmax over the n actions
(the authors' 7-way softmax for BabyAI) and the model takes the actions one-hot.

Observations are state vectors (a linear embedding), frames (``pixels``: the authors' conv
encoder and transposed-conv decoder) or symbolic grids (``grid``: BabyAI's (7, 7, 3) view,
through a small conv encoder of 2x2 kernels; decoded with the squared error to each cell value,
a unit variance, as frames are).

Only the posterior sample and the LSTM cell depend on the recurrence, so only they run in the
time loop: the backward LSTM is one fused ``nn.LSTM`` call, the input projections of the
posterior (b_t part) and of the LSTM cell (o_t part) are computed for all steps at once before
the loop, and the prior, both decoders and the auxiliary model run on all steps at once after.
The loop itself is one autograd node with a hand-written backward through time
(common/recurrence.py), which also carries the auxiliary cost's gradient cut; ``fused=False``
runs it as a plain autograd loop instead, the reference the node is tested against.

With ``reward_head`` in the config, p(r_t | h_{t-1}, z_t) is learned with the rest (its NLL
is ``ModelOutput.reward_nll``) and ``imagine`` returns its mean (issue 9: the planner's
learned reward).
"""

from __future__ import annotations

import dataclasses
import math

import torch
from torch import nn
from torch.nn import functional as F

from zforce.common.config import ModelSizes
from zforce.common.recurrence import LOG_VAR_CLAMP, posterior_recurrence

LOG_2PI = math.log(2 * math.pi)


@dataclasses.dataclass(kw_only=True)
class ModelConfig(ModelSizes):
    """The built model's config: the run's sizes (``[model]``, :class:`ModelSizes`: embed,
    hidden, latent, mlp, conv_channels) plus what the data and the method fix. It travels
    flat, as ``to_dict()``, in every weights message and checkpoint."""

    obs_dim: int               # state size; for pixels, the frame's size x size x 3
    act_dim: int
    kind: str = "latent"       # "latent" | "recurrent-policy" | "recurrent-decoder"
    obs: str = "state"         # "state" | "pixels": (size, size, 3) frames | "grid": (size, size, 3) cells
    image_size: int = 0
    act_n: int = 0             # Discrete(act_n) actions (then act_dim == act_n, one-hot); 0: a Box

    @classmethod
    def from_sizes(cls, sizes: ModelSizes, **fields) -> "ModelConfig":
        """The run config's ``[model]`` sizes with the shapes and kind in ``fields``."""
        return cls(**dataclasses.asdict(sizes), **fields)

    def __post_init__(self):
        if self.obs not in ("state", "pixels", "grid"):
            raise ValueError(f"ModelConfig.obs {self.obs!r}: expected 'state', 'pixels' or 'grid'")
        if self.obs != "state" and self.obs_dim != 3 * self.image_size ** 2:
            raise ValueError(f"{self.obs} model: obs_dim {self.obs_dim} != 3 x image_size^2 ({self.image_size})")
        if self.obs_residual and self.obs != "state":
            raise ValueError(f"model.obs_residual predicts state deltas: not for {self.obs} observations")
        if self.act_n and (self.act_n < 2 or self.act_dim != self.act_n):
            raise ValueError(f"Discrete actions: act_n {self.act_n} must be >= 2 and equal act_dim ({self.act_dim})")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def obs_shape(self) -> tuple:
        return (self.image_size, self.image_size, 3) if self.obs != "state" else (self.obs_dim,)


def full_precision(*tensors: torch.Tensor) -> list[torch.Tensor]:
    """bf16/fp16 tensors (autocast's outputs) cast to fp32, others as they are: the losses are
    summed over many steps and must not be in bf16 (learner/elbo.py: precision_context)."""
    return [t.float() if t.dtype in (torch.bfloat16, torch.float16) else t for t in tensors]


def gaussian_nll(x: torch.Tensor, mean: torch.Tensor, log_var: torch.Tensor) -> torch.Tensor:
    """-log N(x; mean, exp(log_var)), summed over the last dim."""
    return 0.5 * (LOG_2PI + log_var + (x - mean).square() * torch.exp(-log_var)).sum(-1)


def gaussian_kl(mean_q, log_var_q, mean_p, log_var_p) -> torch.Tensor:
    """KL(N_q || N_p) for diagonal Gaussians, summed over the last dim."""
    return 0.5 * (log_var_p - log_var_q
                  + (torch.exp(log_var_q) + (mean_q - mean_p).square()) * torch.exp(-log_var_p) - 1).sum(-1)


class GaussianHead(nn.Module):
    """MLP -> (mean, log_var), log_var clamped."""

    def __init__(self, inputs: int, hidden: int, outputs: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(inputs, hidden), nn.LeakyReLU(), nn.Linear(hidden, 2 * outputs))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_var = self.net(x).chunk(2, dim=-1)
        return mean, log_var.clamp(-LOG_VAR_CLAMP, LOG_VAR_CLAMP)


class GaussianActions(GaussianHead):
    """The action decoder for Box actions: a diagonal Gaussian; its mode is the mean."""

    def nll(self, x: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return gaussian_nll(actions, *full_precision(*self(x)))

    def mode(self, x: torch.Tensor) -> torch.Tensor:
        return self(x)[0]

    def with_noise(self, x: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """The draw mean + std x ``noise`` for given standard-normal ``noise`` (the planner's
        searched action noise, planner.action_sample)."""
        mean, log_var = self(x)
        return mean + torch.exp(0.5 * log_var) * noise

    def choose(self, x: torch.Tensor, sample: bool, generator: torch.Generator | None = None) -> torch.Tensor:
        """The mode, or with ``sample`` a draw from the Gaussian."""
        if not sample:
            return self.mode(x)
        mean, log_var = self(x)
        return mean + torch.exp(0.5 * log_var) * torch.randn(mean.shape, generator=generator, device=x.device)


class CategoricalActions(nn.Module):
    """The action decoder for Discrete(n) actions: MLP -> a softmax over the n actions; the
    actions it scores and returns are one-hot (the model's action input)."""

    def __init__(self, inputs: int, hidden: int, classes: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(inputs, hidden), nn.LeakyReLU(), nn.Linear(hidden, classes))

    def log_probs(self, x: torch.Tensor) -> torch.Tensor:
        return torch.log_softmax(full_precision(self.net(x))[0], -1)

    def nll(self, x: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """-log p(a | x) for one-hot ``actions`` (..., n); all-zero rows (padding) score 0."""
        return -(actions * self.log_probs(x)).sum(-1)

    def with_noise(self, x: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        raise ValueError("a draw from given standard-normal noise is for Box actions, not Discrete ones")

    def mode(self, x: torch.Tensor) -> torch.Tensor:
        logits = self.net(x)
        return F.one_hot(logits.argmax(-1), logits.shape[-1]).to(logits.dtype)

    def choose(self, x: torch.Tensor, sample: bool, generator: torch.Generator | None = None) -> torch.Tensor:
        """The most likely action, or with ``sample`` a draw from the softmax; one-hot."""
        if not sample:
            return self.mode(x)
        probs = self.log_probs(x).exp()
        drawn = torch.multinomial(probs.reshape(-1, probs.shape[-1]), 1, generator=generator).reshape(probs.shape[:-1])
        return F.one_hot(drawn, probs.shape[-1]).to(probs.dtype)


def action_decoder(c: "ModelConfig", inputs: int) -> nn.Module:
    """p(a | inputs): categorical for Discrete actions, a diagonal Gaussian for a Box."""
    return CategoricalActions(inputs, c.mlp, c.act_n) if c.act_n else GaussianActions(inputs, c.mlp, c.act_dim)


def _conv_sizes(size: int, layers: int) -> list[int]:
    """Spatial sizes through ``layers`` convolutions of kernel 4, stride 2, no padding."""
    sizes = [size]
    for _ in range(layers):
        sizes.append((sizes[-1] - 4) // 2 + 1)
    return sizes


class ConvEncoder(nn.Module):
    """Frames (..., S, S, 3), normalised, -> (..., embed): convolutions of kernel 4 and stride 2
    with batch norm and leaky ReLU, flattened, then a linear layer (the authors' image encoder:
    3-32-64-128-256 at 64x64, flattened to 1024)."""

    def __init__(self, size: int, channels: list[int], embed: int):
        super().__init__()
        sizes = _conv_sizes(size, len(channels))
        if sizes[-1] < 1:
            raise ValueError(f"{len(channels)} stride-2 convolutions do not fit a {size}x{size} frame "
                             f"(sizes {sizes}): use fewer model.conv_channels or a larger env.image_size")
        layers, inputs = [], 3
        for width in channels:
            layers += [nn.Conv2d(inputs, width, 4, 2), nn.BatchNorm2d(width), nn.LeakyReLU()]
            inputs = width
        self.size = size
        self.convs = nn.Sequential(*layers, nn.Flatten())
        self.out = nn.Sequential(nn.Linear(inputs * sizes[-1] ** 2, embed), nn.LeakyReLU())

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        lead = frames.shape[:-3]
        x = frames.reshape(-1, self.size, self.size, 3).permute(0, 3, 1, 2)
        return self.out(self.convs(x)).reshape(*lead, -1)


class ConvDecoder(nn.Module):
    """(..., inputs) -> the mean of the frame, (..., S, S, 3), and a log-variance of 0: the
    squared error to the frame (the authors' decoder: linear, then transposed convolutions
    mirroring the encoder back to 3 x S x S)."""

    def __init__(self, inputs: int, size: int, channels: list[int]):
        super().__init__()
        sizes = _conv_sizes(size, len(channels))
        self.size, self.first = size, (channels[-1], sizes[-1])
        self.linear = nn.Sequential(nn.Linear(inputs, channels[-1] * sizes[-1] ** 2), nn.LeakyReLU())
        layers = []
        widths = [3, *channels]
        for i in range(len(channels), 0, -1):
            # output_padding recovers the size that the encoder's floor division dropped.
            extra = sizes[i - 1] - ((sizes[i] - 1) * 2 + 4)
            layers.append(nn.ConvTranspose2d(widths[i], widths[i - 1], 4, 2, output_padding=extra))
            if i > 1:
                layers += [nn.BatchNorm2d(widths[i - 1]), nn.LeakyReLU()]
        self.deconvs = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        lead = x.shape[:-1]
        width, side = self.first
        y = self.deconvs(self.linear(x).reshape(-1, width, side, side))
        mean = y.permute(0, 2, 3, 1).reshape(*lead, self.size, self.size, 3)
        return mean, torch.zeros_like(mean)


class GridEncoder(nn.Module):
    """Symbolic grids (..., S, S, 3), normalised, -> (..., embed): a small conv net (kernel 2,
    stride 1, leaky ReLU; BabyAI's 7x7 view becomes 64 x 4 x 4), flattened, then a linear layer."""

    def __init__(self, size: int, channels: list[int], embed: int):
        super().__init__()
        if size - len(channels) < 1:
            raise ValueError(f"{len(channels)} 2x2 convolutions do not fit a {size}x{size} grid: "
                             f"use fewer model.grid_channels")
        layers, inputs = [], 3
        for width in channels:
            layers += [nn.Conv2d(inputs, width, 2), nn.LeakyReLU()]
            inputs = width
        self.size = size
        self.convs = nn.Sequential(*layers, nn.Flatten())
        self.out = nn.Sequential(nn.Linear(inputs * (size - len(channels)) ** 2, embed), nn.LeakyReLU())

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        lead = grid.shape[:-3]
        x = grid.reshape(-1, self.size, self.size, 3).permute(0, 3, 1, 2)
        return self.out(self.convs(x)).reshape(*lead, -1)


class GridDecoder(nn.Module):
    """(..., inputs) -> the mean of every cell value, shaped (..., S, S, 3), and a log-variance
    of 0: the squared error to the (normalised) grid, as the pixel decoder's. A free variance
    per cell collapses to the clamp on cells that rarely change, and a rare value there then
    costs e^8 times its error: the loss swung by hundreds of nats between batches."""

    def __init__(self, inputs: int, hidden: int, size: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(inputs, hidden), nn.LeakyReLU(), nn.Linear(hidden, 3 * size * size))
        self.shape = (size, size, 3)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean = self.net(x).unflatten(-1, self.shape)
        return mean, torch.zeros_like(mean)


def obs_encoder(c: ModelConfig) -> nn.Module:
    """o_t -> its embedding: a linear layer for state vectors, a conv net for frames or grids."""
    if c.obs == "pixels":
        return ConvEncoder(c.image_size, c.conv_channels, c.embed)
    if c.obs == "grid":
        return GridEncoder(c.image_size, c.grid_channels, c.embed)
    return nn.Sequential(nn.Linear(c.obs_dim, c.embed), nn.LeakyReLU())


def obs_decoder(c: ModelConfig, inputs: int) -> nn.Module:
    """(inputs) -> (mean, log_var) of o_t, shaped like o_t."""
    if c.obs == "pixels":
        return ConvDecoder(inputs, c.image_size, c.conv_channels)
    if c.obs == "grid":
        return GridDecoder(inputs, c.mlp, c.image_size)
    return GaussianHead(inputs, c.mlp, c.obs_dim)


def observation_nll(obs: torch.Tensor, mean: torch.Tensor, log_var: torch.Tensor) -> torch.Tensor:
    """gaussian_nll over every dimension of o_t (B, T, *obs_shape) -> (B, T)."""
    return gaussian_nll(obs.flatten(2), mean.flatten(2), log_var.flatten(2))


def predicted_obs(config: "ModelConfig", mean: torch.Tensor, last_obs: torch.Tensor | None) -> torch.Tensor:
    """The observation decoder's mean as o_t: itself, or with ``obs_residual`` o_{t-1} + it.
    ``last_obs`` is that o_{t-1}, in the same (normalised) units, with the mean's shape."""
    if not config.obs_residual:
        return mean
    if last_obs is None:
        raise ValueError("model.obs_residual: the model predicts o_t - o_{t-1}, so imagine needs last_obs (o_{t-1})")
    if last_obs.shape != mean.shape:
        raise ValueError(f"last_obs has shape {tuple(last_obs.shape)}, the prediction {tuple(mean.shape)}")
    return mean + last_obs


@dataclasses.dataclass
class ModelOutput:
    """Per-step terms, each (B, T); the loss weighs and sums them."""

    obs_nll: torch.Tensor
    act_nll: torch.Tensor
    kl: torch.Tensor
    aux_nll: torch.Tensor
    state: tuple[torch.Tensor, torch.Tensor]  # forward LSTM (h, c) after the last step, (B, H)
    # -log p(r_t | h_{t-1}, z_t) of the reward head; zeros when the model has no head or the
    # call gave no rewards (None here means zeros: the baselines never set it).
    reward_nll: torch.Tensor | None = None

    def __post_init__(self):
        if self.reward_nll is None:
            self.reward_nll = torch.zeros_like(self.act_nll)


class LatentModel(nn.Module):
    """The z-forcing latent model: forward LSTM with latent input, backward LSTM, posterior,
    prior, observation and action decoders, auxiliary model p(b | z)."""

    # What only training reads (the ELBO's posterior over the backward LSTM, and the auxiliary
    # cost): an actor runs the forward LSTM, the prior and the decoders, so the weights streams
    # leave these out (common/weights.py, acting_state), about half the model's tensors.
    TRAINING_ONLY = ("backward_embed", "backward_lstm", "post_h", "post_b", "post_out", "aux")

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        c = config
        self.embed = obs_encoder(c)
        self.backward_embed = obs_encoder(c)   # separate from the forward net's, as the authors'
        self.backward_lstm = nn.LSTM(c.embed, c.hidden, batch_first=True)
        self.cell = nn.LSTMCell(c.embed + c.latent, c.hidden)
        # Posterior MLP on [h_{t-1}, b_t], first layer split so the b_t part is batched.
        self.post_h = nn.Linear(c.hidden, c.mlp)
        self.post_b = nn.Linear(c.hidden, c.mlp, bias=False)
        self.post_out = nn.Linear(c.mlp, 2 * c.latent)
        self.prior = GaussianHead(c.hidden, c.mlp, c.latent)
        self.action_decoder = action_decoder(c, c.hidden + c.latent)
        self.obs_decoder = obs_decoder(c, c.act_dim + c.hidden + c.latent)
        self.aux = GaussianHead(c.latent, c.mlp, c.hidden)
        # p(r_t | h_{t-1}, z_t), reading what the action decoder reads. Only built when asked
        # for, so weights of a model without one keep loading into a config without one.
        self.reward_head = GaussianHead(c.hidden + c.latent, c.mlp, 1) if c.reward_head else None
        for name, param in self.backward_lstm.named_parameters():
            if "weight_hh" in name:
                nn.init.orthogonal_(param)

    def backward_parameters(self) -> list[nn.Parameter]:
        """The backward network g: the auxiliary cost must not train these."""
        return [*self.backward_embed.parameters(), *self.backward_lstm.parameters()]

    def initial_state(self, batch: int, device=None, dtype=None) -> tuple[torch.Tensor, torch.Tensor]:
        zeros = torch.zeros(batch, self.config.hidden, device=device, dtype=dtype)
        return zeros, zeros.clone()

    def start(self, obs0: torch.Tensor, state=None) -> tuple[torch.Tensor, torch.Tensor]:
        """h_0 = f(o_0, h_init, z_0 = 0): the state after seeing the first observation."""
        if state is None:
            state = self.initial_state(obs0.shape[0], obs0.device, obs0.dtype)
        z0 = obs0.new_zeros(obs0.shape[0], self.config.latent)
        return self.cell(torch.cat([self.embed(obs0), z0], -1), state)

    def backward_states(self, obs: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """b_t for t = 1..T from o_1..o_T: one fused LSTM over the time-reversed sequence.

        ``mask`` (B, T): the real steps of each row, padding at the end. Each row is then
        reversed within its own length (its padding stays behind, where the LSTM reads it
        after every real step), so b_t of a real step summarises that row's real future
        o_t..o_L only. Reversing the first L steps is its own inverse, so the same gather puts
        the states back in time order. Without a mask (or with no padding) every row is whole."""
        future = obs[:, 1:]                                                # (B, T, *obs)
        if mask is None or bool(mask.all()):
            out, _ = self.backward_lstm(self.backward_embed(future.flip(1)))
            return out.flip(1)                                             # (B, T, H)
        steps = future.shape[1]
        t = torch.arange(steps, device=obs.device)
        # A row's length: one past its last real step.
        lengths = ((mask > 0) * (t + 1)).amax(1, keepdim=True)            # (B, 1)
        order = torch.where(t < lengths, lengths - 1 - t, t)              # (B, T)
        rows = torch.arange(future.shape[0], device=obs.device)[:, None]
        out, _ = self.backward_lstm(self.backward_embed(future[rows, order]))
        return out[rows, order]                                            # (B, T, H)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor, state=None,
                generator: torch.Generator | None = None, fused: bool = True,
                rewards: torch.Tensor | None = None, mask: torch.Tensor | None = None) -> ModelOutput:
        """obs (B, T+1, obs_dim), actions (B, T, act_dim); ``state`` carries the forward LSTM
        across consecutive chunks of one episode (pass it detached). ``fused``: the time loop
        as one autograd node with a hand-written backward (common/recurrence.py); False runs
        the same maths as a plain autograd loop (the reference it is tested against).
        ``rewards`` (B, T): r_t, the reward of a_{t-1} (a chunk's ``rewards[t - 1]``); with a
        reward head, ``reward_nll`` is its -log p(r_t | h_{t-1}, z_t), else zeros. ``mask``
        (B, T): the real steps of rows padded at their end, so that the backward LSTM runs from
        each row's own last real observation (:meth:`backward_states`); the terms of padded
        steps are still computed (the objective masks them out)."""
        batch, steps = actions.shape[:2]
        c = self.config
        # A chunk that continues an episode starts from the previous chunk's final state, which
        # has already seen o_0 (that chunk's last observation).
        h, cell_state = self.start(obs[:, 0]) if state is None else state
        b = self.backward_states(obs, mask)                                # (B, T, H)
        # The o_t part of the LSTM input projection, for every step at once.
        w_embed, w_latent = self.cell.weight_ih.split([c.embed, c.latent], dim=1)
        embedded = self.embed(obs[:, 1:])                                  # (B, T, E)
        gates_in = F.linear(embedded, w_embed, self.cell.bias_ih + self.cell.bias_hh)  # (B, T, 4H)
        noise = torch.randn(batch, steps, c.latent, generator=generator, device=obs.device)
        if fused:
            # hz = [h_prev, z]: the decoders' input. z_aux: z again, as its own output, so that
            # the auxiliary head's gradient reaches the node apart from the ELBO's (the cut in
            # learner/elbo.py: backpropagate).
            h_prev, hz, z_aux, post_mean, post_log_var, h, cell_state = posterior_recurrence(
                h, cell_state, b, self.post_b.weight, self.post_h.weight, self.post_h.bias,
                self.cell.weight_hh, w_latent, self.post_out.weight, self.post_out.bias, gates_in, noise)
        else:
            h_prev, z, post_mean, post_log_var, h, cell_state = self._reference_recurrence(
                h, cell_state, b, w_latent, gates_in, noise)
            hz, z_aux = torch.cat([h_prev, z], -1), z
        prior_mean, prior_log_var = full_precision(*self.prior(h_prev))
        obs_mean, obs_log_var = full_precision(*self.obs_decoder(torch.cat([actions, hz], -1)))
        obs_mean = predicted_obs(c, obs_mean, obs[:, :-1].to(obs_mean.dtype))
        # Auxiliary cost p(b_t | z_t). The target is detached; the path through z_t's
        # posterior is cut in learner/elbo.py: backpropagate().
        aux_mean, aux_log_var = full_precision(*self.aux(z_aux))
        b_target, = full_precision(b.detach())
        reward_nll = None
        if self.reward_head is not None and rewards is not None:
            reward_mean, reward_log_var = full_precision(*self.reward_head(hz))
            reward_nll = gaussian_nll(rewards.unsqueeze(-1), reward_mean, reward_log_var)
        return ModelOutput(
            obs_nll=observation_nll(obs[:, 1:], obs_mean, obs_log_var),
            act_nll=self.action_decoder.nll(hz, actions),
            kl=gaussian_kl(post_mean, post_log_var, prior_mean, prior_log_var),
            aux_nll=gaussian_nll(b_target, aux_mean, aux_log_var),
            state=(h, cell_state),
            reward_nll=reward_nll,
        )

    def _reference_recurrence(self, h, cell_state, b, w_latent, gates_in, noise):
        """The time loop in plain autograd: (h_prev, z, post_mean, post_log_var, h_T, c_T)."""
        c = self.config
        # Both per-step products with h_{t-1} (posterior layer, LSTM recurrence) as one matmul.
        w_h = torch.cat([self.post_h.weight, self.cell.weight_hh], 0)      # (mlp + 4H, H)
        post_b = self.post_b(b) + self.post_h.bias                         # (B, T, mlp)
        # unbind, not [:, t]: the backward of T slices would write T full-size gradients.
        post_b_steps, gates_in_steps, noise_steps = post_b.unbind(1), gates_in.unbind(1), noise.unbind(1)
        hs, zs, post_means, post_log_vars = [], [], [], []
        for t in range(noise.shape[1]):
            hs.append(h)
            from_h = F.linear(h, w_h)
            hidden = F.leaky_relu(from_h[:, : c.mlp] + post_b_steps[t])
            mean, log_var = self.post_out(hidden).chunk(2, dim=-1)
            log_var = log_var.clamp(-LOG_VAR_CLAMP, LOG_VAR_CLAMP)
            z = mean + torch.exp(0.5 * log_var) * noise_steps[t]           # reparameterised sample
            gates = gates_in_steps[t] + from_h[:, c.mlp:] + F.linear(z, w_latent)
            i, f, g, o = gates.chunk(4, dim=-1)
            cell_state = torch.sigmoid(f) * cell_state + torch.sigmoid(i) * torch.tanh(g)
            h = torch.sigmoid(o) * torch.tanh(cell_state)
            zs.append(z)
            post_means.append(mean)
            post_log_vars.append(log_var)
        return (torch.stack(hs, 1), torch.stack(zs, 1), torch.stack(post_means, 1),
                torch.stack(post_log_vars, 1), h, cell_state)

    # ------------------------------------------------- acting and imagining (policy, planner)
    def prior_sample(self, h: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """z_t ~ p(z_t | h_{t-1}), one reparameterised sample per row of h (B, H) -> (B, Z)."""
        mean, log_var = self.prior(h)
        return mean + torch.exp(0.5 * log_var) * torch.randn(mean.shape, generator=generator, device=h.device)

    @torch.no_grad()
    def act(self, recurrent, generator: torch.Generator | None = None, sample: bool = False):
        """The imitation policy's step: z_t from the prior p(z_t | h_{t-1}), the action
        decoder's mean (its mode; with ``sample`` a draw) for (h_{t-1}, z_t). Returns (action, z_t)."""
        h, _ = recurrent
        z = self.prior_sample(h, generator)
        return self.action_decoder.choose(torch.cat([h, z], -1), sample, generator), z

    @torch.no_grad()
    def observe(self, recurrent, obs: torch.Tensor, z: torch.Tensor):
        """h_t = f(o_t, h_{t-1}, z_t) after the real environment answered with o_t."""
        return self.cell(torch.cat([self.embed(obs), z], -1), recurrent)

    @torch.no_grad()
    def imagine(self, recurrent, z: torch.Tensor | None = None, action: torch.Tensor | None = None,
                generator: torch.Generator | None = None, last_obs: torch.Tensor | None = None,
                action_noise: torch.Tensor | None = None) -> "Imagined":
        """One model step with no environment, batched over the rows of ``recurrent``:
        z_t (given, or from the prior with ``generator``), a_{t-1} the action decoder's mean
        for (h_{t-1}, z_t), o_t the observation decoder's mean for (a, h_{t-1}, z_t) where a is
        ``action`` if given (an open-loop test on recorded actions) else the decoded one, and
        h_t = f(o_t, h_{t-1}, z_t) advanced with that predicted o_t, and with a reward head
        r_t its mean for (h_{t-1}, z_t). With ``obs_residual`` o_t is ``last_obs`` (o_{t-1},
        required) plus the decoder's mean. With ``action_noise`` (B, A) standard normals a_{t-1}
        is the action decoder's draw mean + std x noise instead of its mean (Box actions only:
        the planner's ``action_sample``). The planner calls it on (N envs x m candidates) rows
        at once; nothing loops over the batch."""
        h, _ = recurrent                                                   # (B, H)
        if z is None:
            z = self.prior_sample(h, generator)                            # (B, Z)
        hz = torch.cat([h, z], -1)
        decoded = self.action_decoder.mode(hz) if action_noise is None else \
            self.action_decoder.with_noise(hz, action_noise)               # (B, A)
        obs, _ = self.obs_decoder(torch.cat([decoded if action is None else action, hz], -1))  # (B, *obs)
        obs = predicted_obs(self.config, obs, last_obs)
        reward = None if self.reward_head is None else self.reward_head(hz)[0].squeeze(-1)  # (B,)
        return Imagined(action=decoded, obs=obs, z=z, recurrent=self.observe(recurrent, obs, z), reward=reward)


@dataclasses.dataclass
class Imagined:
    """One imagined step of a batch of B rows (``imagine``), in the model's (normalised) units."""

    action: torch.Tensor                         # (B, A): the action decoder's mean
    obs: torch.Tensor                            # (B, *obs_shape): the predicted o_t (mean)
    z: torch.Tensor | None                       # (B, Z) z_t, None for the baselines
    recurrent: tuple[torch.Tensor, torch.Tensor]  # (h_t, c_t), each (B, H), after the predicted o_t
    reward: torch.Tensor | None = None           # (B,) the reward head's mean r_t; None without a head


class RecurrentBaseline(nn.Module):
    """The paper's baselines, same sizes and data: an LSTM over o_0..o_{T-1} whose state h_t
    decodes a_t (``recurrent-policy``), and also o_{t+1} from (h_t, a_t) (``recurrent-decoder``).
    One fused ``nn.LSTM`` call; no latent variables, so no KL and no auxiliary cost."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        if config.kind not in ("recurrent-policy", "recurrent-decoder"):
            raise ValueError(f"RecurrentBaseline kind {config.kind!r}")
        self.config = config
        c = config
        self.embed = obs_encoder(c)
        self.lstm = nn.LSTM(c.embed, c.hidden, batch_first=True)
        self.action_decoder = action_decoder(c, c.hidden)
        self.obs_decoder = obs_decoder(c, c.hidden + c.act_dim) if c.kind == "recurrent-decoder" else None

    def forward(self, obs: torch.Tensor, actions: torch.Tensor, state=None,
                generator: torch.Generator | None = None, rewards: torch.Tensor | None = None,
                mask: torch.Tensor | None = None) -> ModelOutput:
        """As :meth:`LatentModel.forward`; ``rewards`` and ``mask`` are accepted and ignored (no
        reward head; a forward-only recurrence reads no step after its own)."""
        lstm_state = None if state is None else tuple(s.unsqueeze(0) for s in state)
        h, (h_n, c_n) = self.lstm(self.embed(obs[:, :-1]), lstm_state)    # h_t for t = 0..T-1
        zeros = actions.new_zeros(actions.shape[:2])
        if self.obs_decoder is not None:
            obs_mean, obs_log_var = full_precision(*self.obs_decoder(torch.cat([h, actions], -1)))
            obs_mean = predicted_obs(self.config, obs_mean, obs[:, :-1].to(obs_mean.dtype))
            obs_nll = observation_nll(obs[:, 1:], obs_mean, obs_log_var)
        else:
            obs_nll = zeros
        # The state after the chunk must have seen o_T too, as the latent model's does.
        _, (h_n, c_n) = self.lstm(self.embed(obs[:, -1:]), (h_n, c_n))
        h_n, c_n = full_precision(h_n, c_n)   # the carried state stays fp32 under autocast
        return ModelOutput(obs_nll=obs_nll, act_nll=self.action_decoder.nll(h, actions),
                           kl=zeros, aux_nll=zeros, state=(h_n[0], c_n[0]))

    def start(self, obs0: torch.Tensor):
        _, (h, c) = self.lstm(self.embed(obs0[:, None]))
        return h[0], c[0]

    @torch.no_grad()
    def act(self, recurrent, generator: torch.Generator | None = None, sample: bool = False):
        return self.action_decoder.choose(recurrent[0], sample, generator), None

    @torch.no_grad()
    def observe(self, recurrent, obs: torch.Tensor, z=None):
        _, (h, c) = self.lstm(self.embed(obs[:, None]), tuple(s.unsqueeze(0) for s in recurrent))
        return h[0], c[0]

    @torch.no_grad()
    def imagine(self, recurrent, z=None, action: torch.Tensor | None = None,
                generator: torch.Generator | None = None, last_obs: torch.Tensor | None = None,
                action_noise: torch.Tensor | None = None) -> Imagined:
        """:meth:`LatentModel.imagine` without a latent: a_t from h_t, o_{t+1} from (h_t, a),
        the LSTM advanced on the prediction. Only the recurrent decoder predicts observations."""
        if self.obs_decoder is None:
            raise ValueError("only the latent model and the recurrent decoder predict observations")
        h = recurrent[0]
        decoded = self.action_decoder.mode(h) if action_noise is None else self.action_decoder.with_noise(h, action_noise)
        obs, _ = self.obs_decoder(torch.cat([h, decoded if action is None else action], -1))
        obs = predicted_obs(self.config, obs, last_obs)
        return Imagined(action=decoded, obs=obs, z=None, recurrent=self.observe(recurrent, obs))


def build_model(config: ModelConfig) -> nn.Module:
    return LatentModel(config) if config.kind == "latent" else RecurrentBaseline(config)
