"""Loss landscape of the context encoder (paper Appendix I.5, Table 7, Figure 11).

The encoder loss (the method's context objective: TCMRL's full loss, FOCAL's L_Dm) is evaluated on a
fixed set of meta-batches, on the plane theta + a d1 + b d2 around the trained parameters theta of
the encoder and the method's modules, with d1, d2 Gaussian directions *filter-normalised* (Li et al.,
2018: each row of a weight matrix rescaled to the norm of that row of theta; 1-D tensors per tensor).

Reported (``L0`` = loss at the centre, grid over [-1, 1]^2):
  * sharpness(eps): (max L on the circles of radius eps/2 and eps - L0) / (1 + |L0|)
  * ring-mean dL(r): mean of L - L0 over the grid points at radius ~r
  * Hessian condition number at the centre: |lambda_max| / |lambda_min| of the 2x2 in-plane Hessian
    [d_i^T H d_j], computed exactly with Hessian-vector products
  * low-loss area fraction: share of the grid with L <= L0 + 0.1 |L0|
"""

from __future__ import annotations

import os

import numpy as np
import torch

from tcmrl.device import make_generator, resolve_device
from tcmrl.files import atomic_path, save_figure, write_json
from tcmrl.nets import effective_matmul_precision, matmul_precision


def _filter_normalised(params: list[torch.Tensor], gen: torch.Generator) -> list[torch.Tensor]:
    out = []
    for p in params:
        d = torch.randn(p.shape, generator=gen).to(p.device)  # drawn on the CPU: the same plane on any device
        if p.dim() >= 2:
            d = d * (p.norm(dim=tuple(range(1, p.dim())), keepdim=True) /
                     d.norm(dim=tuple(range(1, p.dim())), keepdim=True).clamp(min=1e-12))
        else:
            d = d * p.norm() / d.norm().clamp(min=1e-12)
        out.append(d)
    return out


def landscape(run_dir: str, grid: int = 21, n_batches: int = 4, eps: float = 0.1, seed: int = 0,
              out_dir: str | None = None, data: str | None = None, device: str | None = None) -> dict:
    """At the run's own matmul precision (``matmul_precision`` of its config); reads the run, writes only
    ``out_dir`` (default ``RUN/landscape``); ``device``: default the run's."""
    import dataclasses

    from tcmrl.agent import resolve_data
    from tcmrl.config import load_config

    cfg = load_config(os.path.join(run_dir, "config.json"))
    cfg = dataclasses.replace(cfg, data=resolve_data(run_dir, cfg, data), device=device or cfg.device)
    with matmul_precision(effective_matmul_precision(cfg.matmul_precision, resolve_device(cfg.device))):
        return _landscape(run_dir, cfg, grid, n_batches, eps, seed, out_dir)


def _landscape(run_dir, cfg, grid, n_batches, eps, seed, out_dir) -> dict:
    from tcmrl.train import Trainer

    tr = Trainer(cfg, run_dir, resume=True, read_only=True)
    params = [*tr.encoder.parameters(), *tr.method.main_parameters()]
    theta = [p.detach().clone() for p in params]
    tr.rng = np.random.default_rng(seed)
    batches = [tr.sample() for _ in range(n_batches)]

    def loss() -> torch.Tensor:
        total = 0.0
        for k, (rl, ctx) in enumerate(batches):
            b = tr.context_batch(rl, ctx, np.random.default_rng([seed, k]), make_generator(tr.device, k))
            b.train = False  # a method's own optimisers (E6) must not step here
            total = total + tr.method.loss(b)[0]
        return total / n_batches

    gen = torch.Generator().manual_seed(seed)
    d1, d2 = _filter_normalised(theta, gen), _filter_normalised(theta, gen)

    # Exact in-plane Hessian at the centre by Hessian-vector products.
    for p in params:
        p.requires_grad_(True)
    # (a parameter the loss does not use, such as ANOLE's idle encoder, has a zero gradient and curvature)
    g = torch.autograd.grad(loss(), params, create_graph=True, allow_unused=True, materialize_grads=True)
    H = np.zeros((2, 2))
    for i, di in enumerate((d1, d2)):
        gd = sum((gi * dd).sum() for gi, dd in zip(g, di))
        hd = torch.autograd.grad(gd, params, retain_graph=True, allow_unused=True, materialize_grads=True)
        for j, dj in enumerate((d1, d2)):
            H[i, j] = float(sum((h * dd).sum() for h, dd in zip(hd, dj)))
    H = (H + H.T) / 2
    eig = np.linalg.eigvalsh(H)
    cond = float(np.abs(eig).max() / max(np.abs(eig).min(), 1e-12))

    axis = np.linspace(-1, 1, grid)
    L = np.zeros((grid, grid))
    with torch.no_grad():
        for i, a in enumerate(axis):
            for j, b in enumerate(axis):
                for p, t0, u, v in zip(params, theta, d1, d2):
                    p.copy_(t0 + a * u + b * v)
                L[i, j] = float(loss())
        for p, t0 in zip(params, theta):
            p.copy_(t0)
        # sharpness: the loss on circles of radius eps/2 and eps (16 directions each) in the plane
        ring = []
        for r in (eps / 2, eps):
            for phi in np.linspace(0, 2 * np.pi, 16, endpoint=False):
                a, b = r * np.cos(phi), r * np.sin(phi)
                for p, t0, u, v in zip(params, theta, d1, d2):
                    p.copy_(t0 + a * u + b * v)
                ring.append(float(loss()))
        for p, t0 in zip(params, theta):
            p.copy_(t0)
        L0 = float(loss())
    A, Bm = np.meshgrid(axis, axis, indexing="ij")
    R = np.sqrt(A ** 2 + Bm ** 2)
    step = axis[1] - axis[0]
    res = {"run": run_dir, "method": cfg.method, "family": cfg.family, "grid": grid, "eps": eps, "loss_center": L0,
           "sharpness": float((max(ring) - L0) / (1 + abs(L0))),
           "ring_mean_dL": {f"{r:.2f}": float((L[ring_sel] - L0).mean()) if (ring_sel := np.abs(R - r) < step / 2).any()
                            else None for r in (0.25, 0.5, 1.0)},
           "hessian_in_plane": H.tolist(), "hessian_condition_number": cond,
           "low_loss_area_fraction": float((L <= L0 + 0.1 * abs(L0)).mean())}
    out_dir = out_dir or os.path.join(run_dir, "landscape")
    os.makedirs(out_dir, exist_ok=True)
    with atomic_path(os.path.join(out_dir, "landscape.npz")) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, alpha=axis, beta=axis, loss=L)
    write_json(os.path.join(out_dir, "landscape.json"), res)
    _plot(A, Bm, L, res, os.path.join(out_dir, "landscape.png"))
    return res


def _plot(A, B, L, res, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(11, 4.5))
    ax = fig.add_subplot(1, 2, 1)
    # the loss above its grid minimum on a log scale: a linear scale spends its colours on the rim
    excess = L - L.min() + 1e-6 * max(1.0, abs(float(L.min())))
    levels = np.geomspace(excess.min(), excess.max(), 30) if excess.max() > excess.min() else 30
    cs = ax.contourf(A, B, excess, levels=levels, cmap="viridis", norm=matplotlib.colors.LogNorm())
    fig.colorbar(cs, ax=ax, label=f"encoder loss − {L.min():.4g} (log scale)")
    ax.plot(0, 0, "r+", ms=12)
    ax.set_xlabel("direction 1 (filter-normalised)")
    ax.set_ylabel("direction 2")
    ax.set_title(f"{res['method']} on {res['family']}: loss landscape")
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    ax3.plot_surface(A, B, L, cmap="viridis", linewidth=0)
    ax3.set_xlabel("direction 1")
    ax3.set_ylabel("direction 2")
    ax3.set_zlabel("encoder loss")
    ax3.set_title(f"sharpness({res['eps']}) {res['sharpness']:.3g}, cond {res['hessian_condition_number']:.3g}")
    fig.tight_layout()
    save_figure(fig, path)
