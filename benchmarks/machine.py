"""What machine and software a benchmark ran on, and the CPU's peak floating-point rate."""

from __future__ import annotations

import importlib.metadata
import os
import platform
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

#: Double-precision FMA units per core assumed for the peak (Intel Xeon Scalable parts
#: with AVX-512 have two 512-bit FMA ports; client parts and some Xeon SKUs have one).
FMA_UNITS = 2

_PACKAGES = (
    "jax",
    "jaxlib",
    "diffrax",
    "equinox",
    "optax",
    "numpy",
    "scipy",
    "control",
    "matplotlib",
)


def _lscpu() -> dict[str, str]:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return {}
    pairs = (line.split(":", 1) for line in out.splitlines() if ":" in line)
    return {k.strip(): v.strip() for k, v in pairs}


def _cpuinfo() -> dict[str, str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    first = text.split("\n\n", 1)[0]
    pairs = (line.split(":", 1) for line in first.splitlines() if ":" in line)
    return {k.strip(): v.strip() for k, v in pairs}


def cpu_info() -> dict[str, Any]:
    """CPU model, cores, clock and vector width, from ``lscpu`` and ``/proc/cpuinfo``,
    and the peak GFLOP/s that follows (see :func:`peak_gflops`)."""
    ls, ci = _lscpu(), _cpuinfo()
    flags = set(ci.get("flags", ls.get("Flags", "")).split())
    cores_per_socket = int(ls.get("Core(s) per socket", "0") or 0)
    sockets = int(ls.get("Socket(s)", "1") or 1)
    cores = cores_per_socket * sockets or (os.cpu_count() or 1)
    mhz = None
    for key in ("CPU max MHz", "CPU MHz"):
        if ls.get(key):
            mhz = float(ls[key])
            break
    if mhz is None and ci.get("cpu MHz"):
        mhz = float(ci["cpu MHz"])
    if mhz is None:
        m = re.search(r"@\s*([\d.]+)\s*GHz", ci.get("model name", ""))
        mhz = float(m.group(1)) * 1000 if m else None
    if "avx512f" in flags:
        vector_bits = 512
    elif "avx2" in flags or "avx" in flags:
        vector_bits = 256
    else:
        vector_bits = 128
    info: dict[str, Any] = {
        "model": ci.get("model name", ls.get("Model name", platform.processor())),
        "cores": cores,
        "logical_cpus": os.cpu_count(),
        "threads_per_core": int(ls.get("Thread(s) per core", "1") or 1),
        "clock_mhz": mhz,
        "clock_source": "lscpu 'CPU max MHz' / /proc/cpuinfo 'cpu MHz' (nominal; turbo not counted)",
        "vector_bits": vector_bits,
        "fma": "fma" in flags,
        "fma_units_assumed": FMA_UNITS,
        "hypervisor": ls.get("Hypervisor vendor"),
        "l2_cache": ls.get("L2 cache"),
        "l3_cache": ls.get("L3 cache"),
    }
    info["peak_gflops"] = peak_gflops(info)
    return info


def peak_gflops(info: dict[str, Any]) -> dict[str, float | None]:
    """Peak GFLOP/s: ``cores x GHz x (vector_bits / element bits) x 2 (FMA) x FMA units``,
    for all cores and for one core, in float64 and float32."""
    ghz = (info.get("clock_mhz") or 0) / 1000
    if not ghz:
        return {
            "float64": None,
            "float32": None,
            "float64_one_core": None,
            "float32_one_core": None,
        }
    fma = 2 if info.get("fma") else 1
    per_cycle64 = info["vector_bits"] / 64 * fma * info["fma_units_assumed"]
    one64 = ghz * per_cycle64
    return {
        "float64": one64 * info["cores"],
        "float32": 2 * one64 * info["cores"],
        "float64_one_core": one64,
        "float32_one_core": 2 * one64,
        "float64_flops_per_cycle_per_core": per_cycle64,
    }


def versions() -> dict[str, str | None]:
    """Python and library versions."""
    out: dict[str, str | None] = {"python": sys.version.split()[0]}
    for name in _PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_state(repo: Path) -> dict[str, Any]:
    """The commit of ``repo`` and whether its working tree differs from it."""

    def git(*args: str) -> str | None:
        try:
            return subprocess.run(
                ["git", "-C", str(repo), *args], capture_output=True, text=True, check=True
            ).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return None

    status = git("status", "--porcelain", "--", "nmp_jax")
    return {
        "commit": git("rev-parse", "HEAD"),
        "nmp_jax_modified": bool(status) if status is not None else None,
    }


def machine_info(repo: Path | None = None) -> dict[str, Any]:
    """Everything above, plus the platform and the load average when called."""
    info: dict[str, Any] = {
        "cpu": cpu_info(),
        "versions": versions(),
        "platform": platform.platform(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "xla_flags": os.environ.get("XLA_FLAGS"),
    }
    if repo is not None:
        info["git"] = git_state(repo)
    return info
