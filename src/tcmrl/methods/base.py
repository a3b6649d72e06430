"""The method seam: a method is a set of context objectives over the shared backbone.

A method is one file in ``methods/`` with two classes:

* a **config dataclass** of the method's own fields (loss weights, module sizes, ...), with dataclass
  defaults; it travels as the ``method_config`` block of ``TrainConfig`` and ``config.json``;
* a ``ContextMethod`` subclass, registered with ``@register``, that owns the modules its losses need
  (estimators, a variational net, a GAN, ...) and implements ``loss(batch) -> (loss, logs)``.

Class attributes of the method declare what the library needs to know (read by ``config``, the CLI,
sweeps and the report, which never name a method):

``name``, ``paper_name``  registered name (``tcmrl train --method name``) and the label of the paper's tables
``Config``                the config dataclass
``defaults``              overrides applied for every family; keys may be method or ``TrainConfig`` fields
                          (e.g. ``latent``, ``enc_hidden``: the source's encoder)
``family_defaults``       per-family overrides, applied after ``defaults``
``variants``              named switches (Table 3's ablations are TCMRL's variants); "full" = none
``paper_ablations``       (optional) the paper's cells of the variants, for the report's ablation table
``swept_fields``          (optional) method fields the report tabulates when runs differ in them
                          (TCMRL: ``K``, Table 4): {field: (title, paper_cells_fn or None)}
``in_quickstart``         whether ``tcmrl quickstart`` trains it
``encoder_trained_by_loss`` False where the method's RL-phase loss leaves the encoder alone (ANOLE has none;
                          CORRO's is pretrained, then frozen)
``best_of_variants``      (optional) variants whose best (by mean OOD return) the report adds as a row
                          (CORRO: the paper reports the better of its two negative generators)
``no_result_families``    (optional) {family: why}: families where the method cannot run faithfully; the
                          report prints the reason in its cells instead of a number (ANOLE: shared rewards)
``offline_contexts``      False where a context cannot come from an offline trajectory (ANOLE: its contexts
                          are a table of the training tasks), so ``evaluate --offline`` skips that protocol
                          and the report prints n/a
``test_time_variants``    (optional) variants that change only the meta-test (IDAQ's ``native`` budget): their
                          TrainConfig keys are meta-test fields only and their method fields are read only by
                          ``test_strategy``, so ``tcmrl evaluate RUN --variant V`` meta-tests a ``full`` run as V
                          (into ``eval-V/``) instead of training it again

Hooks with defaults (override where the method needs them; BASELINES.md §1 numbers them E1-E10):

``min_sequence_length(mcfg)``  shortest context sequence the losses need (TCMRL: K)
``aggregate(c_t, mask, dims)`` (E2) per-transition contexts -> one context; default the masked mean
``private_parameters()``       (E6) parameters the method trains itself, left out of the main optimiser
``extra_state()`` / ``load_extra_state(st)`` (E6) the state of those optimisers, saved in the checkpoint
``prepare_context(ctx, rows, rng)`` / ``before_step(step, view)`` (E5) change the sampled context sequences
                               before encoding; periodic work with the actor (``view.act``)
``needs_pretraining()`` / ``pretrain(view)`` (E4) a phase before RL step 0 (``TrainView``); its progress
                               lives in the method's buffers and ``extra_state``, so a run interrupted
                               inside it resumes there (``view.checkpoint()``), and a finished one skips it
``pretrain_steps()``           steps done in that phase (``train_summary.json``: pretrain_steps, pretrain_time_s)
``rl_context(batch)``          (E7) the context the actor-critic trains on, and whether L_Q trains it
                               (default: the task context, detached: the RL losses never train the encoder)
``test_strategy()``            (E8) how meta-testing picks its contexts (default: Algorithm 2)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

METHODS: dict[str, type[ContextMethod]] = {}
DEFAULT_METHOD = "tcmrl"  # the paper's method: what ``tcmrl train`` trains without --method


def register(cls):
    """Class decorator: make ``cls`` available as ``--method cls.name`` (its declarations are checked on
    first use, ``check_declarations``: the config module is not importable yet at registration)."""
    if not cls.name or not dataclasses.is_dataclass(cls.Config):
        raise TypeError(f"{cls.__name__}: a method needs a name and a Config dataclass")
    METHODS[cls.name] = cls
    return cls


_CHECKED: set[str] = set()


def get_method(name: str) -> type[ContextMethod]:
    from tcmrl.errors import ConfigError

    if name not in METHODS:
        raise ConfigError(f"unknown method '{name}' (registered: {', '.join(sorted(METHODS))})")
    cls = METHODS[name]
    if name not in _CHECKED:
        cls.check_declarations()
        _CHECKED.add(name)
    return cls


@dataclass
class ContextBatch:
    """What the encoder produced for one meta-batch, and the data it came from.

    B tasks (distinct), J context sequences per task, T steps per sequence, z = latent size.
    """

    c_t: torch.Tensor  # (B, J, T, z) per-transition contexts c^t (Eq. 1)
    mask: torch.Tensor  # (B, J, T) bool, False on padding past an early termination
    c_seq: torch.Tensor  # (B, J, z) sequence contexts: aggregate of c^t over each sequence
    ctx: dict[str, torch.Tensor]  # the context sequences' fields (obs, act, ctx_rew, next_obs): (B, J, T, .)
    rl: dict[str, torch.Tensor]  # the RL batch of each task: (B, n, .)
    rng: np.random.Generator
    generator: torch.Generator
    c_task: torch.Tensor | None = None  # (B, z) task contexts: aggregate over all J sequences (the RL's context)
    task_rows: np.ndarray | None = None  # (B,) (E3) each task's row in the training TaskData
    step: int = 0  # (E3) the gradient step this batch is for
    train: bool = True  # False (landscape, diagnostics): the loss only, no steps of the method's own optimisers
    encoder: nn.Module | None = None  # the context encoder, for methods that encode more (CORRO's negatives)

    @property
    def labels(self) -> torch.Tensor:
        """Task label (row in the meta-batch) of each flattened sequence context, shape (B*J,)."""
        b, j = self.c_seq.shape[:2]
        return torch.arange(b, device=self.c_seq.device).repeat_interleave(j)


@dataclass
class TrainView:
    """What a method's pretraining (E4) may use: the training tasks' data, the encoder, the run's random
    streams (checkpointed: a resumed pretraining continues them), a logger of pretraining metrics
    (``log(step, metrics)``, its own step axis: ``pretrain_metrics.jsonl`` and TensorBoard ``pretrain/``) and
    ``checkpoint()``, which saves a resumable checkpoint now."""

    data: object  # tcmrl.data.TaskData of the training tasks
    encoder: nn.Module
    rng: np.random.Generator
    generator: torch.Generator
    log: object
    checkpoint: object
    log_every: int = 100
    progress: bool = False  # show a progress bar (tcmrl.progress.progress_bar)
    act: object = None  # (E5) act(obs, c, deterministic=True): the backbone's (target) policy, no gradient


@dataclass
class NoConfig:
    """The config of a method without fields of its own."""


class ContextMethod(nn.Module):
    name = ""
    paper_name = ""
    Config: type = NoConfig
    defaults: dict = {}
    family_defaults: dict[str, dict] = {}
    variants: dict[str, dict] = {"full": {}}
    paper_ablations = None
    swept_fields: dict[str, tuple] = {}
    in_quickstart = False
    no_result_families: dict[str, str] = {}
    best_of_variants: tuple[str, ...] = ()
    encoder_trained_by_loss = True
    offline_contexts = True
    test_time_variants: tuple[str, ...] = ()

    def __init__(self, cfg, obs_dim: int, act_dim: int):
        """``cfg``: the run's ``TrainConfig``; the method's own fields are ``self.cfg`` (its Config)."""
        super().__init__()
        self.train_cfg = cfg
        self.cfg = cfg.method_config
        self.obs_dim, self.act_dim, self.latent = obs_dim, act_dim, cfg.latent

    # -- declarations -----------------------------------------------------------------------------
    @classmethod
    def check_declarations(cls) -> None:
        """Every key of ``defaults``, ``family_defaults`` and ``variants`` names a field (a TypeError: a bug
        in the method's file, not in the user's input)."""
        if "full" not in cls.variants:
            raise TypeError(f"{cls.__name__}: variants must include 'full'")
        for where, changes in [("defaults", cls.defaults), *((f"variant {v}", c) for v, c in cls.variants.items()),
                               *((f"family_defaults[{f}]", c) for f, c in cls.family_defaults.items())]:
            cls.check_keys(changes, where)
        from tcmrl.config import META_TEST_FIELDS

        for v in cls.test_time_variants:
            trains = set(cls.variants.get(v, {"<not a variant>": None})) - cls.field_names() - set(META_TEST_FIELDS)
            if v == "full" or trains:
                raise TypeError(f"{cls.__name__}.test_time_variants: '{v}' is not a variant that changes only "
                                f"the meta-test ({sorted(trains) or 'full'})")

    @classmethod
    def check_keys(cls, changes: dict, where: str) -> None:
        from tcmrl.config import TrainConfig

        own = {f.name for f in dataclasses.fields(cls.Config)}
        train = {f.name for f in dataclasses.fields(TrainConfig)}
        clash = own & train
        if clash:
            raise TypeError(f"{cls.__name__}.Config fields {sorted(clash)} shadow TrainConfig fields")
        bad = set(changes) - own - train
        if bad:
            raise TypeError(f"{cls.__name__}.{where}: unknown field(s) {sorted(bad)}")

    @classmethod
    def field_names(cls) -> set[str]:
        return {f.name for f in dataclasses.fields(cls.Config)}

    @classmethod
    def resolved_defaults(cls, family: str) -> dict:
        """The method's overrides for ``family`` (method and TrainConfig fields together); a reward variant
        without its own entry takes its base family's (``paper_family``: sparse-point-robot-pearl ->
        sparse-point-robot)."""
        from tcmrl.envs import paper_family

        own = cls.family_defaults.get(family, cls.family_defaults.get(paper_family(family), {}))
        return {**cls.defaults, **own}

    @staticmethod
    def min_sequence_length(mcfg) -> int:
        """The shortest context sequence the method's losses need (TCMRL: its subtrajectory length K).
        The trainer chains whole trajectories until a sequence is at least this long."""
        return 1

    # -- training ---------------------------------------------------------------------------------
    def loss(self, batch: ContextBatch) -> tuple[torch.Tensor, dict[str, float]]:
        raise NotImplementedError

    @staticmethod
    def aggregate(c_t: torch.Tensor, mask: torch.Tensor, dims) -> torch.Tensor:
        """(E2) The context of a set of transitions: the masked mean of their c^t over ``dims`` (Eq. 1)."""
        m = mask.unsqueeze(-1).to(c_t.dtype)
        return (c_t * m).sum(dims) / m.sum(dims).clamp(min=1.0)

    def prepare_context(self, ctx: dict, task_rows: np.ndarray, rng: np.random.Generator) -> dict:
        """(E5) The sampled context sequences (fields (B, J, T, .) and ``mask``) before encoding; default as
        they are (GENTLE: mixed with its relabelled transitions)."""
        return ctx

    def before_step(self, step: int, view: TrainView) -> None:
        """(E5) Periodic work before gradient step ``step``, with the actor through ``view.act``."""

    def needs_pretraining(self) -> bool:
        """(E4) Whether ``pretrain`` still has work before RL step 0."""
        return False

    def pretrain(self, view: TrainView) -> None:
        """(E4) The phase before RL (CORRO: the CVAE, then the contrastive encoder)."""

    def pretrain_steps(self) -> int:
        return 0

    def rl_context(self, batch: ContextBatch) -> tuple[torch.Tensor, bool]:
        """(E7) (B, z) contexts of the RL batch's tasks, and ``grad_to_q``: whether L_Q's gradient reaches them
        (V, pi and the dual critic always see them detached). Called after ``loss``'s backward: a context that
        shares ``loss``'s graph must be recomputed here."""
        return batch.c_task, False

    def test_strategy(self):
        """(E8) How meta-testing chooses contexts (``evaluation.TestStrategy``; default: Algorithm 2)."""
        from tcmrl.evaluation import TestStrategy

        return TestStrategy()

    def private_parameters(self) -> list[nn.Parameter]:
        """(E6) Parameters this method updates with its own optimisers inside ``loss``."""
        return []

    def main_parameters(self) -> list[nn.Parameter]:
        """The method's parameters trained by the main optimiser (with the encoder)."""
        private = {id(p) for p in self.private_parameters()}
        return [p for p in self.parameters() if id(p) not in private]

    def extra_state(self) -> dict:
        """(E6) State outside ``state_dict`` (own optimisers, pools) that a bit-identical resume needs."""
        return {}

    def load_extra_state(self, state: dict) -> None:
        pass
