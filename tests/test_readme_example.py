"""The README's own-drive worked example, run as written (issue 19).

The code block after "A worked example that runs as is" is read from README.md and run line
by line with bash, `python` being this environment's interpreter; the only change is its
scratch root `/tmp/` moved into the test's temporary folder (a test writes nowhere else). It
turns an exported synthetic clip into a plain image folder + poses + intrinsics + LiDAR with
`make_clip folder` and predicts it with the densification baseline (no model to compile).
"""

from __future__ import annotations

import json
import os
import pathlib
import re
import shlex
import subprocess
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
MARKER = "A worked example that runs as is"


def _example_commands() -> list[str]:
  """The worked example's commands (continuation lines joined), as the README has them."""
  text = (ROOT / "README.md").read_text()
  assert MARKER in text, f"README.md lost its '{MARKER}' paragraph"
  block = re.search(r"```bash\n(.*?)```", text[text.index(MARKER):], re.S)
  assert block, "no bash block after the worked-example paragraph"
  joined = block.group(1).replace("\\\n", " ")
  return [line.strip() for line in joined.splitlines()
          if line.strip() and not line.strip().startswith("#")]


def test_the_readme_own_drive_example_runs_as_written(tmp_path):
  commands = _example_commands()
  assert [shlex.split(c)[:3] for c in commands] == [
      ["python", "-m", "drivemvs_jax.data.synthetic"],
      ["python", "-m", "drivemvs_jax.data.make_clip"],
      ["python", "-m", "drivemvs_jax.predict"]], commands
  scratch = f"{tmp_path}/"
  env = dict(os.environ)
  env["PATH"] = os.pathsep.join([str(pathlib.Path(sys.executable).parent), env["PATH"]])
  env["JAX_PLATFORMS"] = "cpu"
  for command in commands:
    proc = subprocess.run(["bash", "-c", command.replace("/tmp/", scratch)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, (command, proc.stdout[-2000:], proc.stderr[-3000:])

  # The README's sizes: 8 frames at 96x128; every frame predicted, finite, non-negative.
  clip, out = tmp_path / "mine", tmp_path / "mine_depth"
  assert (clip / "clip.json").is_file()
  assert len(list((clip / "images").iterdir())) == 8
  summary = json.loads((out / "predict.json").read_text())
  assert summary["frames"] == 8, summary
  for f in range(8):
    depth = np.load(out / "depth" / f"{f:06d}.npy")
    assert depth.shape == (96, 128) and np.all(np.isfinite(depth)) and np.all(depth >= 0)
    assert (depth > 0).mean() > 0.5
