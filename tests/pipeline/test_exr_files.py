"""The OpenEXR decoder (data/sources/base.read_exr) on files written by the OpenEXR library
itself (the `openexr` package, in the [test] extra), not by our own writer."""

import numpy as np
import pytest

from drivemvs_jax.data.sources import base

OpenEXR = pytest.importorskip("OpenEXR")
SEED = 20261220


@pytest.mark.parametrize("compression", ["NO", "RLE", "ZIPS", "ZIP"])
def test_files_of_the_openexr_library_decode_exactly(tmp_path, compression):
  rng = np.random.default_rng(SEED)
  # Smooth depth, as a renderer writes it: the library stores a chunk raw when compressing it
  # does not pay (random floats), so the data must compress for the decoders to be exercised.
  # 37 rows: ZIP's 16-line chunks end on a partial chunk; RLE sees runs of one value.
  rows, cols = np.mgrid[0:37, 0:23].astype(np.float32)
  depth = 4.0 + 0.5 * rows               # constant along a row, a step at column 15
  depth[:, 15:] += 10.0
  depth[:5] = np.inf                      # MVS-Synth's sky
  depth[10:14, 3:20] = 12.5
  depth[20, rng.integers(0, 23, 4)] = rng.uniform(1.0, 80.0, 4).astype(np.float32)
  half = (0.125 * rows - 2.0 * (cols > 7)).astype(np.float16)
  path = tmp_path / f"{compression}.exr"
  header = {"compression": getattr(OpenEXR, f"{compression}_COMPRESSION"),
            "type": OpenEXR.scanlineimage}
  OpenEXR.File(header, {"Y": depth, "H": half}).write(str(path))
  channels = base.read_exr(path)
  assert path.stat().st_size < depth.nbytes + half.nbytes or compression == "NO"  # compressed
  assert sorted(channels) == ["H", "Y"], f"seed {SEED}"
  np.testing.assert_array_equal(channels["Y"], depth, err_msg=f"seed {SEED}")
  assert channels["H"].dtype == np.float32
  np.testing.assert_array_equal(channels["H"], half.astype(np.float32), err_msg=f"seed {SEED}")


def test_a_piz_file_of_the_openexr_library_is_refused_by_name(tmp_path):
  path = tmp_path / "piz.exr"
  header = {"compression": OpenEXR.PIZ_COMPRESSION, "type": OpenEXR.scanlineimage}
  OpenEXR.File(header, {"Y": np.ones((8, 8), np.float32)}).write(str(path))
  with pytest.raises(base.DataError, match=r"piz\.exr.*PIZ"):
    base.read_exr(path)
