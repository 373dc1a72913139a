"""`minimal_box` on a cloud whose every point is on its convex hull (a scanned ball)."""
import numpy as np

from cellctl.vision.measure import minimal_box


def test_ball_gives_its_bounding_cube_and_holds_every_point():
    rng = np.random.default_rng(3)
    v = rng.normal(size=(3000, 3))
    P = 0.05 * v / np.linalg.norm(v, axis=1, keepdims=True) + [0.2, -0.1, 0.9]     # 10 cm ball
    best, pca = minimal_box(P)
    q = (P - best.centre) @ best.axes
    assert np.all(np.abs(q) <= best.dimensions / 2 + 1e-9)
    # any box around a 10 cm ball is at least the 10 cm cube; the sample reaches nearly to it
    assert 0.97 * 0.1 ** 3 <= best.volume <= 1.001 * pca.volume
    assert np.allclose(best.dimensions, 0.1, atol=0.003)
