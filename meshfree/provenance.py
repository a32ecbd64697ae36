"""Provenance record attached to every result: commit, package versions, machine, seed, parameters."""

import datetime
import os
import platform
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def git_commit():
    try:
        out = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10)
        commit = out.stdout.strip() or "unknown"
        # results/ is what the studies write: a run rewriting earlier outputs does not make the code dirty
        dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no", "--",
                                ".", ":(exclude)results"], capture_output=True, text=True, timeout=10).stdout.strip()
        return commit + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def package_versions():
    versions = {"python": platform.python_version()}
    for name in ("numpy", "scipy", "dolfinx", "gmsh", "meshio", "petsc4py", "pandas", "matplotlib"):
        try:
            mod = __import__(name)
            versions[name] = getattr(mod, "__version__", "unknown")
        except Exception:  # an optional package may be absent or fail to import; record that
            versions[name] = None
    return versions


def cpu():
    """The CPU's model name and the instruction sets that change floating-point rounding (numerical
    libraries choose CPU-specific kernels: OpenBLAS by CPU model, NumPy's SIMD loops by instruction
    set): the same code and seeds give byte-identical tables on one CPU, and may differ in the last
    digits on another."""
    model, flags = platform.processor() or "unknown", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                model = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
                break
    except OSError:
        pass
    return {"model": model, "simd": [f for f in ("fma", "avx2", "avx512f") if f in flags]}


def os_release():
    """The operating system's release from os-release(5): {"pretty_name", "version_id"} (None where absent).
    The Debian release sets the versions of numpy, SciPy, PETSc and dolfinx (Debian 12 and 13 ship
    different ones), which can change the last digits of the tables."""
    try:
        fields = platform.freedesktop_os_release()
    except OSError:                                   # neither /etc/os-release nor /usr/lib/os-release
        fields = {}
    return {"pretty_name": fields.get("PRETTY_NAME"), "version_id": fields.get("VERSION_ID")}


def provenance(seed=None, scene=None, parameters=None, timestamp=True):
    """Dict with commit, versions, machine, seed and parameters (JSON-serialisable)."""
    rec = {"commit": git_commit(), "versions": package_versions(),
           "machine": {"node": platform.node(), "platform": platform.platform(), "processor": platform.machine(),
                       "cpus": os.cpu_count(), "cpu": cpu(), "os": os_release()},
           "seed": seed}
    if scene is not None:
        rec["scene"] = scene
    if parameters is not None:
        rec["parameters"] = parameters
    if timestamp:
        rec["utc"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    return rec
