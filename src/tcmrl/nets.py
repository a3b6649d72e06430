"""Network building blocks shared by the behaviour agents, the backbone and the methods.

``EnsembleLinear`` holds E independent layers as one stacked weight so that E networks (one per
task, or the twin critics) run as a single batched matrix multiply (``torch.baddbmm``).
"""

from __future__ import annotations

import contextlib
import functools
import math

import torch
from torch import nn

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0

# TrainConfig.matmul_precision (tcmrl.config.MATMUL_PRECISIONS): "ieee" = float32 matmuls in full
# float32 (the default, exact); "bf16" = float32 tensors, but oneDNN rounds matmul inputs to bfloat16 and
# accumulates in float32 on the CPU's bf16 units (AMX; see bf16_matmul_supported): the CPU's analogue of TF32 on
# GPUs, ~4x the sgemm rate here. On a CUDA device "bf16" selects TF32 matmuls (10 mantissa bits, bf16 has 7).


@functools.cache
def bf16_matmul_supported() -> bool:
    """Whether ``matmul_precision("bf16")`` really rounds CPU matmul inputs to bfloat16: probed by the size of the
    error, because oneDNN reports bf16 support on any AVX-512 CPU (``_is_mkldnn_bf16_supported``) and then may
    ignore the setting. Without AVX512-BF16 or AMX (session 12's Skylake Xeon) the matmuls stay MKL's exact float32;
    on session 41's Zen 5 (AVX512-BF16, no AMX) oneDNN v3.12 runs its own float32 brgemm kernel with the bf16
    attribute unused, so the product differs from MKL's, but only at float32 rounding (~3e-7 relative, where bf16
    inputs give ~2e-3)."""
    if not (torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()):
        return False
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(64, 256, generator=g), torch.randn(256, 64, generator=g)
    exact = a @ b
    with matmul_precision("bf16"):
        rel = ((a @ b - exact).norm() / exact.norm()).item()
    return rel > 1e-4  # bf16's 8-bit mantissa: ~2e-3 here; float32 in another summation order: ~1e-7


def effective_matmul_precision(precision: str, device: torch.device | str) -> str:
    """The precision matmuls really run at under ``matmul_precision(precision)`` on ``device``: "bf16" on a CPU
    without bf16 units is exact float32 ("ieee"), which is what a run's records must say."""
    if precision == "bf16" and torch.device(device).type == "cpu" and not bf16_matmul_supported():
        return "ieee"
    return precision


@contextlib.contextmanager
def matmul_precision(precision: str):
    """Run the block with float32 matmuls at ``precision`` ("ieee" | "bf16"), on the CPU and on CUDA
    devices; restores the old settings."""
    cpu, cuda = torch.backends.mkldnn.matmul, torch.backends.cuda.matmul
    old = cpu.fp32_precision, cuda.fp32_precision
    cpu.fp32_precision = precision
    cuda.fp32_precision = "tf32" if precision == "bf16" else "ieee"
    try:
        yield
    finally:
        cpu.fp32_precision, cuda.fp32_precision = old


class MLP(nn.Sequential):
    """A Sequential that runs on the rows of a 2-D view of its input, whatever its leading dims.

    On a >2-D input nn.Linear returns a view of its matmul, and an in-place ReLU on a view makes
    autograd rebuild the whole tensor in backward (CopySlices: an extra zeroed copy per layer).
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-1]
        return super().forward(x.reshape(-1, x.shape[-1])).reshape(*lead, -1)


def mlp(in_dim: int, out_dim: int, hidden: int, n_hidden: int, out_scale: float | None = None,
        layer_norm: bool = False) -> MLP:
    """``n_hidden`` ReLU layers of width ``hidden`` then a linear output layer; ``layer_norm``: a LayerNorm
    between each hidden layer's affine map and its ReLU."""
    layers: list[nn.Module] = []
    d = in_dim
    for _ in range(n_hidden):
        layers += [nn.Linear(d, hidden), *([nn.LayerNorm(hidden)] if layer_norm else []),
                   nn.ReLU(inplace=True)]  # in place: no extra activation buffer
        d = hidden
    last = nn.Linear(d, out_dim)
    if out_scale is not None:  # small last layer: outputs start near zero (as rlkit's init_w=3e-3)
        nn.init.uniform_(last.weight, -out_scale, out_scale)
        nn.init.uniform_(last.bias, -out_scale, out_scale)
    layers.append(last)
    return MLP(*layers)


class EnsembleLinear(nn.Module):
    """E independent affine maps: input (E, N, in) -> (E, N, out)."""

    def __init__(self, n_members: int, in_dim: int, out_dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(n_members, in_dim, out_dim))
        self.bias = nn.Parameter(torch.empty(n_members, 1, out_dim))
        bound = 1.0 / math.sqrt(in_dim)  # nn.Linear's default init, member by member
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


def ensemble_mlp(n_members: int, in_dim: int, out_dim: int, hidden: int, n_hidden: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    d = in_dim
    for _ in range(n_hidden):
        layers += [EnsembleLinear(n_members, d, hidden), nn.ReLU(inplace=True)]
        d = hidden
    layers.append(EnsembleLinear(n_members, d, out_dim))
    return nn.Sequential(*layers)


def tanh_gaussian(mean: torch.Tensor, log_std: torch.Tensor, deterministic: bool = False,
                  generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample a = tanh(u), u ~ N(mean, std); return (a, log pi(a)) with the tanh change of variables."""
    log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
    std = log_std.exp()
    if deterministic:
        u = mean
    else:
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        u = mean + std * noise
    # log N(u; mean, std) - sum log(1 - tanh(u)^2), the latter in the stable softplus form.
    normal_logp = (-0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    correction = (2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u))).sum(-1)
    return torch.tanh(u), normal_logp - correction


def polyak_(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau source, in place."""
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters()):
            t.lerp_(s, tau)


class ContextEncoder(nn.Module):
    """e(h^t): one MLP applied to every transition h^t = (s, a, r, s'), giving c^t (paper Eq. 1).

    ``out="tanh"`` bounds every c^t to (-1, 1)^z, as every code base of the lineage does (SPEC §7);
    "linear" leaves it free; "l2" puts it on the unit sphere (CORRO). ``noise="learned_var"`` (UNICORN,
    BASELINES.md E1): with a ``generator``, c^t = out(mu + sigma * eps), sigma^2 = clamp(exp(l), 0.1, 10),
    one learned l per latent dim (init 0); without one (contexts for acting), eps = 0. ``norm="layernorm"``:
    a LayerNorm before each hidden ReLU (``TrainConfig.enc_norm``). ``input_scale=True``
    (``TrainConfig.enc_input_scale="data"``): h^t is standardised by fixed per-feature buffers ``in_mean`` and
    ``in_std`` (set by ``set_input_stats`` from the training data; saved in the state dict). Sets of transitions
    are aggregated by the method (``ContextMethod.aggregate``; ``tcmrl.context``).
    """

    def __init__(self, obs_dim: int, act_dim: int, latent: int, hidden: int, n_hidden: int, out: str = "tanh",
                 noise: str = "none", norm: str = "none", input_scale: bool = False):
        super().__init__()
        if out not in ("tanh", "linear", "l2"):
            raise ValueError(f"encoder output must be 'tanh', 'linear' or 'l2', got {out!r}")
        if noise not in ("none", "learned_var"):
            raise ValueError(f"encoder noise must be 'none' or 'learned_var', got {noise!r}")
        if norm not in ("none", "layernorm"):
            raise ValueError(f"encoder norm must be 'none' or 'layernorm', got {norm!r}")
        self.out, self.noise = out, noise
        self.keep_preact, self.preact = False, None  # (TrainConfig.enc_preact_reg: the trainer reads u here)
        self.net = mlp(2 * obs_dim + act_dim + 1, latent, hidden, n_hidden, layer_norm=norm == "layernorm")
        self.input_scale = input_scale
        if input_scale:  # buffers only when on: the state dicts of runs without it stay as they were
            self.register_buffer("in_mean", torch.zeros(2 * obs_dim + act_dim + 1))
            self.register_buffer("in_std", torch.ones(2 * obs_dim + act_dim + 1))
        if noise == "learned_var":
            self.log_var = nn.Parameter(torch.zeros(latent))

    @property
    def latent(self) -> int:
        return self.net[-1].out_features

    @classmethod
    def from_config(cls, cfg, obs_dim: int, act_dim: int) -> ContextEncoder:
        return cls(obs_dim, act_dim, cfg.latent, cfg.enc_hidden or cfg.hidden, cfg.enc_layers or cfg.n_hidden,
                   cfg.enc_out, cfg.enc_noise, cfg.enc_norm, cfg.enc_input_scale == "data")

    def set_input_stats(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """The fixed standardisation of h^t = (s, a, r, s'); a feature of std below 1e-6 is only centred."""
        self.in_mean.copy_(mean)
        self.in_std.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))

    def variance(self) -> torch.Tensor:
        return self.log_var.exp().clamp(0.1, 10.0)

    def forward(self, obs, act, rew, next_obs, generator: torch.Generator | None = None) -> torch.Tensor:
        h = torch.cat([obs, act, rew, next_obs], -1)
        c = self.net((h - self.in_mean) / self.in_std if self.input_scale else h)
        if self.noise == "learned_var" and generator is not None:
            c = c + self.variance().sqrt() * torch.randn(c.shape, generator=generator, device=c.device)
        if self.keep_preact:
            self.preact = c
        if self.out == "l2":  # on the unit sphere (CORRO's transition encoder)
            return torch.nn.functional.normalize(c, dim=-1)
        return torch.tanh(c) if self.out == "tanh" else c
