#!/usr/bin/env python3
"""Fingerprints of the numeric kernels a dataset collection and a training run go through, as JSON on stdout.

float32 results reproduce bit for bit only on the same kernels: the same CPU kind (torch's ATen dispatch, AVX2 or
AVX512), the same MKL code path (MKL picks its kernels by CPU vendor as well as by instruction set), the same NumPy
SIMD targets and the same library versions. A dataset remade on other kernels has other content, and a run kept
from another machine then refuses to resume (docs/data.md). This probe hashes small computations of each kind --
torch's random numbers, MKL matmuls, ATen's vectorised element-wise kernels and their backward, NumPy's float32
math and a few MuJoCo steps -- so that two machines, or one machine under ``scripts/as_kind.sh``, can be compared
in two seconds instead of a 30-minute dataset remake. ``tests/test_as_kind.py`` compares it with the fingerprints
recorded on the machines the datasets were made on.

Usage: python scripts/kernel_probe.py
"""

from __future__ import annotations

import hashlib
import json
import platform


def _h(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def probe() -> dict:
    import mujoco
    import numpy as np
    import torch

    from tcmrl.nets import bf16_matmul_supported
    from tcmrl.provenance import cpuinfo_field

    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    rand = [torch.randn(n, generator=g) for n in (7, 16, 4099)] + [torch.rand(4099, generator=g)]
    mats = []
    for m, k, n in ((4096, 300, 256), (256, 256, 256), (33, 17, 5), (4096, 64, 1)):
        a, b = torch.randn(m, k, generator=g), torch.randn(k, n, generator=g)
        mats.append(a @ b)
    x = torch.randn(4096, 64, generator=g)
    elem = [torch.tanh(x), torch.exp(x), torch.log(torch.nn.functional.softplus(x) + 1e-8), torch.sigmoid(x),
            x.sum(0), x.mean(1), torch.relu(x) ** 2]
    # log-softmax (TCMRL's L_Cycl, CORRO's InfoNCE): its AVX512 kernel rounds otherwise than its AVX2 one on a Zen 5,
    # whose every other hash here equals the AVX2 machines' (session 41: the quickstart's TCMRL differed from step 2)
    soft = [torch.log_softmax(x, 1), torch.log_softmax(x[:, :20], 1), torch.nn.functional.cross_entropy(x, x.argmax(1))]
    w = torch.randn(64, 32, generator=g, requires_grad=True)
    xg = x.clone().requires_grad_(True)
    torch.tanh(xg @ w).exp().mean().backward()
    r = np.random.default_rng(0).standard_normal(100_003).astype(np.float32)
    npy = [np.exp(r), np.log(np.abs(r) + 1e-3), np.tanh(r), np.float32(r.sum()), r.astype(np.float64).sum()]
    model = mujoco.MjModel.from_xml_string(_CHEETAH_LIKE)
    data = mujoco.MjData(model)
    acts = np.random.default_rng(1).uniform(-1, 1, (200, model.nu))
    states = []
    for u in acts:
        data.ctrl[:] = u
        mujoco.mj_step(model, data)
        states.append(data.qpos.copy())
    return {
        "kind": torch.backends.cpu.get_cpu_capability(),
        "vendor": cpuinfo_field("vendor_id", platform.processor() or "unknown"),
        "versions": {"torch": torch.__version__, "numpy": np.__version__, "mujoco": mujoco.__version__},
        "bf16_matmul": bf16_matmul_supported(),
        "hashes": {"torch_random": _h(*(t.numpy() for t in rand)), "matmul": _h(*(t.numpy() for t in mats)),
                   "elementwise": _h(*(t.numpy() for t in elem)),
                   "backward": _h(xg.grad.numpy(), w.grad.numpy()), "softmax": _h(*(t.numpy() for t in soft)),
                   "numpy": _h(*npy), "mujoco": _h(np.array(states))},
    }


# a planar two-link runner: contacts, joints and actuators as the MuJoCo families step them
_CHEETAH_LIKE = """
<mujoco><option timestep="0.01"/>
 <worldbody><geom type="plane" size="10 10 0.1"/>
  <body pos="0 0 0.7">
   <joint type="slide" axis="1 0 0"/><joint type="slide" axis="0 0 1"/><joint type="hinge" axis="0 1 0"/>
   <geom type="capsule" fromto="-0.5 0 0 0.5 0 0" size="0.05"/>
   <body pos="-0.5 0 0"><joint name="b" type="hinge" axis="0 1 0" range="-1 1"/>
    <geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.04"/></body>
   <body pos="0.5 0 0"><joint name="f" type="hinge" axis="0 1 0" range="-1 1"/>
    <geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.04"/></body>
  </body></worldbody>
 <actuator><motor joint="b" gear="60"/><motor joint="f" gear="60"/></actuator></mujoco>
"""

if __name__ == "__main__":
    print(json.dumps(probe(), indent=1, sort_keys=True))
