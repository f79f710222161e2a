"""docs/foxglove_layout.json is the layout ``ccd_server.viewer.layout`` builds, and it opens
the topics the viewer serves."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("foxglove")

from ccd_server.viewer.bridge import TOPICS  # noqa: E402
from ccd_server.viewer.layout import layout_text  # noqa: E402
from conftest import ROOT  # noqa: E402


def test_committed_layout_is_current():
    committed = (ROOT / "docs" / "foxglove_layout.json").read_text(encoding="utf-8")
    assert committed == layout_text(), "regenerate: python -m ccd_server.viewer.layout docs/foxglove_layout.json"


def _strings(doc):
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield k
            yield from _strings(v)
    elif isinstance(doc, list):
        for v in doc:
            yield from _strings(v)
    elif isinstance(doc, str):
        yield doc


def test_layout_names_only_served_topics():
    doc = json.loads(layout_text())
    used = {s.split(".")[0] for s in _strings(doc) if s.startswith("/")}
    assert used <= set(TOPICS) and {"/map", "/robots", "/plans", "/sensors", "/obstacles", "/status"} <= used
