"""A short chaos soak (``make chaos`` in small): real processes, a few seeded faults.

It asserts that the harness runs, injects and reports, and that the tree keeps every invariant
(exit status 0 only with 0 violations): a violation fails this test with its evidence.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parents[1]


def test_short_soak_runs_reports_and_keeps_the_invariants(tmp_path):
    out = tmp_path / "chaos"
    proc = subprocess.run(
        [sys.executable, "-m", "ccd_server.tools.chaos", "--config", "configs/paper_dynamic.toml",
         "--duration-s", "50", "--seed", "3", "--robots", "3", "--quiet-tail-s", "25", "--arrival-bound-s", "25",
         "--min-gap-s", "4", "--max-gap-s", "6", "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=300)
    report_path = out / "chaos_seed3.json"
    assert report_path.exists(), f"no report; stderr:\n{proc.stderr[-3000:]}"
    rep = json.loads(report_path.read_text())
    assert "invariant | violations" in proc.stdout and "fault | injected" in proc.stdout
    injected = sum(row["injected"] for row in rep["faults"].values())
    assert injected >= 2, rep["fault_log"]
    assert rep["samples"]["pose"] > 1000 and rep["samples"]["map"] >= 20  # it did sample
    assert rep["final_status"] is not None
    assert sum(rep["arrivals"].values()) >= 1  # robots drove; too few arrivals is the no_arrival violation
    assert proc.returncode == (0 if not rep["violations_by_kind"] else 1)
    evidence = json.dumps(
        {"violations": rep["violations"][:10], "fault_log": rep["fault_log"], "last_plan": rep["last_plan"],
         "goals": rep["goals"], "last_poses": rep["last_poses"],
         "plan_feed_renewed_t": rep["plan_feed_renewed_t"],
         "query_sessions_renewed_t": rep["query_sessions_renewed_t"]}, indent=1)
    # every invariant holds, robot_contact and no_arrival included (fleet coordination, issue 10)
    assert not rep["violations_by_kind"], evidence
