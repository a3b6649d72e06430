"""Intra-task similarity and inter-task distinctness of contexts (paper Table 1), their geometry, and t-SNE plots.

Given trajectory contexts with task labels: means over all same-task pairs (intra) and all
different-task pairs (inter) of cosine similarity, Euclidean distance and L1 distance.
Good contexts have high intra cosine / low intra distances and low inter cosine / high inter distances.
"""

from __future__ import annotations

import os

import numpy as np

from tcmrl.files import save_figure


def context_metrics(contexts: np.ndarray, labels: np.ndarray) -> dict[str, float]:
    """contexts (N, z), labels (N,) -> intra_/inter_ {cosine, euclidean, l1} (means over pairs i < j)."""
    c = np.asarray(contexts, dtype=np.float64)
    labels = np.asarray(labels)
    norm = np.linalg.norm(c, axis=1, keepdims=True)
    unit = c / np.maximum(norm, 1e-12)
    cos = unit @ unit.T
    diff = c[:, None, :] - c[None, :, :]
    euc = np.sqrt((diff ** 2).sum(-1))
    l1 = np.abs(diff).sum(-1)
    iu = np.triu_indices(len(c), k=1)
    same = (labels[:, None] == labels[None, :])[iu]
    out = {}
    for name, m in (("cosine", cos), ("euclidean", euc), ("l1", l1)):
        v = m[iu]
        out[f"intra_{name}"] = float(v[same].mean()) if same.any() else float("nan")
        out[f"inter_{name}"] = float(v[~same].mean()) if (~same).any() else float("nan")
    return out


def context_geometry(contexts: np.ndarray, task_scalar: np.ndarray | None = None) -> dict[str, float]:
    """What lies under Table 1's cosines: contexts (T, k, z), k offline-trajectory contexts of each of T tasks.

    Cosine similarity is measured from the origin, so an offset shared by every context (a tanh unit
    saturated at ±1 for all tasks) makes different tasks look alike however well they are ordered. Returns
    ``constant_dims`` (dimensions whose spread over all contexts is < 1% of the widest one's: they carry
    only the offset), ``offset_ratio`` (norm of the mean context over the RMS distance to it: well above 1,
    the cosines see mostly the offset), ``between_task_share`` (the share of the contexts' variance that lies
    between task centroids, η²), ``pc1_share`` (the share of the centroids' variance on their first principal
    component: near 1 for a family whose tasks differ by one parameter, if the contexts follow it) and, given
    one scalar task parameter per task (``task_scalar`` (T,): a velocity, a wind component),
    ``pc1_task_rank_corr`` (|Spearman ρ| between the centroids' first principal coordinate and that
    parameter: 1 when the contexts' main axis orders the tasks as the parameter does; meaningless for a
    parameter on a full circle).
    """
    c = np.asarray(contexts, dtype=np.float64)
    flat = c.reshape(-1, c.shape[-1])
    mean = flat.mean(0)
    spread = flat.std(0)
    total = ((flat - mean) ** 2).sum()
    cent = c.mean(1) - mean
    _, sv, vt = np.linalg.svd(cent, full_matrices=False)
    sv = sv ** 2
    out = {"constant_dims": int((spread < 0.01 * spread.max()).sum()),
           "offset_ratio": float(np.linalg.norm(mean) / max(np.sqrt(total / len(flat)), 1e-12)),
           "between_task_share": float(1 - ((c - c.mean(1, keepdims=True)) ** 2).sum() / max(total, 1e-300)),
           "pc1_share": float(sv[0] / max(sv.sum(), 1e-300))}
    if task_scalar is not None:
        from scipy.stats import spearmanr

        out["pc1_task_rank_corr"] = float(abs(spearmanr(cent @ vt[0], np.asarray(task_scalar)).statistic))
    return out


def online_context_identification(episode_contexts: np.ndarray, task_ids: np.ndarray, offline_contexts: np.ndarray,
                                  offline_ids: np.ndarray) -> dict[str, list[float]]:
    """How well the contexts inferred online (meta-testing) identify their task, episode by episode.

    ``episode_contexts`` (n, E, z): the context of each episode of each of n tasks ``task_ids``;
    ``offline_contexts`` (m, k, z) of tasks ``offline_ids``: k offline-trajectory contexts per task.
    Per episode: ``accuracy``, the share of tasks whose online context is nearest (Euclidean) to their
    own offline centroid among the n tasks' centroids; ``rel_distance``, the mean distance to the own
    centroid over the mean distance between different tasks' centroids (< 1: closer to its own task).
    """
    rows = np.searchsorted(offline_ids, task_ids)
    cent = np.asarray(offline_contexts, np.float64).mean(1)[rows]  # (n, z), in task_ids order
    n = len(task_ids)
    between = np.linalg.norm(cent[:, None] - cent[None], axis=-1)[~np.eye(n, dtype=bool)].mean()
    acc, rel = [], []
    for e in range(episode_contexts.shape[1]):
        d = np.linalg.norm(np.asarray(episode_contexts[:, e], np.float64)[:, None] - cent[None], axis=-1)  # (n, n)
        acc.append(float((d.argmin(1) == np.arange(n)).mean()))
        rel.append(float(np.diag(d).mean() / max(between, 1e-12)))
    return {"accuracy": acc, "rel_distance": rel}


def tsne_embed(contexts: np.ndarray, dim: int = 2, seed: int = 0) -> np.ndarray:
    from sklearn.manifold import TSNE

    n = len(contexts)
    return TSNE(n_components=dim, perplexity=min(30.0, max(2.0, (n - 1) / 3)), init="pca",
                random_state=seed).fit_transform(np.asarray(contexts, dtype=np.float64))


def plot_tsne(contexts: np.ndarray, task_ids: np.ndarray, is_test: np.ndarray, path: str, title: str = "",
              dim: int = 2, seed: int = 0, task_scalar: np.ndarray | None = None, scalar_name: str = "task") -> str:
    """t-SNE of contexts coloured by task; train tasks as dots, test tasks as crosses. Saves a PNG.

    With ``task_scalar`` (one value per context, e.g. the goal angle) the colour follows that task
    parameter on a continuous scale, so neighbouring tasks get neighbouring colours.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    emb = tsne_embed(contexts, dim, seed)
    uniq = np.unique(task_ids)
    if task_scalar is not None:
        lo, hi = float(np.min(task_scalar)), float(np.max(task_scalar))
        by_task = {t: float(task_scalar[np.flatnonzero(task_ids == t)[0]]) for t in uniq}
        colour = {t: plt.cm.viridis((v - lo) / max(hi - lo, 1e-12)) for t, v in by_task.items()}
    else:
        colour = {t: plt.cm.hsv(k / max(len(uniq), 1)) for k, t in enumerate(uniq)}
    fig = plt.figure(figsize=(6.5, 5.5))
    ax = fig.add_subplot(111, projection="3d" if dim == 3 else None)
    for test, marker in ((False, "o"), (True, "x")):
        sel = is_test == test
        if not sel.any():
            continue
        cols = [colour[t] for t in task_ids[sel]]
        pts = emb[sel].T
        ax.scatter(*pts, c=cols, marker=marker, s=18 if not test else 30, alpha=0.8)
    ax.set_title(title or f"t-SNE ({dim}-D) of contexts, coloured by task", fontsize=9)
    from matplotlib.lines import Line2D  # markers in a neutral colour: colour means the task, not the split

    ax.legend(handles=[Line2D([], [], ls="", marker=m, color="0.3", label=lab)
                       for m, lab in (("o", "train tasks"), ("x", "test tasks"))], loc="best")
    if task_scalar is not None:
        sm = plt.cm.ScalarMappable(cmap="viridis", norm=plt.Normalize(float(np.min(task_scalar)),
                                                                      float(np.max(task_scalar))))
        fig.colorbar(sm, ax=ax, label=scalar_name)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    save_figure(fig, path, dpi=120)
    return path
