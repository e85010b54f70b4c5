"""Zero-init equivalence of the paper form at T > 1 (issue 21 item 5).

DriveMVS with every branch on (`vectors_drivemvs`: PACV, prompt encoder, TCC refinements with
their temporal neighbourhood, the STD's temporal layers with the geometry-aware motion module),
initialised from MVSAnywhere's full-model vector weights with its new branches at their zero
init, run on clips of T = 2 and T = 4 frames, must compute what MVSAnywhere computes on each
frame alone: MVSAnywhere has no temporal path, and every temporal path of DriveMVS ends in a
zero-initialised projection (TCC `mono_sa` / `metric_sa` / `metric_ca` `proj`, the temporal
layers' `proj_out` and motion `fc2`), so at init frames must not see each other.

References: the `vectors` port of MVSAnywhere (itself checked against the PyTorch vectors in
test_full_model.py) run frame by frame at T = 1, and for T = 2 (frames = the file's two
samples) the PyTorch vectors themselves. Both with MVSAnywhere's per-frame heuristic range and
one refinement pass, with and without prompts. A control perturbs one zero-initialised
projection and checks that the clip's frames then do see each other (the test can fail).
"""
import pathlib

import jax
import ml_collections
import numpy as np
import pytest

from drivemvs_jax.convert import common
from drivemvs_jax.tools import parity

DATA = pathlib.Path(__file__).resolve().parents[1] / "data"
FULL_FILES = sorted(DATA.glob("full_model_*.safetensors"))
# With the reference in the clip's [B*T] batch layout every compared tensor was bitwise equal
# on this CPU (T = 2 and 4, with and without prompts; the errors are printed). The bounds are
# a few float32 ulps, for other XLA builds; a frame that saw another would be off by far more
# (the control below: > 1e-4 in depth). With the frames in other batch sizes (T = 4 against
# two batches of 2) the reduction order alone gave 1.4e-5 in the pass-1 cost volume.
DEPTH_RTOL = 1e-6
TOKEN_ATOL = 1e-6


@pytest.fixture(scope="module", params=FULL_FILES, ids=lambda p: p.stem)
def models(request):
  """(vector file, DriveMVS-at-zero-init converted, MVSAnywhere converted)."""
  vf = common.load_vector_file(request.param)
  return (vf, parity.convert_full_model(vf, as_drivemvs=True),
          parity.convert_full_model(vf, as_drivemvs=False))


def _forward(converted, batch, variables=None):
  cfg, conv_vars, _ = converted
  frozen = ml_collections.FrozenConfigDict(cfg)
  # pylint: disable-next=protected-access
  _, fn = parity._full_model_fn(parity._freeze(frozen), frozen, 1)
  return jax.tree.map(np.asarray, fn(conv_vars if variables is None else variables, batch))


def _frames(vf, prompts, seed):
  """The file's samples as a list of T = 1 frames ({key: [V, ...]}), then two more made from
  them (images brightened, sources swapped) so that T = 4 has four different frames."""
  batch = parity.full_model_batch(vf, prompts, seed=seed)
  frames = [{k: v[i, 0] for k, v in batch.items()} for i in range(batch["images"].shape[0])]
  extra = []
  for i, f in enumerate(frames):
    g = dict(f)
    if i % 2 == 0:
      g["images"] = np.clip(0.8 * f["images"] + 0.15, 0.0, 1.0).astype(np.float32)
    else:
      order = [0] + list(range(f["images"].shape[0] - 1, 0, -1))  # reference first
      g = {k: v[order] for k, v in f.items()}
    extra.append(g)
  return frames + extra


def _stack(frames, clip):
  """[B, T, ...] batch: `clip` B=1 clip of all frames (T = len), else B = len frames at T = 1."""
  keys = frames[0].keys()
  if clip:
    return {k: np.stack([f[k] for f in frames])[None] for k in keys}
  return {k: np.stack([f[k] for f in frames])[:, None] for k in keys}


# (name, getter of a [B, T, ...] array from a run's outputs)
def _compared(out):
  passes = out["aux"]["passes"]
  rows = {"cost_volume pass0": passes[0]["cost_volume"],
          "cost_volume pass1": out["aux"]["cost_volume"],
          "cv_tokens": out["aux"]["cv_tokens"],
          "depth_range pass0": passes[0]["depth_range"],
          "depth_range": out["depth_range"],
          "lowest_cost": out["aux"]["lowest_cost"]}
  for i in range(len(out["depth_scales"])):
    rows[f"depth s{i}"] = out["depth_scales"][i]
    rows[f"log_depth s{i}"] = out["log_depth_scales"][i]
    rows[f"sky_prob s{i}"] = out["sky_prob"][i]
    rows[f"logits s{i}"] = out["logits"][i]
  for j, (patch, cls) in enumerate(passes[-1]["cv_outputs"]):
    rows[f"cv_outputs {j} patch"] = patch
    rows[f"cv_outputs {j} cls"] = cls
  return rows


def _per_frame_reference(mvsa, frames):
  """MVSAnywhere on each frame alone: the T frames as a batch of T clips of one frame (the
  clip's B*T layout, so that XLA runs the same kernels on the same batch size)."""
  out = _forward(mvsa, _stack(frames, clip=False))
  rows = _compared(out)
  rows["overall_mask"] = out["aux"]["overall_mask"]
  return {k: np.swapaxes(v, 0, 1) for k, v in rows.items()}  # [1, T, ...]


def _max_errors(got_rows, ref_rows):
  errs = {}
  for k, ref in ref_rows.items():
    got = got_rows[k]
    assert got.shape == ref.shape, (k, got.shape, ref.shape)
    errs[k] = float(np.max(np.abs(got.astype(np.float64) - ref)))
  return errs


# T = 4 compiles a clip twice the length (about a minute each): the heavy run's.
@pytest.mark.parametrize("num_frames", [2, pytest.param(4, marks=pytest.mark.heavy)])
@pytest.mark.parametrize("prompts", ["none", "random"])
def test_clip_at_zero_init_equals_mvsanywhere_frame_by_frame(models, num_frames, prompts):
  vf, dmvs, mvsa = models
  seed = 21
  print(f"seed={seed}")
  frames = _frames(vf, prompts, seed)[:num_frames]
  assert len(frames) == num_frames
  out = _forward(dmvs, _stack(frames, clip=True))
  if prompts == "random":
    assert out["aux"]["metric_valid"].any()  # the prompt branches had something to say
  got = _compared(out)
  got["overall_mask"] = out["aux"]["overall_mask"]
  ref = _per_frame_reference(mvsa, frames)
  errs = _max_errors(got, ref)
  print(f"T={num_frames} prompts={prompts}: max abs errors " +
        ", ".join(f"{k} {v:.3g}" for k, v in errs.items()))
  np.testing.assert_array_equal(got["overall_mask"], ref["overall_mask"])
  for k, r in ref.items():
    if k == "overall_mask":
      continue
    if k.startswith(("cv_tokens", "cv_outputs", "cost_volume", "logits")):
      np.testing.assert_allclose(got[k], r, rtol=0, atol=TOKEN_ATOL, err_msg=k)
    elif k == "lowest_cost":
      # The plane index as a depth: the same plane unless two costs tie within float32.
      np.testing.assert_allclose(got[k], r, rtol=DEPTH_RTOL, err_msg=k)
    else:
      np.testing.assert_allclose(got[k], r, rtol=DEPTH_RTOL, atol=1e-6, err_msg=k)


@pytest.mark.parametrize("prompts", ["none", "random"])
def test_two_frame_clip_matches_the_pytorch_vectors(models, prompts):
  """T = 2 with the file's two samples as the clip's frames: every output and intermediate of
  the file against the PyTorch MVSAnywhere, with the parity tolerances (frame t = sample t)."""
  vf, dmvs, _ = models
  frames = _frames(vf, prompts, seed=0)[:2]
  out = _forward(dmvs, _stack(frames, clip=True))
  t = 2
  as_samples = jax.tree.map(
      lambda x: x.reshape((t, 1) + x.shape[2:]) if x.ndim >= 2 and x.shape[:2] == (1, t) else x,
      out)
  cfg, variables, report = dmvs
  run = parity.FullModelRun(vf, cfg, None, variables, report, _stack(frames, clip=True),
                            as_samples, parity.near_stationary(vf))
  parity.assert_checks(f"DriveMVS at zero init, T=2 clip (prompts={prompts})",
                       parity.full_model_checks(run))


# The two tests below run 4-frame clips, the program of the T = 4 equivalence: the heavy run's.
@pytest.mark.heavy
def test_temporal_layers_are_exactly_the_identity_at_init(models):
  """Inside the decoder: what each temporal layer returns is bit-for-bit what it received (its
  residual branch ends in zeros), at T = 4 with prompts."""
  vf, dmvs, _ = models
  out = _forward(dmvs, _stack(_frames(vf, "random", seed=3), clip=True))
  for p, rec in enumerate(out["aux"]["passes"]):
    dec = rec["decoder"]
    names = [k[:-len("_temporal")] for k in dec if k.endswith("_temporal")]
    assert sorted(names) == ["layer_3", "layer_4", "path_3", "path_4"]
    for name in names:
      np.testing.assert_array_equal(dec[name + "_temporal"], dec[name], err_msg=f"pass{p} {name}")


@pytest.mark.heavy
def test_control_a_nonzero_temporal_projection_mixes_the_frames(models):
  """The equivalence is not vacuous: with one temporal `proj_out` made nonzero, frame 0's depth
  changes when another frame of the clip changes (and not without)."""
  vf, dmvs, _ = models
  rng = np.random.default_rng(7)
  print("seed=7")
  variables = jax.tree.map(np.asarray, dmvs[1])
  params = variables["params"]
  kernel = params["decoder"]["temporal_2"]["proj_out"]["kernel"]
  assert not np.any(kernel)
  params["decoder"]["temporal_2"]["proj_out"]["kernel"] = (
      0.1 * rng.standard_normal(kernel.shape)).astype(np.float32)
  frames = _frames(vf, "none", seed=0)
  base = _forward(dmvs, _stack(frames, clip=True), variables)
  changed = list(frames)
  changed[3] = dict(frames[3], images=np.ascontiguousarray(frames[3]["images"][..., ::-1, :]))
  moved = _forward(dmvs, _stack(changed, clip=True), variables)
  assert np.max(np.abs(moved["depth"][0, 0] - base["depth"][0, 0])) > 1e-4
  # At zero init the same change leaves frame 0 exactly as it was.
  base0 = _forward(dmvs, _stack(frames, clip=True))
  moved0 = _forward(dmvs, _stack(changed, clip=True))
  np.testing.assert_array_equal(moved0["depth"][0, :3], base0["depth"][0, :3])
