"""Run a suite's cells, cached by content hash, on both cores (or on Ray), one JSON file per cell.

Output folder (``--out``, default ``runs/bench/SUITE``)::

    cells/<slug>-<key16>.json      one record per cell, written atomically when the cell ends
    cells/<slug>-<key16>.psd.npz   its Welch PSDs (uncontrolled/controlled, 0-200 Hz), for figures
    checkpoints/...                 policies retrained by the suite (``train`` controllers)
    results.json                    the aggregate: every cell record of this suite, in suite order

A record: ``{"key", "status": "ok" | "failed" | "unavailable", "cell": {...}, "result": <the
contract's evaluate JSON, ok only>, "error": str, "wall_s": float, "cpu_s": float, "code_version": str}``.

The cache key is the SHA-256 of the cell (controller spec, training seed, plant, scenario, seed,
evaluation settings) and the *code version*: a hash of the package sources that evaluation runs
(``plants/``, ``bench/evaluate.py``, ``bench/metrics.py``), the shipped data (``plants/data``), the
controller's own ``agents`` modules and every ``agents`` module they import, its policy/checkpoint or
external module, and the versions of python, numpy, scipy, torch, control and filterpy. A cell whose record with the same key says ``ok`` is not run again,
so an interrupted run resumes where it stopped; failed and unavailable cells are always retried.

Batched perturbed members (suite entries with ``batch:``): the cells of one batched run (same
controller, training seed, scenario, evaluation settings and ``BatchSpec``) go to one worker as one
job, ``evaluate(controller, plant="perturbed:TIER", seed=FIRST, batch=N)`` (row r: member FIRST + r,
exciter seed FIRST + r), and come back as one record per member, in the same format, with
``batch_wall_s`` (the run's wall time; ``wall_s``/``cpu_s`` are the run's divided by N). A run is
cached per member but repeated as a whole when any member is missing.

Simulation-vs-experiment cells (``sim_vs_experiment:``) call ``bench.sim2real.sim_vs_experiment``;
their record's ``result`` is the rig run's, and ``sim_vs_experiment`` holds the NMSE of the sensor and
actuator signals (fractions) and the simulation's result.

Workers: ``concurrent.futures.ProcessPoolExecutor(jobs)`` (fork start on Linux, one torch thread per
worker) or Ray tasks (``backend="ray"``: ``ray.init(address=$RAY_ADDRESS)``, a local instance when
unset). Workers return records and the driver writes the files, so a cluster's workers need no shared
folder (retrained checkpoints and ``--rerun`` recordings excepted: those are paths).
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import re
import subprocess
import sys
import time
import traceback
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.suite import Cell, ControllerSpec, Suite, TrainSpec, training_status
from plants.errors import BadInput
from plants.fileio import atomic_path, atomic_save_npz, atomic_write_json, make_folder

ROOT = Path(__file__).resolve().parent.parent
PSD_MAX_HZ = 200.0
UNAVAILABLE_MARKERS = ("not available", "no shipped policy")


# ---------------------------------------------------------------- code version

def _hash_files(h, paths) -> None:
    for p in sorted(paths):
        h.update(str(p.relative_to(ROOT)).encode() + b"\0")
        h.update(p.read_bytes())
        h.update(b"\0")


_BASE_VERSION: str | None = None


def base_code_version() -> str:
    """Hash of what every evaluation runs whatever the controller: ``plants/`` sources and shipped
    data, ``bench/evaluate.py`` and ``bench/metrics.py``, and the library versions."""
    global _BASE_VERSION
    if _BASE_VERSION is None:
        from importlib.metadata import PackageNotFoundError, version

        h = hashlib.sha256()
        files = [p for p in (ROOT / "plants").rglob("*.py") if "__pycache__" not in p.parts]
        files += [ROOT / "bench" / "evaluate.py", ROOT / "bench" / "metrics.py"]
        files += [p for p in (ROOT / "plants" / "data").rglob("*") if p.is_file()]
        _hash_files(h, files)
        libs = {"python": platform.python_version()}
        for lib in ("numpy", "scipy", "torch", "control", "filterpy"):
            try:
                libs[lib] = version(lib)
            except PackageNotFoundError:
                libs[lib] = None
        h.update(json.dumps(libs, sort_keys=True).encode())
        _BASE_VERSION = h.hexdigest()
    return _BASE_VERSION


def _agents_file(module: str) -> Path | None:
    parts = module.split(".")
    if parts[0] != "agents":
        return None
    base = ROOT.joinpath(*parts)
    for cand in (base.with_suffix(".py"), base / "__init__.py"):
        if cand.is_file():
            return cand
    return None


def agents_closure(files) -> list:
    """``files`` plus every ``agents`` module they import, transitively (read from the source's
    import statements, including imports inside functions), so that a controller's cache key moves
    with its own code and not with the code of unrelated controllers."""
    import ast

    seen: set = set()
    todo = [Path(f) for f in files if f is not None]
    for m in ("agents", "agents.base", "agents.registry"):   # what evaluate() itself imports
        todo.append(_agents_file(m))
    while todo:
        f = todo.pop()
        if f is None or f in seen or not f.is_file():
            continue
        seen.add(f)
        try:
            tree = ast.parse(f.read_text(encoding="utf-8"))
        except (SyntaxError, UnicodeDecodeError):
            continue
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                mod = node.module or ""
                if node.level:   # relative import: from the file's package, level-1 packages up
                    pkg = _module_name(f).split(".")
                    if f.name != "__init__.py":
                        pkg = pkg[:-1]
                    pkg = pkg[:len(pkg) - (node.level - 1)]
                    mod = ".".join(pkg + ([mod] if mod else []))
                names = [mod] + [f"{mod}.{a.name}" for a in node.names]
            for name in names:
                todo.append(_agents_file(name))
    return sorted(seen)


def _module_name(path: Path) -> str:
    try:
        rel = path.resolve().relative_to(ROOT)
    except ValueError:
        return path.stem
    parts = list(rel.with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def controller_code_version(spec: ControllerSpec, checkpoint: Path | None = None) -> str:
    """Base code version plus the controller's own files: its ``agents`` modules and what they import,
    its shipped policy or checkpoint, or its external module (and distribution version)."""
    from agents import registry

    h = hashlib.sha256(base_code_version().encode())
    data: list = []      # non-source files (policies, checkpoints)
    sources: list = []   # python modules whose agents imports are followed
    name = spec.name
    if checkpoint is not None:
        data.append(Path(checkpoint))
        sources.append(_agents_file("agents.mlp"))
    elif name in registry._EXTRA:
        sources.append(_module_file(getattr(registry._EXTRA[name], "__module__", None)))
    elif name in registry.BUILTIN:
        sources.append(_module_file(registry.BUILTIN[name].partition(":")[0]))
    elif name in registry.POLICIES:
        data.append(registry.policy_path(name))
        sources.append(_agents_file("agents.mlp"))
    elif name in registry._external():
        ep = registry._external()[name]
        sources.append(_module_file(ep.module))
        h.update(f"{ep.dist.name if ep.dist else ''}=={ep.dist.version if ep.dist else ''}".encode())
    elif name and Path(name).is_file():
        data.append(Path(name))
        sources.append(_agents_file("agents.mlp"))
    for f in agents_closure([x for x in sources if x is not None]):
        h.update(str(f).encode() + b"\0" + f.read_bytes() + b"\0")
    for f in data:
        if f is not None and f.is_file():
            h.update(f.read_bytes())
    return h.hexdigest()


def _module_file(module: str | None) -> Path | None:
    import importlib.util

    if not module:
        return None
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        return None
    return Path(spec.origin) if spec and spec.origin and spec.origin != "built-in" else None


def cell_key(cell: Cell, code_version: str) -> str:
    """SHA-256 over the cell's description and the code version (the cache key)."""
    doc = {"cell": cell.describe(), "code_version": code_version}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def slug(desc: dict) -> str:
    """A readable file-name stem for a cell description (``Cell.describe()``)."""
    t = f"-t{desc['train_seed']}" if desc.get("train_seed") is not None else ""
    raw = f"{desc['controller']['label']}{t}__{desc['plant']}__{desc['scenario']}__s{desc['seed']}"
    return re.sub(r"[^A-Za-z0-9_.@+=-]+", "-", raw)[:150]


def record_stem(record: dict) -> str:
    """The file stem of a record in ``cells/``: slug plus the first 16 hex digits of the key."""
    return f"{slug(record['cell'])}-{record['key'][:16]}"


# ---------------------------------------------------------------- the worker side

def _limit_threads() -> None:
    """One thread per worker: the environment variables make a torch imported later start with one
    intra-op thread (importing torch here would cost seconds per worker); a torch already imported
    (fork from a parent that had it) is set directly."""
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["MKL_NUM_THREADS"] = "1"
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def _psd_arrays(ev, row: int = 0) -> dict:
    from bench import metrics

    n0 = ev.warmup_samples
    fs = 1000.0 if not ev.results else ev.results[0]["fs"]
    f, pu = metrics.psd(ev.uncontrolled.sensors[row, n0:], fs)
    _, pc = metrics.psd(ev.controlled.sensors[row, n0:], fs)
    sel = f <= PSD_MAX_HZ
    return {"freqs_hz": f[sel], "uncontrolled_v2_hz": pu[sel], "controlled_v2_hz": pc[sel]}


def run_cell(job: dict) -> dict:
    """Evaluate one cell (a plain-dict job, picklable for process pools and Ray). Never raises:
    a crash becomes ``status: failed`` with the error; a controller missing in this version becomes
    ``status: unavailable``. Returns the record plus ``_psd`` arrays (not written to JSON)."""
    _limit_threads()
    from bench.evaluate import evaluate

    c = job["cell"]
    t0, cpu0 = time.perf_counter(), time.process_time()
    record = {"key": job["key"], "cell": c, "code_version": job["code_version"]}
    try:
        name = job.get("checkpoint") or c["controller"]["name"]
        with warnings.catch_warnings(record=True) as caught:   # numeric warnings of a diverging loop
            warnings.simplefilter("always", RuntimeWarning)
            if c.get("sim_vs_experiment"):
                from bench.sim2real import sim_vs_experiment

                cmp = sim_vs_experiment(name, sim_plant=c["sim_vs_experiment"], scenario=c["scenario"],
                                        seconds=c["evaluation"]["seconds"], warmup=c["evaluation"]["warmup"],
                                        seed=c["seed"], model=c["controller"]["model"] or c["evaluation"]["model"])
                record["sim_vs_experiment"] = {k: cmp[k] for k in ("sim_plant", "sensor_nmse", "actuator_nmse",
                                                                   "simulation")}
                ev = None
            else:
                ev = evaluate(name, plant=c["plant"], scenario=c["scenario"], seconds=c["evaluation"]["seconds"],
                              warmup=c["evaluation"]["warmup"], seed=c["seed"], batch=1,
                              model=c["controller"]["model"] or c["evaluation"]["model"],
                              options=_options(c["controller"]["options"]))
        if caught:
            record["warnings"] = sorted({f"{w.category.__name__}: {w.message}" for w in caught})[:5]
        record["status"] = "ok"
        if ev is None:                        # simulation vs experiment: the rig run's result, no PSD file
            record["result"] = cmp["experiment"]
        else:
            record["result"] = ev.results[0]
            record["_psd"] = _psd_arrays(ev)
        if job.get("rerun") and ev is not None:
            from bench.recording import record_evaluation

            record_evaluation(ev, job["rerun"])
    except BadInput as exc:
        msg = str(exc)
        record["status"] = "unavailable" if any(m in msg for m in UNAVAILABLE_MARKERS) else "failed"
        record["error"] = f"BadInput: {msg}"
    except Exception as exc:  # noqa: BLE001 - a crashing cell is recorded, the suite goes on
        record["status"] = "failed"
        record["error"] = f"{type(exc).__name__}: {exc}"
        record["traceback"] = traceback.format_exc(limit=8)
    record["wall_s"] = round(time.perf_counter() - t0, 3)
    record["cpu_s"] = round(time.process_time() - cpu0, 3)   # this worker's CPU time: a load-free cost
    return record


def run_batch(job: dict) -> list:
    """Evaluate the members of one batched run (``job["cells"]``: their descriptions, consecutive
    members of one tier) in one closed loop; one record per member, in member order, each as
    ``run_cell`` would write it. Never raises: a crash fails every member with the error."""
    _limit_threads()
    from bench.evaluate import evaluate

    cells, keys = job["cells"], job["keys"]
    c = cells[0]
    b = c["batch"]
    t0, cpu0 = time.perf_counter(), time.process_time()
    records = [{"key": k, "cell": cc, "code_version": job["code_version"]} for k, cc in zip(keys, cells)]
    rows = [int(cc["plant"].rsplit(":", 1)[1]) - b["first"] for cc in cells]
    shared: dict = {}
    try:
        if sorted(rows) != list(range(b["size"])) or any(cc["seed"] != b["first"] + r for cc, r in zip(cells, rows)):
            raise ValueError(f"batch {b} does not match its member cells")
        name = job.get("checkpoint") or c["controller"]["name"]
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RuntimeWarning)
            ev = evaluate(name, plant=f"perturbed:{b['tier']}", scenario=c["scenario"],
                          seconds=c["evaluation"]["seconds"], warmup=c["evaluation"]["warmup"], seed=b["first"],
                          batch=b["size"], model=c["controller"]["model"] or c["evaluation"]["model"],
                          options=_options(c["controller"]["options"]))
        if caught:
            shared["warnings"] = sorted({f"{w.category.__name__}: {w.message}" for w in caught})[:5]
        for rec, cc, r in zip(records, cells, rows):
            res = dict(ev.results[r])
            res["plant"] = cc["plant"]                # the member, not the family the batch ran on
            assert res["seed"] == cc["seed"]
            rec.update(status="ok", result=res, _psd=_psd_arrays(ev, r))
    except BadInput as exc:
        msg = str(exc)
        status = "unavailable" if any(m in msg for m in UNAVAILABLE_MARKERS) else "failed"
        for rec in records:
            rec.update(status=status, error=f"BadInput: {msg}")
    except Exception as exc:  # noqa: BLE001 - a crashing run is recorded, the suite goes on
        tb = traceback.format_exc(limit=8)
        for rec in records:
            rec.update(status="failed", error=f"{type(exc).__name__}: {exc}", traceback=tb)
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    for rec in records:
        rec.update(shared)
        rec["wall_s"] = round(wall / len(records), 3)
        rec["cpu_s"] = round(cpu / len(records), 3)
        rec["batch_wall_s"] = round(wall, 3)
    return records


def run_job(job: dict) -> list:
    """A worker's entry point: a batched run (``run_batch``) or one cell (``run_cell``); a list of records."""
    return run_batch(job) if "cells" in job else [run_cell(job)]


def _options(pairs) -> dict | None:
    """Controller options from a cell description (a dict, or nested (key, value) pairs) -> dict."""
    if not pairs:
        return None
    return dict(pairs) if not isinstance(pairs, dict) else dict(pairs)


def train_job(job: dict) -> dict:
    """Retrain one policy with ``avcbench train`` (the contract's command). ``job['out']`` receives the
    actor file the cells load; the training checkpoint and the learning curve land beside it
    (``.ckpt``, ``.curve.csv``/``.png``). Nothing appears under those names unless training finished."""
    from agents.rl_common import actor_file_for, curve_files_for

    _limit_threads()
    t0 = time.perf_counter()
    t = job["train"]
    out = Path(job["out"])
    try:
        with atomic_path(out.with_suffix(".ckpt")) as tmp:
            cmd = [sys.executable, "-m", "bench.cli", "train", t["agent"], "--plant", t["plant"],
                   "--steps", str(t["steps"]), "--seed", str(job["seed"]), "--out", str(tmp)]
            for key, val in sorted(t.get("set", {}).items()):
                cmd += ["--set", f"{key}={val if isinstance(val, str) else json.dumps(val)}"]
            # where ``avcbench train --out tmp`` puts the actor file and the curve (rl_common.Curve.write)
            side = [actor_file_for(tmp), *curve_files_for(tmp)]
            try:
                proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
                if proc.returncode != 0:
                    tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["(no output)"]
                    raise RuntimeError(f"`{' '.join(cmd[2:])}` exited {proc.returncode}: {tail[0]}")
                for src, dst in zip(side[1:], curve_files_for(out)):
                    if src.exists():
                        os.replace(src, dst)
                os.replace(side[0], out)      # the actor file last: its presence means "trained"
            finally:
                for f in side:
                    f.unlink(missing_ok=True)
        return {"ok": True, "wall_s": time.perf_counter() - t0}
    except Exception as exc:  # noqa: BLE001
        return {"ok": False, "error": f"{type(exc).__name__}: {exc}", "wall_s": time.perf_counter() - t0}


# ---------------------------------------------------------------- executors

class _Local:
    """jobs == 1: in this process (debugging, tests); else a process pool."""

    def __init__(self, jobs: int):
        self.jobs = jobs
        self.pool = None
        if jobs > 1:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            ctx = mp.get_context("fork" if sys.platform.startswith("linux") else "spawn")
            self.pool = ProcessPoolExecutor(jobs, mp_context=ctx, initializer=_limit_threads)

    def map_unordered(self, fn, jobs):
        """Yield (index, result) as jobs finish."""
        if self.pool is None:
            for i, job in enumerate(jobs):
                yield i, fn(job)
            return
        from concurrent.futures import as_completed
        from concurrent.futures.process import BrokenProcessPool

        futures = {self.pool.submit(fn, job): i for i, job in enumerate(jobs)}
        try:
            for fut in as_completed(futures):
                try:
                    yield futures[fut], fut.result()
                except BrokenProcessPool as exc:
                    yield futures[fut], exc
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise

    def close(self):
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


class _Ray:
    """Ray tasks (one CPU each). Connects to ``$RAY_ADDRESS`` when set, reuses an initialised Ray,
    else starts a local instance with ``jobs`` CPUs (shut down again at the end)."""

    def __init__(self, jobs: int):
        try:
            import ray
        except ImportError:
            raise BadInput("--backend ray needs Ray: pip install 'avcbench[ray]'") from None
        self.ray = ray
        self.owned = False
        if not ray.is_initialized():
            env = {"env_vars": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}}
            address = os.environ.get("RAY_ADDRESS")
            if address:
                ray.init(address=address, runtime_env=env, log_to_driver=False)
            else:
                ray.init(num_cpus=jobs, include_dashboard=False, runtime_env=env, log_to_driver=False)
            self.owned = True

    def map_unordered(self, fn, jobs):
        ray = self.ray
        remote = ray.remote(num_cpus=1, max_retries=0)(fn)
        refs = {remote.remote(job): i for i, job in enumerate(jobs)}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                try:
                    yield refs[ref], ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - a lost worker: the cell fails
                    yield refs[ref], exc

    def close(self):
        if self.owned:
            self.ray.shutdown()


MAX_LOCAL_JOBS = 256
"""Most worker processes of the local backend (the pool forks them all at once)."""


def _check_jobs(backend: str, jobs: int) -> None:
    if jobs < 1:
        raise BadInput(f"--jobs must be >= 1, got {jobs}")
    if backend == "local" and jobs > MAX_LOCAL_JOBS:
        raise BadInput(f"--jobs {jobs}: the local backend runs at most {MAX_LOCAL_JOBS} worker processes")


def make_executor(backend: str, jobs: int):
    _check_jobs(backend, jobs)
    if backend == "local":
        return _Local(jobs)
    if backend == "ray":
        return _Ray(jobs)
    raise BadInput(f"--backend must be local or ray, got {backend!r}")


# ---------------------------------------------------------------- the driver

@dataclass
class SuiteRun:
    """What a run produced: ``records`` in suite order, and counts."""

    suite: Suite
    out_dir: Path
    records: list
    ran: int
    cached: int
    seconds_wall: float

    def count(self, status: str) -> int:
        return sum(r["status"] == status for r in self.records)

    @property
    def failed(self) -> list:
        return [r for r in self.records if r["status"] == "failed"]


def _write_record(cells_dir: Path, stem: str, record: dict) -> None:
    psd = record.pop("_psd", None)
    if psd is not None:
        atomic_save_npz(cells_dir / f"{stem}.psd.npz", **{k: np.asarray(v, np.float32) for k, v in psd.items()})
    atomic_write_json(cells_dir / f"{stem}.json", record)


def _read_cached(path: Path, key: str) -> dict | None:
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return rec if rec.get("key") == key and rec.get("status") == "ok" else None


def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="cell", file=sys.stderr, disable=not enabled or total == 0,
                dynamic_ncols=True)


def check_run(suite: Suite, backend: str, jobs: int) -> None:
    """Refuse a backend, a worker count or a cell's plant time that ``run_suite`` cannot run (``BadInput``)."""
    from bench.evaluate import check_run_size

    if backend not in ("local", "ray"):
        raise BadInput(f"--backend must be local or ray, got {backend!r}")
    _check_jobs(backend, jobs)
    for cell in suite.cells:
        try:
            check_run_size(cell.evaluation.seconds, cell.evaluation.warmup, cell.batch.size if cell.batch else 1,
                           names=("evaluation.seconds", "evaluation.warmup", "members per batched run", "seed"))
        except BadInput as exc:
            raise BadInput(f"{suite.path}: {cell.title()}: {exc}") from None


def run_suite(suite: Suite, out_dir: str | Path, backend: str = "local", jobs: int = 2,
              rerun_dir: str | Path | None = None, progress: bool = True) -> SuiteRun:
    """Run every cell of ``suite`` not already cached in ``out_dir``; write records and the aggregate.

    Never raises for a crashing cell (it is recorded as failed); raises ``BadInput`` for bad arguments
    before anything runs."""
    check_run(suite, backend, jobs)
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    cells_dir = out_dir / "cells"
    if rerun_dir is not None:
        try:
            from bench.recording import record_evaluation  # noqa: F401 - checked before anything runs
        except ImportError:
            raise BadInput("--rerun needs bench.recording, which is not available in this version") from None
        rerun_dir = make_folder(rerun_dir, "--rerun")
    executor = None
    try:
        # 1. retraining (``train`` controllers), cached by its own key
        checkpoints: dict[tuple, Path | str] = {}   # (label, train_seed) -> checkpoint path, or error text
        train_jobs, train_keys = [], []
        if training_status() is None:
            for spec in suite.controllers:
                if spec.train is None or spec.label in suite.unavailable:
                    continue
                for tseed in spec.train_seeds:
                    tkey = hashlib.sha256(json.dumps({"train": spec.train.as_dict(), "seed": tseed,
                                                      "code": _train_code_version()}, sort_keys=True).encode()).hexdigest()
                    path = out_dir / "checkpoints" / f"{spec.train.agent}-{re.sub('[^A-Za-z0-9_.-]+', '-', spec.train.plant)}-{spec.train.steps}-s{tseed}-{tkey[:16]}.pt"
                    checkpoints[(spec.label, tseed)] = path
                    if not path.is_file():
                        train_jobs.append({"train": spec.train.as_dict(), "seed": tseed, "out": str(path)})
                        train_keys.append((spec.label, tseed))
        if train_jobs:
            executor = make_executor(backend, jobs)
            bar = _progress(len(train_jobs), f"{suite.name}: training", progress)
            for i, res in executor.map_unordered(train_job, train_jobs):
                if isinstance(res, Exception) or not res.get("ok"):
                    checkpoints[train_keys[i]] = f"training failed: {res if isinstance(res, Exception) else res['error']}"
                bar.update(1)
            bar.close()

        # 2. the cells
        versions: dict = {}
        records: list = [None] * len(suite.cells)
        jobs_list, job_index, stems = [], [], {}   # job_index[j]: the cell indices that job j scores
        batches: dict = {}                           # batched runs: group key -> members
        cached = n_cells = 0
        for i, cell in enumerate(suite.cells):
            ckpt = checkpoints.get((cell.label, cell.train_seed)) if cell.controller.train else None
            vkey = (cell.label, cell.train_seed)
            if vkey not in versions:
                versions[vkey] = controller_code_version(cell.controller, ckpt if isinstance(ckpt, Path) else None)
            key = cell_key(cell, versions[vkey])
            stem = f"{slug(cell.describe())}-{key[:16]}"
            stems[i] = stem
            base = {"key": key, "cell": cell.describe(), "code_version": versions[vkey]}
            if cell.label in suite.unavailable:
                records[i] = {**base, "status": "unavailable", "error": suite.unavailable[cell.label], "wall_s": 0.0}
                continue
            if isinstance(ckpt, str):
                records[i] = {**base, "status": "failed", "error": ckpt, "wall_s": 0.0}
                continue
            if cell.batch is not None:          # recordings are per single cell; batches write none
                hit = _read_cached(cells_dir / f"{stem}.json", key)
                gkey = (cell.label, cell.train_seed, cell.scenario, cell.evaluation, cell.batch)
                group = batches.setdefault(gkey, {"members": [], "ckpt": ckpt})
                group["members"].append((i, base, hit))
                continue
            rerun = str(rerun_dir / f"{stem}.rrd") if rerun_dir is not None else None
            hit = _read_cached(cells_dir / f"{stem}.json", key)
            if hit is not None and (rerun is None or Path(rerun).is_file()):
                records[i] = hit
                cached += 1
                continue
            job = {**base, "rerun": rerun}
            if isinstance(ckpt, Path):
                job["checkpoint"] = str(ckpt)
            jobs_list.append(job)
            job_index.append([i])
        for group in batches.values():          # a run is repeated whole when any member is missing
            members = group["members"]
            if all(hit is not None for _, _, hit in members):
                for i, _, hit in members:
                    records[i] = hit
                cached += len(members)
                continue
            job = {"cells": [b["cell"] for _, b, _ in members], "keys": [b["key"] for _, b, _ in members],
                   "code_version": members[0][1]["code_version"]}
            if isinstance(group["ckpt"], Path):
                job["checkpoint"] = str(group["ckpt"])
            jobs_list.append(job)
            job_index.append([i for i, _, _ in members])

        n_cells = sum(len(ix) for ix in job_index)
        if jobs_list:
            if executor is None:
                executor = make_executor(backend, jobs)
            bar = _progress(n_cells, f"{suite.name}: {cached} cached, running", progress)
            for j, recs in executor.map_unordered(run_job, jobs_list):
                if isinstance(recs, Exception):
                    job = jobs_list[j]
                    err = f"worker lost: {type(recs).__name__}: {recs}"
                    cells_j = job["cells"] if "cells" in job else [job["cell"]]
                    keys_j = job["keys"] if "keys" in job else [job["key"]]
                    recs = [{"key": k, "cell": cc, "code_version": job["code_version"], "status": "failed",
                             "error": err, "wall_s": 0.0} for k, cc in zip(keys_j, cells_j)]
                for i, rec in zip(job_index[j], recs):
                    _write_record(cells_dir, stems[i], rec)
                    records[i] = rec
                    bar.update(1)
                    if rec["status"] == "failed":
                        bar.write(f"failed: {suite.cells[i].title()}: {rec['error']}", file=sys.stderr)
            bar.close()
    finally:
        if executor is not None:
            executor.close()

    for i, rec in enumerate(records):
        if rec["status"] != "ok":
            _write_record(cells_dir, stems[i], rec)   # failures on disk too, for inspection
    run = SuiteRun(suite, out_dir, records, n_cells if jobs_list else 0, cached, time.perf_counter() - t_start)
    atomic_write_json(out_dir / "results.json", {
        "suite": suite.name, "suite_file": str(suite.path), "cells": records,
        "counts": {s: run.count(s) for s in ("ok", "failed", "unavailable")},
    })
    return run


_TRAIN_VERSION: str | None = None


def _train_code_version() -> str:
    """Training depends on every package source (agents, plants, bench, deploy)."""
    global _TRAIN_VERSION
    if _TRAIN_VERSION is None:
        h = hashlib.sha256(base_code_version().encode())
        _hash_files(h, [p for d in ("agents", "bench", "deploy") for p in (ROOT / d).rglob("*.py") if "__pycache__" not in p.parts])
        _TRAIN_VERSION = h.hexdigest()
    return _TRAIN_VERSION


def psd_file(out_dir: Path, record: dict) -> Path:
    """The PSD file beside a record (written for ok cells)."""
    return Path(out_dir) / "cells" / f"{record_stem(record)}.psd.npz"
