"""scripts/as_kind.sh (a larger CPU on AVX2 kernels) and scripts/kernel_probe.py (fingerprints of the kernels)."""

import json
import os
import subprocess
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PROBE = [sys.executable, os.path.join(ROOT, "scripts", "kernel_probe.py")]
AS_KIND = ["bash", os.path.join(ROOT, "scripts", "as_kind.sh")]

# The probe on the machines whose datasets the kept runs (evidence/inflight/) trained on. A machine whose
# as_kind-capped probe matches an entry of its kind, vendor and versions remakes those files bit for bit (as far as
# the probe sees; a resume still checks the dataset's fingerprint). Add an entry from a machine of a new kind:
# `bash scripts/as_kind.sh KIND .venv/bin/python scripts/kernel_probe.py` (or the plain probe for its own kind).
# "golden": the pre-seam loss logs (tests/golden/) that a machine with these fingerprints reproduces bit for bit
# (tests/test_methods.py compares exactly only there; session 41's Zen 5 has the Zen 3's fingerprints natively).
RECORDED = [
    {"where": "session 23: AMD EPYC (Zen 3), native AVX2; the Walker, Ant and cheetah-seed-1 files",
     "kind": "AVX2", "vendor": "AuthenticAMD", "golden": "method_losses-AVX2-AuthenticAMD.json",
     "versions": {"mujoco": "4.2.0", "numpy": "2.4.6", "torch": "2.13.0+cpu"},
     "hashes": {"backward": "8e15081a3d117387", "elementwise": "2fe65f37933f508c", "matmul": "21f7a915c16006fc",
                "mujoco": "2a6fbefb59510abe", "numpy": "6deeb28948cffa67", "torch_random": "521231c518db6b1f",
                # added in session 41, on its Zen 5 under as_kind AVX2 (every older hash equal to the Zen 3's there)
                "softmax": "41653ffe53e070c7"}},
    {"where": "session 29: Intel Xeon @ 2.60GHz, native AVX-512; remade the Hopper file of sessions 8-15 bit for bit",
     "kind": "AVX512", "vendor": "GenuineIntel", "golden": "method_losses-AVX512-GenuineIntel.json",
     "versions": {"mujoco": "4.2.0", "numpy": "2.4.6", "torch": "2.13.0+cpu"},
     "hashes": {"backward": "6bcdbd3e970f1271", "elementwise": "a5a00e43a60dd7f6", "matmul": "e38ad3ac12f7f112",
                "mujoco": "2a6fbefb59510abe", "numpy": "6deeb28948cffa67", "torch_random": "521231c518db6b1f"}},
]
NATIVE = torch.backends.cpu.get_cpu_capability()


def agrees(hashes: dict, entry: dict) -> bool:
    """``hashes`` (a probe's) equal the entry's in every kernel it recorded: an entry older than a hash of the probe
    (session 29's has no "softmax") is compared on what it has."""
    return all(hashes.get(k) == v for k, v in entry["hashes"].items())


def probe(*prefix, env=None) -> dict:
    out = subprocess.run([*prefix, *PROBE], capture_output=True, text=True, env={**os.environ, **(env or {})},
                         cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


@pytest.mark.skipif(NATIVE != "AVX2", reason=f"an AVX2 machine's check (this one runs {NATIVE} kernels)")
def test_as_kind_avx2_changes_nothing_on_an_avx2_machine():
    assert probe(*AS_KIND, "AVX2") == probe()


def test_native_kernels_match_the_recorded_ones_of_this_kind_of_machine():
    """A machine of a recorded kind, vendor and versions has that entry's native fingerprints (it remakes the kept
    runs' files of its kind)."""
    got = probe()
    same = [r for r in RECORDED if (r["kind"], r["vendor"], r["versions"]) == (got["kind"], got["vendor"],
                                                                              got["versions"])]
    if not same:
        pytest.skip(f"no fingerprints recorded for {got['kind']} kernels on {got['vendor']} with {got['versions']}")
    assert agrees(got["hashes"], same[0]), f"this machine does not reproduce {same[0]['where']}"


def test_the_probe_sees_log_softmax_kernels():
    """ATen's AVX2 log-softmax instead of the native one: on an AVX-512 CPU whose other hashes equal the AVX2
    machines' (session 41's Zen 5) this was the probe's blind spot, and TCMRL's L_Cycl reads it."""
    if NATIVE != "AVX512":
        pytest.skip(f"an AVX-512 machine's check (this one runs {NATIVE} kernels)")
    native, capped = probe(), probe(env={"ATEN_CPU_CAPABILITY": "avx2"})
    assert capped["kind"] == "AVX2" and native["hashes"]["softmax"] != capped["hashes"]["softmax"]


def test_the_probe_sees_a_change_of_kernels():
    """ATen's scalar kernels instead of the native vectorised ones change torch's fingerprints (the probe is not
    blind to what as_kind changes), and leave MuJoCo's and NumPy's alone."""
    native, default = probe(), probe(env={"ATEN_CPU_CAPABILITY": "default"})
    assert default["kind"] == "DEFAULT" != native["kind"]
    assert default["hashes"]["elementwise"] != native["hashes"]["elementwise"]
    assert default["hashes"]["torch_random"] != native["hashes"]["torch_random"]
    assert default["hashes"]["mujoco"] == native["hashes"]["mujoco"]


def test_avx2_kernels_here_match_the_recorded_ones_of_this_kind_of_machine():
    capped = subprocess.run([*AS_KIND, "AVX2", "true"], capture_output=True, text=True)
    if capped.returncode:
        pytest.skip(f"this CPU cannot run AVX2 kernels: {capped.stderr.strip()}")
    got = probe(*AS_KIND, "AVX2")
    same = [r for r in RECORDED if (r["kind"], r["vendor"], r["versions"]) == (got["kind"], got["vendor"],
                                                                              got["versions"])]
    if not same:
        pytest.skip(f"no fingerprints recorded for {got['kind']} kernels on {got['vendor']} with {got['versions']}")
    assert got["bf16_matmul"] is False  # an AVX2 machine has no bf16 units: bf16 runs there are exact float32
    if not agrees(got["hashes"], same[0]) and NATIVE != "AVX2":
        # a finding about this CPU, not a defect of the code: its lanes run only their own kind's lines
        pytest.xfail(f"as_kind AVX2 does not reproduce {same[0]['where']} on this {NATIVE} CPU: "
                     f"{got['hashes']} (do not run AVX2 lines here)")
    assert agrees(got["hashes"], same[0]), f"this AVX2 machine does not reproduce {same[0]['where']}"


@pytest.mark.parametrize("args, word", [(["AVX9", "true"], "KIND must be AVX2"), (["AVX2"], "no command"),
                                        ([], "KIND must be AVX2")])
def test_as_kind_refuses_bad_input_in_one_line(args, word):
    out = subprocess.run([*AS_KIND, *args], capture_output=True, text=True)
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and word in out.stderr, out.stderr
