"""The evaluation's statistics: Wilson intervals against published values, and their overlap."""

import pytest

from flows.evaluation.stats import overlap, rate_with_interval, wilson_interval


@pytest.mark.parametrize(
    ("successes", "trials", "low", "high"),
    [  # Wilson score intervals at 95% (Newcombe 1998, table I; and the closed form at p = 0 and 1)
        (81, 263, 0.2553, 0.3662),
        (15, 148, 0.0624, 0.1605),
        (0, 20, 0.0, 0.1611),
        (20, 20, 0.8389, 1.0),
        (1, 29, 0.0061, 0.1718),
    ],
)
def test_wilson_interval_matches_published_values(successes, trials, low, high):
    got = wilson_interval(successes, trials)
    assert got == pytest.approx((low, high), abs=6e-4)


def test_rates_and_overlap():
    assert rate_with_interval(0, 0) == {"success_rate": 0.0, "ci95": [0.0, 1.0]}
    assert rate_with_interval(9, 10)["ci95"][0] > rate_with_interval(1, 10)["ci95"][1]
    assert not overlap(rate_with_interval(19, 20)["ci95"], rate_with_interval(5, 20)["ci95"])
    assert overlap(rate_with_interval(3, 5)["ci95"], rate_with_interval(2, 5)["ci95"])
