"""What numerics a result was computed with: the CPU, and the instruction sets the libraries chose.

Every run here is seeded and bit-reproducible on one machine, but not across CPUs: torch (MKL,
oneDNN, ATen's vector kernels) and numpy's BLAS pick their code paths by CPU, and their sums round
differently. A closed-loop evaluation moves by far less than ``bench.check``'s tolerance; an RL
training, a chaotic process, follows another trajectory (agents/policies/README.md, "Pure PPO").
So trained artefacts and leaderboard pages record this next to the commit.
"""
from __future__ import annotations

import os
import platform
from functools import lru_cache


@lru_cache(maxsize=None)
def cpu_model() -> str:
    """The CPU's model name with its vendor, family and model numbers (virtual machines often hide the
    name), from ``/proc/cpuinfo``; ``platform.processor()`` elsewhere; or "unknown"."""
    fields: dict = {}
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if not line.strip():
                    break  # the first CPU is enough
                key, _, value = line.partition(":")
                fields.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    if "model name" not in fields:
        return platform.processor() or "unknown"
    ident = [fields.get("vendor_id")] + [f"{k.split()[-1]} {fields[k]}" for k in ("cpu family", "model")
                                         if k in fields]
    ident = ", ".join(x for x in ident if x)
    return f"{fields['model name']} [{ident}]" if ident else fields["model name"]


def machine_info() -> dict:
    """``{"cpu", "cpus", "torch", "torch_cpu_capability"}``: the CPU model, the CPUs this process may
    use, and torch's version and vector instruction set (e.g. "AVX2", "AVX512"; None without torch)."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count()
    info = {"cpu": cpu_model(), "cpus": cpus, "torch": None, "torch_cpu_capability": None}
    try:
        import torch

        info["torch"] = str(torch.__version__)
        info["torch_cpu_capability"] = str(torch.backends.cpu.get_cpu_capability())
    except (ImportError, AttributeError):
        pass
    return info


def machine_text(info: dict | None = None) -> str:
    """One line for a generated page: ``CPU (N CPUs; torch VERSION, CAPABILITY kernels)``."""
    info = machine_info() if info is None else info
    torch_part = f"; torch {info['torch']}, {info['torch_cpu_capability']} kernels" if info.get("torch") else ""
    return f"{info.get('cpu', 'unknown')} ({info.get('cpus')} CPUs{torch_part})"
