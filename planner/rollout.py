"""The batched model rollout the planner scores candidates with: ``NormalisedModel.imagine``
repeated T times, rewritten so that it runs at the machine's matmul bound.

One step, per row (real units throughout, ``hz`` = [h_{t-1}, z_t], e_t = embed(o_t))::

    z_t     = mu(h_{t-1}) + sigma(h_{t-1}) * eps_t      (prior = "fixed": z_t = eps_t)
    a_{t-1} = action decoder mean (hz)                  (space = "action": the planned action;
                                                         sampled: mean + std eps^a_t, eps^a searched)
    o_t     = observation decoder mean (a, hz)         (obs_residual: o_{t-1} + it, in fp32)
    r_t     = reward(o_t, a_{t-1})                      (learned: reward head mean (hz))
    h_t     = LSTM cell(e_t, z_t; h_{t-1}, c_{t-1})

What makes it fast (all of it exact algebra on the model's weights, rebuilt by :meth:`load`):

- One row buffer holds [h_{t-1}, z_t, e_t], and the LSTM's gates are one matmul over all of it:
  W_hh, W_ih's z part and W_ih's embedding part stacked into one (H+Z+E, 4H) weight, so the sum
  of the three contributions happens inside the matmul (K = H+Z+E), with no second pass that
  reads the gates back to accumulate into them (a bf16 (2048, 576) x (576, 1024) matmul took
  7.0 ms here on 2 threads, the two it replaces, K = 320 then K = 256 accumulated, 8.3).
- The heads that read [h_{t-1}, z_t] (the observation decoder's first layer, the action
  decoder's, the reward head's) are one matmul on the first H+Z columns of that buffer, their
  weights stacked, their outputs column blocks of one buffer. The observation decoder's action
  input accumulates into its block (``addmm_``, BLAS beta = 1). The prior's first layer reads
  the h columns (z depends on it).
- The normalisation is folded into the weights: the decoders' output layers emit real units,
  the embedding and the decoder's action input take them.
- Outputs nobody reads are not computed: only the prior keeps its log-variance; the decoders
  keep their means; the action decoder is skipped when the actions are planned; the last
  step stops at its reward (h_T, the last embedding and gates, about 3 % of a plan's
  multiply-adds, feed no output).
- Gates are reordered to (i, f, o, g), and the g rows of the gate weights are doubled (exact:
  a power of two), so one sigmoid over the whole contiguous (B, 4H) buffer gives i, f, o and
  sigmoid(2 x_g), and tanh(x) = 2 sigmoid(2x) - 1 for g and for the cell: torch's CPU tanh
  (SLEEF's, 1-ulp) runs 8x slower than its sigmoid here (1.88 against 0.22 ms over a
  (2048, 256) fp32 tensor, one thread), the identity is within 2e-7 of it.
- Buffers are allocated once per batch size; the per-step outputs (z_t, a_{t-1}, r_t) are kept
  step-major, (T, B, .), so that each step writes one contiguous block (a write into a column
  of a (B, T, .) buffer is strided, and a strided cast is not vectorised); the result's (B, T, .)
  tensors are transposed views of them. ``precision = bfloat16`` keeps bf16 copies of
  the fused weights (AMX on recent x86) with the LSTM cell state, z, the rewards and the
  returns in fp32.
- On CPU the large layers (fp32 on CPUs with AVX-512, bf16 where oneDNN runs it natively) run
  through oneDNN's linear with the bias (and the leaky ReLU) fused, their weights packed once
  into oneDNN's blocked layout at load (else every call reorders them: packed, a bf16 (2048, 576)
  x (576, 1024) matmul took 4-10 % less here; in fp32 the packed oneDNN linear beat torch.mm
  with AVX-512, and lost to it on an AVX2 CPU: ``_onednn_fp32``).
- On CPU the LSTM cell step and the prior's sample are compiled C loops (planner/kernels.py,
  ``native``): one pass each instead of chains of eager ops (``_cell_step`` and the prior's
  four lines stay, for CUDA and machines without a C compiler). There the loops also keep
  contiguous copies of h and [h, z] for the prior's and the heads' oneDNN linears, which
  copy a strided input first.
- fp32 on BLAS with those loops (``folded``: CPUs without AVX-512) runs every matmul bare
  (sgemm, beta = 0) and leaves each bias, and each leaky ReLU, to the loop that reads the
  output next: the cell step adds the gates' bias, the prior's sample its output layer's; the
  prior's hidden layer and the embedding take one pass for bias and activation (an addmm writes
  the broadcast bias before the sgemm, then the activation is a second pass); and the heads'
  narrow output layers (6 action, 17 observation outputs, 1 reward) are one compiled loop each
  from the heads' bare output, leaky(x + b1) W^T + b2 (a (2048, 256) x (256, 6) sgemm ran at a
  tenth of its speed). Whole plans ran 1.01-1.13x faster than on addmm (interleaved, presets'
  and authors' sizes, 1 and 2 threads, AVX2 VM, 2026-12-21).
"""

from __future__ import annotations

import dataclasses
import functools

import torch
from torch.nn import functional as F

from zforce.common.model import LatentModel
from zforce.common.precision import onednn_bf16, resolve_precision
from zforce.common.recurrence import LEAKY_SLOPE as LEAK, LOG_VAR_CLAMP  # the heads' slope
from zforce.planner import kernels

# The layers that run through oneDNN on CPU (see _onednn_for), weights packed at load.
ONEDNN_LAYERS = ("gates", "heads", "prior1", "prior2", "embed", "act2", "rew2")
# Where the rollout is ``folded`` (fp32 BLAS with the compiled loops): the layers whose bias the
# loop that reads them next adds, and the heads' output layers that run as compiled loops.
DEFERRED = ("gates", "prior2", "heads")
SECOND_LAYERS = ("act2", "obs2", "rew2")
# oneDNN's fused linear + pointwise op (what torch.compile emits on CPU); absent in builds without it.
_ONEDNN_LINEAR = getattr(getattr(torch.ops, "mkldnn", None), "_linear_pointwise", None) \
    if torch.backends.mkldnn.is_available() else None


def _onednn_fp32() -> bool:
    """Whether fp32 goes through oneDNN's packed linear rather than torch's BLAS (MKL): on CPUs
    with AVX-512 only. Measured on two 2-core AMD EPYC VMs, interleaved plans: with AVX-512
    (AVX512-BF16) oneDNN beat MKL's sgemm (22-25 against 25-37 ms for the authors' gates matmul,
    2026-12-20; MKL's dispatch is known to skip its AVX-512 kernels on AMD CPUs, not checked
    here); with AVX2 only, the plain path was 1.07-1.13x faster over whole plans (2026-12-21).
    Intel's AVX-512 CPUs take oneDNN too, not compared there."""
    return bool(torch.cpu._is_avx512_supported())


def _onednn_runs(dtype: torch.dtype, device: torch.device) -> bool:
    """Whether oneDNN's packed linear runs here in ``dtype`` at all (CPU, built in, right on a tiny case)."""
    return device.type == "cpu" and _ONEDNN_LINEAR is not None and _packed_linear_works(dtype)


def _onednn_for(dtype: torch.dtype, device: torch.device) -> bool:
    """Whether the rollout's large layers go through oneDNN's linear with packed weights: where
    it runs (:func:`_onednn_runs`), in fp32 where :func:`_onednn_fp32` says it beats BLAS, in
    bf16 where oneDNN runs bf16 (natively, or emulated on AVX-512 without AVX512-BF16:
    common/precision.py, ``onednn_bf16``). Elsewhere (CUDA; other CPUs) the plain path: addmm."""
    wanted = _onednn_fp32() if dtype == torch.float32 else onednn_bf16()
    return wanted and _onednn_runs(dtype, device)


@functools.lru_cache(maxsize=None)
def _packed_linear_works(dtype: torch.dtype) -> bool:
    """A packed linear on a tiny input gives x @ W^T + b in this build (else the plain path)."""
    try:
        x, weight, bias = torch.ones(3, 4, dtype=dtype), torch.ones(2, 4, dtype=dtype), torch.ones(2, dtype=dtype)
        y = _ONEDNN_LINEAR(x, torch.ops.mkldnn._reorder_linear_weight(weight), bias, "none", [], "")
        return bool((y.float() == 5.0).all())
    except (AttributeError, RuntimeError):
        return False


@dataclasses.dataclass
class RolloutResult:
    """Per candidate row (B = N x m): the summed reward and what the plan reports of the best."""

    returns: torch.Tensor        # (B,) fp32: sum of r_1..r_T
    rewards: torch.Tensor        # (B, T) fp32
    latents: torch.Tensor        # (B, T, Z) fp32: z_1..z_T
    actions: torch.Tensor        # (B, T, A) fp32, real units: decoded (latent space) or planned


def _recurrence_macs(config) -> int:
    """Multiply-adds of a step's recurrence for one row: embed(o_t), then the gates over [h, z, e]."""
    c = config
    return c.embed * c.obs_dim + 4 * c.hidden * (c.hidden + c.latent + c.embed)


def macs_per_step(config, space: str = "latent", prior: str = "sequential", learned: bool = False,
                  sampled: bool = False) -> int:
    """Multiply-adds of one rollout step for one row, counted from the fused layers' shapes
    (``sampled``: the action decoder's log-variance too, planner.action_sample)."""
    c = config
    hz = c.hidden + c.latent
    macs = _recurrence_macs(c)                                # embed(o_t), the gates from [h, z, e]
    macs += c.mlp * hz                                        # observation decoder hidden from [h, z]
    macs += c.act_dim * c.mlp                                 # ... plus its action input
    macs += c.obs_dim * c.mlp                                 # observation mean
    if prior == "sequential":
        macs += c.mlp * c.hidden + 2 * c.latent * c.mlp       # prior: mean and log-variance
    if space == "latent":
        macs += c.mlp * hz + c.act_dim * c.mlp * (2 if sampled else 1)   # action decoder: mean (and log-variance)
    if learned:
        macs += c.mlp * hz + c.mlp                            # reward head, mean only
    return macs


def macs_per_plan(config, steps: int, space: str = "latent", prior: str = "sequential", learned: bool = False,
                  sampled: bool = False) -> int:
    """Multiply-adds of a ``steps``-step rollout for one row, as :meth:`FusedRollout.run` does
    them: ``steps`` steps, less the last step's recurrence, whose h_T no output reads."""
    return steps * macs_per_step(config, space, prior, learned, sampled) - (_recurrence_macs(config) if steps else 0)


def _mean_rows(linear: torch.nn.Linear, outputs: int):
    """The mean half of a GaussianHead's output layer: (weight (outputs, in), bias)."""
    return linear.weight[:outputs], linear.bias[:outputs]


class FusedRollout:
    """The rollout of :meth:`run` on one model's weights, fused (see the module docstring)."""

    def __init__(self, model, precision: str = "float32", device="cpu", space: str = "latent",
                 prior: str = "sequential", learned: bool = False, native: bool = True, sampled: bool = False,
                 model_actions: str = "executed"):
        self.device = torch.device(device)
        # "auto": bf16 where this device multiplies in it natively, else fp32 (common/precision.py).
        precision = resolve_precision(precision, self.device, "planner.precision")
        self.dtype = torch.bfloat16 if precision == "bfloat16" else torch.float32
        self.space, self.prior, self.learned = space, prior, learned
        # planner.action_sample: in latent space a_{t-1} is the action decoder's draw with the
        # candidate's own noise (run's action_eps), not its mean.
        if sampled and space != "latent":
            raise ValueError("planner.action_sample draws the decoded action: for space = 'latent' only")
        self.sampled = sampled
        # What the model was trained on (mbrl.model_actions): "executed", the actions clipped to
        # the env's box, so that with bounds the observation decoder reads a decoded action
        # clipped as the env applies it; "sampled", the actions as recorded (a decoded mean beyond
        # the box among them), read as decoded.
        if model_actions not in ("executed", "sampled"):
            raise ValueError(f"model_actions: 'executed' or 'sampled', not {model_actions!r}")
        self.clip_decoded = model_actions == "executed"
        # On CPU the LSTM cell step and the prior's sample as compiled loops (planner/kernels.py)
        # where they build; else (CUDA, no compiler, native = False) torch ops.
        self.native = kernels.load() if native and self.device.type == "cpu" else None
        self._buffers: dict[tuple, dict] = {}
        self.load(model)

    # ----------------------------------------------------------------------- weights
    @torch.no_grad()
    def load(self, model) -> None:
        """(Re)build the fused weights from a NormalisedModel of a LatentModel."""
        inner = model.model
        if not isinstance(inner, LatentModel):
            raise ValueError(f"the planner needs the latent model, not {type(inner).__name__}")
        c = inner.config
        if c.obs != "state":
            raise ValueError("the planner plans on state observations (obs = 'state'), not pixels")
        if self.learned and getattr(inner, "reward_head", None) is None:
            raise ValueError("planner.reward = 'learned' needs a model with a reward head (model.reward_head = true)")
        self.config = c
        H, Z, A, O = c.hidden, c.latent, c.act_dim, c.obs_dim
        obs_mean, obs_std = model.obs_mean.float(), model.obs_std.float()
        act_mean, act_std = model.act_mean.float(), model.act_std.float()
        w = {}
        # LSTM: gates reordered (i, f, g, o) -> (i, f, o, g), on [h, z, e]; the cell's input is
        # [e, z], so W_ih splits into its embedding and z parts.
        order = torch.cat([torch.arange(0, 2 * H), torch.arange(3 * H, 4 * H), torch.arange(2 * H, 3 * H)])
        w_ih_embed, w_ih_z = inner.cell.weight_ih.split([c.embed, Z], dim=1)
        # The g rows doubled: the rollout takes tanh(x_g) as 2 sigmoid(2 x_g) - 1.
        double_g = torch.cat([torch.ones(3 * H), torch.full((H,), 2.0)])
        w["gates"] = torch.cat([inner.cell.weight_hh, w_ih_z, w_ih_embed], 1)[order] * double_g[:, None]
        w["gates_b"] = (inner.cell.bias_ih + inner.cell.bias_hh)[order] * double_g
        # Embedding of a real-unit o_t: W (o - mean) / std + b.
        embed = inner.embed[0]
        w["embed"] = embed.weight / obs_std
        w["embed_b"] = embed.bias - w["embed"] @ obs_mean
        # Prior on h: hidden, then mean and log-variance.
        w["prior1"], w["prior1_b"] = inner.prior.net[0].weight, inner.prior.net[0].bias
        w["prior2"], w["prior2_b"] = inner.prior.net[2].weight, inner.prior.net[2].bias
        # Observation decoder: first layer over [a, h, z] split into the a part (real-unit a in)
        # and the [h, z] part; output layer's mean rows in real units.
        first = inner.obs_decoder.net[0]
        w_a, w_hz = first.weight.split([A, H + Z], dim=1)
        w["obs1"] = w_hz
        w["obs1_act"] = w_a / act_std
        w["obs1_b"] = first.bias - w["obs1_act"] @ act_mean
        mean_w, mean_b = _mean_rows(inner.obs_decoder.net[2], O)
        # With obs_residual the output is o_t - o_{t-1} in real units (the run adds o_{t-1} in fp32).
        w["obs2"], w["obs2_b"] = mean_w * obs_std[:, None], mean_b * obs_std + (0.0 if c.obs_residual else obs_mean)
        # Action decoder (latent space): first layer on [h, z], mean rows in real units.
        if self.space == "latent":
            w["act1"], w["act1_b"] = inner.action_decoder.net[0].weight, inner.action_decoder.net[0].bias
            mean_w, mean_b = _mean_rows(inner.action_decoder.net[2], A)
            w["act2"], w["act2_b"] = mean_w * act_std[:, None], mean_b * act_std + act_mean
            if self.sampled:  # the log-variance rows too, unscaled: std = exp(lv / 2) x act_std
                out = inner.action_decoder.net[2]
                w["act2"] = torch.cat([w["act2"], out.weight[A:]], 0)
                w["act2_b"] = torch.cat([w["act2_b"], out.bias[A:]], 0)
                self.act_std = act_std.to(self.device)
        if self.learned:
            head = inner.reward_head
            w["rew1"], w["rew1_b"] = head.net[0].weight, head.net[0].bias
            w["rew2"], w["rew2_b"] = _mean_rows(head.net[2], 1)
        # The first layers on [h, z], stacked: their outputs are column blocks of one buffer.
        self.heads = [n for n in ("obs1", "act1", "rew1") if n in w]
        self.head_widths = [w[n].shape[0] for n in self.heads]
        w["heads"] = torch.cat([w.pop(n) for n in self.heads], 0)
        w["heads_b"] = torch.cat([w.pop(n + "_b") for n in self.heads], 0)
        # Stored as (in, out) for x @ W, in the compute precision.
        self.w = {k: (v.t() if v.dim() == 2 else v).contiguous().to(self.device, self.dtype) for k, v in w.items()}
        # On CPU (_onednn_for): oneDNN's linear with the bias (and the leaky ReLU) fused into the
        # matmul (the op inductor emits) for the layers that read a whole buffer or its leading
        # columns (ONEDNN_LAYERS), so neither the bias broadcast nor the activation costs a pass
        # over the output; their (out, in) weights packed once into oneDNN's blocked layout (else
        # each call reorders them). The heads' second layers read column blocks of the heads'
        # output: the observation decoder's through addmm, which reads the block in place; the
        # action decoder's and the reward head's (6 and 1 outputs) through oneDNN, which copies
        # the block but beat the thin sgemm (0.30 against 0.87 ms at (2048, 256) x (256, 6),
        # fp32, one thread).
        # The plain path (CUDA; fp32 on CPUs without AVX-512): addmm, its bias in BLAS's beta = 1.
        # A column of ones leading the row buffer, with the biases leading the weights, was this
        # path's form until it lost on the AVX2 VM: it makes K odd (577, 321, 257), and whole plans
        # ran faster with addmm (interleaved, 2026-12-21; medians of 2 runs: 1.05-1.08x at the
        # presets' sizes on 1 thread, 1.02-1.07x on 2, 1.01-1.04x and 0.93-1.05x at the authors').
        onednn = _onednn_for(self.dtype, self.device)
        self.onednn = {k: torch.ops.mkldnn._reorder_linear_weight(w[k].contiguous().to(self.device, self.dtype))
                       for k in ONEDNN_LAYERS if k in w} if onednn else {}
        # fp32 on BLAS with the compiled loops (CPUs without AVX-512): the matmuls run bare and the
        # loops add the biases and take the leaky ReLUs (see kernels.c, "the fp32 layers' ends").
        self.folded = self.native is not None and not onednn and self.dtype == torch.float32
        # The biases the loop that reads the layer's output next adds: the cell step the gates',
        # the prior's sample its output layer's, the heads' kernels the heads' (per block).
        self.late = {k: self.w[k + "_b"] for k in DEFERRED} if self.folded else {}
        self.head_bias = dict(zip(self.heads, self.w["heads_b"].split(self.head_widths))) if self.folded else {}
        # The heads' narrow output layers for those kernels, in nn.Linear's (out, in) layout.
        self.narrow = {k: self.w[k].t().contiguous() for k in SECOND_LAYERS if k in self.w} if self.folded else {}
        self._buffers.clear()

    @property
    def contiguous_inputs(self) -> bool:
        """The compiled loops keep contiguous copies of h and [h, z] for oneDNN's linears (which
        copy a strided input first): with the loops, on oneDNN's path."""
        return self.native is not None and bool(self.onednn)

    def _first(self, full: torch.Tensor, name: str, width: int, leaky: bool, out: torch.Tensor,
               copy: torch.Tensor | None = None) -> torch.Tensor:
        """A layer on the row buffer's first ``width`` columns (h; [h, z]; all), or on ``copy``,
        a contiguous copy of those columns where the compiled loops keep one."""
        if copy is not None:
            return self._linear(copy, name, leaky)
        return self._linear(full[:, :width], name, leaky, out)

    def _linear(self, x: torch.Tensor, name: str, leaky: bool, out: torch.Tensor | None = None) -> torch.Tensor:
        """x @ W + b, then leaky ReLU if ``leaky``: fused in oneDNN where it is set up; where
        ``folded``, a bare sgemm (into ``out``) and one compiled pass for the bias and activation,
        or the bias left to the next loop (``late``); else addmm and an in-place activation."""
        weight = self.onednn.get(name)
        if weight is not None:
            return _ONEDNN_LINEAR(x, weight, self.w[name + "_b"], "leaky_relu" if leaky else "none",
                                  [LEAK] if leaky else [], "")
        if self.folded and (leaky or name in self.late):
            y = torch.mm(x, self.w[name], out=out) if out is not None else torch.mm(x, self.w[name])
            return self.native.bias_leaky(y, self.w[name + "_b"], LEAK) if leaky else y
        y = torch.addmm(self.w[name + "_b"], x, self.w[name], out=out) if out is not None else \
            torch.addmm(self.w[name + "_b"], x, self.w[name])
        return F.leaky_relu_(y, LEAK) if leaky else y

    def _second(self, first: torch.Tensor, head: str, layer: str, out: torch.Tensor | None = None) -> torch.Tensor:
        """A head's output layer on its block of the heads' output: leaky ReLU, then ``layer``,
        written into ``out`` (fp32) if given; returned in the compute precision. Where ``folded``,
        one compiled loop that also adds the block's bias."""
        if self.folded:
            return self.native.head(first, self.head_bias[head], self.narrow[layer], self.w[layer + "_b"], out, LEAK)
        y = self._linear(F.leaky_relu_(first, LEAK), layer, False)
        if out is not None:
            out.copy_(y)
        return y

    # ----------------------------------------------------------------------- rollout
    def _buffers_for(self, rows: int, steps: int) -> dict:
        key = (rows, steps)
        if key not in self._buffers:
            c, dt, dev = self.config, self.dtype, self.device
            H, Z, M = c.hidden, c.latent, c.mlp
            new = lambda *shape, dtype=dt: torch.empty(*shape, dtype=dtype, device=dev)  # noqa: E731
            # A layer's output buffer only where addmm runs it: oneDNN's linear returns its own.
            out = lambda name, *shape: None if name in self.onednn else new(*shape)  # noqa: E731
            self._buffers = {key: {
                "row": new(rows, H + Z + c.embed), "cell": new(rows, H, dtype=torch.float32),
                "gates": out("gates", rows, 4 * H),
                # With the compiled loops on oneDNN's path: contiguous copies of h and [h, z], which
                # the loops write beside the row buffer (oneDNN's linear copies a strided input
                # first: the prior's h columns and the heads' [h, z] were two copies a step).
                "h": new(rows, H) if self.contiguous_inputs else None,
                "hz": new(rows, H + Z) if self.contiguous_inputs else None,
                # The torch ops' cell step (_cell_step) only: fp32 scratch.
                "tanh_c": new(rows, H, dtype=torch.float32) if self.native is None else None,
                "gates32": new(rows, 4 * H, dtype=torch.float32) if self.native is None and dt != torch.float32
                else None,
                "prior1": out("prior1", rows, M), "prior2": out("prior2", rows, 2 * Z),
                "heads": out("heads", rows, sum(self.head_widths)),
                "obs": new(rows, c.obs_dim) if self.folded else None,   # the head kernels write into it
                "latents": new(steps, rows, Z, dtype=torch.float32),
                "actions": new(steps, rows, c.act_dim, dtype=torch.float32),
                "rewards": new(steps, rows, dtype=torch.float32),
                "clipped": new(rows, c.act_dim, dtype=torch.float32),   # the action the reward is charged
                # action_sample: the action decoder's mean and log-variance, then its std (fp32)
                "act_out": new(rows, 2 * c.act_dim, dtype=torch.float32) if self.sampled else None,
                "act_std": new(rows, c.act_dim, dtype=torch.float32) if self.sampled else None,
                # obs_residual: o_{t-1}, then o_t, in fp32 (bf16's 8-bit mantissa would round a
                # position of 1-2 m to 8 mm, more than a slow step's move).
                "last_obs": new(rows, c.obs_dim, dtype=torch.float32) if c.obs_residual else None,
            }}
        return self._buffers[key]

    @torch.no_grad()
    def run(self, recurrent, eps: torch.Tensor, planned: torch.Tensor | None = None,
            reward=None, reward_state=None, bounds=None, obs: torch.Tensor | None = None,
            action_eps: torch.Tensor | None = None) -> RolloutResult:
        """Roll B rows forward T steps. ``recurrent`` (h, c) (B, H) each; ``eps`` (B, T, Z) the
        standard-normal noise of z_t; ``planned`` (B, T, A) real-unit actions (space = action);
        ``reward`` a planner/rewards.py Reward (ignored when learned), ``reward_state`` its (B, ...)
        state; ``bounds`` (low, high) (A,) fp32: the env's action bounds, the action ``reward``
        is given clipped to them, as the env charges its control cost on the action it clips
        (common/envs.py), and the observation decoder reads it clipped too where the model was
        trained on the executed actions (``model_actions``), as recorded where it was not. ``obs`` (B, O) real units: the observation
        each row starts from, o_0, which a model with ``obs_residual`` needs (it predicts
        o_t - o_{t-1}). ``action_eps`` (B, T, A): with ``sampled``, the standard-normal noise of
        each decoded action's draw. The returned tensors are views of reused buffers: copy what
        you keep."""
        w, c = self.w, self.config
        H = c.hidden
        rows, steps = eps.shape[:2]
        if c.obs_residual and (obs is None or tuple(obs.shape) != (rows, c.obs_dim)):
            raise ValueError(f"model.obs_residual: the rollout needs obs, the ({rows}, {c.obs_dim}) observations "
                             f"its rows start from (it predicts o_t - o_{{t-1}}); got "
                             f"{None if obs is None else tuple(obs.shape)}")
        if self.sampled and (action_eps is None or tuple(action_eps.shape) != (rows, steps, c.act_dim)):
            raise ValueError(f"planner.action_sample: the rollout needs action_eps ({rows}, {steps}, {c.act_dim}), got "
                             f"{None if action_eps is None else tuple(action_eps.shape)}")
        b = self._buffers_for(rows, steps)
        last_obs = b["last_obs"]
        if last_obs is not None:
            last_obs.copy_(obs)
        full, cell = b["row"], b["cell"]
        h_part, z_part, e_part = full.split([H, c.latent, c.embed], dim=1)
        width = H + c.latent
        h_part.copy_(recurrent[0])
        cell.copy_(recurrent[1])
        # The layers on h and on [h, z] read contiguous copies where the loops keep them.
        h_copy, hz_copy = (b["h"], b["hz"]) if self.contiguous_inputs else (None, None)
        h_copies = z_copies = ()
        if hz_copy is not None:
            h_copies, z_copies = (h_copy, hz_copy[:, :H]), (hz_copy[:, H:],)
            for copy in h_copies:
                copy.copy_(recurrent[0])
        low = self.dtype != torch.float32
        for t in range(steps):
            z_t = b["latents"][t]
            if self.prior == "sequential":
                hidden = self._first(full, "prior1", H, True, b["prior1"], h_copy)
                prior = self._linear(hidden, "prior2", False, b["prior2"])
                if self.native is not None:  # the else branch, one loop
                    self.native.prior_sample(prior, eps[:, t], z_t, z_part, *z_copies, bias=self.late.get("prior2"))
                else:
                    # z_t in fp32 (bf16 elementwise kernels are slow here): one cast of (B, 2Z).
                    mean, log_var = (prior.float() if low else prior).chunk(2, dim=-1)
                    std = log_var.clamp_(-LOG_VAR_CLAMP, LOG_VAR_CLAMP).mul_(0.5).exp_()
                    z_part.copy_(torch.addcmul(mean, std, eps[:, t], out=z_t))
            else:
                z_part.copy_(z_t.copy_(eps[:, t]))
                for copy in z_copies:
                    copy.copy_(z_t)
            # The heads on [h_{t-1}, z_t], one matmul.
            heads = dict(zip(self.heads, self._first(full, "heads", width, False, b["heads"], hz_copy)
                             .split(self.head_widths, dim=1)))
            if self.sampled:
                self._second(heads["act1"], "act1", "act2", b["act_out"])   # written into act_out (fp32)
                mean, log_var = b["act_out"].split(c.act_dim, dim=1)
                std = torch.clamp(log_var, -LOG_VAR_CLAMP, LOG_VAR_CLAMP, out=b["act_std"]).mul_(0.5).exp_()
                torch.addcmul(mean, std.mul_(self.act_std), action_eps[:, t], out=b["actions"][t])
                if bounds is not None:
                    # a draw the env would clip is executed (and recorded) clipped by the actor:
                    # the decoder reads it as executed (an unbounded draw's tail, recorded and
                    # trained on, widened the decoder's std run after run: 90-320 rad/s on +-20)
                    torch.clamp(b["actions"][t], bounds[0], bounds[1], out=b["actions"][t])
                action = b["actions"][t].to(self.dtype)
            elif self.space == "latent":
                action = self._second(heads["act1"], "act1", "act2", b["actions"][t])
                if bounds is not None and self.clip_decoded:
                    # the model learned the next observation from the action the env applied
                    torch.clamp(b["actions"][t], bounds[0], bounds[1], out=b["actions"][t])
                    action = b["actions"][t].to(self.dtype)
            else:
                b["actions"][t].copy_(planned[:, t])
                action = b["actions"][t].to(self.dtype)
            obs1 = heads["obs1"].addmm_(action, w["obs1_act"])
            obs = self._second(obs1, "obs1", "obs2", b["obs"])
            if last_obs is not None:
                # o_t = o_{t-1} + the decoded delta, kept in fp32; the embedding reads it in the
                # compute precision.
                obs = last_obs.add_(obs)
                embed_in = obs.to(self.dtype) if low else obs
            else:
                embed_in = obs
            if self.learned:
                self._second(heads["rew1"], "rew1", "rew2", b["rewards"][t][:, None])
            else:
                charged = b["actions"][t] if bounds is None else \
                    torch.clamp(b["actions"][t], bounds[0], bounds[1], out=b["clipped"])
                r, reward_state = reward.step(obs.float(), charged, reward_state)
                b["rewards"][t].copy_(r)
            if t + 1 == steps:
                break  # h_T: no output reads it (macs_per_plan counts the plan without it)
            # e_t = embed(o_t) into the row, then the gates over [h_{t-1}, z_t, e_t] in one matmul.
            embedded = self._linear(embed_in, "embed", True, e_part)
            if embedded.data_ptr() != e_part.data_ptr():
                e_part.copy_(embedded)                # oneDNN's linear has no out=
            gates = self._first(full, "gates", width + c.embed, False, b["gates"])
            if self.native is not None:
                # what _cell_step does, as one loop
                self.native.lstm_cell(gates, cell, h_part, *h_copies, bias=self.late.get("gates"))
            else:
                self._cell_step(gates, cell, h_part, b)
        return RolloutResult(returns=b["rewards"].sum(0), rewards=b["rewards"].t(),
                             latents=b["latents"].transpose(0, 1), actions=b["actions"].transpose(0, 1))

    def _cell_step(self, gates: torch.Tensor, cell: torch.Tensor, h_part: torch.Tensor, b: dict) -> None:
        """c_t = f c_{t-1} + i g, h_t = o tanh(c_t) as torch ops, from the (B, 4H) gates in (i, f, o, g)
        order with the g rows doubled: ``cell`` in place, h_t into the row buffer's ``h_part``."""
        H = self.config.hidden
        low = self.dtype != torch.float32
        if low:
            # bf16's transcendental kernels are slower than fp32's and strided ones slower
            # still: one conversion pass to a contiguous fp32 copy, then fp32 throughout.
            gates = b["gates32"].copy_(gates)    # a plain cast is vectorised; mixed-dtype arithmetic is not
        gate_i, gate_f, gate_o, gate_g = gates.split(H, dim=1)
        gates.sigmoid_()                  # i, f, o; and sigmoid(2 x_g) (the g rows doubled)
        gate_g.mul_(2.0).sub_(1.0)        # = tanh(x_g)
        cell.mul_(gate_f).addcmul_(gate_i, gate_g)
        tanh_c = b["tanh_c"]
        torch.mul(cell, 2.0, out=tanh_c).sigmoid_().mul_(2.0).sub_(1.0)  # = tanh(c_t)
        if low:
            h_part.copy_(tanh_c.mul_(gate_o))
        else:
            torch.mul(gate_o, tanh_c, out=h_part)
