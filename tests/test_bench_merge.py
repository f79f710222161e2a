"""``benchmarks/run_all.py --merge``: a re-run replaces only its own entries in a results file."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture()
def run_all(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    import run_all as mod

    def fake_run_one(name: str, quick: bool, tmp: Path) -> dict:
        return {"name": name, "title": name, "tables": [], "seconds": 0.1,
                "targets": [{"name": "t", "value": 1.0, "op": "<=", "target": 2.0, "unit": "ms", "met": True}]}

    monkeypatch.setattr(mod, "run_one", fake_run_one)
    yield mod
    sys.modules.pop("run_all", None)


def _target(met: bool) -> dict:
    return {"name": "t", "value": 3.0, "op": "<=", "target": 2.0, "unit": "ms", "met": met}


def test_merge_replaces_only_the_rerun_benchmarks_and_recounts_the_targets(run_all, tmp_path, capsys):
    out = tmp_path / "results.json"
    base = {"machine": {"cpu": "old"}, "started": "2026-01-01T00:00:00", "seconds": 900.0, "quick": False,
            "note": "the published run", "targets_met": 1, "targets": 2,
            "benchmarks": {"bench_replan": {"name": "bench_replan", "targets": [_target(True)]},
                           "bench_warehouse": {"name": "bench_warehouse", "targets": [_target(False)]}}}
    out.write_text(json.dumps(base))
    assert run_all.main(["--only", "bench_warehouse", "--merge", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["started"] == base["started"] and doc["note"] == base["note"] and doc["machine"] == base["machine"]
    assert doc["benchmarks"]["bench_replan"] == base["benchmarks"]["bench_replan"]  # kept as it was
    rerun = doc["benchmarks"]["bench_warehouse"]
    assert rerun["targets"][0]["met"] and "rerun" in rerun
    assert (doc["targets_met"], doc["targets"]) == (2, 2)
    assert "2/2 targets met" in capsys.readouterr().out


def test_merge_without_a_results_file_is_one_error_line(run_all, tmp_path, capsys):
    assert run_all.main(["--only", "bench_warehouse", "--merge", "--out", str(tmp_path / "none.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --merge needs an existing results file")


def test_a_failed_rerun_keeps_the_files_earlier_entry(run_all, tmp_path, capsys, monkeypatch):
    out = tmp_path / "results.json"
    kept = {"name": "bench_warehouse", "targets": [_target(True)], "data": {"p95": 81}}
    base = {"machine": {}, "started": "2026-01-01T00:00:00", "seconds": 1.0, "quick": False,
            "targets_met": 1, "targets": 1, "benchmarks": {"bench_warehouse": kept}}
    out.write_text(json.dumps(base))
    monkeypatch.setattr(run_all, "run_one", lambda name, quick, tmp: {"name": name, "error": "exit status 1"})
    assert run_all.main(["--only", "bench_warehouse", "--merge", "--out", str(out)]) == 1
    doc = json.loads(out.read_text())
    assert doc["benchmarks"]["bench_warehouse"] == kept and (doc["targets_met"], doc["targets"]) == (1, 1)
    assert "kept the file's earlier bench_warehouse entry" in capsys.readouterr().out
