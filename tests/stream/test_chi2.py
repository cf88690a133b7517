"""Chi-square quantiles without scipy, against scipy.stats (the oracle)."""

import math

import pytest
from scipy.stats import chi2

from twin.stream.chi2 import chi2_cdf_series, chi2_ppf, chi2_sf

PROBABILITIES = (1e-12, 1e-6, 0.025, 0.3, 0.5, 0.9, 0.975, 0.9999, 1 - 1e-12)


@pytest.mark.parametrize("dof", range(1, 13))
def test_quantiles_equal_scipys_to_round_off(dof):
    for p in PROBABILITIES:
        assert chi2_ppf(p, dof) == pytest.approx(chi2.ppf(p, dof), rel=1e-13), p


@pytest.mark.parametrize("dof", range(1, 13))
def test_tails_equal_scipys(dof):
    for x in (1e-4, 0.3, 2.0, 11.0, 40.0, 150.0):
        assert chi2_sf(x, dof) == pytest.approx(chi2.sf(x, dof), rel=1e-12)
        if x < 20:
            assert chi2_cdf_series(x, dof) == pytest.approx(chi2.cdf(x, dof), rel=1e-12)


def test_edges_and_bad_arguments():
    assert chi2_sf(0.0, 3) == 1.0 and chi2_cdf_series(0.0, 3) == 0.0
    assert chi2_ppf(0.5, 2) == pytest.approx(2 * math.log(2), rel=1e-15)  # exp(-x/2) = 1/2
    for bad in (0.0, 1.0, -0.1, math.nan):
        with pytest.raises(ValueError):
            chi2_ppf(bad, 3)
    with pytest.raises(ValueError):
        chi2_sf(1.0, 0)
