"""Masked photometric stereo (normals.py) on tiny synthetic scenes with known answers."""

from __future__ import annotations

import dask.array as da
import numpy as np
import pytest

from paintscan_dask.model.conventions import light_vector, normals_from_height
from paintscan_dask.evaluation.metrics import angular_error_deg
from paintscan_dask.model.instrument import response_matrix
from paintscan_dask.evaluation.normal_map import normal_map_legend, normal_map_rgb
from paintscan_dask.kernels.photometric_stereo import luminance, luminance_weights, photometric_stereo
from paintscan_dask.stages.normals import normals_dask

AZIMUTHS = [0, 90, 180, 270, 45, 135, 315, 225]  # the columns of Eq. 10


def sphere(n=48):
    """Unit normals (3, n, n) of a sphere filling most of the tile; NaN outside."""
    yy, xx = np.mgrid[0:n, 0:n]
    u, v = (xx - n / 2 + 0.5) / (0.45 * n), (yy - n / 2 + 0.5) / (0.45 * n)
    r2 = u * u + v * v
    normal = np.stack([u, v, np.sqrt(np.clip(1 - r2, 0, None))])
    normal[:, r2 >= 0.9] = np.nan
    return normal


def render(normal, light, albedo):
    """Lambertian luminance (D, L, y, x) = albedo_k n.l_jk; attached shadows (n.l <= 0) invalid."""
    dot = np.einsum("dka,ayx->dkyx", light, normal)
    valid = np.isfinite(dot) & (dot > 0)
    return np.asarray(albedo)[None] * dot, valid


def eq10_lights(lamp_azimuths=(0,)):
    """(8, lamps, 3): lamp k lights from azimuth a_j + lamp_azimuths[k] in direction j."""
    return np.stack([light_vector(np.add(AZIMUTHS, a), 45) for a in lamp_azimuths], axis=1)


def test_sphere_under_the_eight_lights_of_eq_10():
    normal = sphere()
    light = eq10_lights()
    I, valid = render(normal, light, np.full((1, 48, 48), 0.7))
    got, albedo = photometric_stereo(I, valid, light)
    inside = np.isfinite(normal[0])
    err = angular_error_deg(got, normal, inside)
    assert err["max"] < 0.5 and err["count"] > 0.9 * inside.sum()
    np.testing.assert_allclose(albedo[0][np.isfinite(got[0])], 0.7 * np.cos(np.pi / 4), rtol=1e-5)
    assert got.dtype == np.float32 and albedo.dtype == np.float32
    assert np.all(got[2][np.isfinite(got[2])] > 0)
    np.testing.assert_allclose(np.linalg.norm(got[:, inside & np.isfinite(got[0])], axis=0), 1, atol=1e-6)


def test_dropping_two_of_eight_observations_per_pixel_is_still_exact():
    normal = sphere()
    light = eq10_lights()
    I, valid = render(normal, light, np.full((1, 48, 48), 0.5))
    rng = np.random.default_rng(1)
    drop = np.argsort(rng.random((8, 48, 48)), axis=0)[:2]  # two random directions per pixel
    spoiled = I.copy()
    for k in range(2):
        np.put_along_axis(valid[:, 0], drop[k][None], False, axis=0)
        np.put_along_axis(spoiled[:, 0], drop[k][None], 5.0, axis=0)  # a highlight, masked out
    got, _ = photometric_stereo(spoiled, valid, light)
    ok = np.isfinite(got[0])
    assert ok.sum() > 0.8 * np.isfinite(normal[0]).sum()
    assert angular_error_deg(got, normal, ok)["max"] < 0.5


@pytest.mark.parametrize("azimuths", [[0, 180], [0], [90, 270]])
def test_fewer_than_three_distinct_lights_give_nan(azimuths):
    normal = sphere(16)
    light = light_vector(azimuths, 45)[:, None, :]
    I, _ = render(normal, light, np.ones((1, 16, 16)))
    got, albedo = photometric_stereo(I, np.ones(I.shape, bool), light)
    assert np.isnan(got).all() and np.isnan(albedo).all()


def test_two_lights_of_one_lamp_and_one_of_the_other_do_not_fix_n():
    # three distinct lights, but lamp 2's single observation only fixes its own albedo
    light = np.stack([light_vector([0, 90, 180], 45), light_vector([180, 270, 135], 45)], axis=1)
    n = np.array([0.2, 0.1, 0.97]) / np.linalg.norm([0.2, 0.1, 0.97])
    I = np.einsum("dka,a->dk", light, n)[..., None] * np.array([0.5, 0.3])[None, :, None]
    valid = np.zeros(I.shape, bool)
    valid[[0, 1], 0] = True
    valid[2, 1] = True
    got, _ = photometric_stereo(I, valid, light)
    assert np.isnan(got).all()
    valid[2, 0] = True  # a third light of lamp 1: now n is fixed
    got, _ = photometric_stereo(I, valid, light)
    np.testing.assert_allclose(got[:, 0], n, atol=1e-6)


@pytest.mark.parametrize("albedo_model", ["per_lamp", "shared"])
def test_a_normal_turned_away_from_a_lit_observation_is_rejected(albedo_model):
    light = light_vector(np.arange(8) * 45.0, 45)[:, None, :]
    n = np.array([np.sin(np.deg2rad(70)), 0.0, np.cos(np.deg2rad(70))])  # a steep wall facing +x
    I = 0.5 * np.maximum(light @ n, 0.0)[..., None]
    valid = I > 0  # the attached shadows dropped by selection
    got, _ = photometric_stereo(I, valid, light, albedo_model=albedo_model)
    np.testing.assert_allclose(got[:, 0], n, atol=1e-6)
    valid[4] = True  # the light facing the wall's back kept, reading black: consistent
    got, _ = photometric_stereo(I, valid, light, albedo_model=albedo_model)
    assert np.isfinite(got).all()
    I[4] = 0.02  # ... reading stray light: the fitted normal turns away from a light it says it sees
    assert (light[4, 0] @ n) < 0
    got, _ = photometric_stereo(I, valid, light, albedo_model=albedo_model)
    assert np.isnan(got).all()


def test_opposite_lamps_with_different_albedos_recover_the_normal():
    normal = sphere()
    light = eq10_lights((0, 180))
    yy, xx = np.mgrid[0:48, 0:48]
    albedo = np.stack([0.6 + 0.2 * np.sin(xx / 5.0), 0.15 + 0.1 * np.cos(yy / 3.0)])  # a colourful paint
    I, valid = render(normal, light, albedo)
    valid[:3, 1] = False  # the blue lamp spoiled in three directions
    got, a = photometric_stereo(I, valid, light)
    ok = np.isfinite(got[0])
    assert ok.sum() > 0.95 * np.isfinite(normal[0]).sum()
    assert angular_error_deg(got, normal, ok)["max"] < 0.5
    np.testing.assert_allclose(a[:, ok], albedo[:, ok] * np.cos(np.pi / 4), rtol=1e-4)
    # a single shared albedo cannot explain it: the paper's Eq. 9 as written is biased here
    biased, _ = photometric_stereo(I, valid, light, albedo_model="shared")
    assert angular_error_deg(biased, normal, ok)["max"] > 5


def test_same_side_lamps_share_the_light_and_mask_either_lamp():
    normal = sphere()
    light = eq10_lights((0, 0))
    I, valid = render(normal, light, np.stack([np.full((48, 48), 0.8), np.full((48, 48), 0.2)]))
    valid[:4, 1] = False  # blue shadowed in half the directions
    got, _ = photometric_stereo(I, valid, light)
    assert angular_error_deg(got, normal)["max"] < 0.5


def test_noise_is_averaged_and_refinement_helps():
    normal = sphere()
    light = eq10_lights((0, 180))
    I, valid = render(normal, light, np.stack([np.full((48, 48), 0.6), np.full((48, 48), 0.2)]))
    noisy = I + np.random.default_rng(3).normal(0, 0.004, I.shape)
    closed, _ = photometric_stereo(noisy, valid, light, refine=0)
    refined, _ = photometric_stereo(noisy, valid, light)
    assert angular_error_deg(refined, normal)["mean"] <= angular_error_deg(closed, normal)["mean"] + 1e-6
    assert angular_error_deg(refined, normal)["mean"] < 2.0


def test_a_surface_rising_toward_plus_x_has_negative_nx():
    z = np.tile(np.arange(16.0) * 10.0, (16, 1))  # um, rising along columns (+x)
    truth = normals_from_height(z, 0.05)
    assert np.all(truth[0] < 0)
    light = eq10_lights()
    I, valid = render(truth, light, np.ones((1, 16, 16)))
    got, _ = photometric_stereo(I, valid, light)
    assert np.all(got[0] < 0) and np.allclose(got[1], 0, atol=1e-6)
    np.testing.assert_allclose(got, truth, atol=1e-6)


def test_luminance_weights_read_a_flat_grey_as_its_reflectance():
    from paintscan_dask.simulate.scanner import spectral_responses

    H = response_matrix(spectral_responses())
    grey = np.full(H.shape[1], 0.4)
    rho = (H @ grey).reshape(2, 3)
    w = luminance_weights(H)
    np.testing.assert_allclose(np.sum(w * rho, axis=1), 0.4, rtol=1e-9)


def test_nan_observations_are_invalid_and_inputs_are_checked():
    light = eq10_lights()
    n = np.array([0.1, 0.2, 0.97]) / np.linalg.norm([0.1, 0.2, 0.97])
    I = (light @ n)[..., None] * 0.5
    I[0] = np.nan
    got, _ = photometric_stereo(I, np.ones(I.shape, bool), light)
    np.testing.assert_allclose(got[:, 0], n, atol=1e-6)
    with pytest.raises(ValueError, match="albedo_model"):
        photometric_stereo(I, np.ones(I.shape, bool), light, albedo_model="mean")
    with pytest.raises(ValueError, match="light"):
        photometric_stereo(I, np.ones(I.shape, bool), light[:4])


def test_chunked_equals_unchunked_including_ragged_chunks():
    normal = sphere(40)
    light = eq10_lights((0, 180))
    I, valid = render(normal, light, np.stack([np.full((40, 40), 0.6), np.full((40, 40), 0.3)]))
    weights = np.array([[0.2, 0.7, 0.1], [0.1, 0.3, 0.6]])
    rgb_ratio = np.array([[0.5, 1.0, 1.5], [0.8, 1.0, 1.2]])  # any RGB with the right weighted sum
    aligned = I[:, :, None] * rgb_ratio[None, :, :, None, None] / np.sum(weights * rgb_ratio, axis=1)[None, :, None, None, None]
    aligned[~np.repeat(valid[:, :, None], 3, axis=2)] = np.nan
    np.testing.assert_allclose(luminance(aligned, weights)[valid], I[valid], rtol=1e-12)
    whole_n, whole_a = photometric_stereo(luminance(aligned, weights), valid, light)
    dn, dalb = normals_dask(da.from_array(aligned, chunks=(3, 1, 3, 17, 13)), da.from_array(valid, chunks=(8, 2, 9, 40)),
                            light, weights=weights)
    assert dn.chunks[1:] == ((17, 17, 6), (13, 13, 13, 1))
    got_n, got_a = da.compute(dn, dalb)
    np.testing.assert_array_equal(got_n, whole_n)
    np.testing.assert_array_equal(got_a, whole_a[0])
    with pytest.raises(ValueError, match="albedo_lamp"):
        normals_dask(da.from_array(aligned), valid, light, weights=weights, albedo_lamp=2)


def test_metrics_and_the_fig_9_colour_map():
    normal = sphere(32)
    err = angular_error_deg(normal, normal)
    assert err["max"] < 1e-6 and err["count"] == np.isfinite(normal[0]).sum()
    tilted = normals_from_height(np.tile(np.arange(8.0), (8, 1)) * 50.0, 0.05)  # 45 degrees toward -x
    flat = np.zeros_like(tilted)
    flat[2] = 1
    assert angular_error_deg(tilted, flat)["mean"] == pytest.approx(45.0)
    rgb = normal_map_rgb(flat)
    np.testing.assert_allclose(rgb, 1.0)  # vertical is white, as in Fig. 9
    rgb = normal_map_rgb(normal)
    assert rgb.shape == (32, 32, 3) and np.all(rgb[~np.isfinite(normal[0])] == 0)
    assert normal_map_legend(33).shape == (33, 33, 3)


def test_closed_form_3x3_eigen_and_solve_match_lapack():
    from paintscan_dask.kernels.photometric_stereo import _eigenvalues3, _null_vector3, _solve3
    rng = np.random.default_rng(11)
    X = rng.normal(size=(2000, 3, 3))
    S = X @ X.transpose(0, 2, 1)
    S[:500] = X[:500, :, :2] @ X[:500, :, :2].transpose(0, 2, 1)  # rank 2: smallest eigenvalue 0 (coplanar lights)
    S[500] = 2.5 * np.eye(3)  # all three equal
    expected = np.linalg.eigvalsh(S)
    got = _eigenvalues3(S)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * expected[:, 2:].max())
    simple = (expected[:, 1] - expected[:, 0]) > 1e-3 * expected[:, 2]
    v = _null_vector3(S[simple], got[simple, 0])
    reference = np.linalg.eigh(S[simple])[1][:, :, 0]
    assert np.abs(np.sum(v * reference, axis=1)).min() > 1 - 1e-9
    b = rng.normal(size=(2000, 3))
    well = simple & (expected[:, 0] > 1e-3 * expected[:, 2])
    np.testing.assert_allclose(_solve3(S[well], b[well]), np.linalg.solve(S[well], b[well][..., None])[..., 0],
                               rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("lamps", [(0,), (0, 180), (0, 0)], ids=["one", "opposite", "same"])
def test_compiled_photometric_stereo_equals_numpy(lamps):
    rng = np.random.default_rng(len(lamps))
    shape = (29, 41)
    tilt, azimuth = np.deg2rad(rng.uniform(0, 50, shape)), rng.uniform(0, 2 * np.pi, shape)
    normal = np.stack([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)])
    light = eq10_lights(lamps)
    I, valid = render(normal, light, rng.uniform(0.1, 0.9, (len(lamps),) + shape))
    I *= 1 + 0.01 * rng.standard_normal(I.shape)
    valid &= rng.random(valid.shape) > 0.3  # drops: some pixels keep too few lights and are rejected
    I[2, 0, 5, 7] = np.nan
    valid[:, :, 0, :3] = False  # nothing at all
    reference = photometric_stereo(I, valid, light, compiled=False)
    got = photometric_stereo(I, valid, light)
    rejected = np.isnan(reference[0][0])
    assert rejected.any() and not rejected.all()
    for g, r in zip(got, reference):
        assert g.dtype == np.float32 and g.shape == r.shape
        np.testing.assert_array_equal(np.isnan(g), np.isnan(r))
        np.testing.assert_allclose(g, r, rtol=2e-7, atol=1e-7)


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64, np.int32])
def test_luminance_is_the_einsum(dtype):
    rng = np.random.default_rng(4)
    aligned = (rng.uniform(0, 20, (8, 2, 3, 11, 7))).astype(dtype)
    weights = rng.uniform(0.1, 0.5, (2, 3))
    got = luminance(aligned, weights)
    np.testing.assert_array_equal(got, np.einsum("dlc...,lc->dl...", aligned.astype(np.float64), weights))
    assert got.dtype == np.float64 and got.shape == (8, 2, 11, 7)
