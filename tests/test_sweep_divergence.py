"""A sweep in which a known share of the vehicles diverges: the flag, the counts, NaN-safe
percentiles, drivers and plots, and the other vehicles' results unchanged."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import small_study

from jaxquad import sweep
from jaxquad.sweep import engine

DIVERGING = np.array([1, 5, 6, 17, 30])  # of 40 vehicles


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    study = sweep.load_study(small_study(tmp_path_factory.mktemp("study"), n=40))
    clean = sweep.simulate_vehicles(study)
    draw = engine.sample_vehicles

    def spinning(study_, start=0, stop=None):
        sample = draw(study_, start, stop)
        hit = np.isin(sample["index"], DIVERGING)
        sample["omega"] = np.where(hit[:, None], 1e30, sample["omega"])  # overflows at once
        return sample

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(engine, "sample_vehicles", spinning)
        broken = sweep.simulate_vehicles(study)
    return study, clean, broken


def test_the_diverging_vehicles_are_flagged_and_the_others_untouched(runs):
    study, clean, broken = runs
    assert not clean["diverged"].any()
    assert np.flatnonzero(broken["diverged"]).tolist() == DIVERGING.tolist()
    assert not broken["recovered"][DIVERGING].any()
    keep = ~np.isin(np.arange(study.n), DIVERGING)
    for name in sweep.METRICS:
        assert np.all(np.isnan(broken[name][DIVERGING])), name
        np.testing.assert_array_equal(broken[name][keep], clean[name][keep], err_msg=name)
    np.testing.assert_array_equal(broken["recovered"][keep], clean["recovered"][keep])


def test_the_summary_counts_them_and_its_statistics_skip_them(runs, tmp_path):
    study, _, broken = runs
    summary = sweep.summarize(study, broken)
    assert summary["diverged"] == {"count": 5, "fraction": 5 / 40}
    for name, entry in summary["metrics"].items():
        values = broken[name][np.isfinite(broken[name])]
        assert entry["count"] == values.size, name
        if values.size:
            assert entry["p50"] == pytest.approx(np.percentile(values, 50), rel=1e-5), name
            assert entry["max"] == pytest.approx(values.max(), rel=1e-5), name
    for name, driver in summary["drivers"].items():
        assert all(np.isfinite(r) for r in driver["spearman"].values()), name
    table = sweep.summary_table(summary)
    assert "diverged" in table and "nan" not in table.lower()
    written = sweep.plot_sweep(study, broken, summary, tmp_path)
    assert written and all(p.stat().st_size > 1000 for p in written)
