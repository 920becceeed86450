import math

import numpy as np
import pytest

from anatomap.planner.errors import ConfigError
from anatomap.planner.geometry.cone import Cone, LatticeIndex
from anatomap.planner.geometry.points import lattice_points


def test_cone_containment_known_points():
    cone = Cone(depth_mm=50, half_angle_deg=30)
    apex = np.zeros(3)
    axis = np.array([0.0, 0.0, -1.0])
    r40 = 40 * math.tan(math.radians(30))
    pts = np.array(
        [
            [0, 0, -10],  # on axis
            [0, 0, 10],  # behind the apex
            [0, 0, -51],  # too deep
            [r40 - 0.01, 0, -40],  # just inside the wall
            [r40 + 0.01, 0, -40],  # just outside
            [0, 0, 0],  # the apex itself
        ]
    )
    assert cone.contains(apex, axis, pts).tolist() == [True, False, False, True, False, True]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"depth_mm": 0},
        {"depth_mm": -5},
        {"half_angle_deg": 0},
        {"half_angle_deg": 90},
        {"depth_mm": float("nan")},
    ],
)
def test_invalid_cone_raises(kwargs):
    with pytest.raises(ConfigError, match="sensor"):
        Cone(**kwargs)


def test_lattice_incidence_equals_exact_kdtree_incidence():
    rng = np.random.default_rng(0)
    box_min, box_max, sp = np.zeros(3), np.array([90.0, 60.0, 90.0]), 4.0
    pts = lattice_points(box_min, box_max, sp)
    axes = [np.arange(lo + sp / 2, hi, sp) for lo, hi in zip(box_min, box_max, strict=True)]
    shape = tuple(len(a) for a in axes)
    ids = np.arange(len(pts)).reshape(shape)
    idx = LatticeIndex(pts[0].copy(), sp, ids)
    cone = Cone()
    apexes = np.column_stack([rng.uniform(0, 90, 40), np.full(40, 58.0), rng.uniform(0, 90, 40)])
    axes = rng.normal(size=(40, 3)) * 0.3 + [0, -1, 0]
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    a = idx.incidence(cone, apexes, axes, len(pts))
    b = cone.incidence(apexes, axes, pts)
    assert a.nnz > 0
    assert (a != b).nnz == 0


def test_enclosing_ball_contains_cone():
    cone = Cone(depth_mm=50, half_angle_deg=30)
    c, r = cone.enclosing_ball()
    rim = np.array(
        [
            [cone.radius_mm * math.cos(t), cone.radius_mm * math.sin(t), -50]
            for t in np.linspace(0, 2 * math.pi, 16)
        ]
    )
    centre = np.array([0, 0, -c])
    assert np.all(np.linalg.norm(rim - centre, axis=1) <= r + 1e-9)
    assert c <= r + 1e-9
