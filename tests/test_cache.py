"""Content-addressed result cache: equal content hits, any change misses."""

import os

import numpy as np
import pandas as pd
import pytest

from pipeline.cache import ResultCache, content_key, source_digest


def _frame():
    return pd.DataFrame({"t": np.arange(5) / 30.0, "vx": np.linspace(0, 0.3, 5)})


def test_equal_content_equal_key_and_changes_change_it():
    base = content_key(_frame(), {"cd3": 1.66, "cd0": 5.69}, "settings", 3)
    assert base == content_key(_frame(), {"cd0": 5.69, "cd3": 1.66}, "settings", 3)
    changed = _frame()
    changed.loc[2, "vx"] += 1e-12  # one number, one ulp-scale change
    assert content_key(changed, {"cd3": 1.66, "cd0": 5.69}, "settings", 3) != base
    assert content_key(_frame(), {"cd3": 1.67, "cd0": 5.69}, "settings", 3) != base
    assert content_key(_frame(), {"cd3": 1.66, "cd0": 5.69}, "settings", 4) != base
    # a float and an int of equal value are different settings
    assert content_key(1.0) != content_key(1)


def test_unhashable_type_is_refused():
    with pytest.raises(TypeError, match="cannot hash"):
        content_key(object())


def test_cache_round_trip_hits_and_disabled(tmp_path):
    cache = ResultCache(tmp_path / "c")
    calls = []

    def compute():
        calls.append(1)
        return {"rmse": np.array([0.01, 0.02])}

    key = content_key("x")
    a = cache.get_or_compute(key, compute)
    b = cache.get_or_compute(key, compute)
    assert len(calls) == 1 and cache.hits == 1 and cache.misses == 1
    np.testing.assert_array_equal(a["rmse"], b["rmse"])
    off = ResultCache(tmp_path / "c", enabled=False)
    off.get_or_compute(key, compute)
    assert len(calls) == 2


def test_corrupt_entry_is_recomputed(tmp_path):
    cache = ResultCache(tmp_path)
    key = content_key("y")
    cache.put(key, 1)
    (tmp_path / f"{key}.pkl").write_bytes(b"not a pickle")
    assert cache.get(key) is None
    assert cache.get_or_compute(key, lambda: 2) == 2
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_source_digest_is_stable():
    assert source_digest("pipeline.model") == source_digest("pipeline.model")
    assert source_digest("pipeline.model") != source_digest("pipeline.estimation")
