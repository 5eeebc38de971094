"""Where a benchmark number came from: device, Warp version, commit, date and command line."""

from __future__ import annotations

import datetime as _dt
import platform
import shlex
import subprocess
import sys
from pathlib import Path

import warp as wp

#: Root of the checkout this package was imported from (for the commit id).
REPO_ROOT = Path(__file__).resolve().parents[2]


def cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo (platform.processor() elsewhere)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def cpu_count() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def device_name(device: str) -> str:
    """Human-readable name of a Warp device: the GPU's name, or the CPU model for ``cpu``."""
    d = wp.get_device(device)
    if d.is_cuda:
        return str(d.name)
    return f"{cpu_model()} ({cpu_count()} cores visible; the CPU step uses solver.cpu_threads of them)"


def cuda_available() -> bool:
    wp.init()
    return wp.get_cuda_device_count() > 0


def git_commit() -> dict:
    """``{"commit": sha or "unknown", "dirty": bool}`` of the checkout holding this package."""
    def git(*args):
        return subprocess.run(["git", "-C", str(REPO_ROOT), *args], capture_output=True, text=True,
                              timeout=10, check=False)

    try:
        sha = git("rev-parse", "HEAD")
        if sha.returncode != 0:
            return {"commit": "unknown", "dirty": False}
        status = git("status", "--porcelain", "--untracked-files=no")
        return {"commit": sha.stdout.strip(), "dirty": bool(status.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"commit": "unknown", "dirty": False}


def run_header(argv: list[str] | None, devices: list[str]) -> dict:
    """The provenance block printed above every table and stored under ``"header"`` in JSON."""
    git = git_commit()
    args = list(sys.argv[1:] if argv is None else argv)
    return {
        "command": "csm_bench " + shlex.join(args),
        "date": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
        "commit": git["commit"],
        "working_tree_modified": git["dirty"],
        "warp_version": wp.config.version,
        "python": platform.python_version(),
        "devices": {d: device_name(d) for d in devices},
    }


def header_lines(header: dict) -> list[str]:
    lines = [f"# {header['command']}",
             f"# date {header['date']}  commit {header['commit'][:12]}"
             + (" (working tree modified)" if header.get("working_tree_modified") else "")
             + f"  warp {header['warp_version']}  python {header['python']}"]
    for dev, name in header["devices"].items():
        lines.append(f"# device {dev}: {name}")
    return lines
