"""The conventions of REFERENCE section 3, checked on cases worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from paintscan_dask.model import conventions as cv


def test_rotation_turns_x_toward_y():
    # y points down the image: +90 degrees takes a point right of the centre to below it
    np.testing.assert_allclose(cv.rotation_matrix(90) @ [1.0, 0.0], [0.0, 1.0], atol=1e-12)


@pytest.mark.parametrize("theta", [0.0, 3.0, 45.0, 90.0, -137.5, 180.0])
def test_placement_affine_keeps_the_centre_and_reports_its_rotation(theta):
    centre, shift = np.array([100.0, 80.0]), np.array([2.5, -1.0])
    affine = cv.placement_affine(theta, shift, centre)
    np.testing.assert_allclose(affine @ [*centre, 1.0], centre + shift)
    assert cv.affine_rotation_deg(affine) == pytest.approx(theta if theta != -180 else 180.0)
    p = np.array([130.0, 20.0, 1.0])
    there = affine @ p
    back = cv.invert_affine(affine) @ [*there, 1.0]
    np.testing.assert_allclose(back, p[:2], atol=1e-9)


def test_compose_applies_inner_first():
    a = cv.placement_affine(30, [1, 2], [0, 0])
    b = cv.placement_affine(-10, [5, 0], [3, 3])
    p = np.array([7.0, -2.0])
    np.testing.assert_allclose(cv.compose_affines(a, b) @ [*p, 1], a @ [*(b @ [*p, 1]), 1])


def test_light_vectors_are_the_columns_of_eq_10():
    # REFERENCE section 2: azimuths 0, 90, 180, 270, 45, 135, 315, 225 at 45 degrees incidence
    s, h = 1 / np.sqrt(2), 0.5
    expected = np.array([[s, 0, s], [0, s, s], [-s, 0, s], [0, -s, s],
                         [h, h, s], [-h, h, s], [h, -h, s], [-h, -h, s]])
    got = cv.light_vector([0, 90, 180, 270, 45, 135, 315, 225], 45)
    np.testing.assert_allclose(got, expected, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(got, axis=-1), 1.0)


def test_a_lamp_fixed_in_the_scanner_turns_the_other_way_in_the_painting():
    # the painting turned by +90 in the scanner sees a lamp at scanner azimuth 0 from azimuth -90
    np.testing.assert_allclose(cv.painting_light_vector(0, 45, 90), cv.light_vector(-90, 45), atol=1e-12)
    assert cv.painting_light_vector(0, 45, 90)[1] < 0


def test_normals_of_a_tilted_plane():
    pitch_mm = 0.05
    rows, cols = np.mgrid[0:20, 0:30]
    # z rises 10 um per pixel to the right (+x): dz/dx = 10 um / 50 um = 0.2
    height = 10.0 * cols + 0.0 * rows
    n = cv.normals_from_height(height, pitch_mm)
    expected = np.array([-0.2, 0.0, 1.0]) / np.linalg.norm([-0.2, 0.0, 1.0])
    np.testing.assert_allclose(n[:, 5, 5], expected, atol=1e-12)
    assert np.all(n[2] > 0)


def test_pixel_centres():
    np.testing.assert_allclose(cv.pixel_centres_mm(3, 0.5), [0.0, 0.5, 1.0])
    assert cv.WAVELENGTHS.size == 61 and cv.WAVELENGTHS[0] == 400 and cv.WAVELENGTHS[-1] == 700
    assert cv.band_names(["white", "blue"]) == ["white_R", "white_G", "white_B", "blue_R", "blue_G", "blue_B"]
