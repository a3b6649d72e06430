#!/usr/bin/env bash
# Run a command on the numeric kernels of a smaller kind of CPU, so that a machine with AVX-512 remakes the datasets
# and resumes the runs of the AVX2 machines bit for bit (docs/data.md, "Reproducibility across machines"):
# torch's ATen dispatch (ATEN_CPU_CAPABILITY), oneDNN (ONEDNN_MAX_CPU_ISA; it also stops bf16 matmuls on AVX512-BF16
# units, so a bf16 run computes the exact float32 of an AVX2 machine, as its records then say), MKL
# (MKL_ENABLE_INSTRUCTIONS) and NumPy's SIMD targets (NPY_DISABLE_CPU_FEATURES) are capped at AVX2. On an AVX2 machine
# it changes nothing (scripts/kernel_probe.py gives the same fingerprints with and without it;
# tests/test_as_kind.py). Whether it reproduces an AVX2 machine's numbers on a given AVX-512 machine is checked, not
# assumed: `bash scripts/as_kind.sh AVX2 .venv/bin/python scripts/kernel_probe.py` against the fingerprints recorded
# in tests/test_as_kind.py, and every resume checks its dataset's fingerprint (a file with other content is refused).
# Sessions 21-22 (AMD Zen 4) remade both kinds' files this way; their script did not land and this one is rebuilt
# from their notes (the AVX512 recipe for a Zen 4, which MKL gives other kernels than a Xeon, was lost with it).
# Usage: bash scripts/as_kind.sh AVX2 CMD [ARG ...]
#        e.g. SNAPSHOT=1 setsid nohup bash scripts/as_kind.sh AVX2 bash scripts/run_evidence.sh queue logs/queue.txt &
# Every lane of a machine runs as the same kind: lanes of two kinds would remake the same datasets/ files apart.
set -euo pipefail
kind=${1:-}
[ $# -ge 1 ] && shift
case "$kind" in
  AVX2)
    export ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 DNNL_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2
    # NumPy 2 names its AVX-512 targets X86_V4, AVX512_ICL, AVX512_SPR; NumPy 1 AVX512F ... (unknown names are ignored)
    export NPY_DISABLE_CPU_FEATURES="X86_V4 AVX512_ICL AVX512_SPR AVX512F AVX512CD AVX512_KNL AVX512_KNM AVX512_SKX AVX512_CLX AVX512_CNL AVX512FP16" ;;
  *) echo "as_kind: KIND must be AVX2 (the only kind a larger CPU can be capped to here), got '$kind'" >&2; exit 2 ;;
esac
[ $# -ge 1 ] || { echo "as_kind: no command to run (usage: as_kind.sh $kind CMD [ARG ...])" >&2; exit 2; }
py="$(cd "$(dirname "$0")/.." && pwd)/.venv/bin/python"
[ -x "$py" ] || py=python3
got=$("$py" -c "import torch; print(torch.backends.cpu.get_cpu_capability())")
[ "$got" = "$kind" ] || { echo "as_kind: torch runs $got kernels here even capped at $kind (a CPU without $kind?)" >&2; exit 2; }
exec "$@"
