"""Connected components of free space (episode sampling's reachability), against a breadth-first search."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from pcntf_warp._src.scenes.suites import connected_components


def bfs_labels(mask: np.ndarray) -> np.ndarray:
    ny, nx = mask.shape
    labels = np.full(mask.shape, -1)
    for start in zip(*np.nonzero(mask)):
        if labels[start] >= 0:
            continue
        members, queue = [start], deque([start])
        labels[start] = 0
        while queue:
            y, x = queue.popleft()
            for yy, xx in ((y - 1, x), (y + 1, x), (y, x - 1), (y, x + 1)):
                if 0 <= yy < ny and 0 <= xx < nx and mask[yy, xx] and labels[yy, xx] < 0:
                    labels[yy, xx] = 0
                    members.append((yy, xx))
                    queue.append((yy, xx))
        smallest = min(y * nx + x for y, x in members)
        for cell in members:
            labels[cell] = smallest
    return labels


@pytest.mark.parametrize("density", [0.3, 0.55, 0.6, 0.9])
def test_components_match_breadth_first_search(density):
    mask = np.random.default_rng(int(density * 100)).random((40, 57)) < density
    np.testing.assert_array_equal(connected_components(mask), bfs_labels(mask))


def test_a_long_serpentine_corridor_is_one_component():
    mask = np.ones((81, 81), bool)
    mask[1::4, :-1] = False
    mask[3::4, 1:] = False
    labels = connected_components(mask)
    assert set(np.unique(labels)) == {-1, 0}
