"""The measured reflectance sets that a prior can be built from (``spectra.REFLECTANCE_SETS``)."""

from __future__ import annotations

import numpy as np
import pytest

from paintscan_dask.errors import PaintscanError
from paintscan_dask.model.priors import DEFAULT_PRIOR_SETS, prior_from_sets
from paintscan_dask.model.spectra import reflectance_set


def test_pmc_keeps_the_measured_values_at_its_10_nm_steps():
    import colour

    measured = np.array([sd.values for sd in colour.SDS_COLOURCHECKERS["PMC"].values()])  # 400..700 nm, 10 nm
    values = reflectance_set("pmc")
    assert values.shape == (30, 61)
    np.testing.assert_allclose(values[:, ::2], measured, atol=1e-12)
    assert "pmc" not in DEFAULT_PRIOR_SETS


def test_a_prior_from_pmc_holds_it_and_its_pairwise_km_mixtures():
    prior = prior_from_sets(("cie1995-tcs", "pmc"))
    n = 14 + 30
    assert len(prior) == n + n * (n - 1) // 2
    np.testing.assert_array_equal(prior.samples[14:n], reflectance_set("pmc"))
    with pytest.raises(PaintscanError, match="'munsell'"):
        prior_from_sets(("pmc", "munsell"))
