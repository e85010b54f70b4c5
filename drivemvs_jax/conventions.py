"""The project's conventions, written once (DESIGN.md §2).

Axis letters used in every docstring and shape annotation:

  B  batch (clips)            T  frames of a clip
  V  views of one frame (view 0 = reference, 1..N = sources)
  N  number of source views   D  depth planes (hypotheses)
  H, W  pixels                C  channels
  L  tokens                   P  points (LiDAR)

Arrays are channels-last. Poses are 4x4 `a_T_b`: `p_a = a_T_b @ p_b` (column vectors); the
batch carries `cam_T_world` (extrinsics). Camera frames are OpenCV (x right, y down,
z forward). Metres everywhere. `K` is 3x3 in pixels of the image it describes; resizing or
cropping changes the image and `K` together (`geometry.cameras`). Pixel (x, y) has its centre
at (x + 0.5, y + 0.5), as in MVSAnywhere. Images are float32 RGB in [0, 1]; ImageNet
normalisation happens inside the model. Depth and prompts are float32 metres with 0 meaning
invalid; functions that consume them also take (or derive) an explicit boolean mask. The only
sentinel is the paper's -1 in the absolute cost of the PACV, made in one function
(`models.cost_volume`).
"""

from __future__ import annotations

# Pixel-centre offset: pixel index i covers [i, i+1) and has its centre at i + 0.5.
PIXEL_CENTER_OFFSET = 0.5

# ImageNet statistics (RGB order) applied inside the model to [0,1] images.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# Normalised log depth is clipped to [eps, 1 - eps] before the logit (DESIGN §2).
LOGIT_CLIP_EPS = 1e-3

# MVSAnywhere's projection guard: z' + eps is the projected depth; |z'| <= eps divides by 1.
PROJECTION_EPS = 1e-8

# Ground truth is valid above this depth in evaluation (MVSAnywhere / DVMVS protocol).
EVAL_MIN_DEPTH = 0.5

# Test-time depth range from prompts: (0.5 * q02, 2 * q98) clamped to this interval (DESIGN §6).
PROMPT_RANGE_CLAMP = (0.5, 250.0)
