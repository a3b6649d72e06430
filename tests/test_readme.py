"""The README's evidence table says what the committed evidence says: each number is recomputed from the archived
run directories under ``evidence/v2`` (their ``eval/results.json`` and the data summary of ``run.json``) and from
the paper's tables in ``tcmrl.paper``, so an edit of the table or a rerun of a run that is not carried into the
other fails here."""

import os
import re

import numpy as np
import pytest

from tcmrl.analysis.report import _data_record, load_runs
from tcmrl.paper import table2_returns

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HEADING = "### Where the paper's comparison stands"


def readme_rows() -> list[list[str]]:
    text = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read()
    assert HEADING in text, f"README.md lost its section {HEADING!r}"
    table = text.split(HEADING, 1)[1].split("\n| family (report)", 1)[1].split("\n\n", 1)[0]
    rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in table.splitlines()[2:]]
    assert len(rows) >= 6, "README's evidence table lost rows"
    return rows


def number(cell: str) -> float:
    """The cell's first number; the README writes minus signs as U+2212."""
    m = re.search(r"[−-]?\d+(\.\d+)?", cell)
    assert m, f"no number in {cell!r}"
    return float(m.group(0).replace("−", "-"))


def seeds_of(cell: str) -> list[int]:
    """'3 × 10k' -> seeds 0-2; '2 × 10k (seeds 1-2)' -> 1, 2; '1 × 20k (seed 1)' -> 1."""
    n = int(cell.split("×")[0])
    m = re.search(r"\(seeds? (\d+)(?:-(\d+))?[,)]", cell)
    seeds = list(range(int(m.group(1)), int(m.group(2) or m.group(1)) + 1)) if m else list(range(n))
    assert len(seeds) == n, f"README row {cell!r}: {n} seeds named as {seeds}"
    return seeds


def family_of(cell: str) -> str:
    """'[Half-Cheetah-Vel](docs/report-cheetah-vel-v2-seeds/report.md)' -> 'cheetah-vel': the longest family name
    that the report's folder name is or begins with (any suffix: -v2, -ablation, -40k, ...)."""
    from tcmrl.envs import FAMILIES

    name = re.search(r"docs/report-([\w.-]+)/", cell).group(1)
    names = [f for f in FAMILIES if name == f or name.startswith(f + "-")]
    assert names, f"README row {cell!r}: its report names no family"
    return max(names, key=len)


def test_readme_evidence_table_is_the_archived_evidence():
    t2 = {(r["family"], r["method"], r["split"]): r["mean"] for r in table2_returns()}
    for family_cell, seeds_cell, tcmrl_cell, focal_cell, paper_cell, random_cell, data_cell in readme_rows():
        family = family_of(family_cell)
        seeds, steps = seeds_of(seeds_cell), int(seeds_cell.split("×")[1].split("k")[0]) * 1000
        root = re.search(r"evidence/([\w.-]+)", seeds_cell)  # a row may name its root: "(seed 2, evidence/v2-40k)"
        root = root.group(1) if root else "v2"
        records = []
        for method, variant, cell in (("tcmrl", "full", tcmrl_cell), ("focal", "full", focal_cell),
                                      ("tcmrl", "no-cycl", tcmrl_cell.split("no L_Cycl")[-1])):
            if variant == "no-cycl" and "no L_Cycl" not in tcmrl_cell:
                continue
            runs = load_runs([os.path.join(ROOT, "evidence", root, family, f"{method}-{variant}", f"seed{s}")
                              for s in seeds])
            assert {r["res"]["step"] for r in runs} == {steps}, f"{family} {method}-{variant}: not {steps} steps"
            mean = np.mean([r["res"]["ood"]["return"] for r in runs])
            assert number(cell) == pytest.approx(mean, abs=0.006), (family, method, variant, mean)
            records += runs
        rnd = {round(r["res"]["ood"]["random_policy_return"], 2) for r in records}
        assert rnd == {number(random_cell)}, (family, rnd)
        data = {round(_data_record(r)["avg"], 2) for r in records}
        assert data == {number(data_cell)}, (family, data)
        paper = [number(x) for x in paper_cell.split("/")]
        assert paper == [pytest.approx(t2[family, m, "ood"], abs=0.006) for m in ("TCMRL", "FOCAL")], family


def test_readme_table_reader_reads_what_it_should():
    """The parser above on a made-up row: without this a table it misread could pass vacuously."""
    assert number("−5.65 ± 0.41 (no L_Cycl −8.52 ± 1.93)") == -5.65
    assert number("264.49") == 264.49
    assert seeds_of("3 × 10k") == [0, 1, 2] and seeds_of("2 × 10k (seeds 1-2)") == [1, 2]
    assert seeds_of("1 × 20k (seed 1)") == [1] and seeds_of("1 × 40k (seed 2, evidence/v2-40k)") == [2]
    with pytest.raises(AssertionError):
        seeds_of("2 × 10k (seed 1)")
    assert family_of("[Half-Cheetah-Vel](docs/report-cheetah-vel-40k/report.md)") == "cheetah-vel"
    assert family_of("[Point-Robot](docs/report-point-robot-ablation/report.md)") == "point-robot"
    assert family_of("[S](docs/report-sparse-point-robot-pearl-v2/report.md)") == "sparse-point-robot-pearl"
    with pytest.raises(AssertionError):
        family_of("[X](docs/report-cheetah/report.md)")
    assert len(readme_rows()) == 7
