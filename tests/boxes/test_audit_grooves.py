"""Outside audit, round 15: seamless layers whose cartons touch (no gap) with chamfered top edges,
seen from above with the layer running out of the image. Nothing anchors the tiling but the shallow
grooves where the rounded edges of neighbours meet (``boxes._add_groove_seams``); before them the
whole layer gave no box (audit scenes square_1124 / square_1127: 0 of 8)."""
import math

import numpy as np
import pytest

from cellctl.frame import Intrinsics
from cellctl.vision.boxes import detect_boxes


def _chamfered_box(o3d, size, T, c):
    """A carton whose 12 edges are chamfered by ``c`` (m): the convex hull of its 24 corner points."""
    from scipy.spatial import ConvexHull

    lx, ly, lz = (0.5 * v for v in size)
    pts = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            for sz in (-1, 1):
                pts += [(sx * (lx - c), sy * (ly - c), sz * lz), (sx * (lx - c), sy * ly, sz * (lz - c)),
                        (sx * lx, sy * (ly - c), sz * (lz - c))]
    P = np.array(pts)
    hull = ConvexHull(P)
    tri = hull.simplices.copy()
    # outward winding
    cen = P.mean(axis=0)
    for k, (a, b, d) in enumerate(tri):
        if np.cross(P[b] - P[a], P[d] - P[a]) @ (P[a] - cen) < 0:
            tri[k] = (a, d, b)
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(P), o3d.utility.Vector3iVector(tri))
    return m.transform(T)


def _layer_scene(synth, rng, size, nx, ny, chamfer, eye, target, intr):
    import open3d as o3d

    L, W, H = size
    z = 0.144 + H / 2
    boxes = []
    for i in range(nx):
        for j in range(ny):
            T = np.eye(4)
            yaw = math.radians(rng.uniform(-0.5, 0.5))
            T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
            T[:3, 3] = ((i - (nx - 1) / 2) * L + rng.uniform(-0.001, 0.001),
                        (j - (ny - 1) / 2) * W + rng.uniform(-0.001, 0.001), z)
            boxes.append(T)
    floor = np.eye(4)
    floor[2, 3] = -0.01
    meshes = [synth._box_mesh((8.0, 8.0, 0.02), floor)] + synth._pallet_meshes(np.eye(4))
    meshes += [_chamfered_box(o3d, size, T, chamfer) for T in boxes]
    T_bc = synth.look_at(eye, target)
    depth, gid, _, _ = synth.render(meshes, T_bc, intr)
    depth = synth.tof_noise(depth, rng)
    return depth, T_bc, boxes


def _seen_whole(T, size, T_bc, intr, margin=0.0):
    """The top face's four corners project inside the image."""
    L, W, H = size
    Tcb = np.linalg.inv(T_bc)
    for sx in (-1, 1):
        for sy in (-1, 1):
            p = T @ np.array([sx * L / 2, sy * W / 2, H / 2, 1.0])
            q = Tcb @ p
            u, v = intr.fx * q[0] / q[2] + intr.cx, intr.fy * q[1] / q[2] + intr.cy
            if not (margin <= u < intr.width - margin and margin <= v < intr.height - margin):
                return False
    return True


def _match(dets, boxes, size, tol=0.5):
    """(true boxes found, detections matching no true box) by centre distance < tol * min side."""
    r = tol * min(size)
    found, false = set(), 0
    for d in dets:
        dist = [np.linalg.norm(d.T[:3, 3] - T[:3, 3]) for T in boxes]
        k = int(np.argmin(dist))
        if dist[k] < r and k not in found:
            found.add(k)
        else:
            false += 1
    return found, false


@pytest.mark.parametrize("seed,chamfer,tilt", [(12, 0.004, 12.0), (46, 0.004, 5.0), (42, 0.004, 15.0)])
def test_seamless_square_layer_out_of_the_image(synth, seed, chamfer, tilt):
    """Square 0.3 m cartons, 2 x 4 touching on the pallet, overhead camera close enough that the
    layer's two ends leave the image: every top seen whole is found, and no false box."""
    rng = np.random.default_rng(seed)
    size = (0.3, 0.3, 0.3)
    intr = Intrinsics(640, 480, 580.0, 580.0, 319.5, 239.5)
    top = 0.144 + 0.3
    h = 1.25
    a = math.radians(tilt)
    eye = (0.0, -h * math.sin(a), top + h * math.cos(a))
    depth, T_bc, boxes = _layer_scene(synth, rng, size, 2, 4, chamfer, eye, (0.0, 0.0, top), intr)
    # the layer (1.2 m) runs out of the image along its length: the ends give no anchor
    whole = [k for k, T in enumerate(boxes) if _seen_whole(T, size, T_bc, intr, margin=2)]
    assert len(whole) < len(boxes)
    dets = detect_boxes(depth, intr, size, T_base_camera=T_bc)
    found, false = _match(dets, boxes, size)
    assert set(whole) <= found, f"seen whole {sorted(whole)}, found {sorted(found)}"
    assert false == 0
    for d in dets:
        k = int(np.argmin([np.linalg.norm(d.T[:3, 3] - T[:3, 3]) for T in boxes]))
        assert np.linalg.norm(d.T[:3, 3] - boxes[k][:3, 3]) < 0.01
