"""The offline dataset file: one self-describing HDF5 file per (family, profile). Nothing is pickled.

Layout (schema version 1)::

    /                       attrs: format, schema_version, family, profile, package_version, created,
                                   obs_dim, act_dim, horizon, n_tasks, config (JSON), split (JSON),
                                   seeds (JSON), has_dense_rewards
    /tasks/params/<name>    (n_tasks, *shape) float64   task parameters of every task
    /tasks/is_test          (n_tasks,) bool             train/test membership
    /trajectories/<field>   one row per trajectory, padded to the horizon H:
        observations (N, H, obs) f32, actions (N, H, act) f32, rewards (N, H) f32,
        dense_rewards (N, H) f32 [sparse family], next_observations (N, H, obs) f32,
        terminated (N, H) bool, truncated (N, H) bool, lengths (N,) i64,
        task_id (N,) i64, checkpoint_id (N,) i64 (behaviour-policy env step of the checkpoint)
    every dataset has attrs["sha256"] of its bytes, checked on load.

Steps at t >= lengths[n] are zero padding.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field, replace

import h5py
import numpy as np

from tcmrl.errors import ConfigError, DataError
from tcmrl.files import atomic_path

FORMAT = "tcmrl-offline-meta-rl"
SCHEMA_VERSION = 1
TRAJ_FIELDS = {  # name -> (dtype, trailing shape given obs/act dims)
    "observations": (np.float32, "obs"), "actions": (np.float32, "act"), "rewards": (np.float32, ""),
    "next_observations": (np.float32, "obs"), "terminated": (np.bool_, ""), "truncated": (np.bool_, ""),
}
OPTIONAL_TRAJ_FIELDS = {"dense_rewards": (np.float32, "")}
INDEX_FIELDS = {"lengths": np.int64, "task_id": np.int64, "checkpoint_id": np.int64}


def sha256(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


@dataclass
class Dataset:
    """An offline dataset in memory (numpy). ``trajectories[field]`` rows are trajectories."""

    family: str
    profile: str
    obs_dim: int
    act_dim: int
    horizon: int
    task_params: dict[str, np.ndarray]
    is_test: np.ndarray
    trajectories: dict[str, np.ndarray]
    config: dict = field(default_factory=dict)
    split: dict = field(default_factory=dict)
    seeds: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)  # package_version, created, ...
    path: str | None = None

    @property
    def n_tasks(self) -> int:
        return int(self.is_test.shape[0])

    @property
    def n_trajectories(self) -> int:
        return int(self.trajectories["lengths"].shape[0])

    @property
    def has_dense_rewards(self) -> bool:
        return "dense_rewards" in self.trajectories

    def returns(self) -> np.ndarray:
        """Undiscounted return of every trajectory (the reported reward: sparse for the sparse family)."""
        return self.trajectories["rewards"].sum(1)

    def task_ids(self, split: str) -> np.ndarray:
        sel = {"train": ~self.is_test, "test": self.is_test, "all": np.ones_like(self.is_test)}[split]
        return np.flatnonzero(sel)

    def with_checkpoints(self, first: int = 0, last: int = 0, per_checkpoint: int = 0) -> Dataset:
        """This dataset with only the trajectories of behaviour checkpoints ``first <= checkpoint_id <= last``
        (0: no bound), and of those only the first ``per_checkpoint`` (in file order) of each task and
        checkpoint (0: all); all three 0: self. Every task must keep some (a ConfigError naming the config
        fields)."""
        if not first and not last and not per_checkpoint:
            return self
        ck = self.trajectories["checkpoint_id"]
        keep = (ck >= first) & ((ck <= last) if last else True)
        if per_checkpoint:  # rank of each trajectory within its (task, checkpoint) group, in file order
            group = self.trajectories["task_id"].astype(np.int64) * (int(ck.max()) + 1) + ck
            order = np.argsort(group, kind="stable")
            rank = np.empty(len(group), np.int64)
            rank[order] = np.arange(len(group)) - np.searchsorted(group[order], group[order])
            keep &= rank < per_checkpoint
        kept = np.unique(self.trajectories["task_id"][keep])
        if len(kept) < self.n_tasks:
            have = ", ".join(str(int(c)) for c in np.unique(ck))
            raise ConfigError(f"{self.path or 'dataset'}: config fields 'data_first_checkpoint' = {first}, "
                              f"'data_last_checkpoint' = {last} leave {self.n_tasks - len(kept)} of "
                              f"{self.n_tasks} tasks without trajectories (its checkpoints: {have})")
        return replace(self, trajectories={k: v[keep] for k, v in self.trajectories.items()})


def _write_header(f: h5py.File, ds: Dataset) -> None:
    """Root attributes, task parameters and the split: everything but the trajectories."""
    from tcmrl import __version__

    f.attrs.update({
        "format": FORMAT, "schema_version": SCHEMA_VERSION, "family": ds.family,
        "profile": ds.profile, "package_version": ds.meta.get("package_version", __version__),
        "created": ds.meta.get("created", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())),
        "obs_dim": ds.obs_dim, "act_dim": ds.act_dim, "horizon": ds.horizon, "n_tasks": ds.n_tasks,
        "config": json.dumps(ds.config, sort_keys=True), "split": json.dumps(ds.split),
        "seeds": json.dumps(ds.seeds), "has_dense_rewards": ds.has_dense_rewards,
        "meta": json.dumps({k: v for k, v in ds.meta.items() if k not in ("created", "package_version")},
                           sort_keys=True),
    })
    for gname, arrays in {"tasks/params": ds.task_params, "tasks": {"is_test": ds.is_test}}.items():
        g = f.require_group(gname)
        for name, arr in arrays.items():
            _create(g, name, arr.shape, arr.dtype)[()] = arr
            g[name].attrs["sha256"] = sha256(arr)


def _create(g: h5py.Group, name: str, shape: tuple, dtype) -> h5py.Dataset:
    size = int(np.prod(shape))
    return g.create_dataset(name, shape=shape, dtype=dtype, compression="lzf" if size > 4096 else None)


def _atomic_h5(path: str, write) -> None:
    """Run ``write(h5py.File)`` on a temp file, fsync it and rename it to ``path``."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w", libver="latest") as f:  # the newest format checksums its metadata
            write(f)
            f.flush()
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())


def save(ds: Dataset, path: str) -> None:
    """Write ``ds`` to ``path`` atomically (temp file, fsync, rename): a kill never leaves half a file."""
    validate(ds, path)

    def write(f):
        _write_header(f, ds)
        g = f.require_group("trajectories")
        for name, arr in ds.trajectories.items():
            _create(g, name, arr.shape, arr.dtype)[()] = arr
            g[name].attrs["sha256"] = sha256(arr)

    _atomic_h5(path, write)


def save_streamed(header: Dataset, part_paths: list[str], path: str) -> None:
    """Write a dataset whose trajectories lie in ``part_paths`` (HDF5 files of trajectory fields, in
    order), one part and one field at a time: memory stays at one part's field, however large the
    dataset. Checksums are computed incrementally over the same bytes as ``save`` (row order), so
    the result equals ``save`` of the concatenation. ``header.trajectories`` names the fields
    (arrays of any length, e.g. empty)."""
    fields = list(header.trajectories)
    where = path
    rows, seen = [], np.zeros(header.n_tasks, bool)
    for p in part_paths:  # validate every part (shapes, values, ranges) before anything is written
        with h5py.File(p, "r") as f:
            block = {k: f[k][()] for k in fields}
        _check_trajectories(block, header, f"{where} (part {os.path.basename(p)})")
        seen[np.unique(block["task_id"])] = True
        rows.append(int(block["lengths"].shape[0]))
    _check_coverage(seen, header, where)
    _check_tasks(header, where)

    def write(f):
        _write_header(f, header)
        g = f.require_group("trajectories")
        n = sum(rows)
        for k in fields:
            h, d, r0 = hashlib.sha256(), None, 0
            for p, nr in zip(part_paths, rows):
                with h5py.File(p, "r") as pf:
                    arr = np.ascontiguousarray(pf[k][()])
                if d is None:
                    d = _create(g, k, (n, *arr.shape[1:]), arr.dtype)
                d[r0:r0 + nr] = arr
                h.update(arr.tobytes())
                r0 += nr
            d.attrs["sha256"] = h.hexdigest()

    _atomic_h5(path, write)


def _read(f: h5py.File, key: str, path: str, verify: bool) -> np.ndarray:
    if key not in f:
        raise DataError(f"{path}: missing field '{key}'")
    try:
        arr = f[key][()]
    except Exception as e:  # h5py raises OSError/KeyError on damaged chunks
        raise DataError(f"{path}: field '{key}' cannot be read ({type(e).__name__}: {e})") from None
    if verify and f[key].attrs.get("sha256") != sha256(arr):
        raise DataError(f"{path}: field '{key}' fails its checksum (file corrupt or modified)")
    return arr


# Root attributes that say how and when a file was made, not what it holds. Until session 12 ``meta`` (torch
# version, collection wall time) was fingerprinted too, so a dataset remade bit for bit got another fingerprint.
_PROVENANCE_ATTRS = ("created", "package_version", "meta")


def fingerprint(path: str, legacy: bool = False) -> str:
    """sha256 over the file's per-array checksums and its root attributes but the provenance ones: identifies a
    dataset's content in milliseconds, without reading its arrays (the arrays' own checksums are checked when
    they are loaded). ``legacy``: the fingerprint as recorded before session 12 (``meta`` included)."""
    skip = _PROVENANCE_ATTRS[:2] if legacy else _PROVENANCE_ATTRS
    h = hashlib.sha256()
    try:
        with h5py.File(path, "r") as f:
            for k in sorted(f.attrs):
                if k not in skip:
                    h.update(f"{k}={f.attrs[k]}".encode())

            def visit(name, obj):
                if isinstance(obj, h5py.Dataset):
                    h.update(f"{name}:{obj.attrs.get('sha256', '')}".encode())
            f.visititems(visit)
    except (OSError, ValueError, TypeError) as e:
        raise DataError(f"{path}: cannot read the dataset ({type(e).__name__}: {e})") from None
    return h.hexdigest()


def has_fingerprint(path: str, want: str) -> bool:
    """Whether the dataset at ``path`` is the one recorded as ``want`` (today's fingerprint or a legacy one)."""
    return fingerprint(path) == want or fingerprint(path, legacy=True) == want  # the legacy one only if needed


def read_meta(path: str) -> dict:
    """A dataset file's provenance record (its ``meta`` attribute: torch version, collection wall time, the
    collecting CPU), without reading any array; {} where the file or the record cannot be read."""
    try:
        with h5py.File(path, "r") as f:
            meta = json.loads(f.attrs.get("meta", "{}"))
    except (OSError, ValueError, TypeError):
        return {}
    return meta if isinstance(meta, dict) else {}


def read_split(path: str) -> dict:
    """The task split recorded in a dataset file (its ``split`` attribute), without reading any array."""
    try:
        with h5py.File(path, "r") as f:
            return json.loads(f.attrs["split"])
    except (OSError, KeyError, ValueError, TypeError) as e:
        raise DataError(f"{path}: cannot read the dataset's task split ({type(e).__name__}: {e})") from None


def load(path: str, family: str | None = None, verify: bool = True) -> Dataset:
    try:
        return _load(path, family, verify)
    except (KeyError, RuntimeError, OSError) as e:  # h5py's words for damaged metadata (files of this version
        # carry metadata checksums: a flipped bit is refused here instead of being read or spinning)
        raise DataError(f"{path}: corrupt HDF5 file ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})"
                        ) from None


def _load(path: str, family: str | None, verify: bool) -> Dataset:
    """Read and validate a dataset file; every problem is a ``DataError`` naming the file and field."""
    if not os.path.isfile(path):
        raise DataError(f"{path}: no such dataset file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DataError(f"{path}: not a readable HDF5 file (truncated or corrupt?): {e}") from None
    with f:
        attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in f.attrs.items()}
        if attrs.get("format") != FORMAT:
            raise DataError(f"{path}: attribute 'format' is {attrs.get('format')!r}, expected {FORMAT!r}")
        if attrs.get("schema_version") != SCHEMA_VERSION:
            raise DataError(f"{path}: attribute 'schema_version' is {attrs.get('schema_version')!r}, "
                            f"this tcmrl reads version {SCHEMA_VERSION}")
        for key in ("family", "profile", "obs_dim", "act_dim", "horizon", "n_tasks", "config", "split"):
            if key not in attrs:
                raise DataError(f"{path}: missing attribute '{key}'")
        if family is not None and attrs["family"] != family:
            raise DataError(f"{path}: attribute 'family' is '{attrs['family']}', expected '{family}'")
        if "tasks/params" not in f:
            raise DataError(f"{path}: missing group 'tasks/params'")
        params = {k: _read(f, f"tasks/params/{k}", path, verify) for k in f["tasks/params"]}
        is_test = _read(f, "tasks/is_test", path, verify)
        traj = {k: _read(f, f"trajectories/{k}", path, verify) for k in TRAJ_FIELDS}
        traj.update({k: _read(f, f"trajectories/{k}", path, verify) for k in INDEX_FIELDS})
        for k in OPTIONAL_TRAJ_FIELDS:
            if f"trajectories/{k}" in f:
                traj[k] = _read(f, f"trajectories/{k}", path, verify)
        try:
            meta = json.loads(attrs.get("meta", "{}"))
            ds = Dataset(family=str(attrs["family"]), profile=str(attrs["profile"]),
                         obs_dim=int(attrs["obs_dim"]), act_dim=int(attrs["act_dim"]),
                         horizon=int(attrs["horizon"]), task_params=params, is_test=is_test.astype(bool),
                         trajectories=traj, config=json.loads(attrs["config"]),
                         split=json.loads(attrs["split"]), seeds=json.loads(attrs.get("seeds", "{}")),
                         meta={**meta, "created": str(attrs.get("created", "")),
                               "package_version": str(attrs.get("package_version", ""))}, path=path)
        except (ValueError, TypeError) as e:
            raise DataError(f"{path}: malformed attributes ({e})") from None
        if int(attrs["n_tasks"]) != ds.n_tasks:
            raise DataError(f"{path}: attribute 'n_tasks' = {attrs['n_tasks']} but 'tasks/is_test' has "
                            f"{ds.n_tasks} entries")
    validate(ds, path)
    return ds


def validate(ds: Dataset, path: str | None = None) -> None:
    """Shapes, dtypes, value ranges and task coverage; raise ``DataError`` naming the field."""
    where = path or ds.path or f"dataset[{ds.family}]"
    _check_family(ds, where)
    _check_trajectories(ds.trajectories, ds, where)
    seen = np.zeros(ds.n_tasks, bool)
    seen[np.unique(ds.trajectories["task_id"])] = True
    _check_coverage(seen, ds, where)
    _check_tasks(ds, where)


def _check_family(ds: Dataset, where: str) -> None:
    """The arrays fit the family the file names (a relabelled file is refused, not trained on)."""
    from tcmrl.envs import FAMILIES

    spec = FAMILIES.get(ds.family)
    if spec is None:
        raise DataError(f"{where}: attribute 'family' = {ds.family!r} is not a family ({', '.join(FAMILIES)})")
    for name, want in (("obs_dim", spec.obs_dim), ("act_dim", spec.act_dim), ("horizon", spec.horizon),
                       ("n_tasks", spec.n_tasks)):
        got = ds.n_tasks if name == "n_tasks" else getattr(ds, name)
        if got != want:
            raise DataError(f"{where}: attribute '{name}' = {got} does not fit family '{ds.family}' ({want})")


def _check_trajectories(tr: dict, ds: Dataset, where: str) -> None:
    """Shapes, NaN/inf, lengths and task-id ranges of a block of trajectories (the whole set or a part)."""
    for k in list(TRAJ_FIELDS) + list(INDEX_FIELDS):
        if k not in tr:
            raise DataError(f"{where}: missing field 'trajectories/{k}'")
    n, h = tr["lengths"].shape[0], ds.horizon
    dims = {"obs": (ds.obs_dim,), "act": (ds.act_dim,), "": ()}
    for k, (_, kind) in {**TRAJ_FIELDS, **{d: v for d, v in OPTIONAL_TRAJ_FIELDS.items() if d in tr}}.items():
        want = (n, h, *dims[kind])
        if tr[k].shape != want:
            raise DataError(f"{where}: field 'trajectories/{k}' has shape {tr[k].shape}, expected {want}")
        if tr[k].dtype != np.bool_ and not np.all(np.isfinite(tr[k])):
            raise DataError(f"{where}: field 'trajectories/{k}' contains NaN or inf")
    for k in INDEX_FIELDS:
        if tr[k].shape != (n,):
            raise DataError(f"{where}: field 'trajectories/{k}' has shape {tr[k].shape}, expected ({n},)")
    if n == 0:
        raise DataError(f"{where}: field 'trajectories/lengths' is empty (no trajectories)")
    if tr["lengths"].min() < 1 or tr["lengths"].max() > h:
        raise DataError(f"{where}: field 'trajectories/lengths' outside [1, {h}]")
    tid = tr["task_id"]
    if tid.min() < 0 or tid.max() >= ds.n_tasks:
        raise DataError(f"{where}: field 'trajectories/task_id' outside [0, {ds.n_tasks})")


def _check_coverage(seen: np.ndarray, ds: Dataset, where: str) -> None:
    missing = np.flatnonzero(~seen)
    if missing.size:
        raise DataError(f"{where}: field 'trajectories/task_id' has no trajectories for tasks "
                        f"{missing[:10].tolist()}{'...' if missing.size > 10 else ''}")


def _check_tasks(ds: Dataset, where: str) -> None:
    for k, v in ds.task_params.items():
        if v.shape[0] != ds.n_tasks:
            raise DataError(f"{where}: field 'tasks/params/{k}' has {v.shape[0]} rows, expected {ds.n_tasks}")
        if not np.all(np.isfinite(v)):
            raise DataError(f"{where}: field 'tasks/params/{k}' contains NaN or inf")
    if ds.is_test.shape != (ds.n_tasks,):
        raise DataError(f"{where}: field 'tasks/is_test' has shape {ds.is_test.shape}")
