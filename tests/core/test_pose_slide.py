"""A pose supported only by a plane of the model lying on a larger plane is not a located part."""
import numpy as np

from cellctl.vision import quality as Q


def _bracket(n=4000, seed=0):
    """Points on an L-bracket: a 0.1 x 0.06 base plate (z=0) and a 0.06 x 0.06 upright (x=0)."""
    rng = np.random.default_rng(seed)
    a = rng.uniform([0, 0, 0], [0.1, 0.06, 0], size=(n // 2, 3))
    b = rng.uniform([0, 0, 0], [0, 0.06, 0.06], size=(n // 2, 3))
    return np.vstack([a, b])


def _plane(half=0.5, step=0.002, z=0.0):
    g = np.arange(-half, half, step)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1)


def test_plate_on_a_table_plane_slides_freely():
    model = _bracket()
    # the upright below the table (hidden): only the base plate matches the table
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, 1.0, -1.0]) @ np.diag([1.0, -1.0, 1.0])
    scene = _plane()
    ratio = Q.slide_ratio(model, scene, T, 0.003, 0.1 * 0.13)
    assert ratio >= Q.SLIDE_MAX_RATIO
    q = Q.assess(model, scene, T, 0.003, diameter=0.13)
    assert q["unconstrained"] and q["confidence"] == 0.0


def test_bracket_seen_on_a_table_is_pinned_down():
    model = _bracket()
    # scene: the bracket's visible surfaces (base plate seen from above, upright from the front)
    # standing on a table whose plane is 1 mm below the plate
    rng = np.random.default_rng(1)
    vis = model[rng.random(len(model)) < 0.7]
    table = _plane(z=-0.001)
    table = table[~((table[:, 0] > 0) & (table[:, 0] < 0.1) & (table[:, 1] > 0) & (table[:, 1] < 0.06))]
    scene = np.vstack([vis, table])
    ratio = Q.slide_ratio(model, scene, np.eye(4), 0.0005, 0.1 * 0.13)
    assert ratio < Q.SLIDE_MAX_RATIO
    q = Q.assess(model, scene, np.eye(4), 0.0005, diameter=0.13)
    assert not q["unconstrained"]


def test_one_view_sees_all_of_a_scan_but_half_of_a_whole_model():
    model = _bracket()
    rng = np.random.default_rng(2)
    sphere = rng.normal(size=(3000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    whole = Q.max_view_fraction(sphere)
    cap = Q.max_view_fraction(sphere[sphere[:, 2] > 0.3])    # one camera's view of it
    assert 0.4 < whole < 0.65
    assert cap > 0.9
    assert Q.max_view_fraction(model) > 0.9                   # an open bracket: all of it seen at once
