"""``--backend ray`` runs the same cells as Ray tasks on a local Ray instance started here, and the
results are identical to the local backend's. Skipped when Ray is not installed (``avcbench[ray]``)."""
from __future__ import annotations

import json
import textwrap

import pytest

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'avcbench[ray]')")

from bench.runner import run_suite  # noqa: E402
from bench.suite import load_suite  # noqa: E402


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
    yield
    ray.shutdown()


def test_ray_and_local_backends_give_identical_results_for_single_and_batched_cells(tmp_path, local_ray):
    p = tmp_path / "s.yaml"
    p.write_text(textwrap.dedent("""
        evaluation: {seconds: 0.5, warmup: 0.2}
        grids:
          - controllers: [none, fxlms]
            plants: [fir, rig]
            scenarios: [sim1]
            seeds: [0, 1]
          - controllers: [fxlms]              # a batched run: one Ray task, one record per member
            plants: [{perturbed: easy, members: 2, batch: true}]
            scenarios: [sim1]
        """))
    suite = load_suite(p)
    on_ray = run_suite(suite, tmp_path / "ray", backend="ray", jobs=2, progress=False)
    local = run_suite(suite, tmp_path / "local", backend="local", jobs=2, progress=False)
    assert ray.is_initialized()                    # the runner reused the instance, did not shut it down
    assert on_ray.ran == local.ran == len(suite.cells)
    by = lambda run: {json.dumps(r["cell"], sort_keys=True): (r["status"], r.get("result"), r.get("error"))  # noqa: E731
                      for r in run.records}
    assert by(on_ray) == by(local)
    files = sorted(f.name for f in (tmp_path / "ray" / "cells").glob("*.json"))
    assert files == sorted(f.name for f in (tmp_path / "local" / "cells").glob("*.json"))
    again = run_suite(suite, tmp_path / "ray", backend="ray", jobs=2, progress=False)
    assert again.ran == 0 and again.cached == len(suite.cells)
