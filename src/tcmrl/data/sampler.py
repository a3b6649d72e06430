"""In-memory task data for the trainer: one packed array, batched sampling over tasks.

``TaskData.from_dataset(ds, split="train")`` holds the chosen tasks' trajectories as one packed
float32 table with a row per (task, trajectory, step), fields side by side. Every sampler draws
for all tasks of a meta-batch at once (one fancy-index gather), with no Python loop over tasks;
the returned torch tensors are zero-copy views of the gathered rows. ``to(device)`` keeps the table on
a GPU and gathers there: the indices are still drawn by numpy on the host (the same transitions on any
device), and only they cross to the device each step.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch

from tcmrl.context import FIELDS as ENCODER_INPUTS
from tcmrl.data.storage import Dataset

FIELDS = ("obs", "act", "rew", "ctx_rew", "next_obs", "term")


@dataclass
class TaskData:
    task_ids: np.ndarray  # dataset task id of each row
    counts: np.ndarray  # (n_tasks,) trajectories per task
    lengths: np.ndarray  # (n_tasks, max_traj) valid steps per trajectory
    packed: np.ndarray  # (n_tasks * max_traj * H, sum of field dims)
    slices: dict[str, slice]  # field -> its columns in ``packed``
    max_traj: int
    horizon: int
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    _packed_dev: torch.Tensor | None = None  # ``packed`` on ``device`` (None on the CPU)

    @classmethod
    def from_dataset(cls, ds: Dataset, split: str = "train", task_ids=None) -> TaskData:
        """Training tasks by default. ``rew`` is what the critic learns from (dense for the sparse
        family), ``ctx_rew`` what the context sees (the task's reported reward)."""
        ids = np.asarray(task_ids if task_ids is not None else ds.task_ids(split))
        tr = ds.trajectories
        rows_per_task = [np.flatnonzero(tr["task_id"] == i) for i in ids]
        counts = np.array([len(r) for r in rows_per_task])
        m, h = int(counts.max()), ds.horizon
        # Row table (n_tasks, max_traj); a task with fewer trajectories repeats rows it never samples.
        table = np.stack([np.resize(r, m) for r in rows_per_task])
        critic_rew = tr["dense_rewards"] if ds.has_dense_rewards else tr["rewards"]
        src = {"obs": tr["observations"], "act": tr["actions"], "rew": critic_rew, "ctx_rew": tr["rewards"],
               "next_obs": tr["next_observations"], "term": tr["terminated"]}
        cols, slices, c = [], {}, 0
        for k in FIELDS:
            a = np.asarray(src[k][table], dtype=np.float32).reshape(len(ids) * m * h, -1)
            slices[k] = slice(c, c + a.shape[1])
            c += a.shape[1]
            cols.append(a)
        return cls(ids, counts, tr["lengths"][table].astype(np.int64), np.concatenate(cols, 1), slices, m, h)

    def split_trajectories(self, share: float, seed: int) -> tuple[TaskData, TaskData]:
        """The same tasks in two parts: ``(kept, held)``, ``held`` a random ``share`` of each task's trajectories
        (rounded, at least one, at least one kept; drawn from ``seed`` alone), ``kept`` the rest, each in data
        order. On the CPU (split before ``to``)."""
        if (self.counts < 2).any():
            raise ValueError(f"every task needs 2 trajectories to hold some out; task "
                             f"{int(self.task_ids[np.argmin(self.counts)])} has {int(self.counts.min())}")
        rng = np.random.default_rng([seed, 0x4E1D])
        n_held = np.clip(np.round(self.counts * share).astype(np.int64), 1, self.counts - 1)
        sides = ([], [])
        for c, h in zip(self.counts, n_held):
            perm = rng.permutation(c)
            sides[0].append(np.sort(perm[h:]))
            sides[1].append(np.sort(perm[:h]))
        per_traj = self.packed.reshape(self.n_tasks, self.max_traj, self.horizon, -1)
        parts = []
        for rows in sides:
            m = max(len(r) for r in rows)
            table = np.stack([np.resize(r, m) for r in rows])  # (a task with fewer repeats rows it never samples)
            k = np.arange(self.n_tasks)[:, None]
            parts.append(replace(self, counts=np.array([len(r) for r in rows]), lengths=self.lengths[k, table],
                                 packed=per_traj[k, table].reshape(self.n_tasks * m * self.horizon, -1),
                                 max_traj=m, device=torch.device("cpu"), _packed_dev=None))
        return parts[0], parts[1]

    def context_input_stats(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-feature mean and std of the context encoder's input (obs, act, ctx_rew, next_obs), over every valid
        step of every stored trajectory (a task's repeated rows counted once)."""
        steps = np.arange(self.horizon)[None, None, :] < self.lengths[:, :, None]
        steps &= (np.arange(self.max_traj)[None, :] < self.counts[:, None])[:, :, None]
        rows = self.packed[steps.reshape(-1)]
        x = np.concatenate([rows[:, self.slices[k]] for k in ENCODER_INPUTS], 1)
        x = x.astype(np.float64)
        return x.mean(0), x.std(0)

    @property
    def n_tasks(self) -> int:
        return len(self.task_ids)

    def field_dims(self) -> dict[str, int]:
        return {k: s.stop - s.start for k, s in self.slices.items()}

    def to(self, device) -> TaskData:
        """This data gathering on ``device`` (a copy of the packed table is kept there; self on the CPU)."""
        device = torch.device(device)
        if device.type == "cpu":
            return self
        return replace(self, device=device, _packed_dev=torch.from_numpy(self.packed).to(device))

    def _gather(self, flat_idx: np.ndarray) -> dict[str, torch.Tensor]:
        if self._packed_dev is None:
            batch = torch.from_numpy(np.take(self.packed, flat_idx, axis=0))  # take: ~3x faster than a[idx]
        else:
            idx = torch.from_numpy(flat_idx).to(self.device, non_blocking=True)
            batch = self._packed_dev[idx]
        return {k: batch[..., sl] for k, sl in self.slices.items()}

    def valid_indices(self) -> tuple[np.ndarray, np.ndarray]:
        """Every valid transition of every task as rows of ``packed``: (n_tasks, max_n) indices, each task's
        first ``counts[k]`` valid (in data order), the rest padding; and ``counts`` (n_tasks,)."""
        j, t = np.arange(self.max_traj), np.arange(self.horizon)
        valid = (j[None, :, None] < self.counts[:, None, None]) & (t[None, None, :] < self.lengths[:, :, None])
        flat = ((np.arange(self.n_tasks)[:, None, None] * self.max_traj + j[None, :, None]) * self.horizon
                + t[None, None, :]).reshape(self.n_tasks, -1)
        valid = valid.reshape(self.n_tasks, -1)
        order = np.argsort(~valid, axis=1, kind="stable")
        return np.take_along_axis(flat, order, 1), valid.sum(1)

    def gather(self, flat_idx: np.ndarray) -> dict[str, torch.Tensor]:
        """The transitions at rows ``flat_idx`` of ``packed`` (any shape), as tensors on the data's device."""
        return self._gather(np.asarray(flat_idx, dtype=np.int64))

    def sample_transitions(self, rows, n: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """``n`` random valid transitions of each task row: dict of (B, n, dim) tensors."""
        rows = np.asarray(rows)[:, None]
        u = rng.random((2, rows.shape[0], n), dtype=np.float32)
        traj = rows * self.max_traj + (u[0] * self.counts.take(rows)).astype(np.int64)
        t = (u[1] * self.lengths.take(traj)).astype(np.int64)
        return self._gather(traj * self.horizon + t)

    def sample_windows(self, rows, n_seq: int, length: int | None, rng: np.random.Generator):
        """``n_seq`` (sub)trajectories of ``length`` steps (default: whole, H) per task row.

        Returns dict of (B, n_seq, L, dim) tensors plus ``mask`` (B, n_seq, L): False past the end of a
        trajectory shorter than L (early termination). Windows start uniformly where they fit.
        """
        L = length or self.horizon
        rows = np.asarray(rows)[:, None]
        u = rng.random((2, rows.shape[0], n_seq), dtype=np.float32)
        traj = rows * self.max_traj + (u[0] * self.counts.take(rows)).astype(np.int64)
        tlen = self.lengths.take(traj)
        start = (u[1] * np.maximum(tlen - L + 1, 1)).astype(np.int64)
        t = start[..., None] + np.arange(L)
        mask = t < tlen[..., None]
        out = self._gather((traj * self.horizon)[..., None] + np.minimum(t, self.horizon - 1))
        out["mask"] = torch.from_numpy(mask).to(self.device)
        return out
