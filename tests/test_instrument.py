"""The instrument model: H, the V(lambda) fit (Eq. 7), light vectors."""

from __future__ import annotations

import numpy as np
import pytest

from paintscan_dask.model import instrument
from paintscan_dask.model.conventions import WAVELENGTHS
from paintscan_dask.io.scanset import Lamp
from paintscan_dask.model.spectra import (REFLECTANCE_SETS, camera_sensitivities, illuminant_spd, luminous_efficiency,
                                    reflectance_set)


def test_response_matrix_integrates_in_5nm_steps():
    responses = np.random.default_rng(0).random((6, 61))
    H = instrument.response_matrix(responses)
    s = np.full(61, 0.5)
    np.testing.assert_allclose(H @ s, 0.5 * 5.0 * responses.sum(axis=1))
    with pytest.raises(ValueError, match="must be"):
        instrument.response_matrix(np.ones((6, 31)))


def test_responses_from_parts_are_lamp_major():
    lamps = np.stack([np.ones(61), np.linspace(2, 1, 61)])
    camera = np.column_stack([np.full(61, 1.0), np.full(61, 2.0), np.full(61, 3.0)])
    r = instrument.responses_from_parts(lamps, camera)
    np.testing.assert_allclose(r[:3, 0], [1, 2, 3])       # white lamp R, G, B
    np.testing.assert_allclose(r[3:, 0], [2, 4, 6])       # blue lamp R, G, B


def test_luminance_fit_recovers_weights_when_v_is_in_the_span():
    rng = np.random.default_rng(1)
    others = rng.random((5, 61))
    v = luminous_efficiency()
    truth = np.array([0.3, -0.2, 0.5, 0.1, 0.05, 0.7])
    # build six responses whose combination with `truth` is exactly V
    sixth = (v - truth[:5] @ others) / truth[5]
    H = instrument.response_matrix(np.vstack([others, sixth]))
    fit = instrument.fit_luminance(H)
    np.testing.assert_allclose(fit.weights, truth, rtol=1e-8)
    assert fit.relative_residual < 1e-10
    s = reflectance_set("colorchecker")[5]
    assert fit.luminance(H @ s) == pytest.approx(np.sum(v * s) * 5.0, rel=1e-8)


def test_luminance_fit_of_a_real_scanner_leaves_a_residual():
    responses = instrument.responses_from_parts([illuminant_spd("FL2"), illuminant_spd("FL7")],
                                                camera_sensitivities())
    fit = instrument.fit_luminance(instrument.response_matrix(responses))
    assert 0 < fit.relative_residual < 1


def test_light_vectors_follow_the_registered_rotation():
    lamps = [Lamp("white", 0.0), Lamp("blue", 180.0, 60.0)]
    L = instrument.light_vectors(lamps, [0.0, 90.0, 2.5])
    assert L.shape == (3, 2, 3)
    np.testing.assert_allclose(L[0, 0], [np.sqrt(0.5), 0, np.sqrt(0.5)], atol=1e-12)
    np.testing.assert_allclose(L[0, 1], [-np.sin(np.deg2rad(60)), 0, 0.5], atol=1e-12)
    np.testing.assert_allclose(L[1, 0], [0, -np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)
    azimuth = np.rad2deg(np.arctan2(L[2, 0, 1], L[2, 0, 0]))
    assert azimuth == pytest.approx(-2.5)


def test_measured_reflectance_sets_are_on_the_grid():
    for name in REFLECTANCE_SETS:
        values = reflectance_set(name)
        assert values.shape[1] == WAVELENGTHS.size and values.shape[0] >= 14
        assert 0 <= values.min() and values.max() <= 1
