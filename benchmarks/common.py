"""What every benchmark shares: timing statistics, markdown tables, machine facts, processes.

A benchmark module exposes ``run(quick: bool) -> dict`` returning a *result*::

    {"name": str, "title": str, "seconds": float,
     "tables": [{"title": str, "headers": [...], "rows": [[...], ...], "notes": [str, ...]}],
     "targets": [{"name": str, "value": float, "op": ">=" | "<=" | "==", "target": float,
                  "unit": str, "met": bool}],
     "data": {...}}            # raw numbers (per-repeat samples) for results.json

and ends with ``main(run, __doc__)`` so that ``python benchmarks/bench_x.py [--quick]
[--json-out FILE]`` prints its tables alone. ``run_all.py`` runs every module in its own
interpreter (a clean resident-memory figure, and one crash cannot take the others down).

Machines are shared and noisy: every figure is a median over repeats, and comparisons are
ratios of medians measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

from wsn_common.io.endpoints import free_endpoint
from wsn_common.io.supervisor import Supervisor

ROOT = Path(__file__).resolve().parent.parent
_T0 = time.monotonic()


# ---- progress and statistics -------------------------------------------------------------------
def say(name: str, text: str) -> None:
    """One progress line on stderr: ``[name +elapsed s] text``."""
    print(f"[{name} +{time.monotonic() - _T0:6.1f}s] {text}", file=sys.stderr, flush=True)


def median(xs: Sequence[float]) -> float:
    return float(statistics.median(xs)) if len(xs) else float("nan")


def percentile(xs: Sequence[float], q: float) -> float:
    """The q-th percentile (0..100), linear interpolation between order statistics."""
    s = sorted(xs)
    if not s:
        return float("nan")
    pos = (len(s) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(s) - 1)
    return float(s[lo] + (s[hi] - s[lo]) * (pos - lo))


def spread(xs: Sequence[float]) -> str:
    """``min..max`` of a sample, for the tables (shows how noisy the machine was)."""
    return f"{fmt(min(xs))}..{fmt(max(xs))}" if len(xs) else "-"


def timed(fn: Callable[[], object]) -> tuple[float, object]:
    """(seconds, result) of one call, ``perf_counter`` clock."""
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def fmt(x) -> str:
    """Compact number formatting for tables."""
    if isinstance(x, bool) or x is None or isinstance(x, str):
        return str(x)
    if isinstance(x, int):
        return f"{x:,}"
    x = float(x)
    if x != x:
        return "nan"
    a = abs(x)
    if a >= 1e5:
        return f"{x:,.0f}"
    if a >= 100:
        return f"{x:.0f}"
    if a >= 10:
        return f"{x:.1f}"
    if a >= 1:
        return f"{x:.2f}"
    if a == 0:
        return "0"
    return f"{x:.3g}"


def target(name: str, value: float, op: str, goal: float, unit: str = "") -> dict:
    met = {">=": value >= goal, "<=": value <= goal, "==": value == goal}[op]
    return {"name": name, "value": float(value), "op": op, "target": float(goal), "unit": unit,
            "met": bool(met)}


def table(title: str, headers: list[str], rows: list[list], notes: list[str] | None = None) -> dict:
    return {"title": title, "headers": headers, "rows": [[fmt(c) for c in r] for r in rows],
            "notes": notes or []}


def markdown(result: dict) -> str:
    """The result's tables and targets as markdown."""
    out = [f"## {result['title']}", ""]
    for t in result["tables"]:
        out += [f"**{t['title']}**", "", "| " + " | ".join(t["headers"]) + " |",
                "|" + "|".join("---" for _ in t["headers"]) + "|"]
        out += ["| " + " | ".join(str(c) for c in r) + " |" for r in t["rows"]]
        out += [f"- {n}" for n in t["notes"]] + [""]
    if result["targets"]:
        out += ["| target | measured | goal | met |", "|---|---|---|---|"]
        for g in result["targets"]:
            out.append(f"| {g['name']} | {fmt(g['value'])} {g['unit']} | {g['op']} {fmt(g['target'])} "
                       f"{g['unit']} | {'yes' if g['met'] else '**NO**'} |")
        out.append("")
    return "\n".join(out)


# ---- the machine ---------------------------------------------------------------------------------
def _version(module: str) -> str | None:
    try:
        mod = __import__(module)
    except Exception:
        return None
    return str(getattr(mod, "__version__", "installed"))


def machine_info() -> dict:
    cpu = None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return {
        "cores": os.cpu_count(), "cores_usable": usable, "cpu": cpu,
        "load_avg_1m": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
        "platform": platform.platform(), "python": platform.python_version(),
        "numpy": _version("numpy"), "numba": _version("numba"), "scipy": _version("scipy"),
        "pyastar2d": _version("pyastar2d"), "psutil": _version("psutil"),
        "zenoh": _zenoh_version(),
    }


def _zenoh_version() -> str | None:
    try:
        from importlib.metadata import version

        return version("eclipse-zenoh")
    except Exception:
        return None


def machine_line(info: dict) -> str:
    return (f"{info['cores']} cores ({info['cores_usable']} usable), {info['cpu']}, load {info['load_avg_1m']}; "
            f"Python {info['python']}, numpy {info['numpy']}, numba {info['numba']}, "
            f"scipy {info['scipy']}, pyastar2d {info['pyastar2d']}, zenoh {info['zenoh']}")


# ---- processes and endpoints -----------------------------------------------------------------------
class _ChildHandle:
    """What a benchmark needs of one child: whether it is still running, and its pid."""

    def __init__(self, supervisor: Supervisor, name: str) -> None:
        self._supervisor = supervisor
        self._name = name

    @property
    def pid(self) -> int:
        return self._supervisor.pid(self._name)

    def poll(self) -> int | None:
        return self._supervisor.returncode(self._name)


class Processes:
    """Child processes of one run (``python -m module ...``), logs to files, always stopped
    (``wsn_common.io.supervisor``: SIGTERM, then SIGKILL after ``stop_grace_s``)."""

    def __init__(self, stop_grace_s: float = 10.0) -> None:
        self.stop_grace_s = stop_grace_s
        self._children = Supervisor(stop_grace_s=stop_grace_s, kind="benchmark process")
        self._count = 0

    def start(self, args: list[str], log_path: Path, cpus: set[int] | None = None) -> _ChildHandle:
        """``cpus``: run the child on these cores only (``taskset``, which execs: the pid is the
        child's), e.g. to keep load generators off the cores of the process measured."""
        name = f"{self._count}:{args[0]}"
        self._count += 1
        pin = ["taskset", "-c", ",".join(str(c) for c in sorted(cpus))] if cpus else []
        self._children.start(name, [*pin, sys.executable, "-m", *args], log_path=log_path, cwd=ROOT)
        return _ChildHandle(self._children, name)

    def stop(self) -> None:
        self._children.stop()
        self._children = Supervisor(stop_grace_s=self.stop_grace_s, kind="benchmark process")

    def __enter__(self) -> "Processes":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def wait_warm(status: Callable[[], dict | None], n_sensors: int, window_readings: int, timeout_s: float) -> dict | None:
    """The first ``ccd/status`` (``status()``) with every sensor alive and two windows' worth of
    readings applied per sensor: a warm map, the start of every measurement; None on timeout."""
    need = 2 * window_readings * n_sensors

    def warm():
        s = status()
        return s if s and s["sensors_alive"] == n_sensors and s["readings_applied"] >= need else None

    return wait_until(warm, timeout_s, 0.3)


def wait_until(pred: Callable[[], object], timeout_s: float, interval_s: float = 0.1):
    """Poll ``pred`` until it returns something truthy (returned) or the time is up (None)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(interval_s)
    return None


# ---- entry point of a single benchmark ----------------------------------------------------------------
__all__ = ["Processes", "ROOT", "free_endpoint", "fmt", "machine_info", "machine_line", "main", "markdown",
           "median", "percentile", "say", "spread", "table", "target", "timed", "wait_until"]


def main(run: Callable[..., dict], doc: str | None, flags: dict[str, str] | None = None) -> int:
    """Command line of one benchmark: ``--quick``, ``--json-out FILE`` and its own boolean ``flags``
    (name -> help), passed to ``run`` as keyword arguments."""
    ap = argparse.ArgumentParser(description=(doc or "").split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="a fast smoke run (fewer repeats, smaller sweeps)")
    ap.add_argument("--json-out", default=None, help="also write the result as JSON here")
    for name, text in (flags or {}).items():
        ap.add_argument(f"--{name.replace('_', '-')}", dest=name, action="store_true", help=text)
    args = ap.parse_args()
    info = machine_info()
    t = time.monotonic()
    result = run(args.quick, **{name: getattr(args, name) for name in (flags or {})})
    result["seconds"] = round(time.monotonic() - t, 1)
    result["quick"] = bool(args.quick)
    result["machine"] = info
    print(markdown(result))
    print(f"_machine: {machine_line(info)}; {result['seconds']} s_")
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(result, indent=1), encoding="utf-8")
    return 0
