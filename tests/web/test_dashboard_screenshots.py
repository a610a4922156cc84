"""The screenshots of docs/dashboard.md (tests/web/screenshots.py): every page photographed from a real server
without a console error, each image small (under 150 KiB), and each one named in the doc and committed.

Real fits (the pearl twice, a silver metallic) and records written as the rig monitor and the workers leave them:
about 40 s.
"""

from __future__ import annotations

import re

import pytest
from browser_harness import ROOT, Server
from screenshots import MAX_BYTES, VIEWPORT, build_lab, shots, take

pytestmark = pytest.mark.timeout(300)

DOC = ROOT / "docs" / "dashboard.md"
PNG = b"\x89PNG\r\n\x1a\n"


def test_every_page_is_photographed_small_and_shown_in_the_doc(browser, server: Server, pearl_fit, one_lobe_pearl,
                                                               silver_fit, tmp_path):
    lab = build_lab(server, pearl_fit, one_lobe_pearl, silver_fit)
    written = take(browser, server, server.key("tina", "technician"), lab, tmp_path)  # raises on a console error
    names = [name for name, *_ in shots(lab)]
    assert [path.name for path in written] == names
    for path in written:
        data = path.read_bytes()
        assert data.startswith(PNG) and len(data) < MAX_BYTES, (path.name, len(data))
        width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        assert (width, height) == (VIEWPORT["width"], VIEWPORT["height"])
    embedded = re.findall(r"!\[[^\]]+\]\(images/([\w.-]+\.png)\)", DOC.read_text())
    assert sorted(embedded) == sorted(names)
    for name in names:  # committed, as small
        committed = ROOT / "docs" / "images" / name
        assert committed.is_file() and committed.stat().st_size < MAX_BYTES, name
