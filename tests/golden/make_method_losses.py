"""Write tests/golden/method_losses-<CPU>-<vendor>.json: the logs of three training steps of TCMRL and FOCAL (tiny
config, point-robot quick data), made with the code before the method-seam refactor (issue 11, commit eab5685) and
compared exactly by tests/test_methods.py::test_losses_bit_identical_to_before_the_seam.

<CPU> is ``torch.backends.cpu.get_cpu_capability()`` and <vendor> the CPU's vendor_id, as a label: float32
kernels round differently on AVX-512 and AVX2 (relative differences up to ~2e-3 after three steps) and MKL picks
its kernels by vendor too, but what decides is the kernels themselves (session 41's AMD Zen 5 runs AVX512 kernels
and reproduces the AMD AVX2 file bit for bit), so the test compares bits where the machine's fingerprints
(scripts/kernel_probe.py) are those recorded with the file ("golden" in tests/test_as_kind.py's RECORDED). A new
kind: check out eab5685, copy this file's writer into it if needed, run it there (``PYTHONPATH=src python
tests/golden/make_method_losses.py``), add the file it writes and the machine's fingerprints with "golden" naming
it. Rerun only on purpose. ``--compare`` writes nothing: it prints, per golden file, how many of today's code's
logged losses on this machine equal it bit for bit."""

import json
import os
import sys
import tempfile

import torch

from tcmrl.config import make_train_config
from tcmrl.data import collect
from tcmrl.train import Trainer

CASES = [("tcmrl", False), ("tcmrl", True), ("focal", False), ("focal", True)]


def golden_name() -> str:
    from tcmrl.provenance import cpuinfo_field

    return f"method_losses-{torch.backends.cpu.get_cpu_capability()}-{cpuinfo_field('vendor_id')}.json"


def logs_of(data: str, method: str, brac: bool, run_dir: str) -> list[dict]:
    cfg = make_train_config("point-robot", method, preset="tiny", data=data, steps=3, brac=brac)
    tr = Trainer(cfg, run_dir)
    return [tr.train_step() for _ in range(3)]


def compare(logs: dict, golden_dir: str) -> list[str]:
    """A line per golden file: how many logged losses of ``logs`` (today's code on this machine) equal it bit for
    bit, and the largest relative difference (the context-spread diagnostics left out, as the test does)."""
    lines = []
    for name in sorted(f for f in os.listdir(golden_dir) if f.startswith("method_losses-")):
        with open(os.path.join(golden_dir, name)) as fh:
            want = json.load(fh)
        pairs = [(float.fromhex(logs[case][step][k]), float.fromhex(v)) for case, steps in want.items()
                 for step, w in enumerate(steps) for k, v in w.items() if not k.startswith("ctx_dist_")]
        worst = max(abs(g - w) / max(abs(w), 1e-30) for g, w in pairs)
        lines.append(f"{name}: {sum(g == w for g, w in pairs)}/{len(pairs)} bit for bit, worst relative {worst:.1e}")
    return lines


if __name__ == "__main__":
    # --compare: today's code against every golden file (writes nothing); without it, write this machine's file
    if sys.argv[1:] not in ([], ["--compare"]):
        print(f"make_method_losses: unknown arguments {sys.argv[1:]} (only --compare)", file=sys.stderr)
        sys.exit(2)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        data = collect("point-robot", "quick", out_dir=tmp, progress=False)
        out = {f"{m}-brac{int(b)}": [{k: float(v).hex() for k, v in lg.items()}
                                     for lg in logs_of(data, m, b, os.path.join(tmp, f"{m}{b}"))]
               for m, b in CASES}
    here = os.path.dirname(os.path.abspath(__file__))
    if sys.argv[1:] == ["--compare"]:
        print("\n".join(compare(out, here)))
        sys.exit(0)
    path = os.path.join(here, golden_name())
    with open(path + ".tmp", "w") as fh:
        json.dump(out, fh, indent=1, sort_keys=True)
    os.replace(path + ".tmp", path)
    print(path, file=sys.stderr)
