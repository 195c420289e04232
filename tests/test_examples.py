"""The README's research script runs (the documented API cannot rot), with the shipped policy."""

import numpy as np


def test_research_script_runs():
    from examples import research_script

    out = research_script.main(["--houses", "2", "--decisions", "3", "--size", "16"])
    assert set(out) == {"navigator"}
    for agg in out.values():
        assert agg["episodes"] == 2
        assert np.isfinite(agg["ne"]) and 0.0 <= agg["spl"] <= 1.0
