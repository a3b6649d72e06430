"""The paper's reported numbers (TCMRL, ICLR 2026 submission), as shipped CSV files.

These are the paper's facts, to print next to ours; nothing here is measured by tcmrl.
"""

from __future__ import annotations

import csv
import os

_DIR = os.path.dirname(__file__)


def _rows(name: str) -> list[dict]:
    with open(os.path.join(_DIR, name)) as fh:
        return list(csv.DictReader(line for line in fh if not line.startswith("#")))


def table9_dataset_returns() -> dict[str, float]:
    return {r["family"]: float(r["dataset_return"]) for r in _rows("table9-dataset-returns.csv")}


def table2_returns() -> list[dict]:
    """Rows: family, split (ood/id), method, mean, ci95."""
    return [{**r, "mean": float(r["mean"]), "ci95": float(r["ci95"])} for r in _rows("table2-returns.csv")]


def table6_simbelief() -> list[dict]:
    """SimBelief's rows (Table 6; an online method, reported here as the paper's numbers only): as Table 2's."""
    return [{**r, "mean": float(r["mean"]), "ci95": float(r["ci95"])} for r in _rows("table6-simbelief.csv")]


def _cells(name: str, column: str, cast=str) -> dict[tuple, tuple[float, float]]:
    """(family, split, cast(column)) -> (mean, ci95) from one of the per-variant tables."""
    return {(r["family"], r["split"], cast(r[column])): (float(r["mean"]), float(r["ci95"])) for r in _rows(name)}


def table3_ablations() -> dict[tuple[str, str, str], tuple[float, float]]:
    """(family, split, variant) -> (mean, ci95); variants named as TCMRL's (``tcmrl.methods.tcmrl.TCMRL.variants``)."""
    return _cells("table3-ablations.csv", "variant")


def table4_subtrajectory_length() -> dict[tuple[str, str, int], tuple[float, float]]:
    """(family, split, K) -> (mean, ci95)."""
    return _cells("table4-subtrajectory-length.csv", "K", int)


TABLE1_FAMILY = "cheetah-vel"  # the one family of Table 1 (Half-Cheetah-Vel)
TABLE1_KEYS = ("intra_cosine", "intra_euclidean", "intra_l1", "inter_cosine", "inter_euclidean", "inter_l1")
TABLE1_HIGHER_BETTER = {"intra_cosine": True, "intra_euclidean": False, "intra_l1": False, "inter_cosine": False,
                        "inter_euclidean": True, "inter_l1": True}  # the table's arrows


def table1_context_metrics() -> list[dict]:
    """Rows of Table 1 (Half-Cheetah-Vel): method (the paper's label) and the six metrics as floats."""
    return [{"method": r["method"], **{k: float(r[k]) for k in TABLE1_KEYS}}
            for r in _rows("table1-context-metrics.csv")]
