#!/usr/bin/env bash
# One-shot accelerator check (bench/accelerator_check.py): reference-vector parity, forward
# latency, train steps and peak memory in one table. Nothing is downloaded.
#
#   bash bench/accelerator_check.sh [--full] [--json OUT.json] [--sections ...] [--budget ...]
#
# On a GPU or TPU host it measures the paper's sizes within about 8 minutes; on CPU it runs the
# same sections at reduced sizes (--full: the accelerator sizes anyway). Exit status 0, 1 when
# parity fails, 2 for bad arguments. PYTHON selects the interpreter (default: the repository's
# .venv, else python3).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
python="${PYTHON:-}"
if [[ -z "$python" ]]; then
  if [[ -x .venv/bin/python ]]; then python=.venv/bin/python; else python=python3; fi
fi
backend="$("$python" -c 'import jax; print(jax.default_backend())')"
preset=accelerator
[[ "$backend" == cpu ]] && preset=cpu
echo "accelerator_check: backend $backend, preset $preset (--full: accelerator sizes)" >&2
exec "$python" -m bench.accelerator_check --preset "$preset" "$@"
