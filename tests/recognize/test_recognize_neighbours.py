"""Two parts lying against each other in a bin, each showing its surface as clutter around the
other: the search found neither the less visible one nor, because of it, the other."""
from __future__ import annotations

import numpy as np
import pytest

from cellctl.vision import recognize as rec
from cellctl.vision.recognize_synth import cad_part, random_bin


@pytest.fixture(scope="module")
def part():
    return rec.prepare_model(mesh=cad_part()).warm()


def _errors(model, T, T_true):
    """(centre error / diameter, rotation error in degrees)."""
    c = np.linalg.norm(T[:3, :3] @ model.centre + T[:3, 3] - T_true[:3, :3] @ model.centre - T_true[:3, 3])
    cos = (np.trace(T[:3, :3].T @ T_true[:3, :3]) - 1) / 2
    return c / model.diameter, float(np.degrees(np.arccos(np.clip(cos, -1, 1))))


def test_part_blocked_by_a_missed_neighbour_found(part):
    """Bench-style bin of 12 CAD parts (seed 2007): part 1 (70% visible) fits at 0.73 without the
    clutter term but scored 0.39 with it, the clutter being the surface of part 7 (48% visible),
    which no search round had a candidate for. Both are reported now, at the right pose, and no
    instance is reported away from a true part's pose."""
    sc = random_bin(cad_part(), 12, seed=2007, spread=0.65, noise=0.0008, shape=(480, 640), fx=572.4)
    vp = rec.estimate_viewpoint(sc.points, sc.grid_index, sc.shape)
    found = rec.recognize(part, sc.points, params=rec.RecognitionParams(max_instances=15), viewpoint=vp)
    for g in (1, 7):
        errs = [_errors(part, f.T_scene_model, sc.poses[g]) for f in found]
        assert any(dc < 0.01 and dr < 2.0 for dc, dr in errs), f"part {g} not found"
    for f in found:
        best = min((_errors(part, f.T_scene_model, G) for G in sc.poses), key=lambda e: e[0])
        assert best[0] < 0.05, f"instance {f.score:.3f} {best[0]:.3f} diameters from every part"
