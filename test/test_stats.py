"""The package's chi-square quantiles against scipy's (an independent implementation)."""

import numpy as np
import pytest
from scipy.stats import chi2

from uwb_relpose.core.stats import chi2_median, chi2_quantile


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
