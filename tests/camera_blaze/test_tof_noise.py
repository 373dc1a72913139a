"""Pure unit tests of the simulated ToF sensor model (drivers/sim/tof_noise.py)."""
from __future__ import annotations

import numpy as np

from cellctl.drivers.sim.tof_noise import ToFNoise, ToFNoiseParams, concavity, range_sigma


def _plane(z=2.0, shape=(120, 160)):
    return np.full(shape, z, np.float32), np.ones(shape, np.float32), np.full(shape, 0.7, np.float32)


def test_disabled_gives_exact_depth():
    d, c, a = _plane(1.234)
    d[:10] = 0
    img = ToFNoise(enabled=False).apply(d, c, a)
    assert np.array_equal(img.depth, d)
    assert np.all(img.confidence[:10] == 0) and np.all(img.confidence[10:] > 0)


def test_range_noise_grows_with_distance():
    p = ToFNoiseParams(multipath_gain=0.0)
    stds = []
    for z in (1.0, 3.0):
        d, c, a = _plane(z)
        img = ToFNoise(p, seed=1).apply(d, c, a)
        ok = img.depth > 0
        err = img.depth[ok] - z
        assert abs(err.mean()) < 0.0005                       # unbiased on a flat wall
        expected = float(range_sigma(np.float32(z), None, p))
        assert 0.85 * expected < err.std() < 1.4 * expected   # 1 mm + 1.5 mm/m, a bit more for weak returns
        stds.append(err.std())
    assert stds[1] > 2 * stds[0]


def test_seeded_and_reproducible():
    d, c, a = _plane()
    x = ToFNoise(seed=7).apply(d, c, a).depth
    y = ToFNoise(seed=7).apply(d, c, a).depth
    z = ToFNoise(seed=8).apply(d, c, a).depth
    assert np.array_equal(x, y) and not np.array_equal(x, z)


def test_flying_pixels_only_at_depth_edges():
    d, c, a = _plane(2.0)
    d[:, 80:] = 1.5                                           # a 0.5 m step at column 80
    p = ToFNoiseParams(sigma0=0.0, sigma_per_m=0.0, multipath_gain=0.0, flying_prob=1.0)
    out = ToFNoise(p, seed=3).apply(d, c, a).depth
    between = (out > 1.52) & (out < 1.98)
    cols = np.nonzero(between.any(axis=0))[0]
    assert set(cols) <= {79, 80}
    assert between[:, 79:81].mean() > 0.8


def test_multipath_biases_concave_corners_long():
    d, c, a = _plane(2.0)
    d[:, :60] = 1.6                                           # wall edge: the floor next to it is concave
    p = ToFNoiseParams(sigma0=0.0, sigma_per_m=0.0, flying_prob=0.0)
    out = ToFNoise(p, seed=0).apply(d, c, a).depth
    near = out[:, 61:66] - 2.0
    far = out[:, 120:] - 2.0
    assert near.min() > 0.0005 and near.max() <= p.multipath_max + 1e-6
    assert np.abs(far).max() < 1e-6
    assert np.all(concavity(d, 15)[:, :60] == 0)


def test_grazing_surfaces_drop_out():
    d, _, a = _plane(2.0)
    cos = np.tile(np.linspace(0.02, 1.0, 160, dtype=np.float32), (120, 1))
    img = ToFNoise(seed=2).apply(d, cos, a)
    dropped = img.depth == 0
    assert dropped[:, :5].mean() > 0.7                       # ~89 degrees
    assert dropped[:, 40:].mean() == 0
    assert np.all(img.confidence[dropped] == 0)


def test_intensity_follows_albedo_and_distance():
    d, c, a = _plane(2.0)
    a[:, 80:] = 0.1
    d[60:] = 1.0
    img = ToFNoise(enabled=False).apply(d, c, a)
    i = img.intensity.astype(float)
    assert i[0, 0] > 5 * i[0, 100]                           # bright vs dark at 2 m
    assert abs(i[100, 0] / i[0, 0] - 4.0) < 0.05             # 1/z^2

