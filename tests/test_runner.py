"""The runner: every cell runs once and is cached by content hash, a re-run resumes, results are
bit-identical in-process and in the process pool, a crashing cell is recorded while the rest
completes, and a controller that does not exist yet is reported as unavailable."""
from __future__ import annotations

import json
import textwrap
import time

import numpy as np
import pytest

from agents import registry
from agents.base import Controller
from agents.template import TemplateController
from bench.runner import cell_key, controller_code_version, run_suite
from bench.suite import load_suite
from plants.errors import BadInput


class Crashes(Controller):
    """Raises after a few samples: a controller with a bug."""

    name = "crashes"

    def __init__(self, ctx=None):
        self.n = 0

    def reset(self, batch_size):
        self.n = 0

    def step(self, sensors_v, reference_v=None):
        self.n += 1
        if self.n > 5:
            raise RuntimeError("boom at sample 6")
        return np.zeros((sensors_v.shape[0], 4))


@pytest.fixture(autouse=True)
def test_controllers():
    registry.register("template-test", TemplateController)
    registry.register("crashes", Crashes)
    yield
    registry._EXTRA.pop("template-test", None)
    registry._EXTRA.pop("crashes", None)


def suite_file(tmp_path, controllers="[none, template-test]", plants="[fir, perturbed:easy:1]",
               scenarios="[sim1, noise]", seconds=0.5, extra=""):
    p = tmp_path / "tiny.yaml"
    p.write_text(textwrap.dedent(f"""
        evaluation: {{seconds: {seconds}, warmup: 0.2}}
        grids:
          - controllers: {controllers}
            plants: {plants}
            scenarios: {scenarios}
            seeds: [0, 1]
        """) + extra)
    return p


def results_by_cell(run):
    return {json.dumps(r["cell"], sort_keys=True): r.get("result") for r in run.records}


def test_every_cell_runs_and_is_written_as_one_json_file(tmp_path):
    s = load_suite(suite_file(tmp_path))
    run = run_suite(s, tmp_path / "out", jobs=1, progress=False)
    assert len(run.records) == 2 * 2 * 2 * 2 and run.ran == 16 and run.count("ok") == 16
    files = sorted((tmp_path / "out" / "cells").glob("*.json"))
    assert len(files) == 16
    for f in files:
        rec = json.loads(f.read_text())
        assert rec["status"] == "ok"
        assert set(rec["result"]) >= {"controller", "plant", "scenario", "seed", "rms", "psd_peaks",
                                      "actuator_max_abs_v", "stable"}
    assert not list((tmp_path / "out").rglob(".*"))     # no temporary file left behind
    agg = json.loads((tmp_path / "out" / "results.json").read_text())
    assert agg["counts"] == {"ok": 16, "failed": 0, "unavailable": 0}
    # the template's feedback changes the signals: its cells are not the uncontrolled ones
    by = {(r["cell"]["controller"]["label"], r["cell"]["plant"], r["cell"]["scenario"], r["cell"]["seed"]): r["result"]
          for r in run.records}
    assert by[("template-test", "fir", "sim1", 0)]["rms"]["controlled"] != by[("none", "fir", "sim1", 0)]["rms"]["controlled"]


def test_a_rerun_with_a_warm_cache_runs_nothing_and_gives_the_same_records(tmp_path):
    s = load_suite(suite_file(tmp_path))
    first = run_suite(s, tmp_path / "out", jobs=1, progress=False)
    t0 = time.perf_counter()
    again = run_suite(load_suite(suite_file(tmp_path)), tmp_path / "out", jobs=2, progress=False)
    assert again.ran == 0 and again.cached == 16
    assert time.perf_counter() - t0 < 10
    assert results_by_cell(again) == results_by_cell(first)


def test_an_interrupted_run_resumes_with_only_the_missing_cells(tmp_path):
    s = load_suite(suite_file(tmp_path))
    run_suite(s, tmp_path / "out", jobs=1, progress=False)
    victims = sorted((tmp_path / "out" / "cells").glob("*.json"))[:3]
    for v in victims:
        v.unlink()            # as if the run had been killed before these cells finished
    again = run_suite(s, tmp_path / "out", jobs=1, progress=False)
    assert again.ran == 3 and again.cached == 13


def test_the_cache_key_changes_with_the_settings_and_the_seed(tmp_path):
    a = load_suite(suite_file(tmp_path, seconds=0.5)).cells[0]
    b = load_suite(suite_file(tmp_path, seconds=0.6)).cells[0]
    v = controller_code_version(a.controller)
    assert cell_key(a, v) == cell_key(a, v)
    assert cell_key(a, v) != cell_key(b, v)
    cells = load_suite(suite_file(tmp_path)).cells
    assert len({cell_key(c, controller_code_version(c.controller)) for c in cells}) == len(cells)
    assert cell_key(a, v) != cell_key(a, "another code version")


def test_results_are_bit_identical_in_process_and_in_the_process_pool(tmp_path):
    s = load_suite(suite_file(tmp_path, plants="[fir, rig]"))
    inline = run_suite(s, tmp_path / "a", jobs=1, progress=False)
    pooled = run_suite(s, tmp_path / "b", jobs=2, progress=False)
    assert pooled.ran == inline.ran == 16
    assert results_by_cell(inline) == results_by_cell(pooled)
    for fa in sorted((tmp_path / "a" / "cells").glob("*.json")):
        ra = json.loads(fa.read_text())
        rb = json.loads((tmp_path / "b" / "cells" / fa.name).read_text())
        assert json.dumps(ra["result"], sort_keys=True) == json.dumps(rb["result"], sort_keys=True)


def test_a_crashing_cell_is_recorded_as_failed_and_the_rest_completes(tmp_path):
    s = load_suite(suite_file(tmp_path, controllers="[none, crashes]", plants="[fir]", scenarios="[sim1]"))
    run = run_suite(s, tmp_path / "out", jobs=2, progress=False)
    status = {(r["cell"]["controller"]["label"], r["cell"]["seed"]): r["status"] for r in run.records}
    assert status == {("none", 0): "ok", ("none", 1): "ok", ("crashes", 0): "failed", ("crashes", 1): "failed"}
    failed = run.failed[0]
    assert "RuntimeError: boom at sample 6" in failed["error"] and "traceback" in failed
    assert list((tmp_path / "out" / "cells").glob("crashes__*.json"))
    again = run_suite(s, tmp_path / "out", jobs=1, progress=False)   # failures are retried, successes cached
    assert again.ran == 2 and again.cached == 2


def test_a_controller_not_written_yet_is_an_unavailable_cell_not_a_crash(tmp_path, monkeypatch):
    monkeypatch.setitem(registry.BUILTIN, "ghost", "agents.ghost_not_written_yet:Ghost")
    s = load_suite(suite_file(tmp_path, controllers="[none, ghost]", plants="[fir]", scenarios="[sim1]"))
    run = run_suite(s, tmp_path / "out", jobs=1, progress=False)
    assert run.count("ok") == 2 and run.count("unavailable") == 2 and not run.failed
    assert all("not available" in r["error"] for r in run.records if r["status"] == "unavailable")


def test_the_bench_command_exits_non_zero_after_a_failed_cell_and_writes_everything(tmp_path, capsys):
    from bench.cli import main

    p = suite_file(tmp_path, controllers="[none, crashes]", plants="[fir]", scenarios="[sim1]")
    with pytest.raises(SystemExit) as exc:
        main(["bench", str(p), "--out", str(tmp_path / "out"), "--leaderboard", str(tmp_path / "lb"), "--jobs", "1"])
    assert exc.value.code == 1
    assert "boom at sample 6" in capsys.readouterr().err
    assert (tmp_path / "lb" / "README.md").is_file() and (tmp_path / "out" / "results.json").is_file()
    assert "boom at sample 6" in (tmp_path / "lb" / "README.md").read_text()


def test_a_bad_suite_is_refused_with_exit_2_before_anything_runs(tmp_path, capsys):
    from bench.cli import main

    p = suite_file(tmp_path, scenarios="[sim1, nosie]")
    with pytest.raises(SystemExit) as exc:
        main(["bench", str(p), "--out", str(tmp_path / "out")])
    assert exc.value.code == 2
    assert f"{p}:6: unknown scenario 'nosie'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_bad_runner_arguments_are_refused(tmp_path):
    s = load_suite(suite_file(tmp_path))
    with pytest.raises(BadInput, match="--jobs"):
        run_suite(s, tmp_path / "out", jobs=0, progress=False)
    with pytest.raises(BadInput, match="--backend"):
        run_suite(s, tmp_path / "out", backend="slurm", progress=False)


def test_rerun_writes_one_recording_per_cell_and_reruns_cached_cells_without_one(tmp_path, monkeypatch):
    import sys
    import types

    calls = []
    fake = types.ModuleType("bench.recording")

    def record_evaluation(ev, path):
        calls.append(path)
        open(path, "wb").write(b"rrd")
    fake.record_evaluation = record_evaluation
    s = load_suite(suite_file(tmp_path, plants="[fir]", scenarios="[sim1]"))
    run_suite(s, tmp_path / "out", jobs=1, progress=False)               # cells cached, no recordings
    monkeypatch.setitem(sys.modules, "bench.recording", fake)
    run = run_suite(s, tmp_path / "out", jobs=1, rerun_dir=tmp_path / "rrd", progress=False)
    assert run.ran == 4 and len(calls) == 4 and len(list((tmp_path / "rrd").glob("*.rrd"))) == 4
    again = run_suite(s, tmp_path / "out", jobs=1, rerun_dir=tmp_path / "rrd", progress=False)
    assert again.ran == 0 and len(calls) == 4


def test_rerun_without_the_recording_module_is_refused_before_anything_runs(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "bench.recording", None)   # import fails, as in a version without it
    s = load_suite(suite_file(tmp_path))
    with pytest.raises(BadInput, match="--rerun needs bench.recording"):
        run_suite(s, tmp_path / "out", jobs=1, rerun_dir=tmp_path / "rrd", progress=False)
    assert not (tmp_path / "out").exists()


def test_a_controllers_cache_key_follows_its_own_agents_modules_only():
    from bench.runner import ROOT, _module_file, agents_closure
    from bench.suite import ControllerSpec

    rel = lambda files: {str(p.relative_to(ROOT)) for p in files}  # noqa: E731
    none = rel(agents_closure([_module_file("agents.base")]))
    template = rel(agents_closure([_module_file("agents.template")]))
    assert {"agents/base.py", "agents/registry.py"} <= none
    assert "agents/template.py" in template and "agents/template.py" not in none
    assert controller_code_version(ControllerSpec("none", "none")) != controller_code_version(
        ControllerSpec("template-test", "template-test"))


def test_a_train_controller_is_retrained_once_per_training_seed_and_evaluated_from_its_checkpoint(tmp_path, monkeypatch):
    """The training step is faked (a seeded random actor) so that the test is fast; the real one runs
    ``avcbench train AGENT --plant P --steps N --seed S --out CKPT``."""
    import torch

    import bench.runner as runner
    from agents.mlp import ActorMLP, save_actor

    jobs = []

    def fake_train(job):
        jobs.append(job)
        torch.manual_seed(job["seed"])
        save_actor(job["out"], ActorMLP(hidden=(8,), action_scale_v=0.05), job["train"]["agent"], {"fake": True})
        return {"ok": True, "wall_s": 0.0}

    monkeypatch.setattr(runner, "train_job", fake_train)
    monkeypatch.setattr(runner, "training_status", lambda: None)
    p = tmp_path / "t.yaml"
    p.write_text(textwrap.dedent("""
        evaluation: {seconds: 0.5, warmup: 0.2}
        define:
          mine: {train: {agent: ddpg, plant: fir, steps: 10, seeds: [0, 1]}}
        grids:
          - {controllers: [mine], plants: [fir], scenarios: [sim1]}
        """))
    monkeypatch.setattr("bench.suite.training_status", lambda: None)
    s = load_suite(p)
    run = run_suite(s, tmp_path / "out", jobs=1, progress=False)
    assert [j["seed"] for j in jobs] == [0, 1] and {j["train"]["steps"] for j in jobs} == {10}
    assert run.count("ok") == 2 and {r["cell"]["train_seed"] for r in run.records} == {0, 1}
    a, b = (r["result"]["rms"]["controlled"] for r in run.records)
    assert a != b                                   # two trainings, two different policies
    again = run_suite(s, tmp_path / "out", jobs=1, progress=False)
    assert len(jobs) == 2 and again.ran == 0        # checkpoints and cells both cached


def test_the_training_cache_key_covers_the_agents_sources(monkeypatch):
    """A suite's cached training is reused only while the code that trains is the same: the key hashes
    agents/ (the algorithms), not only bench/, deploy/ and the plants."""
    from bench import runner

    seen = []
    monkeypatch.setattr(runner, "_TRAIN_VERSION", None)
    monkeypatch.setattr(runner, "_BASE_VERSION", "base")     # both restored after the test
    monkeypatch.setattr(runner, "_hash_files", lambda h, files: seen.extend(files))
    runner._train_code_version()
    names = {(p.parent.name, p.name) for p in seen}
    assert ("agents", "ddpg.py") in names and ("agents", "rl_common.py") in names
