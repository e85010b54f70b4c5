"""Prompt modes: which views of a clip keep their LiDAR prompt (the release's PROMPT_MODES).

* `both`     every view keeps its prompt;
* `cur_only` only the reference view (view 0) keeps it;
* `src_only` only the source views keep theirs (the reference frame then gets metric cues
  only through prompts transferred from its sources, `geometry.prompt_transfer`);
* `none`     no view keeps one.

Training draws one mode per clip (`data.prompt_modes`, default the release's 40/20/20/20);
evaluation applies one mode to every clip (`eval.prompt_mode`, or `all` for one row per mode).
The mode `none` subsumes the paper's metric modality dropout and `cur_only` / `src_only` the
earlier per-clip availability rule (docs/DECISIONS.md).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

PROMPT_MODES = ("both", "cur_only", "src_only", "none")
EVAL_PROMPT_MODES = PROMPT_MODES + ("all",)


def check_mode(mode: str, what: str = "prompt mode") -> str:
  """`mode` if it is one of PROMPT_MODES, else a ValueError naming `what` and the choices."""
  if mode not in PROMPT_MODES:
    raise ValueError(f"{what}={mode!r}: expected one of {', '.join(PROMPT_MODES)}")
  return mode


def eval_modes(mode: str, what: str = "eval.prompt_mode") -> tuple[str, ...]:
  """The modes an evaluation runs: `all` -> every mode, else the one mode (checked)."""
  if mode == "all":
    return PROMPT_MODES
  return (check_mode(mode, what),)


def mode_probabilities(probs: Mapping[str, float] | Any) -> np.ndarray:
  """`[4]` probabilities in PROMPT_MODES order from a {mode: weight} mapping (normalised).

  Unknown keys and negative or all-zero weights are errors naming the key.
  """
  weights = dict(probs.items()) if hasattr(probs, "items") else dict(probs)
  unknown = sorted(set(weights) - set(PROMPT_MODES))
  if unknown:
    raise ValueError(f"data.prompt_modes: unknown mode(s) {unknown}; expected keys among "
                     f"{', '.join(PROMPT_MODES)}")
  p = np.array([float(weights.get(m, 0.0)) for m in PROMPT_MODES], np.float64)
  if np.any(p < 0) or not np.isfinite(p).all() or p.sum() <= 0:
    raise ValueError(f"data.prompt_modes={weights}: weights must be finite, >= 0 and not all 0")
  return p / p.sum()


def sample_prompt_mode(rng: np.random.Generator, probs: Mapping[str, float] | Any) -> str:
  """One mode drawn with `probs` (one uniform draw from `rng`)."""
  p = mode_probabilities(probs)
  idx = int(np.searchsorted(np.cumsum(p), rng.random() * p.sum(), side="right"))
  return PROMPT_MODES[min(idx, len(PROMPT_MODES) - 1)]


def view_keep_mask(mode: str, num_views: int) -> np.ndarray:
  """`[V]` bool: which views keep their prompt under `mode` (view 0 = reference)."""
  check_mode(mode)
  keep = np.ones(num_views, bool)
  if mode in ("src_only", "none"):
    keep[0] = False
  if mode in ("cur_only", "none"):
    keep[1:] = False
  return keep


def apply_prompt_mode(prompt: np.ndarray, mode: str, view_axis: int = -3) -> np.ndarray:
  """A copy of `prompt` (`[..., V, ..., H, W]`, views on `view_axis`) with the dropped views'
  prompts set to 0 (= no return)."""
  prompt = np.asarray(prompt)
  axis = view_axis % prompt.ndim
  keep = view_keep_mask(mode, prompt.shape[axis])
  shape = [1] * prompt.ndim
  shape[axis] = -1
  return np.where(keep.reshape(shape), prompt, np.zeros((), prompt.dtype))


def modes_in(names: Sequence[str]) -> tuple[str, ...]:
  """The modes among `names`, in PROMPT_MODES order (for tables)."""
  return tuple(m for m in PROMPT_MODES if m in set(names))


__all__ = ["EVAL_PROMPT_MODES", "PROMPT_MODES", "apply_prompt_mode", "check_mode", "eval_modes",
           "mode_probabilities", "modes_in", "sample_prompt_mode", "view_keep_mask"]
