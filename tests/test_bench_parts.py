"""bench/parts.py (the per-part roofline) on the `test` model at 64x96: the parts are found,
the standalone parts are the computations the forward ran, their FLOPs add up to the
forward's, the ridge rule, `--profile`, and the CLI's one-line errors."""

import contextlib
import io
import json

import flax.linen as nn
import jax
import numpy as np
import pytest

from bench import common
from bench import parts
from bench.__main__ import _abstract_variables, _model, synthetic_batch

# A bench tool's checks (about a minute of compiles): the heavy run's, beside bench/.
pytestmark = pytest.mark.heavy

HW = (64, 96)
SOURCES = 2
# The test variant has no prompt refiner (the release variants do).
EXPECTED_PARTS = set(parts.PARTS) - {"prompt_refiner"}


@pytest.fixture(scope="module")
def cli(tmp_path_factory):
  """One CLI run at T=2 measuring two cheap parts, with a profile and JSON (every part is
  still recorded: `recorded_calls`). Its recording, with the calls' outputs kept (the same
  compiled program: they are computed either way), serves the tests of the parts below."""
  tmp = tmp_path_factory.mktemp("parts")
  trace, out = tmp / "trace", tmp / "parts.json"
  stdout = io.StringIO()
  recorded = {}
  record_forward = parts.record_forward

  def spy(model, variables, batch, **kwargs):
    calls, depth = record_forward(model, variables, batch, **dict(kwargs, keep_outputs=True))
    recorded.update(model=model, variables=variables, batch=batch, calls=calls, depth=depth)
    return calls, depth

  with pytest.MonkeyPatch.context() as patch, contextlib.redirect_stdout(stdout):
    patch.setattr(parts, "record_forward", spy)
    rc = parts.main(["--variant", "test", "--hw", f"{HW[0]}x{HW[1]}", "--sources",
                     str(SOURCES), "--frames", "2", "--repeats", "1", "--parts",
                     "combiner.blocks,depth_decoding", "--profile", str(trace), "--json",
                     str(out)])
  return {"rc": rc, "table": stdout.getvalue(), "trace": trace, "recorded": recorded,
          "json": json.loads(out.read_text()) if out.exists() else None}


@pytest.fixture(scope="module")
def recorded(cli):
  """The parts' calls of the CLI's T=2 forward, with their outputs."""
  assert cli["rc"] == 0 and cli["recorded"]
  return cli["recorded"]


def _check_counts(count):
  """One merge per fuse block (4), each SA_m, the fuser, MaskSA_m and CA_m; the 6 CV blocks;
  4 temporal layers, 4 fusion blocks, 4 depth and 4 sky heads; 4 depth scales; once each for
  the rest. The test variant has no prompt refiner."""
  expected = dict.fromkeys(EXPECTED_PARTS, 1)
  expected.update({"combiner.merges": 16, "combiner.blocks": 6, "decoder.reassemble": 11,
                   "decoder.temporal": 4, "decoder.fusion": 4, "decoder.heads": 8,
                   "depth_decoding": 4})
  assert {p: n for p, n in count.items() if n} == expected


def test_every_part_is_found_t1(recorded):
  """At T=1 (traced only: which parts run does not need values; the parameters' shapes do
  not depend on T, so the T=2 variables serve)."""
  batch = synthetic_batch(HW, 1, SOURCES, seed=0)
  calls, depth = parts.record_forward(recorded["model"], recorded["variables"], batch,
                                      abstract=True)
  _check_counts({p: sum(c.part == p for c in calls) for p in parts.PARTS})
  assert depth.shape == (1, 1) + HW
  assert all(isinstance(a, jax.ShapeDtypeStruct) for c in calls for a in c.arrays)


def test_release_form_has_the_refiner_and_encodes_per_pass():
  """The release form (traced only): the prompt refiner is a part, and its prompt encoder
  runs through `encode` (the release's per-pass encoding), recorded as the same part."""
  model = _model("release_tiny", "float32")
  batch = synthetic_batch(HW, 1, SOURCES, seed=0)
  variables = nn.meta.unbox(_abstract_variables(model, batch))
  calls, _ = parts.record_forward(model, variables, batch, abstract=True)
  by_part = {p: [c.name for c in calls if c.part == p] for p in parts.PARTS}
  assert by_part["prompt_refiner"] == ["prompt_refiner"]
  assert by_part["prompt_encoder"] == ["prompt_encoder.encode"]
  assert len(by_part["depth_decoding"]) == 5  # 4 scales and the pre-refiner s0
  assert all(by_part.values())


def test_every_part_is_found_t2(recorded, cli):
  assert cli["rc"] == 0
  _check_counts(cli["json"]["configs"][0]["recorded_calls"])
  calls = recorded["calls"]
  _check_counts({p: sum(c.part == p for c in calls) for p in parts.PARTS})
  names = [c.name for c in calls]
  assert len(names) == len(set(names)) + 3  # only depth_decoding repeats its name
  assert np.all(np.isfinite(np.asarray(recorded["depth"])))


@pytest.mark.parametrize("name", ["combiner/metric_ca_0", "combiner/blocks_3",
                                  "decoder/temporal_1", "decoder/refinenet2",
                                  "decoder/output_convs_0", "depth_decoding"])
def test_standalone_part_reproduces_the_forward(recorded, name):
  """Each part is a pure function of its inputs: jitted alone on the recorded inputs it gives
  what it gave inside the forward, to float32 noise (XLA may fuse differently in the two:
  measured 0 with the suite's XLA options, 9e-8 of the output's scale for every part with
  XLA's default optimisations)."""
  call = next(c for c in recorded["calls"] if c.name == name)
  out = jax.jit(call.standalone())(call.variables(recorded["variables"]), call.arrays)
  got, want = jax.tree.leaves(out), jax.tree.leaves(call.output)
  assert len(got) == len(want)
  for g, w in zip(got, want):
    g, w = np.asarray(g, np.float64), np.asarray(w, np.float64)
    assert g.shape == w.shape
    scale = max(np.abs(w).max(), 1e-6)
    assert np.abs(g - w).max() <= 1e-6 * scale, (name, np.abs(g - w).max(), scale)


def test_a_different_input_changes_the_output(recorded):
  """The check above can fail: the standalone block on other inputs is not the recording."""
  call = next(c for c in recorded["calls"] if c.name == "combiner/blocks_3")
  arrays = [a + 0.1 for a in call.arrays]
  out = jax.jit(call.standalone())(call.variables(recorded["variables"]), arrays)
  assert np.abs(np.asarray(out) - np.asarray(call.output)).max() > 1e-3


def test_fuser_flops_closed_form(recorded):
  """fusers_0 is ReLU(Dense(Cm -> C)) on [B*T, 1+L, Cm]: 2 M K N matmul FLOPs exactly (M =
  B*T*(1+L), K = Cm, N = C); XLA adds the bias and ReLU (M N each) and nothing else."""
  call = next(c for c in recorded["calls"] if c.name == "combiner/fusers_0")
  (seq,) = call.arrays
  bt, l1, k = seq.shape
  n = call.module.features
  m = bt * l1
  assert l1 == 1 + (HW[0] // 16) * (HW[1] // 16)
  fn = call.standalone()
  variables = call.variables(recorded["variables"])
  jaxpr = jax.make_jaxpr(fn)(variables, call.arrays)
  assert common.matmul_flops(jaxpr) == 2 * m * k * n
  xla = common.flops(jax.jit(fn).lower(variables, call.arrays).compile())
  assert 2 * m * k * n <= xla <= 2 * m * k * n + 2 * m * n, (xla, 2 * m * k * n)


def test_parts_add_up_to_the_forward(recorded):
  """The matrix products of the parts are those of the whole forward but for the glue (the
  4x4 pose products, K inverses, positional-embedding interpolation): measured 0.999999 of
  the forward's for the test model; the parts may not exceed it."""
  model, variables, batch = recorded["model"], recorded["variables"], recorded["batch"]
  whole = common.matmul_flops(jax.make_jaxpr(
      lambda v, b: model.apply(v, b, train=False)["depth"])(variables, batch))
  total = sum(common.matmul_flops(jax.make_jaxpr(c.standalone())(c.variables(variables),
                                                                 c.arrays))
              for c in recorded["calls"])
  assert 0.999 * whole <= total <= whole * (1 + 1e-9), (total, whole)


def test_ridge_rule_on_synthetic_rows():
  peak_flops, peak_bw = 1e12, 1e11  # ridge: 10 FLOP / byte
  compute = parts.roofline(flops=2e9, nbytes=1e8, seconds=0.01, peak_flops=peak_flops,
                           peak_bw=peak_bw)  # 20 FLOP / byte
  memory = parts.roofline(flops=5e8, nbytes=1e8, seconds=0.01, peak_flops=peak_flops,
                          peak_bw=peak_bw)  # 5 FLOP / byte
  assert compute["bound"] == "compute" and memory["bound"] == "memory"
  assert compute["ridge"] == 10.0 and compute["intensity"] == 20.0
  assert compute["gflops_per_s"] == pytest.approx(200.0)
  assert compute["fraction_of_peak_flops"] == pytest.approx(0.2)
  assert compute["fraction_of_peak_bw"] == pytest.approx(0.1)
  at_ridge = parts.roofline(1e9, 1e8, 0.01, peak_flops, peak_bw)
  assert at_ridge["bound"] == "memory"  # compute only strictly above the ridge
  assert parts.roofline(1e9, 0.0, 0.01, peak_flops, peak_bw)["bound"] == "-"


def test_cli_profile_table_and_json(cli):
  """A non-empty profiler trace, the table, and JSON rows whose rates and bounds follow from
  their own numbers."""
  assert cli["rc"] == 0
  files = [p for p in cli["trace"].rglob("*") if p.is_file()]
  assert files and any(p.stat().st_size > 0 for p in files)
  table = cli["table"]
  assert parts.TABLE_HEADER in table and "| combiner.blocks |" in table
  assert "| not in the chosen parts |" in table and "| whole forward" in table
  result = cli["json"]
  peaks = result["peaks"]
  (config,) = result["configs"]
  assert [r["part"] for r in config["parts"]] == ["combiner.blocks", "depth_decoding"]
  ridge = peaks["flops_per_s"] / peaks["bytes_per_s"]
  for r in config["parts"] + [config["forward"]]:
    assert r["flops"] > 0 and r["bytes"] > 0 and r["seconds"] > 0
    assert r["gflops_per_s"] == pytest.approx(r["flops"] / r["seconds"] / 1e9)
    assert r["bound"] == ("compute" if r["flops"] / r["bytes"] > ridge else "memory")
  blocks, decode = config["parts"]
  # The 6 CV blocks are one computation (measured once), the 4 depth scales four.
  assert (blocks["calls"], blocks["distinct"]) == (6, 1)
  assert (decode["calls"], decode["distinct"]) == (4, 4)
  assert blocks["seconds"] == pytest.approx(6 * blocks["per_call"][0]["seconds"])
  assert blocks["flops"] == pytest.approx(6 * blocks["per_call"][0]["flops"])
  assert config["unattributed_seconds"] == pytest.approx(
      config["forward"]["seconds"] - sum(r["seconds"] for r in config["parts"]))


@pytest.mark.parametrize("argv, needle", [
    (["--parts", "decoder.nope"], "--parts 'decoder.nope': unknown decoder.nope; expected"),
    (["--variant", "huge"], "--variant 'huge': unknown huge; expected"),
    (["--hw", "480x641"], "--hw '480x641': expected HxW"),
    (["--sources", "two"], "--sources 'two': expected a comma list of positive integers"),
])
def test_cli_errors_are_one_line(argv, needle, capsys):
  assert parts.main(argv) == 2
  err = capsys.readouterr().err
  assert needle in err and len(err.strip().splitlines()) == 1, err
