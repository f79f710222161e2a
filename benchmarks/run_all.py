"""Run the whole benchmark suite: one markdown table per benchmark, and ``results.json``.

::

    .venv/bin/python benchmarks/run_all.py [--quick] [--only NAME[,NAME]] [--merge] [--out out/bench/results.json]

Each benchmark runs in its own interpreter (``benchmarks/bench_*.py --json-out ...``), bounded
by a timeout, with its progress lines passed through on stderr; a benchmark that fails is
reported as failed and the others still run. The whole suite takes about 4 minutes on a
2-core machine (``--quick``: about 1 minute). Results go to ``out/bench/results.json`` (ignored
by git); ``benchmarks/results.json`` is the published run, rewritten only on purpose
(``make publish-bench``, i.e. ``--out benchmarks/results.json``). ``--merge`` re-runs some
benchmarks into an existing results file: their entries are replaced, each marked with
``rerun`` (when), the rest and the file's own run time kept, and the target counts recomputed;
a re-run that fails keeps the file's earlier entry (and the exit status is 1).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import ROOT, fmt, machine_info, machine_line, markdown, say

BENCHMARKS = ["bench_map_kernel", "bench_replan", "bench_ingest", "bench_e2e", "bench_scaleout", "bench_viewer",
              "bench_security", "bench_load", "bench_fleet", "bench_cone_cost", "bench_warehouse",
              "bench_warehouse_scale"]
DEFAULT_OUT = ROOT / "out" / "bench" / "results.json"
TIMEOUT_S = {"bench_map_kernel": 240, "bench_replan": 240, "bench_ingest": 300, "bench_e2e": 360,
             "bench_scaleout": 300, "bench_viewer": 300, "bench_security": 420,
             "bench_load": 420, "bench_fleet": 900, "bench_cone_cost": 240, "bench_warehouse": 600,
             "bench_warehouse_scale": 420}


def run_one(name: str, quick: bool, tmp: Path) -> dict:
    out = tmp / f"{name}.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / f"{name}.py"), "--json-out", str(out)]
    if quick:
        cmd.append("--quick")
    say("run_all", f"{name}: starting (timeout {TIMEOUT_S[name]} s)")
    t = time.monotonic()
    try:
        proc = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=None, text=True,
                              timeout=TIMEOUT_S[name])
    except subprocess.TimeoutExpired:
        return {"name": name, "error": f"timed out after {TIMEOUT_S[name]} s", "seconds": time.monotonic() - t}
    if proc.returncode != 0 or not out.exists():
        return {"name": name, "error": f"exit status {proc.returncode}", "stdout_tail": proc.stdout[-2000:],
                "seconds": round(time.monotonic() - t, 1)}
    result = json.loads(out.read_text())
    say("run_all", f"{name}: done in {result['seconds']} s")
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fast smoke run of every benchmark")
    ap.add_argument("--only", default=None, help="comma-separated benchmark names (default: all)")
    ap.add_argument("--out", default=str(DEFAULT_OUT), help=f"results JSON (default: {DEFAULT_OUT.relative_to(ROOT)})")
    ap.add_argument("--merge", action="store_true",
                    help="replace only these benchmarks' entries in the existing --out file (marked 'rerun')")
    args = ap.parse_args(argv)
    names = BENCHMARKS if not args.only else [n.strip() for n in args.only.split(",")]
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        print(f"error: unknown benchmark(s) {unknown}; known: {BENCHMARKS}", file=sys.stderr)
        return 2
    base = None
    if args.merge:
        try:
            base = json.loads(Path(args.out).read_text(encoding="utf-8"))
            if not isinstance(base.get("benchmarks"), dict):
                raise ValueError("no 'benchmarks' object")
        except (OSError, ValueError) as err:
            print(f"error: --merge needs an existing results file at {args.out}: {err}", file=sys.stderr)
            return 2
    info = machine_info()
    started = time.time()
    results = []
    with tempfile.TemporaryDirectory(prefix="wsn-bench-") as tmp:
        for name in names:
            results.append(run_one(name, args.quick, Path(tmp)))
    total = time.time() - started

    print(f"# Benchmarks{' (quick)' if args.quick else ''}\n")
    print(f"_machine: {machine_line(info)}_\n")
    for r in results:
        if "error" in r:
            print(f"## {r['name']}: FAILED ({r['error']})\n")
            continue
        print(markdown(r))
        print(f"_{r['seconds']} s_\n")
    failed = [r["name"] for r in results if "error" in r]
    if base is not None:  # the file's other benchmarks stay; their targets count too
        when = time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(started))
        for r in results:
            r["rerun"] = when
        merged = dict(base["benchmarks"])
        for r in results:
            if "error" in r and r["name"] in merged:  # a failed re-run does not throw away a result
                print(f"kept the file's earlier {r['name']} entry: its re-run failed ({r['error']})\n")
                continue
            merged[r["name"]] = r
        results = [merged[n] for n in BENCHMARKS if n in merged]
    print("## Targets\n\n| benchmark | target | measured | goal | met |\n|---|---|---|---|---|")
    n_met = n_all = 0
    for r in results:
        for g in r.get("targets", []):
            n_all += 1
            n_met += g["met"]
            print(f"| {r['name']} | {g['name']} | {fmt(g['value'])} {g['unit']} | {g['op']} {fmt(g['target'])} "
                  f"{g['unit']} | {'yes' if g['met'] else '**NO**'} |")
    print(f"\n{n_met}/{n_all} targets met; suite took {total:.0f} s")

    doc = {"machine": info, "started": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(started)),
           "seconds": round(total, 1), "quick": args.quick,
           "targets_met": n_met, "targets": n_all,
           "benchmarks": {r["name"]: r for r in results}}
    if base is not None:  # the run it was merged into gives the file's time, machine and note
        doc = {**base, "targets_met": n_met, "targets": n_all, "benchmarks": doc["benchmarks"]}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    print(f"results: {args.out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
