"""The device path (issue 13 §7): device names, runs that never wait on the device inside a training step,
and (where a GPU exists) the whole run on CUDA with bit-identical resume."""

import json
import os

import pytest
import torch
from torch.overrides import TorchFunctionMode

from tcmrl.config import make_train_config
from tcmrl.data import collect
from tcmrl.device import resolve_device
from tcmrl.errors import ConfigError
from tcmrl.methods import METHODS
from tcmrl.train import Trainer

CUDA = torch.cuda.is_available()


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    return collect("point-robot", "quick", out_dir=str(tmp_path_factory.mktemp("d")), progress=False)


def _cfg(data, method="tcmrl", **kw):
    return make_train_config("point-robot", method, preset="tiny", data=data, **{"steps": 20, **kw})


def test_device_names():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if CUDA else "cpu")
    for bad in ("gpu", "cuda:", "CPU", "cuda:-1", ""):
        with pytest.raises(ConfigError, match="must be auto, cpu, cuda or cuda:N"):
            resolve_device(bad)
    if not CUDA:
        with pytest.raises(ConfigError, match="no CUDA device"):
            resolve_device("cuda")
    with pytest.raises(ConfigError, match="'device'"):
        make_train_config("point-robot", device="tpu")


# What makes a CUDA step wait for the device: reading a value back, or an op whose output size depends on
# the data (boolean-mask indexing, nonzero). Caught here on the CPU, where each is harmless but would be a sync.
_SYNCING = {"item", "tolist", "numpy", "cpu", "__bool__", "__float__", "__int__", "__index__", "nonzero",
            "masked_select", "unique", "argwhere", "cholesky", "linalg_cholesky"}


class _SyncRecorder(TorchFunctionMode):
    def __init__(self):
        super().__init__()
        self.calls = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        name = getattr(func, "__name__", str(func))
        if name in _SYNCING:
            self.calls.append(name)
        if name in ("__getitem__", "__setitem__") and len(args) > 1:
            idx = args[1] if isinstance(args[1], tuple) else (args[1],)
            if any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in idx):
                self.calls.append(f"{name}[bool mask]")
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("method,variant", [(m, "full") for m in sorted(METHODS)] + [("gentle", "faithful")])
def test_a_training_step_never_waits_for_the_device(method, variant, data_file, tmp_path):
    """Every registered method's step (both backbones: BRAC-SAC with BRAC on, and TD3+BC) reads nothing back to
    the host: its logs stay 0-dim tensors until ``fit`` logs them, once per ``log_every`` steps."""
    tr = Trainer(_cfg(data_file, method, brac=True, variant=variant), str(tmp_path / "r"))
    tr.train_step(sync=False)  # the first step builds the optimisers' states
    rec = _SyncRecorder()
    with rec:
        logs = tr.train_step(sync=False)
        logs.update(tr.train_step(sync=False))  # (TD3+BC: its actor steps every second step)
    tr.release()
    assert rec.calls == [], f"{method}: {sorted(set(rec.calls))} inside a training step"
    assert all(isinstance(v, (torch.Tensor, float, int)) for v in logs.values())
    assert all(v.device == tr.device for v in logs.values() if isinstance(v, torch.Tensor))


def test_logs_read_back_once_equal_the_values(data_file, tmp_path):
    from tcmrl.train import host_values, mean_values

    tr = Trainer(_cfg(data_file, "focal"), str(tmp_path / "r"))
    raw = [tr.train_step(sync=False) for _ in range(3)]
    tr.release()
    means = mean_values({k: [lg[k] for lg in raw] for k in raw[0]})
    for k in raw[0]:
        slow = sum(float(lg[k]) for lg in raw) / 3  # the obvious loop, one value at a time
        assert means[k] == pytest.approx(slow, rel=1e-12, abs=1e-12), k
    assert host_values(raw[0]) == {k: float(v) for k, v in raw[0].items()}


def test_resume_on_another_device_warns_and_continues(data_file, tmp_path):
    """A checkpoint whose generator state was made on another device kind continues from a reseeded
    generator, saying so (its generator state cannot be loaded)."""
    run = str(tmp_path / "r")
    Trainer(_cfg(data_file, steps=10, checkpoint_every=10, log_every=10), run).fit(progress=False)
    path = os.path.join(run, "checkpoint.pt")
    st = torch.load(path, weights_only=True)
    assert st["gen_device"] == "cpu"
    st["gen_device"] = "cuda"
    torch.save(st, path)
    with pytest.warns(UserWarning, match="not bit-identical"):
        tr = Trainer(_cfg(data_file, steps=20, checkpoint_every=10, log_every=10), run, resume=True)
    assert tr.fit(progress=False)["step"] == 20


def test_evaluate_and_load_on_a_chosen_device(data_file, tmp_path):
    from tcmrl.agent import Agent
    from tcmrl.evaluation import evaluate_run

    run = str(tmp_path / "r")
    Trainer(_cfg(data_file, steps=10, checkpoint_every=10, log_every=10), run).fit(progress=False)
    assert Agent.load(run, "cpu").device == torch.device("cpu")
    res = evaluate_run(run, splits=("test",), device="cpu")
    assert res["device"] == "cpu"
    with open(os.path.join(run, "train_summary.json")) as fh:
        assert json.load(fh)["device"] == str(resolve_device("auto"))


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
@pytest.mark.parametrize("method", sorted(METHODS))
def test_cuda_run_resumes_bit_identically_and_evaluates(method, data_file, tmp_path):
    from tcmrl.agent import Agent
    from tcmrl.evaluation import evaluate_run

    cfg = lambda steps: _cfg(data_file, method, steps=steps, checkpoint_every=10, brac=True, device="cuda")  # noqa: E731
    full = Trainer(cfg(20), str(tmp_path / "full"))
    full.fit(progress=False)
    Trainer(cfg(10), str(tmp_path / "part")).fit(progress=False)
    part = Trainer(cfg(20), str(tmp_path / "part"), resume=True)
    part.fit(progress=False)
    for k, v in full.agent.ac.state_dict().items():
        assert v.is_cuda and torch.equal(v, part.agent.ac.state_dict()[k]), k
    res = evaluate_run(str(tmp_path / "full"), splits=("test",))
    assert res["device"].startswith("cuda")
    assert Agent.load(str(tmp_path / "full"), "cpu").device.type == "cpu"  # a GPU run meta-tests on a CPU too
