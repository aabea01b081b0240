"""The package's chi-square quantiles and tails against scipy's (an independent implementation)."""

import numpy as np
import pytest
from scipy.stats import chi2, ncx2

from uwb_relpose.core.stats import (_noncentral_chi2_sf, chi2_median, chi2_quantile,
                                    detectable_noncentrality)


@pytest.mark.parametrize('dof', [1, 2, 3, 4, 5, 6, 10, 35, 100, 600, 6000])
def test_quantiles_match_scipy_to_double_precision(dof):
    p = np.array([1e-6, 0.005, 0.05, 0.3, 0.5, 0.9, 0.95, 0.995, 1 - 1e-9])
    ours = chi2_quantile(p, dof)
    # Both are exact methods in float64: a few ulps of the quantile (1e-12 relative).
    np.testing.assert_allclose(ours, chi2.ppf(p, dof), rtol=1e-12)
    assert chi2_median(dof) == pytest.approx(chi2.median(dof), rel=1e-12)


def test_edges_and_broadcasting():
    assert chi2_quantile(0.0, 6) == 0.0 and chi2_quantile(1.0, 6) == np.inf
    assert np.isnan(chi2_quantile(1.5, 6)) and np.isnan(chi2_quantile(0.5, 0))
    both = chi2_quantile([0.005, 0.995], [6, 600])
    np.testing.assert_allclose(both, [chi2.ppf(0.005, 6), chi2.ppf(0.995, 600)], rtol=1e-12)
    assert isinstance(chi2_quantile(0.95, 6), float)


@pytest.mark.parametrize('dof', [1, 2, 6, 30, 200])
@pytest.mark.parametrize('nc', [0.5, 5.0, 40.0, 300.0])
def test_noncentral_tail_matches_scipy(dof, nc):
    x = np.array([0.2, 1.0, 0.5 * (dof + nc), dof + nc, 2.0 * (dof + nc)])
    ours = [_noncentral_chi2_sf(float(v), dof, nc) for v in x]
    # A sum of exact terms in float64 against scipy's own series: 1e-10 relative, and 1e-15
    # absolute for tails that underflow the relative test.
    np.testing.assert_allclose(ours, ncx2.sf(x, dof, nc), rtol=1e-10, atol=1e-15)


@pytest.mark.parametrize('dof', [1, 2, 6, 30])
def test_detectable_noncentrality_gives_the_power_it_was_asked_for(dof):
    lam = detectable_noncentrality(1e-3, dof, 0.8)
    assert ncx2.sf(chi2.isf(1e-3, dof), dof, lam) == pytest.approx(0.8, abs=1e-9)
    if dof == 1:
        # Baarda's classical value: (z(1 - 0.001 / 2) + z(0.8))^2 = (3.2905 + 0.8416)^2.
        assert lam == pytest.approx(17.075, abs=1e-3)
