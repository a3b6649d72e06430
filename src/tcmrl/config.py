"""Typed training configuration, with the per-family defaults in one visible table (SPEC §3-§5).

``make_train_config(family, method, **overrides)`` = dataclass defaults <- FAMILY_DEFAULTS[family]
<- PRESETS[preset] <- overrides. Every run saves the exact resolved config as ``config.json``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import typing
from dataclasses import dataclass

from tcmrl.envs import FAMILIES
from tcmrl.errors import ConfigError
from tcmrl.methods.base import DEFAULT_METHOD

MATMUL_PRECISIONS = ("ieee", "bf16")  # TrainConfig.matmul_precision (tcmrl.nets.matmul_precision)
# Choices of the string-valued fields (checked by ``check``).
CHOICES: dict[str, tuple[str, ...]] = {
    "matmul_precision": MATMUL_PRECISIONS,
    "alpha_optim": ("sgd", "adam"),
    "divergence": ("kl", "kl-exp"),
    "enc_out": ("tanh", "linear", "l2"),
    "enc_noise": ("none", "learned_var"),
    "backbone": ("brac_sac", "td3bc", "context_only"),
    "enc_norm": ("none", "layernorm"),
    "enc_input_scale": ("none", "data"),
    "dual_batches": ("same", "fresh"),
}


@dataclass
class TrainConfig:
    # -- what -------------------------------------------------------------------------------
    family: str = "point-robot"
    method: str = DEFAULT_METHOD  # registered name (tcmrl.methods.METHODS)
    variant: str = "full"  # one of the method's named variants (TCMRL: Table 3's ablations)
    data: str = ""  # dataset file (tcmrl collect)
    # train on the trajectories of behaviour checkpoints first..last only (their env step, the file's
    # checkpoint_id; 0 = no bound): e.g. 12000 drops the `fast` cheetah file's 3k-9k checkpoints, whose
    # trajectories are 62-100% flipped or stalled (docs/data.md). Meta-testing reads the run's data the same way
    data_first_checkpoint: int = 0
    data_last_checkpoint: int = 0
    # of those, only the first N trajectories of each task and checkpoint (0 = all): the same behaviour policies
    # with less data, to tell the amount of data from its quality (session 19)
    data_traj_per_checkpoint: int = 0
    seed: int = 0
    steps: int = 50_000  # gradient steps (paper: 50k point robot, 40k cheetah, 100k most, 200k ant)
    preset: str = ""  # name in PRESETS applied before overrides ("" = none)
    # -- meta-batch (Algorithm 1) -------------------------------------------------------------
    meta_batch: int = 16  # B distinct training tasks per step
    rl_batch: int = 256  # transitions per task for the actor-critic
    n_ctx_traj: int = 2  # context (sub)trajectories per task (2: every label case of L_Cm occurs)
    ctx_len: int = 0  # T_ctx: window length cut from trajectories; 0 = whole trajectories (H)
    ctx_concat: int = 0  # whole trajectories chained per context sequence; 0 = auto (enough for K > H)
    # -- networks -------------------------------------------------------------------------------
    hidden: int = 256
    n_hidden: int = 3
    latent: int = 20
    enc_hidden: int = 0  # context encoder width; 0 = ``hidden`` (the reference: 200)
    enc_layers: int = 0  # context encoder hidden layers; 0 = ``n_hidden`` (the reference: 3)
    enc_out: str = "tanh"  # "tanh": bounded contexts, as the whole lineage (SPEC §7); "linear": sessions 1-3
    # "learned_var": c^t = out(mu + sigma * eps) in training, sigma^2 = clamp(exp(l), 0.1, 10) with one learned
    # l per latent dim (UNICORN, BASELINES.md E1); eps = 0 when inferring contexts for acting
    enc_noise: str = "none"
    # "layernorm": a LayerNorm (learned gain and bias) after each hidden layer's affine map, before its ReLU: keeps
    # the last hidden features' scale fixed (Ant-Goal TCMRL's grew to norm ~46 with one common direction, which
    # drove 17 of 20 tanh units to one sign for every task; docs/results.md session 26). "none": the lineage's MLP
    enc_norm: str = "none"
    # "data": the encoder's input (s, a, r, s') is standardised per feature by the training data's mean and std,
    # fixed at the start of training and saved with the encoder. Humanoid-Dir's observation holds contact and
    # actuator forces of std up to ~300 beside a reward of std 0.6 that alone names the task (docs/data.md);
    # "none": raw inputs, as the lineage
    enc_input_scale: str = "none"
    # weight of a penalty mean(u^2) on the encoder's pre-activation outputs u (before tanh) over the context
    # transitions of the batch, as policy_reg does for the policy's pre-tanh mean: its gradient does not vanish
    # where tanh saturates, so a unit stuck at one sign for every task is pulled back (0: off, the lineage)
    enc_preact_reg: float = 0.0
    # bound on the L2 norm of the encoder's whole gradient before each Adam step (torch's clip_grad_norm_; 0: off,
    # the lineage). One burst of L_Cm (Eq. 9) sent Ant-Goal TCMRL's encoder gradient to norm ~1,000 against a usual
    # 5-16 and left 15 of 20 tanh units at one sign; a bound of 10 kept them live in the replay (results.md s. 27)
    enc_grad_clip: float = 0.0
    # -- offline actor-critic (SAC with BRAC, SPEC §3) ----------------------------------------
    # tcmrl.rl.BACKBONES; "context_only": the method's context objectives alone, no actor-critic and nothing to
    # meta-test (rl/context_only.py: the encoder of the full run at ~1/5 of its FLOPs on MuJoCo)
    backbone: str = "brac_sac"
    lr: float = 3e-4
    gamma: float = 0.99
    reward_scale: float = 5.0
    tau: float = 0.005
    policy_reg: float = 1e-3  # 1e-3 (mean^2 + log_std^2)
    brac: bool = True
    alpha_init: float = 50.0
    alpha_max: float = 2000.0
    # alpha_raw <- alpha_raw + alpha_lr (D̂ - target), clipped to [0, alpha_max] where used (SPEC §7, CSRO);
    # "adam": Adam on alpha * (target - D̂) at alpha_lr, the stored value clipped (sessions 1-3; moves ~alpha_lr a step)
    alpha_optim: str = "sgd"
    alpha_lr: float = 1.0
    target_divergence: float = 0.05
    # "kl": BRAC's softplus dual E_b[-softplus D(s,a)] + E_pi[log(softplus D(s,ã) + 1e-8)] + 1 with the output
    # penalty (SPEC §7); "kl-exp": E_pi[D] - E_b[exp(D - 1)], unpenalised (sessions 1-3)
    divergence: str = "kl"
    dual_penalty: float = 5.0  # "kl": weight of E[max(|D(s, a_mix)| - 1, 0)^2], a_mix between beta's and pi's actions
    dual_fresh_samples: bool = True  # a new policy sample for each of the dual_iters steps (False: one shared)
    dual_iters: int = 3  # c_iter
    # "same": D's dual_iters steps all use the step's RL batch; "fresh": steps 2..dual_iters each draw a new
    # RL batch of the same tasks and contexts, as CSRO's _optimize_c does (sample_sac per call; session 19)
    dual_batches: str = "same"
    dual_lr: float = 1e-4
    dual_gp: float = 0.0  # BRAC's gradient penalty on the dual critic (off: SPEC is silent, it doubles D's cost)
    train_dual_without_brac: bool = False  # the public code trains a dead dual critic; we do not
    # share of each training task's trajectories (drawn by the run's seed) that no loss trains on; > 0: alpha's step
    # reads D̂ on a batch of them (the step's tasks and contexts, a fresh policy sample) instead of on the actor's
    # batch, which D has just trained on. D learns the data set's own pairs, so the D̂ that CSRO's alpha follows
    # stays above the target at a KL near 0 (docs/methods.md, "Why D̂ stays above its target"). 0: CSRO's form
    dual_holdout: float = 0.0
    # -- TD3+BC (backbone "td3bc", rl/td3bc.py: GENTLE's faithful backbone) ---------------------------
    policy_delay: int = 2  # actor and target updates every this many steps
    td3_noise: float = 0.2  # target policy smoothing noise std
    td3_noise_clip: float = 0.5
    bc_alpha: float = 2.5  # lambda = bc_alpha / mean |Q|
    # -- meta-testing (Algorithm 2, SPEC §5) -------------------------------------------------
    eval_every: int = 5_000  # gradient steps between evaluations during training (0 = never)
    adapt_episodes: int = 2  # adaptation episodes before the deterministic evaluation rollout
    explore_steps: int = -1  # t_r random-action steps at the start of each task; -1 = one horizon
    # the final meta-test repeats with this many evaluation seeds (seed, seed+1, ...) and reports their mean:
    # with 20 test tasks one seed's exploration episode moved ER-TRL's return by 4.5 (docs/results.md,
    # session 9). A runtime field: a run saved without it is evaluated with today's default, and
    # eval/results.json records the seeds used
    eval_seeds: int = 5
    # -- bookkeeping -------------------------------------------------------------------------
    log_every: int = 100
    checkpoint_every: int = 2_000
    # also keep the checkpoint of every keep_every-th step as checkpoints/step-N.pt (0: only the latest): a
    # run's course can then be meta-tested or diagnosed after it (a multiple of checkpoint_every; a hard link
    # where the file system allows, so each costs one checkpoint's size on disk, ~11-17 MB on MuJoCo)
    keep_every: int = 0
    torch_threads: int = 0  # 0 = torch default
    # where the tensors live (tcmrl.device): auto = the GPU when torch sees one. A run may resume on another
    # device (not bit-identically then: CPU and CUDA kernels and random streams differ)
    device: str = "auto"
    wandb_project: str = ""  # also log to this Weights & Biases project (the ``wandb`` extra); "" = off
    matmul_precision: str = "ieee"  # "bf16": float32 matmuls on the CPU's bf16 units (opt-in, see nets.py)
    malloc_mmap_threshold_mib: int = 0  # glibc: pin the mmap threshold at this many MiB (train.pin_mmap_threshold;
    # 16: 0.02-0.04 GiB less peak RSS, speed -12% to +6% as measured, docs/results.md); 0 = glibc default

    # -- the method's own fields (its Config dataclass; config.json's "method_config" block) ---------
    method_config: typing.Any = None

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1, sort_keys=True)

    @property
    def m(self):
        """The method's config (shorthand for ``method_config``)."""
        return self.method_config

    @property
    def data_selection(self) -> tuple[int, int, int]:
        """The part of its dataset the run trains on: ``Dataset.with_checkpoints`` arguments (all 0: all)."""
        return self.data_first_checkpoint, self.data_last_checkpoint, self.data_traj_per_checkpoint


# Per-family defaults of the backbone (SPEC §3; steps from the paper's H.2). A method's own per-family
# defaults (TCMRL's K, ...) live with the method: ``ContextMethod.family_defaults`` in ``methods/``; a
# reward variant (``*-pearl``) takes its base family's there and here (its row is its base's, added below).
FAMILY_DEFAULTS: dict[str, dict] = {
    "point-robot": dict(gamma=0.9, reward_scale=100.0, brac=False, steps=50_000),
    "sparse-point-robot": dict(gamma=0.9, reward_scale=100.0, brac=False, steps=100_000),
    "point-robot-wind": dict(gamma=0.9, reward_scale=100.0, brac=False, steps=100_000),
    "cheetah-vel": dict(alpha_init=50.0, alpha_max=2000.0, steps=40_000),
    "hopper-rand-params": dict(alpha_init=50.0, alpha_max=1e4, steps=100_000),
    "walker-rand-params": dict(alpha_init=50.0, alpha_max=1e4, latent=40, steps=100_000),
    "ant-goal": dict(alpha_init=500.0, alpha_max=2000.0, steps=200_000),
    "humanoid-dir": dict(alpha_init=500.0, alpha_max=2000.0, steps=100_000),
}
FAMILY_DEFAULTS.update({name: dict(FAMILY_DEFAULTS[spec.paper_name])
                        for name, spec in FAMILIES.items() if spec.paper_name})

# Fields that say how a run is executed, not what it computes: a resumed run or a reused sweep trial may
# change them (``steps``: to train on; ``checkpoint_every``: a slow run resumed near a deadline may save
# more often, since a checkpoint never changes what is computed).
META_TEST_FIELDS = ("adapt_episodes", "explore_steps", "eval_seeds")  # read by meta-testing only
RUNTIME_FIELDS = ("steps", "device", "wandb_project", "checkpoint_every", "keep_every", "eval_seeds")

# Values that reproduce the behaviour of runs saved before a field existed: a saved config.json lacking
# the field is read with this value, not today's default (SPEC §7: old runs keep their saved config).
# Method fields are included: a config.json of sessions 1-4 is flat (no "method_config" block).
LEGACY_VALUES: dict[str, object] = {
    "alpha_optim": "adam", "divergence": "kl-exp", "dual_penalty": 0.0, "dual_fresh_samples": False,
    "enc_hidden": 0, "enc_layers": 0, "enc_out": "linear", "dm_form": "paper", "dm_agg": "pooled",
}

# Named presets. ``peer-equivalent``: the per-step computation of the field's public TCMRL code at
# its point-robot defaults (meta-batch 16, 256 RL and ~1024 context transitions per task (2 sequences
# of 26 chained 20-step trajectories = 1040; one context per sequence, as the public code has one per task), 3x256
# nets, latent 20, a dual critic trained 3x per step although BRAC is off), for speed comparisons.
# A preset key that is a field of neither TrainConfig nor the chosen method is skipped (``cm_anchor``
# is TCMRL's).
PRESETS: dict[str, dict] = {
    "peer-equivalent": dict(meta_batch=16, rl_batch=256, ctx_len=0, n_ctx_traj=2, ctx_concat=26, hidden=256, n_hidden=3,
                            latent=20, dual_iters=3, train_dual_without_brac=True),
    # Reduced, fast-converging config for the quickstart and the CI learning test (NOT the paper's):
    # small nets, reward scale 5, lr 1e-3 and tau 0.05 so that Q converges in ~1k steps.
    "quick": dict(steps=4000, hidden=64, n_hidden=2, rl_batch=128, reward_scale=5.0, lr=1e-3, tau=0.05,
                  eval_every=0, log_every=250, checkpoint_every=500),
    "tiny": dict(meta_batch=4, rl_batch=32, hidden=32, n_hidden=2, latent=5, enc_hidden=0, enc_layers=0, cm_anchor=8,
                 eval_every=0,
                 log_every=10, checkpoint_every=50, cvae_steps=20, contrastive_steps=20,
                 pretrain_checkpoint_every=10, dyn_hidden=16, dyn_max_epochs=3, pool_per_task=64, ctx_size=32,
                 refresh_every=10),
}


_INT = re.compile(r"[+-]?\d+")
_TRUE, _FALSE = ("true", "1"), ("false", "0")


def coerce(kind, value, what: str, text: bool = False):
    """``value`` as a field of type ``kind`` (bool | int | float | str), or a ConfigError naming ``what``.

    ``text=True`` (``--set key=value``): strings are parsed by the field's type. Otherwise (JSON grids,
    saved configs, Python calls) the value must already have the type. Either way a bool takes only
    true/false/1/0, an int rejects 1e4 and 32.5, a float takes any finite number.
    """
    if isinstance(value, str) and not text and kind is not str:
        raise ConfigError(f"{what} must be {kind.__name__}, got the string {value!r}")
    bad = ConfigError(f"{what} must be {kind.__name__ if kind is not bool else 'true/false/1/0'}, got {value!r}")
    if kind is bool:
        if isinstance(value, str):
            if value.lower() in _TRUE + _FALSE:
                return value.lower() in _TRUE
            raise bad
        if isinstance(value, bool) or (isinstance(value, int) and value in (0, 1)):
            return bool(value)
        raise bad
    if kind is int:
        if isinstance(value, str) and _INT.fullmatch(value.strip()):
            return int(value)
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise bad
    if kind is float:
        try:
            x = float(value) if isinstance(value, str) else (float(value) if isinstance(value, (int, float))
                                                             and not isinstance(value, bool) else None)
        except ValueError:
            x = None
        if x is None or not math.isfinite(x):
            raise bad
        return x
    if kind is str:
        if isinstance(value, str):
            return value
        raise bad
    raise TypeError(f"unsupported field type {kind}")


def reject_reserved(keys, reserved: tuple[str, ...], where: str) -> None:
    """Keys that have their own option (``--family``, a grid's ``seeds``, ...) are not overrides."""
    for k in keys:
        if k in reserved:
            raise ConfigError(f"{where}: '{k}' is not an override; it has its own option or grid field")


def coerce_fields(cls, values: dict, where: str, reserved: tuple[str, ...] = (), text: bool = False) -> dict:
    """Every value of ``values`` as the type of its field of dataclass ``cls`` (unknown or reserved keys
    are a ConfigError naming them); ``text``: the values are strings to parse (``--set``)."""
    hints = typing.get_type_hints(cls)
    reject_reserved(values, reserved, where)
    out = {}
    for k, v in values.items():
        if k not in hints:
            raise ConfigError(f"{where}: unknown field '{k}'")
        out[k] = coerce(hints[k], v, f"{where} field '{k}'", text)
    return out


TRAIN_ONLY = ("family", "method", "variant", "preset", "method_config")  # set by their own arguments


def split_fields(method_cls, values: dict, where: str, text: bool = False, lenient: bool = False
                 ) -> tuple[dict, dict]:
    """Typed (TrainConfig fields, method fields) from one flat dict of overrides (``--set``, a grid, a
    preset); a key of neither is a ConfigError naming it (``lenient``: skipped)."""
    train_keys = {f.name for f in dataclasses.fields(TrainConfig)} - set(TRAIN_ONLY)
    own = method_cls.field_names()
    reject_reserved(values, TRAIN_ONLY, where)
    bad = sorted(set(values) - train_keys - own)
    if bad and not lenient:
        raise ConfigError(f"{where}: unknown field '{bad[0]}' (not a TrainConfig field, nor one of method "
                          f"'{method_cls.name}': {', '.join(sorted(own)) or 'it has none'})")
    train = coerce_fields(TrainConfig, {k: v for k, v in values.items() if k in train_keys}, where, text=text)
    meth = coerce_fields(method_cls.Config, {k: v for k, v in values.items() if k in own}, where, text=text)
    return train, meth


def _check_variant_name(cls, variant: str) -> None:
    if variant not in cls.variants:
        raise ConfigError(f"unknown variant '{variant}' of method '{cls.name}' (choose from {', '.join(cls.variants)})")


def make_train_config(family: str, method: str = DEFAULT_METHOD, preset: str = "", variant: str = "full",
                      text_overrides: dict | None = None, **overrides) -> TrainConfig:
    """Dataclass defaults <- FAMILY_DEFAULTS[family] <- the method's defaults and family_defaults <-
    PRESETS[preset] <- the method's variant <- ``overrides`` (TrainConfig and method fields, one namespace)
    <- ``text_overrides`` (strings parsed by each field's type: ``--set key=value``)."""
    from tcmrl.methods import get_method

    if family not in FAMILY_DEFAULTS:
        raise ConfigError(f"unknown family '{family}' (choose from {', '.join(FAMILY_DEFAULTS)})")
    if preset and preset not in PRESETS:
        raise ConfigError(f"unknown preset '{preset}' (choose from {', '.join(PRESETS)})")
    cls = get_method(method)
    _check_variant_name(cls, variant)
    train, meth = {}, {}
    for where, values, lenient in (("family defaults", FAMILY_DEFAULTS[family], False),
                                   (f"method '{method}' defaults", cls.resolved_defaults(family), False),
                                   (f"preset '{preset}'", PRESETS.get(preset, {}), True),
                                   (f"variant '{variant}'", cls.variants[variant], False),
                                   ("train config", overrides, False), ("--set", text_overrides or {}, False)):
        t, m = split_fields(cls, values, where, text=where == "--set", lenient=lenient)
        train.update(t)
        meth.update(m)
    cfg = TrainConfig(family=family, method=method, variant=variant, preset=preset, **train,
                      method_config=cls.Config(**meth))
    check(cfg)
    check_new(cfg)
    return cfg


def with_overrides(cfg: TrainConfig, overrides: dict, where: str, text: bool = False) -> TrainConfig:
    """``cfg`` with typed overrides of TrainConfig or method fields (``tcmrl train --config FILE --set``)."""
    from tcmrl.methods import get_method

    train, meth = split_fields(get_method(cfg.method), overrides, where, text=text)
    out = dataclasses.replace(cfg, **train, method_config=dataclasses.replace(cfg.method_config, **meth))
    check(out)
    check_new(out)
    return out


def test_time_variant(cfg: TrainConfig, variant: str) -> TrainConfig:
    """The config a ``full`` run is meta-tested with as its method's test-time ``variant`` (IDAQ's
    ``native``): the variant's overrides (meta-test fields only) on the run's config, named after it."""
    from tcmrl.methods import get_method

    cls = get_method(cfg.method)
    _check_variant_name(cls, variant)
    if variant == "full":
        raise ConfigError("variant 'full' is the run's own meta-test: leave --variant out")
    if variant not in cls.test_time_variants:
        raise ConfigError(f"variant '{variant}' of method '{cfg.method}' changes training, not only the meta-test: "
                          f"train it (tcmrl train --variant {variant}); test-time variants: "
                          f"{', '.join(cls.test_time_variants) or 'none'}")
    if cfg.variant != "full":
        raise ConfigError(f"a test-time variant is applied to a 'full' run; this run is variant '{cfg.variant}'")
    return with_overrides(dataclasses.replace(cfg, variant=variant), cls.variants[variant], f"variant '{variant}'")


def check_new(cfg: TrainConfig) -> None:
    """Rules for configs made now (saved configs of older runs are read even where they break them)."""
    if cfg.log_every < 1 or cfg.checkpoint_every < 1:
        raise ConfigError("config fields 'log_every' and 'checkpoint_every' must be >= 1")
    if cfg.keep_every < 0 or cfg.keep_every % cfg.checkpoint_every:
        raise ConfigError(f"config field 'keep_every' = {cfg.keep_every} must be 0 or a multiple of "
                          f"'checkpoint_every' = {cfg.checkpoint_every} (only checkpointed steps can be kept)")
    if cfg.checkpoint_every % cfg.log_every:
        raise ConfigError(f"config field 'checkpoint_every' = {cfg.checkpoint_every} must be a multiple of "
                          f"'log_every' = {cfg.log_every} (a resumed run then logs exactly what an uninterrupted "
                          "one does)")


def check(cfg: TrainConfig) -> None:
    from tcmrl.methods import get_method

    cls = get_method(cfg.method)
    if cfg.family not in FAMILY_DEFAULTS:  # also guards the names that become report file names
        raise ConfigError(f"config field 'family' = {cfg.family!r} is not a family ({', '.join(FAMILY_DEFAULTS)})")
    if not isinstance(cfg.method_config, cls.Config):
        raise ConfigError(f"config field 'method_config' must be a {cls.Config.__name__} for method '{cfg.method}'")
    if cfg.variant not in cls.variants:
        raise ConfigError(f"config field 'variant' = {cfg.variant!r} is not a variant of method '{cfg.method}' "
                          f"({', '.join(cls.variants)})")
    check_method = getattr(cfg.method_config, "check", None)
    if check_method is not None:
        check_method()
    from tcmrl.device import check_device_name

    check_device_name(cfg.device)
    for k, options in CHOICES.items():
        if getattr(cfg, k) not in options:
            raise ConfigError(f"config field '{k}' must be one of {options}, got {getattr(cfg, k)!r}")
    if cfg.backbone == "context_only":
        from tcmrl.methods.base import ContextMethod

        # a context the critic trains (E7) or periodic work that acts with the policy (GENTLE's relabelling)
        # would learn from an untrained actor-critic here: not the method's contexts
        uses_rl = [k for k in ("rl_context", "before_step") if getattr(cls, k) is not getattr(ContextMethod, k)]
        if uses_rl:
            raise ConfigError(f"config field 'backbone' = 'context_only': method '{cfg.method}' trains its contexts "
                              f"with the actor-critic ({', '.join(uses_rl)}), which this backbone does not train")
    if cfg.malloc_mmap_threshold_mib < 0:
        raise ConfigError(f"config field 'malloc_mmap_threshold_mib' must be >= 0, got {cfg.malloc_mmap_threshold_mib}")
    for k in ("meta_batch", "rl_batch", "n_ctx_traj", "hidden", "latent", "steps", "policy_delay", "eval_seeds"):
        if getattr(cfg, k) < 1:
            raise ConfigError(f"config field '{k}' must be >= 1, got {getattr(cfg, k)}")
    for k in ("enc_hidden", "enc_layers", "enc_preact_reg", "enc_grad_clip", "dual_penalty", "alpha_lr", "eval_every",
              "torch_threads", "adapt_episodes", "dual_iters", "ctx_len", "ctx_concat", "n_hidden",
              "data_first_checkpoint", "data_last_checkpoint", "data_traj_per_checkpoint"):
        if getattr(cfg, k) < 0:
            raise ConfigError(f"config field '{k}' must be >= 0, got {getattr(cfg, k)}")
    if cfg.data_last_checkpoint and cfg.data_last_checkpoint < cfg.data_first_checkpoint:
        raise ConfigError(f"config field 'data_last_checkpoint' = {cfg.data_last_checkpoint} is below "
                          f"'data_first_checkpoint' = {cfg.data_first_checkpoint}")
    if cfg.explore_steps < -1:
        raise ConfigError(f"config field 'explore_steps' must be >= -1 (-1: one horizon), got {cfg.explore_steps}")
    for k in ("lr", "dual_lr"):
        if not getattr(cfg, k) > 0:
            raise ConfigError(f"config field '{k}' must be > 0, got {getattr(cfg, k)}")
    for k in ("tau", "gamma"):
        if not 0 < getattr(cfg, k) <= 1:
            raise ConfigError(f"config field '{k}' must be in (0, 1], got {getattr(cfg, k)}")
    if not 0 <= cfg.dual_holdout < 1:
        raise ConfigError(f"config field 'dual_holdout' must be in [0, 1), got {cfg.dual_holdout}")
    if cfg.dual_holdout > 0 and not (cfg.brac and cfg.backbone == "brac_sac"):
        raise ConfigError(f"config field 'dual_holdout' = {cfg.dual_holdout}: there is no alpha to drive without "
                          f"BRAC (brac {cfg.brac}, backbone {cfg.backbone!r})")


def read_json_object(path: str, what: str) -> dict:
    """The JSON object in ``path``, or one ConfigError naming the file (unreadable, not JSON, not UTF-8,
    not an object)."""
    try:
        with open(path) as fh:
            raw = json.load(fh)
    except (OSError, ValueError) as e:  # ValueError: bad JSON or not UTF-8
        raise ConfigError(f"{path}: cannot read the {what} file ({type(e).__name__}: {e})") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: the {what} file must hold a JSON object")
    return raw


def read_json_fields(path: str, allowed: set[str], what: str) -> dict:
    """A JSON object from ``path`` whose keys must all be in ``allowed`` (one clear error otherwise)."""
    raw = read_json_object(path, what)
    bad = sorted(set(raw) - allowed)
    if bad:
        raise ConfigError(f"{path}: unknown {what} field(s) {bad}")
    return raw


def _legacy_variant(cls, mcfg) -> str:
    """The variant a flat (pre-seam) config was trained as: of the variants whose switches all hold, the
    one with the most switches (only-inv over no-for), else "full"."""
    best, n_best = "full", 0
    for name, changes in cls.variants.items():
        own = {k: v for k, v in changes.items() if k in cls.field_names()}
        if own and all(getattr(mcfg, k) == v for k, v in own.items()) and len(own) > n_best:
            best, n_best = name, len(own)
    return best


def config_from_dict(raw: dict, where: str) -> TrainConfig:
    """A TrainConfig from a saved config's JSON object. A flat config of sessions 1-4 (no "method_config")
    is split by field: the method's fields go to its block, fields of other methods are dropped, and a
    field missing from the file takes its legacy value (``LEGACY_VALUES``)."""
    from tcmrl.methods import METHODS, get_method

    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: the config must be a JSON object")
    cls = get_method(coerce(str, raw.get("method", DEFAULT_METHOD), f"{where} field 'method'"))
    train_keys = {f.name for f in dataclasses.fields(TrainConfig)}
    raw = dict(raw)
    block = raw.pop("method_config", None)
    legacy = block is None
    if legacy:
        known = train_keys | set().union(*(m.field_names() for m in METHODS.values())) | set(LEGACY_VALUES)
        bad = sorted(set(raw) - known)
        if bad:
            raise ConfigError(f"{where}: unknown config field(s) {bad}")
        full = {**LEGACY_VALUES, **raw}
        block = {k: v for k, v in full.items() if k in cls.field_names()}
        raw = {k: v for k, v in full.items() if k in train_keys}
    elif not isinstance(block, dict):
        raise ConfigError(f"{where}: config field 'method_config' must be a JSON object")
    bad = sorted(set(raw) - train_keys)
    if bad:
        raise ConfigError(f"{where}: unknown config field(s) {bad}")
    mcfg = cls.Config(**coerce_fields(cls.Config, block, f"{where} method_config"))
    if legacy and "variant" not in raw:
        raw["variant"] = _legacy_variant(cls, mcfg)
    cfg = TrainConfig(**coerce_fields(TrainConfig, raw, where), method_config=mcfg)
    check(cfg)
    return cfg


def load_config(path: str) -> TrainConfig:
    """The TrainConfig of a saved ``config.json`` (also the flat ones of sessions 1-4); the JSON shape is
    checked by ``config_from_dict``, which also serves configs given as dicts."""
    try:
        with open(path) as fh:
            raw = json.load(fh)
    except (OSError, ValueError) as e:  # ValueError: bad JSON or not UTF-8
        raise ConfigError(f"{path}: cannot read the config file ({type(e).__name__}: {e})") from None
    return config_from_dict(raw, path)
