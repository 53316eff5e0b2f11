"""Ragged chunks: the block helpers, and chunked == unchunked for every kernel that reads a halo.

Hypothesis draws the chunkings: any block sizes, the last one often 1 px, on shapes that are
no multiple of anything.
"""

from __future__ import annotations

import dask
import dask.array as da
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from paintscan_dask.chunking import halo_blocks, merge_small_blocks, regular, stored_chunks, with_halo_blocks
from paintscan_dask.model.conventions import UM_PER_MM, normals_from_gradients
from paintscan_dask.evaluation.metrics import height_errors, interior, normal_errors
from paintscan_dask.stages.height import height_dask
from paintscan_dask.kernels.selection import select_observations
from paintscan_dask.stages.select import valid_cube

from reliefs import synthetic_relief
from test_select import lights, scene

PITCH = 0.05


@st.composite
def chunking(draw, length, *, smallest=1):
    """Block sizes summing to ``length``: random cuts, and half the time a 1 px last block."""
    if length <= smallest:
        return (length,)
    cuts = draw(st.lists(st.integers(smallest, length - 1), max_size=5, unique=True))
    edges = sorted({0, length, *cuts})
    if draw(st.booleans()) and length - 1 not in edges:
        edges = sorted({*edges, length - 1})
    return tuple(int(b - a) for a, b in zip(edges[:-1], edges[1:]))


@given(st.lists(st.integers(1, 700), min_size=1, max_size=8), st.integers(1, 300))
def test_merged_blocks_cover_the_axis_and_are_never_narrower_than_the_minimum(sizes, minimum):
    merged = merge_small_blocks(sizes, minimum)
    assert sum(merged) == sum(sizes)
    assert len(merged) == 1 or min(merged) >= minimum
    edges = set(np.cumsum((0, *sizes)).tolist())
    assert set(np.cumsum((0, *merged)).tolist()) <= edges  # only whole blocks are joined


@given(st.integers(1, 5000), st.integers(1, 1024), st.integers(0, 300), st.sampled_from([1, 2, 4, 8]))
def test_halo_blocks_of_a_regular_grid_cover_whole_chunks(length, chunk, depth, multiple):
    chunk = multiple * -(-chunk // multiple)
    blocks = halo_blocks(regular(length, chunk), depth=depth, multiple=multiple)
    assert sum(blocks) == length
    assert len(blocks) == 1 or min(blocks) >= depth
    assert all(b % multiple == 0 for b in blocks[:-1])
    (zarr_chunk,) = stored_chunks((blocks,))
    inner_edges = np.cumsum(blocks)[:-1]
    assert np.all(inner_edges % zarr_chunk == 0)  # each block covers whole Zarr chunks of the stored grid


def test_examples_of_the_module():
    assert regular(1112, 512) == (512, 512, 88)
    assert halo_blocks((512, 512, 88), depth=128) == (512, 600)
    assert halo_blocks((512, 1), depth=3) == (513,)
    assert halo_blocks((100, 100, 30), depth=128) == (230,)
    assert halo_blocks((130, 130, 60), depth=16, multiple=4) == (132, 132, 56)
    assert halo_blocks((1, 256), depth=32, multiple=2) == (257,)
    x = da.zeros((600, 300), chunks=(512, 300))
    assert with_halo_blocks(x, {0: 128, 1: 128}).chunks == ((600,), (300,))
    assert with_halo_blocks(x, {0: 64}) is x


@pytest.fixture(scope="module")
def relief():
    z = synthetic_relief((203, 257), pitch_mm=PITCH, seed=4)
    q, p = np.gradient(z, PITCH * UM_PER_MM)
    one = height_dask(gradients=(da.from_array(p, chunks=-1), da.from_array(q, chunks=-1)), pitch_mm=PITCH,
                      overlap=32, robust_iterations=0).compute()
    return p, q, one


@settings(max_examples=25, deadline=None)
@given(st.data())
def test_height_of_any_chunking_equals_the_unchunked_one(relief, data):
    p, q, one = relief
    chunks = (data.draw(chunking(p.shape[0])), data.draw(chunking(p.shape[1])))
    with dask.config.set(scheduler="synchronous"):
        tiled = height_dask(gradients=(da.from_array(p, chunks=chunks), da.from_array(q, chunks=chunks)),
                            pitch_mm=PITCH, overlap=32, robust_iterations=0)
        d = tiled.compute() - one
    assert tiled.shape == p.shape and all(len(c) == 1 or min(c) >= 32 for c in tiled.chunks)
    # the bound of tiled against global least squares on ragged chunks (test_height)
    assert np.sqrt(np.mean((d - d.mean()) ** 2)) < 0.1 and abs(d.mean()) < 0.1


@pytest.fixture(scope="module")
def observations():
    light = lights((0.0, 0.0))
    aligned, _, _ = scene(light, shape=(37, 29), seed=5)
    saturated = np.zeros((8, 2, 37, 29), bool)
    saturated[4, 1, 30:33, 27:] = True
    return light, aligned, saturated, select_observations(aligned, light, saturated, noise=0.01)


@settings(max_examples=25, deadline=None)
@given(st.data())
def test_selection_of_any_chunking_equals_the_unchunked_one(observations, data):
    light, aligned, saturated, expected = observations
    ys, xs = data.draw(chunking(aligned.shape[3])), data.draw(chunking(aligned.shape[4]))
    lazy = valid_cube(da.from_array(aligned, chunks=(8, 2, 3, ys, xs)), light,
                      da.from_array(saturated, chunks=(8, 2, ys, xs)), noise=0.01)
    with dask.config.set(scheduler="synchronous"):
        np.testing.assert_array_equal(lazy.compute(), expected)


@pytest.fixture(scope="module")
def scores():
    rng = np.random.default_rng(6)
    inside = ndimage.binary_opening(rng.random((61, 47)) < 0.8, iterations=1)
    slope = ndimage.gaussian_filter(rng.normal(0, 1, (2, 61, 47)), (0, 2, 2))
    truth = normals_from_gradients(slope[0], slope[1])
    normal = normals_from_gradients(slope[0] + 0.05 * rng.normal(size=slope[0].shape), slope[1])
    normal[:, rng.random(inside.shape) < 0.05] = np.nan
    height, true_height = rng.normal(0, 10, (2, 61, 47))
    return inside, normal, truth, height, true_height


@settings(max_examples=25, deadline=None)
@given(st.data(), st.integers(1, 12))
def test_evaluation_of_any_chunking_equals_the_unchunked_one(scores, data, edge_px):
    inside, normal, truth, height, true_height = scores
    chunks = (data.draw(chunking(inside.shape[0])), data.draw(chunking(inside.shape[1])))
    with dask.config.set(scheduler="synchronous"):
        mask = interior(da.from_array(inside, chunks=chunks), edge_px=edge_px)
        expected = ndimage.binary_erosion(inside, iterations=edge_px, border_value=0)
        np.testing.assert_array_equal(mask.compute(), expected)
        if not expected.any():
            return
        chunked = normal_errors(da.from_array(normal, chunks=(3, *chunks)), truth, mask)
        whole = normal_errors(normal, truth, expected)
        assert chunked == pytest.approx(whole, rel=1e-12)
        chunked = height_errors(da.from_array(height, chunks=chunks), true_height, mask)
        assert chunked == pytest.approx(height_errors(height, true_height, expected), rel=1e-12)
