"""The typed override parser: ``--set``, grid overrides and saved configs go through one coercion."""

import json
import pathlib
import subprocess
import sys

import pytest

from tcmrl.config import FAMILY_DEFAULTS, coerce, load_config, make_train_config
from tcmrl.data import make_config
from tcmrl.errors import ConfigError


@pytest.mark.parametrize("kind,value,want", [
    (bool, "true", True), (bool, "False", False), (bool, "1", True), (bool, "0", False), (bool, True, True),
    (bool, 0, False), (int, "32", 32), (int, "-3", -3), (int, 7, 7), (float, "1e-3", 1e-3), (float, 2, 2.0),
    (float, "0.5", 0.5), (str, "bf16", "bf16"),
])
def test_coerce_accepts(kind, value, want):
    got = coerce(kind, value, "f", text=isinstance(value, str))  # strings only as --set text
    assert got == want and type(got) is kind
    if isinstance(value, str) and kind is not str:  # from JSON or Python a string is not a number
        with pytest.raises(ConfigError, match="got the string"):
            coerce(kind, value, "f")


@pytest.mark.parametrize("kind,value", [
    (bool, "maybe"), (bool, 2), (bool, "yes"), (int, "1e4"), (int, "32.5"), (int, 32.5), (int, 1e4), (int, True),
    (int, "abc"), (int, None), (float, "abc"), (float, "nan"), (float, True), (float, None), (float, [1]),
    (str, 3), (str, None),
])
def test_coerce_refuses(kind, value):
    with pytest.raises(ConfigError, match="field 'x' must be"):
        coerce(kind, value, "config field 'x'", text=True)


def test_overrides_are_typed_everywhere(tmp_path):
    from tcmrl.config import split_fields
    from tcmrl.methods import get_method

    train, meth = split_fields(get_method("tcmrl"), {"use_for": "False", "K": "8", "lr": "1e-3"}, "--set", text=True)
    assert train == {"lr": 1e-3} and meth == {"use_for": False, "K": 8}  # one namespace, split by owner
    cfg = make_train_config("point-robot", "tcmrl", **train, **meth)
    assert cfg.m.use_for is False and cfg.m.K == 8 and cfg.lr == 1e-3  # --set use_for=False turns the term off
    for bad in ({"K": "8"}, {"hidden": 1.5}, {"gamma": [1]}, {"meta_batch": None}, {"use_inv": "maybe"}):
        with pytest.raises(ConfigError, match=f"train config field '{next(iter(bad))}' must be"):
            make_train_config("point-robot", "tcmrl", **bad)
    with pytest.raises(ConfigError, match="unknown field 'nope'"):
        make_train_config("point-robot", "tcmrl", nope=1)
    with pytest.raises(ConfigError, match="collect config field 'n_traj' must be int"):
        make_config("point-robot", "quick", n_traj=2.5)
    # a saved config.json with a wrong-typed field is refused, naming the file and the field
    raw = json.loads(make_train_config("point-robot").to_json())
    raw["hidden"] = "256"
    path = tmp_path / "config.json"
    path.write_text(json.dumps(raw))
    with pytest.raises(ConfigError, match=r"config.json field 'hidden' must be int"):
        load_config(str(path))


@pytest.mark.parametrize("cmd,setting,message", [
    ("train", "K=abc", "field 'K' must be int"), ("train", "use_for=maybe", "field 'use_for' must be true/false"),
    ("train", "family=ant-goal", "'family' is not an override"), ("train", "data=y.h5", "'data' is not an override"),
    ("collect", "profile=paper", "'profile' is not an override"), ("collect", "n_traj=1e4", "'n_traj' must be int"),
])
def test_cli_bad_set_is_one_line_exit_2(tmp_path, cmd, setting, message):
    extra = ["--data", "x.h5"] if cmd == "train" else []
    r = subprocess.run([sys.executable, "-m", "tcmrl.cli", cmd, "--family", "point-robot", *extra,
                        "--out", str(tmp_path / "r"), "--set", setting], capture_output=True, text=True)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().count("\n") == 0 and message in r.stderr, r.stderr
    assert not (tmp_path / "r").exists()


def test_grid_overrides_are_checked(tmp_path):
    from tcmrl.sweep import load_grid

    for over, message in (({"data": "x.h5"}, "'data' is not an override"), ([1], "must be an object")):
        path = tmp_path / "g.json"
        path.write_text(json.dumps({"out": "o", "families": ["point-robot"], "methods": ["tcmrl"], "seeds": [0],
                                    "overrides": over}))
        with pytest.raises(ConfigError, match=message):
            load_grid(str(path))


REPO = pathlib.Path(__file__).resolve().parents[1]
GRIDS = sorted((REPO / "grids").glob("*.json"))


@pytest.mark.parametrize("grid", GRIDS, ids=[g.stem for g in GRIDS])
def test_every_committed_grid_builds_its_trials_configs(grid):
    """A typo in a committed grid would otherwise surface hours later, in a lane."""
    from tcmrl.sweep import load_grid, trials

    g = load_grid(str(grid))
    ts = trials(g)
    assert len(ts) >= len(g["seeds"]) * len(g["families"])
    for t in ts:
        over = {**t["overrides"], **({"steps": t["steps"]} if t["steps"] else {})}
        cfg = make_train_config(t["family"], t["method"], variant=t["variant"], data=t["data"] or "", seed=t["seed"],
                                **over)
        assert (cfg.family, cfg.method, cfg.seed) == (t["family"], t["method"], t["seed"])
        assert all(getattr(cfg, k, getattr(cfg.method_config, k, None)) == v for k, v in over.items())


def test_the_queue_names_committed_grids_and_dataset_entries():
    """Every job of grids/queue-next.txt is a grid file or a scripts/make_datasets.sh entry."""
    script = (REPO / "scripts" / "make_datasets.sh").read_text()
    jobs = [w for line in (REPO / "grids" / "queue-next.txt").read_text().splitlines()
            if line.strip() and not line.lstrip().startswith("#") for w in line.split()]
    assert jobs
    for w in jobs:
        if w.startswith("cpu:"):
            assert w[4:] in ("AVX2", "AVX512"), w
        elif w.startswith("data:"):
            assert w[5:] in FAMILY_DEFAULTS or f"{w[5:]})" in script, w  # a family, or an entry of its own
        else:
            assert (REPO / "grids" / f"{w}.json").is_file(), w


@pytest.mark.parametrize("out,message", [("/proc/nope", "No such file"), ("/etc/hostname", "not a directory")])
def test_unusable_out_is_one_line_exit_2(out, message):
    r = subprocess.run([sys.executable, "-m", "tcmrl.cli", "collect", "--family", "point-robot", "--profile", "quick",
                        "--quiet", "--out", out], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0, r.stderr
    assert f"{out}: cannot use as output directory" in r.stderr and message in r.stderr


def test_a_saved_config_names_a_known_family(tmp_path):
    raw = json.loads(make_train_config("point-robot").to_json())
    raw["family"] = "../../etc"
    path = tmp_path / "config.json"
    path.write_text(json.dumps(raw))
    with pytest.raises(ConfigError, match="config field 'family' = '../../etc' is not a family"):
        load_config(str(path))


def test_a_reward_variant_trains_with_its_base_familys_config_for_every_method():
    """``*-pearl`` differs from its base family in the reward only: every method resolves the same config
    (backbone and method fields), although no method names the variant in its ``family_defaults``."""
    import dataclasses

    from tcmrl.envs import FAMILIES
    from tcmrl.methods import METHODS

    variants = {name: spec.paper_name for name, spec in FAMILIES.items() if spec.paper_name}
    assert variants == {"sparse-point-robot-pearl": "sparse-point-robot", "humanoid-dir-pearl": "humanoid-dir"}
    for variant, base in variants.items():
        assert FAMILY_DEFAULTS[variant] == FAMILY_DEFAULTS[base]
        for method in METHODS:
            a, b = (dataclasses.asdict(make_train_config(f, method)) for f in (variant, base))
            assert a.pop("family") == variant and b.pop("family") == base
            assert a == b, (variant, method)
    # the base families' own entries still differ, so the comparison can fail
    assert make_train_config("humanoid-dir", "tcmrl").m.K != make_train_config("cheetah-vel", "tcmrl").m.K
