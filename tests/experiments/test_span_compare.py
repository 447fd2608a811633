"""experiments/span_compare.py: seeds matched by id, the counts against the target, and paired
differences, on hand-made rows (no run needed)."""

import importlib.util
import os

import numpy as np
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_spec = importlib.util.spec_from_file_location(
    "span_compare", os.path.join(REPO, "experiments", "span_compare.py"))
span_compare = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(span_compare)


def _row(seed, bound, heldout, ret, kl=10.0, lam=0.5):
    return {"seed": seed, "lam": lam, "N": 25, "tasks": 2500, "span_bound": bound,
            "span_tasks": 1000, "span_start": 1500, "span_kl": kl, "longest_tasks": 2000,
            "longest_start": 500, "longest_kl": 2 * kl, "longest_bound": bound + 0.01,
            "heldout": heldout, "ratio": bound / heldout, "vacuous": False, "initial_cost": 0.4,
            "return_all": ret, "return_last200": ret + 10}


def test_paired_differences_match_seeds_by_id_not_position():
    base = [_row(0, 0.20, 0.10, -60.0), _row(1, 0.30, 0.20, -80.0), _row(2, 0.12, 0.10, -50.0)]
    # The other run lists its seeds in another order and lacks seed 2.
    other = [_row(1, 0.28, 0.20, -70.0, lam=0.05), _row(0, 0.15, 0.10, -65.0, lam=0.05)]
    s0 = span_compare.summary("a", base, 1.6, None)
    s1 = span_compare.summary("b", other, 1.6, base)
    assert "paired_seeds" not in s0
    assert s0["at_most_target"] == 2  # 2.0x no; 1.5x and 1.2x yes
    assert s1["paired_seeds"] == [1, 0] and s1["at_most_target"] == 2
    d_ratio = [0.28 / 0.20 - 0.30 / 0.20, 0.15 / 0.10 - 0.20 / 0.10]
    assert s1["diff_ratio"]["mean"] == pytest.approx(np.mean(d_ratio))
    assert s1["diff_return_all"]["mean"] == pytest.approx(np.mean([10.0, -5.0]))
    lo, hi = s1["diff_return_all"]["mean_ci95"]
    assert -5.0 <= lo <= hi <= 10.0
    text = span_compare.markdown([s0, s1], 1.6)
    assert "| a | 0.5 | 3 x 2500 | 0.120-0.300 | 1.20-2.00x | 2 of 3 |" in text
    assert "| b | 0.05 | 2 x 2500 |" in text and "| b | 2 |" in text


def test_seed_ranges_are_checked():
    assert span_compare.parse_seeds("0:5") == (0, 5)
    assert span_compare.parse_seeds(None) is None
    for bad in ("5", "a:b", "3:3", "-1:2"):
        with pytest.raises(SystemExit, match="--seeds"):
            span_compare.parse_seeds(bad)
