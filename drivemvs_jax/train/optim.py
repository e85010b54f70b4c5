"""Optimiser: regex parameter groups, per-group learning-rate schedules, masked AdamW.

The paper's recipe (DESIGN §6): three groups chosen by regex on '/'-joined parameter paths,
each with its own schedule,

  matching  `^(matching_encoder|cost_volume)/`                     1e-4, x0.1 after 24k steps
  tcc       `^(patch_embed|combiner|prompt_encoder|decoder|prompt_refiner)/`  5e-5 linear to 5e-8 (240k)
  mono      `^mono_encoder/`                                      5e-6 linear to 5e-9 (240k)

AdamW (0.9, 0.999, 1e-8), decoupled weight decay 1e-4 (lr * wd * param, as PyTorch's AdamW),
not applied to norms, biases, other 1-D parameters and (by default) position embeddings / class
tokens; gradients clipped by their global norm; frozen groups get `optax.set_to_zero` and hold
no optimiser state.

  tx, lr_fns = build_optimizer(config.optim, params, total_steps=config.train.num_steps)
  learning_rates(lr_fns, step) -> {group: lr}     (the same schedules, for logging)

Groups are matched in priority order (first match wins); a parameter that matches no group
goes to `default_group`, or raises an error naming every unmatched path when there is none.
"""

from __future__ import annotations

import math
import re
from typing import Any, Callable, Mapping, Sequence

import jax
import ml_collections
import optax

PyTree = Any
Schedule = Callable[[Any], Any]

SCHEDULE_KINDS = ("step", "linear", "constant", "onecycle", "frozen")

# Leaves never decayed, whatever their rank: biases, norm scales, LayerScale gammas.
DEFAULT_NO_DECAY = (r"(^|/)bias$", r"(^|/)scale$", r"(^|/)gamma$")
# Embedding-like leaves (rank >= 2) excluded from decay unless `decay_embeddings`.
EMBEDDING_PATTERNS = (r"(^|/)(pos_embed|position_embedding|cls_token|mask_token|"
                      r"register_tokens?|posemb\w*)$",)


# ------------------------------------------------------------------------------------------
# Config
# ------------------------------------------------------------------------------------------


def _schedule_cfg(kind: str, **fields) -> ml_collections.ConfigDict:
  """One group's schedule (all fields present for every kind so overrides keep types)."""
  c = ml_collections.ConfigDict()
  c.kind = kind                 # one of SCHEDULE_KINDS
  c.base_lr = 0.0               # step / constant / onecycle peak; linear start
  c.end_lr = 0.0                # linear end
  c.num_steps = -1              # linear / onecycle length; -1 = the run's total steps
  c.boundaries = ()             # step: steps at which the lr is multiplied ...
  c.factors = ()                # ... by these factors (cumulative)
  c.warmup_steps = 0            # linear warm-up from 0 prepended to any kind (0 = none)
  c.update(fields)
  return c


def default_optim_config() -> ml_collections.ConfigDict:
  """The paper's recipe (DESIGN §6) as an ml_collections ConfigDict (`config.optim`).

  Fields:
    groups: ((name, regex), ...) in priority order; regexes are `re.search`ed on the
      '/'-joined parameter path (e.g. 'decoder/head_0/kernel'); the first match wins.
    default_group: group of parameters matching no regex ('' = unmatched params are an error).
    schedules: per group name, a schedule config (kind, base_lr, end_lr, num_steps,
      boundaries, factors, warmup_steps). Kind 'frozen' freezes the group.
    schedule: 'paper' (each group's own schedule) or 'onecycle' (the supplement's OneCycleLR:
      every non-frozen group gets a OneCycle peaking at its base_lr over the run).
    onecycle: OneCycle shape: `anneal` 'cos' (optax.cosine_onecycle_schedule) or 'linear'
      (optax.linear_onecycle_schedule), pct_start, div_factor, final_div_factor.
    frozen: extra group names to freeze (set_to_zero, no state), whatever their schedule.
    b1, b2, eps: AdamW moments.
    weight_decay: decoupled weight decay (multiplied by the lr, as PyTorch AdamW).
    decay_min_ndim: parameters of lower rank (biases, norm scales) are never decayed.
    no_decay: extra regexes of parameter paths not to decay.
    decay_embeddings: decay position embeddings / class tokens too (the paper's 'whole
      network'; default False).
    clip_norm: global gradient-norm clip over the trainable parameters (0 = off).
    skip_nonfinite: >0 wraps the optimiser in optax.apply_if_finite with this many
      consecutive non-finite steps allowed (0 = off: the loop stops at the first non-finite
      loss instead).
    grad_accum_steps: optax.MultiSteps gradient accumulation (1 = off; MVSAnywhere uses 2).
  """
  c = ml_collections.ConfigDict()
  c.groups = (
      ("matching", r"^(matching_encoder|cost_volume)/"),
      ("mono", r"^mono_encoder/"),
      ("tcc", r"^(patch_embed|combiner|prompt_encoder|decoder|prompt_refiner)/"),
  )
  c.default_group = ""
  c.schedules = ml_collections.ConfigDict()
  c.schedules.matching = _schedule_cfg("step", base_lr=1e-4, boundaries=(24_000,),
                                       factors=(0.1,))
  c.schedules.tcc = _schedule_cfg("linear", base_lr=5e-5, end_lr=5e-8, num_steps=240_000)
  c.schedules.mono = _schedule_cfg("linear", base_lr=5e-6, end_lr=5e-9, num_steps=240_000)
  c.schedule = "paper"
  c.onecycle = ml_collections.ConfigDict(dict(
      anneal="cos", pct_start=0.3, div_factor=25.0, final_div_factor=1e4, num_steps=-1))
  c.frozen = ()
  c.b1 = 0.9
  c.b2 = 0.999
  c.eps = 1e-8
  c.weight_decay = 1e-4
  c.decay_min_ndim = 2
  c.no_decay = ()
  c.decay_embeddings = False
  c.clip_norm = 1.0
  c.skip_nonfinite = 0
  c.grad_accum_steps = 1
  return c


# ------------------------------------------------------------------------------------------
# Parameter paths and groups
# ------------------------------------------------------------------------------------------


def _key_name(k) -> str:
  for attr in ("key", "name", "idx"):
    if hasattr(k, attr):
      return str(getattr(k, attr))
  return str(k)


def path_str(path: Sequence[Any]) -> str:
  """'/'-joined parameter path of a `tree_flatten_with_path` key path."""
  return "/".join(_key_name(k) for k in path)


def param_paths(params: PyTree) -> list[str]:
  """Every leaf's '/'-joined path, in flattening order."""
  return [path_str(p) for p, _ in jax.tree_util.tree_flatten_with_path(params)[0]]


def _group_list(optim_cfg) -> list[tuple[str, str]]:
  groups = []
  for item in optim_cfg.groups:
    if len(item) != 2:
      raise ValueError(f"optim.groups: expected (name, regex) pairs, found {item!r}")
    name, regex = str(item[0]), str(item[1])
    try:
      re.compile(regex)
    except re.error as e:
      raise ValueError(f"optim.groups[{name!r}]: bad regex {regex!r}: {e}") from e
    groups.append((name, regex))
  names = [n for n, _ in groups]
  if len(set(names)) != len(names):
    raise ValueError(f"optim.groups: duplicate group names in {names}")
  return groups


def group_names(optim_cfg) -> list[str]:
  """Group names in priority order, the default group last (if it is not already listed)."""
  names = [n for n, _ in _group_list(optim_cfg)]
  default = str(optim_cfg.get("default_group", ""))
  if default and default not in names:
    names.append(default)
  return names


def group_labels(optim_cfg, params: PyTree) -> PyTree:
  """A tree like `params` holding each leaf's group name (first matching regex wins).

  Raises:
    ValueError naming the unmatched paths when some match no regex and there is no
      `default_group`.
  """
  groups = [(n, re.compile(r)) for n, r in _group_list(optim_cfg)]
  default = str(optim_cfg.get("default_group", ""))
  unmatched = []

  def label(path, _):
    p = path_str(path)
    for name, rx in groups:
      if rx.search(p):
        return name
    if default:
      return default
    unmatched.append(p)
    return ""

  labels = jax.tree_util.tree_map_with_path(label, params)
  if unmatched:
    shown = ", ".join(unmatched[:20]) + (f", ... ({len(unmatched)} in all)"
                                         if len(unmatched) > 20 else "")
    raise ValueError(f"optim.groups: {len(unmatched)} parameters match no group regex and "
                     f"optim.default_group is empty: {shown}")
  return labels


def decay_mask(optim_cfg, params: PyTree) -> PyTree:
  """Bool tree: True where weight decay applies (rank >= decay_min_ndim, not excluded)."""
  patterns = list(DEFAULT_NO_DECAY) + [str(r) for r in optim_cfg.get("no_decay", ())]
  if not optim_cfg.get("decay_embeddings", False):
    patterns += list(EMBEDDING_PATTERNS)
  rxs = [re.compile(r) for r in patterns]
  min_ndim = int(optim_cfg.get("decay_min_ndim", 2))

  def decays(path, x):
    p = path_str(path)
    return bool(len(x.shape) >= min_ndim and not any(rx.search(p) for rx in rxs))

  return jax.tree_util.tree_map_with_path(decays, params)


# ------------------------------------------------------------------------------------------
# Schedules
# ------------------------------------------------------------------------------------------


def _steps(n: int, total_steps: int | None, where: str) -> int:
  n = int(n)
  if n < 0:
    if total_steps is None:
      raise ValueError(f"{where}: num_steps=-1 means 'the run's total steps', but "
                       "build_optimizer got no total_steps")
    n = int(total_steps)
  if n <= 0:
    raise ValueError(f"{where}: num_steps must be positive, found {n}")
  return n


def make_schedule(sched_cfg, *, total_steps: int | None = None, onecycle_cfg=None,
                  where: str = "schedule") -> Schedule:
  """An optax schedule `step -> lr` for one group's schedule config.

  Kinds: 'step' (base_lr times the cumulative product of `factors` for every boundary
  reached: lr(boundary) is already scaled), 'linear' (base_lr -> end_lr over num_steps, then
  end_lr), 'constant', 'onecycle' (peak base_lr; shape from `onecycle_cfg`), 'frozen' (0).
  """
  kind = str(sched_cfg.kind)
  base = float(sched_cfg.get("base_lr", 0.0))
  if kind == "frozen":
    sched = optax.constant_schedule(0.0)
  elif kind == "constant":
    sched = optax.constant_schedule(base)
  elif kind == "step":
    bounds = [int(b) for b in sched_cfg.get("boundaries", ())]
    factors = [float(f) for f in sched_cfg.get("factors", ())]
    if len(bounds) != len(factors):
      raise ValueError(f"{where}: 'step' needs as many factors as boundaries, found "
                       f"{bounds} and {factors}")
    if bounds != sorted(bounds) or len(set(bounds)) != len(bounds):
      raise ValueError(f"{where}: boundaries must be strictly increasing, found {bounds}")
    sched = optax.piecewise_constant_schedule(base, dict(zip(bounds, factors)))
  elif kind == "linear":
    n = _steps(sched_cfg.get("num_steps", -1), total_steps, where)
    sched = optax.linear_schedule(base, float(sched_cfg.end_lr), n)
  elif kind == "onecycle":
    oc = onecycle_cfg if onecycle_cfg is not None else default_optim_config().onecycle
    n = int(sched_cfg.get("num_steps", -1))
    if n < 0:
      n = int(oc.get("num_steps", -1))
    n = _steps(n, total_steps, where)
    kw = dict(transition_steps=n, peak_value=base, pct_start=float(oc.pct_start),
              div_factor=float(oc.div_factor), final_div_factor=float(oc.final_div_factor))
    if oc.anneal == "cos":
      sched = optax.cosine_onecycle_schedule(**kw)
    elif oc.anneal == "linear":
      sched = optax.linear_onecycle_schedule(**kw)
    else:
      raise ValueError(f"optim.onecycle.anneal: expected 'cos' or 'linear', found "
                       f"{oc.anneal!r}")
  else:
    raise ValueError(f"{where}: unknown schedule kind {kind!r}; expected one of "
                     f"{SCHEDULE_KINDS}")
  warmup = int(sched_cfg.get("warmup_steps", 0))
  if warmup > 0 and kind != "frozen":
    sched = optax.join_schedules(
        [optax.linear_schedule(0.0, float(sched(0)), warmup),
         lambda s, f=sched, w=warmup: f(s - w)], [warmup])
  return sched


def is_frozen(optim_cfg, name: str) -> bool:
  sched = optim_cfg.schedules.get(name)
  return name in tuple(optim_cfg.get("frozen", ())) or (
      sched is not None and sched.kind == "frozen")


def make_lr_fns(optim_cfg, *, total_steps: int | None = None) -> dict[str, Schedule]:
  """{group: schedule} for every group (frozen groups: constant 0)."""
  mode = str(optim_cfg.get("schedule", "paper"))
  if mode not in ("paper", "onecycle"):
    raise ValueError(f"optim.schedule: expected 'paper' or 'onecycle', found {mode!r}")
  fns = {}
  for name in group_names(optim_cfg):
    if name not in optim_cfg.schedules:
      raise ValueError(f"optim.schedules: no schedule for group {name!r} (groups: "
                       f"{group_names(optim_cfg)}; schedules: {list(optim_cfg.schedules)})")
    sched_cfg = optim_cfg.schedules[name]
    if is_frozen(optim_cfg, name):
      fns[name] = optax.constant_schedule(0.0)
      continue
    if mode == "onecycle":
      sched_cfg = _schedule_cfg("onecycle", base_lr=float(sched_cfg.base_lr),
                                num_steps=int(optim_cfg.onecycle.get("num_steps", -1)))
    fns[name] = make_schedule(sched_cfg, total_steps=total_steps,
                              onecycle_cfg=optim_cfg.get("onecycle"),
                              where=f"optim.schedules.{name}")
  return fns


def learning_rates(lr_fns: Mapping[str, Schedule], step) -> dict[str, Any]:
  """{group: lr at `step`} (works on Python ints and traced step counters)."""
  return {name: fn(step) for name, fn in lr_fns.items()}


# ------------------------------------------------------------------------------------------
# The optimiser
# ------------------------------------------------------------------------------------------


def build_optimizer(optim_cfg, params: PyTree, *, total_steps: int | None = None
                    ) -> tuple[optax.GradientTransformation, dict[str, Schedule]]:
  """(tx, lr_fns) for `params` (unboxed arrays or ShapeDtypeStructs; only paths/ranks used).

  The transformation is
    zero frozen grads -> clip by global norm -> per group AdamW(schedule, masked wd)
  wrapped in `apply_if_finite` / `MultiSteps` when configured. Group labels and the decay
  mask are recomputed from whatever tree `tx.init`/`tx.update` sees, so the same `tx` works
  for any tree with the same paths (e.g. abstract and concrete params).
  """
  names = group_names(optim_cfg)
  group_labels(optim_cfg, params)            # validate now: error names unmatched paths
  lr_fns = make_lr_fns(optim_cfg, total_steps=total_steps)
  labels_fn = lambda p: group_labels(optim_cfg, p)
  trainable_fn = lambda p: jax.tree.map(
      lambda lab: "frozen" if is_frozen(optim_cfg, lab) else "trainable", labels_fn(p))
  mask_fn = lambda p: decay_mask(optim_cfg, p)

  per_group = {}
  for name in names:
    if is_frozen(optim_cfg, name):
      per_group[name] = optax.set_to_zero()
    else:
      per_group[name] = optax.adamw(lr_fns[name], b1=float(optim_cfg.b1),
                                    b2=float(optim_cfg.b2), eps=float(optim_cfg.eps),
                                    weight_decay=float(optim_cfg.weight_decay), mask=mask_fn)
  parts = [optax.partition({"frozen": optax.set_to_zero(), "trainable": optax.identity()},
                           trainable_fn)]
  if float(optim_cfg.get("clip_norm", 0.0)) > 0:
    parts.append(optax.clip_by_global_norm(float(optim_cfg.clip_norm)))
  parts.append(optax.partition(per_group, labels_fn))
  tx = optax.chain(*parts)
  if int(optim_cfg.get("skip_nonfinite", 0)) > 0:
    tx = optax.apply_if_finite(tx, max_consecutive_errors=int(optim_cfg.skip_nonfinite))
  if int(optim_cfg.get("grad_accum_steps", 1)) > 1:
    tx = optax.MultiSteps(tx, every_k_schedule=int(optim_cfg.grad_accum_steps))
  return tx, lr_fns


def group_sizes(optim_cfg, params: PyTree) -> dict[str, int]:
  """Number of parameter values per group (for the start-of-run log)."""
  labels = jax.tree.leaves(group_labels(optim_cfg, params))
  sizes = {n: 0 for n in group_names(optim_cfg)}
  for lab, x in zip(labels, jax.tree.leaves(params)):
    sizes[lab] += math.prod(x.shape)
  return sizes
