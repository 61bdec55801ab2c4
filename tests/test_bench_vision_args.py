"""The vision benchmark's unseen-tank seeds (pipeline.bench.vision --unseen-seeds)."""

from __future__ import annotations

import argparse

import pytest

from pipeline.bench.vision import main, seed_list


def test_seed_lists_parse():
    assert seed_list("1") == [1]
    assert seed_list("1,2, 5") == [1, 2, 5]
    for bad in ("", "1,x", "1,1", "-1"):
        with pytest.raises(argparse.ArgumentTypeError, match="seeds"):
            seed_list(bad)


def test_a_bad_seed_list_is_a_one_line_usage_error(capsys):
    with pytest.raises(SystemExit) as err:
        main(["--unseen-seeds", "2,2"])
    assert err.value.code == 2
    msg = capsys.readouterr().err.strip().splitlines()[-1]
    assert "--unseen-seeds" in msg and "distinct" in msg
