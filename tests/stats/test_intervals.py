import math
import subprocess
import sys

import pytest

from tvaudit.stats import success_rate, wilson_interval

Z = 1.959963984540054  # standard normal 97.5% quantile


def wilson_by_hand(x: int, n: int) -> tuple[float, float]:
    p = x / n
    denom = 1 + Z**2 / n
    centre = (p + Z**2 / (2 * n)) / denom
    half = Z / denom * math.sqrt(p * (1 - p) / n + Z**2 / (4 * n**2))
    return 100 * (centre - half), 100 * (centre + half)


@pytest.mark.parametrize("x,n", [(0, 20), (1, 20), (3, 20), (10, 20), (17, 20), (19, 20), (20, 20), (7, 13), (0, 1)])
def test_wilson_matches_the_closed_form(x, n):
    lo, hi = wilson_interval(x, n)
    hand_lo, hand_hi = wilson_by_hand(x, n)
    assert lo == pytest.approx(max(0.0, hand_lo), abs=1e-9)
    assert hi == pytest.approx(min(100.0, hand_hi), abs=1e-9)


def test_paper_anchor_values():
    # The paper: 0/20 -> [0, 16]%, 17/20 -> [64, 95]%.
    assert wilson_interval(0, 20) == (0.0, pytest.approx(16.11, abs=0.01))
    lo, hi = wilson_interval(17, 20)
    assert (round(lo), round(hi)) == (64, 95)
    assert success_rate(19, 20) == 95.0


def test_the_package_names_load_on_use_and_only_those():
    code = ("import sys, tvaudit.stats as st\n"
            "before = 'statsmodels' in sys.modules\n"
            "from tvaudit.stats import Thresholds\n"
            "light = 'statsmodels' in sys.modules\n"
            "from tvaudit.stats import wilson_interval\n"
            "print(before, light, 'statsmodels' in sys.modules, wilson_interval(0, 20)[1] > 16)\n"
            "try:\n    from tvaudit.stats import wilson\nexcept ImportError as e:\n    print(e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True).stdout
    lines = out.splitlines()
    assert lines[0] == "False False True True"
    assert lines[1].startswith("cannot import name 'wilson' from 'tvaudit.stats'")
