"""Throughput figures (``avcbench perf``): plants, environments, identification, evaluation, memory.

Every rate is the median over ``repeats`` timed runs of about ``seconds`` each, wall clock
(``time.perf_counter``); plant rates are *plant-steps* per second (batch size x calls per second).
Beside each wall-clock rate of a single-threaded kernel the report gives its rate per CPU second
(``time.process_time``): on a machine shared with other jobs the wall figure falls with the load,
the CPU figure much less, and ``machine.loadavg_1min`` says how loaded the machine was.

Keys (``--json``): the contract's ``plant_steps_per_s`` {"1","64","1024","8192"} (shared-weights
``fir`` plant, float32) and ``env_steps_per_s`` {"1","64","1024"} (the TorchRL env
``plants.envs.make_env("fir", B)``, one ``step_and_maybe_reset`` per step, TensorDict included; null
with ``env_error`` when it cannot be built), and: ``env_step_only_steps_per_s`` (the same env, ``env.step``
alone, no ``step_mdp``/``maybe_reset``), ``plant_steps_per_cpu_s``,
``plant_steps_per_s_float64``, ``fir_blas_baseline_steps_per_s`` (the plant stepped by its BLAS history
at every batch size, for comparison in the same run), ``fir_numba_steps_per_s`` (B >= 1024 stepped by
the numba kernel, where float32 uses the C kernel: its fallback, same run), ``fir_kernel`` (how batches
are stepped), ``fir_c_pooled_share`` (per B, the share of those steps the C kernel ran on its thread
pool rather than on the caller alone: it chooses by measuring both as it goes), ``fir_per_row_steps_per_s`` (B different plants), ``rig_steps_per_s``,
``gym_env_steps_per_s`` (one ``avcbench/FIR-v0`` env), ``identify_ls_60s_s`` (least squares, all 20
paths jointly, from one 60 s record) with its split, ``peak_memory_mb_b8192`` (tracemalloc peak while
building and stepping B = 8192 plants), ``evaluate_none_s`` (``bench.evaluate.evaluate("none", "fir",
"sim1")`` in process: 35 s at 1 kHz, both runs) and ``evaluate_cli_wall_s`` (the whole command
``avcbench evaluate none --plant fir --scenario sim1 --json`` in a new process, imports included), and
``controller_timing`` (each classical controller, 30 s of 1 kHz for B = 64 ``fir`` plants under ``sim1``:
the closed-loop run alone and the whole evaluation; see ``controller_timing``), and ``loop_check``
(one stability check of a shipped policy's loop on ``fir`` and ``fir-broadband``: the loop matrix's
eigenvalues against the shield's pole count; see ``loop_check_timing``), and ``actor_step`` (a shipped
policy in the 1 kHz loop: ``ActorController.step`` against the network's module forward alone, per
batch size; see ``actor_step_timing``).
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

from plants.machine import machine_info

PLANT_BATCHES = (1, 64, 1024, 8192)
ENV_BATCHES = (1, 64, 1024)
RIG_BATCHES = (1, 64, 1024)
PER_ROW_BATCHES = (64, 1024, 8192)


def _rate(step, batch: int, seconds: float, repeats: int, block: int = 16) -> tuple[float, float]:
    """Median (wall, CPU) plant-steps per second of ``step()`` called in blocks until ``seconds`` pass."""
    for _ in range(block):  # warm caches and lazy set-up
        step()
    wall, cpu = [], []
    for _ in range(repeats):
        n, t0, c0 = 0, time.perf_counter(), time.process_time()
        while True:
            for _ in range(block):
                step()
            n += block
            dt = time.perf_counter() - t0
            if dt >= seconds:
                break
        wall.append(batch * n / dt)
        cpu.append(batch * n / max(time.process_time() - c0, 1e-9))
    return float(np.median(wall)), float(np.median(cpu))


def _drives(batch: int, dtype, seed: int = 0, n: int = 16) -> np.ndarray:
    """(n, B, 5) V of random drives cycled through by the plant benchmarks."""
    return np.random.default_rng(seed).uniform(-1, 1, (n, batch, 5)).astype(dtype)


def _cycle(plant, drives: np.ndarray):
    state = {"i": 0}
    n = len(drives)

    def step():
        state["i"] = (state["i"] + 1) % n
        plant.step(drives[state["i"]])

    return step


def fir_rates(batches, dtype=np.float32, per_row: bool = False, seconds: float = 0.3, repeats: int = 3,
              pooled: dict | None = None) -> dict:
    """{str(B): (wall, cpu) plant-steps/s} of the shipped ``fir`` plant (or B perturbed members).
    ``pooled``, if given, receives {str(B): share of the steps the C kernel ran on its thread pool}
    (it chooses pool or caller alone online; absent where another kernel stepped)."""
    from plants.fir import FIRPlant, load_fir_plant

    nominal = load_fir_plant().weights
    out = {}
    for b in batches:
        if per_row:
            rng = np.random.default_rng(b)
            w = nominal[None] * (1 + 0.1 * rng.standard_normal((b, 1, 1, 1)))
            plant = FIRPlant(w, dtype=dtype)
        else:
            plant = FIRPlant(nominal, batch_size=b, dtype=dtype)
        out[str(b)] = _rate(_cycle(plant, _drives(b, dtype)), b, seconds, repeats)
        hist = getattr(plant, "_hist", None)
        if pooled is not None and getattr(hist, "kernel", None) == "c":
            pooled[str(b)] = hist.pool_share
    return out


def blas_baseline_rates(batches, dtype=np.float32, seconds: float = 0.3, repeats: int = 3) -> dict:
    """{str(B): (wall, cpu)} of the shipped ``fir`` plant stepped by its BLAS history at every batch size
    (``FIRPlant(kernel="blas")``: one single-threaded (4, 5N) @ (5N, B) product per step), for comparison
    with the default in the same run."""
    return kernel_rates(batches, "blas", dtype, seconds=seconds, repeats=repeats)


def fir_kernel_info() -> dict:
    """How batches are stepped: block width, the kernel and threads per dtype, the batch from which the
    compiled kernel is used, the C kernel's build (or why it is not used) and numba's threading layer."""
    from plants import _fir_c, fir_kernel

    info = {"block": fir_kernel.BLOCK,
            "float32": "c" if fir_kernel.c_kernel(np.float32) is not None else "numba",
            "float64": "numba",
            "compiled_from_batch": {"float32": fir_kernel.compiled_from_batch(np.float32),
                                    "float64": fir_kernel.compiled_from_batch(np.float64)},
            "c_threads": fir_kernel.c_threads(), "c_pool_from_batch": fir_kernel.C_POOL_FROM_BLOCKS * fir_kernel.BLOCK,
            "c_prefetch_rows": fir_kernel.C_PREFETCH_ROWS, "numba_threads": fir_kernel.compiled_threads()}
    info.update(_fir_c.status())
    try:
        import numba

        from plants import _fir_numba  # noqa: F401  (sets the threading layer)

        info.update(numba=numba.__version__, threading_layer=numba.config.THREADING_LAYER)
    except ImportError as exc:  # pragma: no cover
        info["numba"] = f"unavailable: {exc}"
    return info


def kernel_rates(batches, kernel: str, dtype=np.float32, per_row: bool = False, seconds: float = 0.3,
                 repeats: int = 3) -> dict:
    """{str(B): (wall, cpu)} of the shipped ``fir`` plant (or B perturbed members) stepped by one
    history kind at every batch size (``FIRPlant(kernel=...)``: "blas", "numba" or "compiled"), for
    comparison with the default in the same run."""
    from plants.fir import FIRPlant, load_fir_plant

    nominal = load_fir_plant().weights
    out = {}
    for b in batches:
        if per_row:
            rng = np.random.default_rng(b)
            plant = FIRPlant(nominal[None] * (1 + 0.1 * rng.standard_normal((b, 1, 1, 1))), dtype=dtype, kernel=kernel)
        else:
            plant = FIRPlant(nominal, batch_size=b, dtype=dtype, kernel=kernel)
        out[str(b)] = _rate(_cycle(plant, _drives(b, dtype)), b, seconds, repeats)
    return out


def rig_rates(batches, seconds: float = 0.3, repeats: int = 3) -> dict:
    """{str(B): (wall, cpu)} plant-steps/s of the rig emulator (float64)."""
    from plants.rig import RigPlant

    out = {}
    for b in batches:
        plant = RigPlant(batch_size=b)
        out[str(b)] = _rate(_cycle(plant, 0.1 * _drives(b, np.float64)), b, seconds, repeats)
    return out


def env_rates(batches, seconds: float = 0.3, repeats: int = 3, mode: str = "step_and_maybe_reset") -> tuple[dict, str | None]:
    """{str(B): wall plant-steps/s} through the TorchRL env (None where unavailable): one
    ``step_and_maybe_reset`` per step (what a collector calls), or with ``mode="step"`` ``env.step`` alone."""
    try:
        import torch

        from plants.envs import make_env
    except Exception as exc:  # the env lives in another engineer's module; report, do not fail
        return {str(b): None for b in batches}, f"plants.envs.make_env not importable: {type(exc).__name__}: {exc}"
    out, err = {}, None
    for b in batches:
        try:
            env = make_env("fir", batch_size=b, scenario="noise", seed=0)
            td = env.reset()
            action = torch.zeros(b, 4, dtype=env.action_spec.dtype).uniform_(-0.5, 0.5)
            state = {"td": td}

            def step():
                t = state["td"]
                t.set("action", action)
                if mode == "step":
                    state["td"] = env.step(t)["next"]
                else:
                    _, state["td"] = env.step_and_maybe_reset(t)

            out[str(b)] = _rate(step, b, seconds, repeats, block=8)[0]
        except Exception as exc:
            out[str(b)] = None
            err = f"B={b}: {type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''}"
    return out, err


def gym_rate(seconds: float = 0.3, repeats: int = 3) -> float:
    """Wall steps/s of one ``avcbench/FIR-v0`` env (plants.gym_envs), random actions, long episode."""
    from plants.gym_envs import VibrationEnv

    env = VibrationEnv("fir", scenario="noise", episode_steps=10**7)
    env.reset(seed=0)
    acts = np.random.default_rng(0).uniform(-1, 1, (16, 4)).astype(np.float32)
    state = {"i": 0}

    def step():
        state["i"] = (state["i"] + 1) % 16
        env.step(acts[state["i"]])

    return _rate(step, 1, seconds, repeats)[0]


def identify_timing(seconds_of_data: float = 60.0, repeats: int = 3) -> dict:
    """Least-squares identification of all 20 paths from one record of ``seconds_of_data`` that
    drives the five inputs jointly (white noise through the shipped plant plus 1 mV sensor noise).
    Returns the median total of ``plants.identify.identify`` and its parts on the estimation split."""
    from plants.fir import load_fir_plant
    from plants.identify import identify, regressors
    from plants.measurements import Measurement

    fs = 1000.0
    n = int(seconds_of_data * fs)
    rng = np.random.default_rng(0)
    x = 0.3 * rng.standard_normal((n, 5))
    d = load_fir_plant().simulate(x[None])[0] + 1e-3 * rng.standard_normal((n, 4))
    rec = Measurement("perf-synthetic", x, d, ["x0", "x1", "x2", "x3", "x4"], ["d1", "d2", "d3", "d4"], fs)
    total, reg, lsq, normal = [], [], [], []
    worst = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = identify([rec], taps=50, method="ls")
        total.append(time.perf_counter() - t0)
        worst = float(np.nanmax(res.nmse))
        n_est = int(0.7 * n)
        t0 = time.perf_counter()
        phi = regressors(x[:n_est], 50)
        reg.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        np.linalg.lstsq(phi, d[:n_est], rcond=None)
        lsq.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        np.linalg.solve(phi.T @ phi, phi.T @ d[:n_est])
        normal.append(time.perf_counter() - t0)
    return {"identify_ls_60s_s": float(np.median(total)), "identify_ls_60s_worst_nmse": worst,
            "identify_ls_60s_parts_s": {"regressors": float(np.median(reg)), "numpy_lstsq": float(np.median(lsq)),
                                        "normal_equations_solve": float(np.median(normal))}}


def peak_memory_mb(batch: int = 8192, steps: int = 50) -> dict:
    """tracemalloc peak (MB) while building ``batch`` FIR plants and stepping them ``steps`` times."""
    from plants.fir import FIRPlant, load_fir_plant

    nominal = load_fir_plant().weights
    out = {}
    for label, dtype, per_row in (("float32", np.float32, False), ("float64", np.float64, False),
                                  ("float32_per_row", np.float32, True)):
        drives = _drives(batch, dtype, n=4)
        tracemalloc.start()
        w = np.broadcast_to(nominal, (batch,) + nominal.shape) if per_row else nominal
        plant = FIRPlant(w, batch_size=None if per_row else batch, dtype=dtype)
        for k in range(steps):
            plant.step(drives[k % 4])
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        del plant
        out[label] = peak / 2**20
    return out


def evaluate_timing(repeats: int = 3, cli: bool = True) -> dict:
    """In-process time of ``evaluate("none", "fir", "sim1")`` and, if ``cli``, the command's wall time."""
    from bench.evaluate import evaluate

    inproc, loops = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ev = evaluate("none", plant="fir", scenario="sim1", seconds=30.0, warmup=5.0, seed=0)
        inproc.append(time.perf_counter() - t0)
        loops.append(ev.uncontrolled.seconds_wall + ev.controlled.seconds_wall)
    out = {"evaluate_none_s": float(np.median(inproc)), "evaluate_none_loops_s": float(np.median(loops))}
    if cli:
        exe = Path(sys.executable).with_name("avcbench")
        cmd = [str(exe)] if exe.is_file() else [sys.executable, "-m", "bench.cli"]
        cmd += ["evaluate", "none", "--plant", "fir", "--scenario", "sim1", "--json"]
        walls = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
            walls.append(time.perf_counter() - t0)
            if proc.returncode != 0:
                out["evaluate_cli_error"] = proc.stderr.strip().splitlines()[-1:] or [f"exit {proc.returncode}"]
                break
        out["evaluate_cli_wall_s"] = float(np.median(walls))
        out["evaluate_cli_command"] = "avcbench evaluate none --plant fir --scenario sim1 --json"
    return out


CONTROLLER_TIMING = ("none", "bound", "fxlms", "fxlms-fb", "fxlms-id", "lqr", "lqg")


def controller_timing(names=CONTROLLER_TIMING, batch: int = 64, seconds: float = 30.0, repeats: int = 3) -> dict:
    """Seconds to run each classical controller for ``seconds`` of 1 kHz on a batch of ``batch`` ``fir``
    plants under ``sim1`` (issue 4's target: under 5 s), medians of ``repeats``. Per name:
    ``closed_loop_s`` (the controlled run: controller + plant + loop, ``Run.seconds_wall``) and
    ``evaluate_s`` (the whole ``bench.evaluate.evaluate`` call: design, the uncontrolled run, the
    controlled run and the scores of every row). ``none`` is the loop and plant alone."""
    from bench.evaluate import evaluate

    out = {}
    for name in names:
        loop, total = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            ev = evaluate(name, plant="fir", scenario="sim1", seconds=seconds, warmup=0.0, batch=batch)
            total.append(time.perf_counter() - t0)
            loop.append(ev.controlled.seconds_wall)
        out[name] = {"closed_loop_s": float(np.median(loop)), "evaluate_s": float(np.median(total))}
    return {"controller_timing": out, "controller_timing_setup": f"fir/sim1, B={batch}, {seconds:g} s of 1 kHz, "
                                                                  f"median of {repeats}"}


def actor_step_timing(policy: str = "ddpg", batches=(1, 16), steps: int = 2000, repeats: int = 3) -> dict:
    """Microseconds per 1 kHz step of a shipped policy in the loop, medians of ``repeats`` runs of
    ``steps`` steps: ``controller_us`` (``ActorController.step``: the history, the network, the drives)
    beside ``forward_us`` (``actor(obs)`` under ``torch.no_grad``, the network alone through its modules,
    the path evaluation took before session 26), per batch size. ``identical``: at the last step of every repeat the
    controller's drives equal the forward's of the same observation, bit for bit."""
    import torch

    from agents.mlp import ActorController, load_actor
    from agents.registry import policy_path

    actor, _ = load_actor(policy_path(policy))
    out = {}
    rng = np.random.default_rng(0)
    for b in batches:
        ctl = ActorController(actor, policy)
        ctl.reset(b)
        y = rng.normal(0, 0.05, (steps, b, 4))
        ctl_us, fwd_us, same = [], [], True
        for _ in range(repeats):
            t0 = time.perf_counter()
            for k in range(steps):
                u = ctl.step(y[k])
            ctl_us.append((time.perf_counter() - t0) / steps * 1e6)
            obs = torch.from_numpy(ctl.observation())
            with torch.no_grad():
                t0 = time.perf_counter()
                for _ in range(steps):
                    want = actor(obs)
                fwd_us.append((time.perf_counter() - t0) / steps * 1e6)
            same = same and np.array_equal(u, want.numpy().astype(np.float64))
        out[str(b)] = {"controller_us": float(np.median(ctl_us)), "forward_us": float(np.median(fwd_us)),
                       "identical": bool(same)}
    return {"actor_step": out, "actor_step_setup": f"shipped {policy}, {steps} steps, median of {repeats}, "
                                                    f"{torch.get_num_threads()} torch thread(s)"}


LOOP_CHECK_MODELS = ("fir", "fir-broadband")


def loop_check_timing(models=LOOP_CHECK_MODELS, policy: str = "reinforce-bb", radius: float = 0.9998,
                      repeats: int = 3) -> dict:
    """Seconds for one stability check of the shipped ``policy``'s obs = 0 loop on each FIR model
    (what the shield does every ``loop_check_every`` updates), two ways, medians of ``repeats``:
    ``eigenvalues_s`` (``linear_loop_matrix``'s eigenvalues, then |p| > radius) and ``pole_count_s``
    (``LoopPoleCount``, the argument principle; the shield's way). ``agree``: both gave the same number
    of poles outside ``radius`` in every repeat."""
    from agents import rl_common as C
    from agents.mlp import load_actor
    from agents.registry import policy_path
    from plants.registry import design_model_weights

    actor, _ = load_actor(policy_path(policy))
    jac = C.actor_jacobian(actor)
    out = {}
    for model in models:
        w = design_model_weights(model)
        eig_s, cnt_s, agree = [], [], True
        for _ in range(repeats):
            t0 = time.perf_counter()
            n_eig = int(np.sum(np.abs(np.linalg.eigvals(C.linear_loop_matrix(jac, w))) > radius))
            eig_s.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            n_cnt = C.LoopPoleCount(w, radius).count(jac)
            cnt_s.append(time.perf_counter() - t0)
            agree = agree and n_cnt == n_eig
        out[model] = {"taps": int(w.shape[-1]), "loop_states": int(C.OBS_DIM + C.N_ACT * (w.shape[-1] - 1)),
                      "eigenvalues_s": float(np.median(eig_s)), "pole_count_s": float(np.median(cnt_s)),
                      "poles_outside": n_eig, "agree": agree}
    return {"loop_check": out, "loop_check_setup": f"shipped {policy}, obs = 0, radius {radius}, median of {repeats}"}


def machine() -> dict:
    """What the figures were measured on."""
    import platform

    info = {**machine_info(), "python": platform.python_version(), "numpy": np.__version__,
            "openblas_num_threads_env": os.environ.get("OPENBLAS_NUM_THREADS")}
    try:
        info["loadavg_1min"] = os.getloadavg()[0]
    except OSError:
        info["loadavg_1min"] = None
    return info


def run_perf(plant_batches=PLANT_BATCHES, env_batches=ENV_BATCHES, rig_batches=RIG_BATCHES,
             per_row_batches=PER_ROW_BATCHES, memory_batch: int = 8192, seconds: float = 0.3, repeats: int = 3,
             identify_seconds: float = 60.0, evaluate: bool = True, cli: bool = True, controllers=CONTROLLER_TIMING,
             loop_models=LOOP_CHECK_MODELS, actor_batches=(1, 16), progress=None) -> dict:
    """All figures as one JSON-ready dict (see the module docstring). ``progress(msg)`` reports stages."""
    say = progress or (lambda msg: None)
    report: dict = {"machine": machine(), "seconds_per_repeat": seconds, "repeats": repeats,
                    "plant": "fir (shipped, 50 taps), shared weights", "plant_dtype": "float32"}
    try:
        import torch

        torch.set_num_threads(1)
        report["torch_threads"] = 1
    except ImportError:
        pass
    say("fir plant, float32")
    pooled: dict = {}
    r32 = fir_rates(plant_batches, np.float32, seconds=seconds, repeats=repeats, pooled=pooled)
    report["plant_steps_per_s"] = {b: v[0] for b, v in r32.items()}
    report["plant_steps_per_cpu_s"] = {b: v[1] for b, v in r32.items()}
    report["fir_kernel"] = fir_kernel_info()
    report["fir_c_pooled_share"] = pooled
    say("fir step, BLAS baseline")
    report["fir_blas_baseline_steps_per_s"] = {b: v[0] for b, v in blas_baseline_rates(
        [b for b in plant_batches if b > 1], np.float32, seconds=seconds, repeats=repeats).items()}
    if report["fir_kernel"]["float32"] == "c":
        say("fir step, numba kernel (the C kernel's fallback)")
        report["fir_numba_steps_per_s"] = {b: v[0] for b, v in kernel_rates(
            [b for b in plant_batches if b >= 1024], "numba", np.float32, seconds=seconds, repeats=repeats).items()}
    say("fir plant, float64")
    report["plant_steps_per_s_float64"] = {b: v[0] for b, v in
                                           fir_rates(plant_batches, np.float64, seconds=seconds, repeats=repeats).items()}
    say("fir plant, per-row weights")
    report["fir_per_row_steps_per_s"] = {b: v[0] for b, v in
                                         fir_rates(per_row_batches, np.float32, per_row=True, seconds=seconds,
                                                   repeats=repeats).items()}
    say("rig emulator")
    report["rig_steps_per_s"] = {b: v[0] for b, v in rig_rates(rig_batches, seconds, repeats).items()}
    say("TorchRL env")
    report["env_steps_per_s"], err = env_rates(env_batches, seconds, repeats)
    report["env_step_only_steps_per_s"], _ = env_rates(env_batches, seconds, repeats, mode="step")
    if err:
        report["env_error"] = err
    say("gymnasium env")
    report["gym_env_steps_per_s"] = gym_rate(seconds, repeats)
    say("identification")
    report.update(identify_timing(identify_seconds, repeats=max(1, min(repeats, 3))))
    say("peak memory")
    report[f"peak_memory_mb_b{memory_batch}"] = peak_memory_mb(memory_batch)
    if evaluate:
        say("evaluate none")
        report.update(evaluate_timing(repeats=max(1, min(repeats, 3)), cli=cli))
    if controllers:
        say("controllers, 30 s at B = 64")
        report.update(controller_timing(controllers, repeats=max(1, min(repeats, 3))))
    if actor_batches:
        say("a shipped policy in the loop: controller step against the module forward")
        report.update(actor_step_timing(batches=actor_batches, repeats=max(1, min(repeats, 3))))
    if loop_models:
        say("loop stability check: eigenvalues and pole count")
        report.update(loop_check_timing(loop_models, repeats=max(1, min(repeats, 3))))
    report["machine"]["loadavg_1min_end"] = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    return report


def format_report(rep: dict) -> str:
    """Human-readable summary of ``run_perf``'s dict."""
    def m(v):
        return "n/a" if v is None else f"{v / 1e6:.2f} M"

    lines = [f"machine: {rep['machine']['cpus']} CPUs, load {rep['machine'].get('loadavg_1min')} -> "
             f"{rep['machine'].get('loadavg_1min_end')} (1-min average)"]
    lines.append("fir plant steps/s (float32 wall | per CPU s | float64 wall):")
    for b, v in rep["plant_steps_per_s"].items():
        lines.append(f"  B={b:>5}: {m(v):>9} | {m(rep['plant_steps_per_cpu_s'][b]):>9} | "
                     f"{m(rep['plant_steps_per_s_float64'][b]):>9}")
    if "fir_blas_baseline_steps_per_s" in rep:
        lines.append("fir step, BLAS baseline (same run): " + ", ".join(
            f"B={b} {m(v)}" for b, v in rep["fir_blas_baseline_steps_per_s"].items()))
    if "fir_numba_steps_per_s" in rep:
        lines.append("fir step, numba kernel (same run): " + ", ".join(
            f"B={b} {m(v)}" for b, v in rep["fir_numba_steps_per_s"].items()))
    if "fir_kernel" in rep:
        lines.append("fir batch kernel: " + ", ".join(f"{k} {v}" for k, v in rep["fir_kernel"].items()))
    lines.append("fir per-row weights: " + ", ".join(f"B={b} {m(v)}" for b, v in rep["fir_per_row_steps_per_s"].items()))
    lines.append("rig: " + ", ".join(f"B={b} {m(v)}" for b, v in rep["rig_steps_per_s"].items()))
    lines.append("TorchRL env: " + ", ".join(f"B={b} {m(v)}" for b, v in rep["env_steps_per_s"].items())
                 + (f"  ({rep['env_error']})" if rep.get("env_error") else ""))
    lines.append("TorchRL env.step only: " + ", ".join(f"B={b} {m(v)}" for b, v in rep.get("env_step_only_steps_per_s", {}).items()))
    lines.append(f"gymnasium env (one plant): {rep['gym_env_steps_per_s'] / 1e3:.1f} k steps/s")
    lines.append(f"LS identification, 20 paths, 60 s: {rep['identify_ls_60s_s']:.2f} s "
                 f"(parts: {', '.join(f'{k} {v:.2f} s' for k, v in rep['identify_ls_60s_parts_s'].items())})")
    for k, v in rep.items():
        if k.startswith("peak_memory_mb"):
            lines.append(f"{k}: " + ", ".join(f"{lab} {mb:.0f} MB" for lab, mb in v.items()))
    if "evaluate_none_s" in rep:
        lines.append(f"evaluate none fir sim1: {rep['evaluate_none_s']:.2f} s in process "
                     f"(loops {rep['evaluate_none_loops_s']:.2f} s)"
                     + (f", {rep['evaluate_cli_wall_s']:.2f} s wall as a command" if "evaluate_cli_wall_s" in rep else ""))
    if "controller_timing" in rep:
        lines.append(f"controllers ({rep['controller_timing_setup']}): closed loop | whole evaluate")
        for name, v in rep["controller_timing"].items():
            lines.append(f"  {name:>9}: {v['closed_loop_s']:6.2f} s | {v['evaluate_s']:6.2f} s")
    if "actor_step" in rep:
        lines.append(f"policy in the loop ({rep['actor_step_setup']}): controller step | module forward alone")
        for b, v in rep["actor_step"].items():
            lines.append(f"  B={b:>4}: {v['controller_us']:6.1f} us | {v['forward_us']:6.1f} us"
                         f"{'' if v['identical'] else '  DRIVES DIFFER'}")
    if "loop_check" in rep:
        lines.append(f"loop stability check ({rep['loop_check_setup']}): eigenvalues | pole count")
        for name, v in rep["loop_check"].items():
            lines.append(f"  {name:>13} ({v['loop_states']} states): {v['eigenvalues_s']:7.3f} s | "
                         f"{v['pole_count_s']:7.4f} s, {v['poles_outside']} outside, "
                         f"{'the same count' if v['agree'] else 'COUNTS DIFFER'}")
    return "\n".join(lines)
