"""benchmarks/report.py --tiny: every figure it lists is written and loads, the document's tables
name every method and claim, and the measured numbers behave as they must."""
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
import report  # noqa: E402


@pytest.mark.slow
def test_tiny_report(tmp_path):
    out = tmp_path / "report"
    # its own compilation cache, so that programs the tiny run compiles twice (the same
    # program for settings it does not depend on) compile once, and nothing lands outside tmp_path
    env = {**os.environ, "JAXPPG_CACHE_DIR": str(tmp_path / "jax-cache")}
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "report.py"), "--tiny", "--out", str(out),
                           "--cache", str(tmp_path / "references")],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert re.search(r"the run took [\d.]+ s", done.stdout)

    text = (out / "results.md").read_text()
    results = json.loads((tmp_path / "references" / "results.json").read_text())
    linked = re.findall(r"!\[[^\]]*\]\(figures/([^)]+)\)", text)
    # every figure is shown in the document but the README's copy of one equal-time figure
    assert set(linked) | {"equal-time.png"} == set(results["figures"].values())
    for name in results["figures"].values():
        with Image.open(out / "figures" / name) as image:
            assert image.format == "PNG" and min(image.size) >= 100
            pixels = np.asarray(image.convert("L"))
        assert pixels.std() > 0                                  # not a blank canvas

    for heading in ("date (UTC)", "git commit", "machine", "time the run took", "report.py --tiny"):
        assert heading in text
    config = report.TINY
    guided = {method for _, methods in config.sweep for method in methods}
    for method in {"pt", *guided}:
        assert f"| `{method}` |" in text, method
    assert len(results["claims"]) == 5
    for claim in results["claims"]:
        assert claim["claim"] in text and claim["verdict"] in text
    # those that need only PT and `improved` are decided here too
    measured = [c["verdict"] != "not measured in this configuration" for c in results["claims"]]
    assert measured[0] and measured[2] and measured[4], results["claims"]

    runs = results["runs"]
    assert all(np.isfinite(r["relmse"]) and r["seconds"] > 0 for r in runs)
    pt = {r["value"]: r for r in runs if r["method"] == "pt" and r["budget"] == "spp"}
    # deterministic seeds: twice the samples of the same estimator, about half the error
    low, high = sorted(pt)
    assert pt[high]["relmse"] < 0.75 * pt[low]["relmse"], pt
    timed = [r for r in runs if r["method"] == "pt" and r["budget"] == "time"]
    assert timed and all(r["spp"] > pt[low]["spp"] and r["relmse"] < pt[low]["relmse"] for r in timed)
    for r in runs:
        if r["method"].startswith("improved") and r["budget"] == "spp":
            assert abs(sum(it["weight"] for it in r["iterations"]) - 1) < 1e-5
