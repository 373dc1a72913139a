"""Real data: NEURA pallet RGB-D capture (masks of 11 small and 2 medium cartons) and PCL mOSD."""
import json

import cv2
import numpy as np

from cellctl.frame import Intrinsics
from cellctl.vision.boxes import _fit_plane, detect_boxes, detect_boxes_in_cloud

from conftest import data_dir


def mesh_size(path):
    """Carton size (L, W, H) in metres from the mesh (mm): extents, L >= W, H the smallest."""
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(path))
    ext = np.sort(np.asarray(m.get_axis_aligned_bounding_box().get_extent()))[::-1] / 1000.0
    return float(ext[0]), float(ext[1]), float(ext[2])


def neura(kind):
    d = data_dir("boxes-pallet-neura") / kind
    depth = cv2.imread(str(d / "raw_depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0
    intr = Intrinsics.from_json(json.loads((d / "intrinsics.json").read_text()))
    T = np.array(json.loads((d / "cam2root.json").read_text())["cam2root"])
    color = cv2.imread(str(d / "color_image.png"))
    masks = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) > 0 for p in sorted(d.glob(f"{kind}_mask_*.png"))]
    return depth, intr, T, color, masks, mesh_size(d / f"{kind}_mesh.ply")


def masks_hit(dets, T_base_camera, intr, masks):
    """For each detection, the masks that contain the image of its top-face centre."""
    T_cb = np.linalg.inv(T_base_camera)
    out = []
    for d in dets:
        top = d.T[:3, 3] + d.T[:3, 2] * d.size[2] / 2
        q = T_cb[:3, :3] @ top + T_cb[:3, 3]
        u, v = int(round(intr.fx * q[0] / q[2] + intr.cx)), int(round(intr.fy * q[1] / q[2] + intr.cy))
        out.append([i for i, m in enumerate(masks) if 0 <= v < m.shape[0] and 0 <= u < m.shape[1] and m[v, u]])
    return out


def top_face_pixels(d, T_base_camera, intr, size):
    """Boolean image of the detection's top-face rectangle projected into the camera."""
    T_cb = np.linalg.inv(T_base_camera)
    top = d.T[:3, 3] + d.T[:3, 2] * size[2] / 2
    corners = []
    for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        p = top + d.T[:3, 0] * sx * size[0] / 2 + d.T[:3, 1] * sy * size[1] / 2
        q = T_cb[:3, :3] @ p + T_cb[:3, 3]
        corners.append((intr.fx * q[0] / q[2] + intr.cx, intr.fy * q[1] / q[2] + intr.cy))
    img = np.zeros((intr.height, intr.width), np.uint8)
    cv2.fillPoly(img, [np.int32(np.round(corners))], 1)
    return img > 0


def test_neura_small_boxes():
    depth, intr, T, color, masks, size = neura("small_box")
    assert len(masks) == 11 and np.allclose(size, (0.2646, 0.170, 0.1082), atol=0.002)
    dets = detect_boxes(depth, intr, size, T_base_camera=T, color=color)
    hits = masks_hit(dets, T, intr, masks)
    # no detection off the masked cartons, none on two, no carton twice
    assert all(len(h) == 1 for h in hits), hits
    found = [h[0] for h in hits]
    assert len(found) == len(set(found))
    # every masked carton, once
    assert sorted(found) == list(range(11))
    for d, h in zip(dets, hits):
        # the face is laid along its own carton, not across two side by side (a carton rotated
        # 90 deg over the seam): little of its outline falls on another carton's mask
        assert max(np.mean(m[top_face_pixels(d, T, intr, size)]) for i, m in enumerate(masks) if i != h[0]) < 0.3
        assert np.allclose(d.size, size)
        assert d.T[:3, 2] @ (T[:3, :3] @ [0, 0, -1.0]) > 0.9      # top faces towards the camera
        # the reported top face lies on the measured depth: 3D points near its centre
        top = d.T[:3, 3] + d.T[:3, 2] * size[2] / 2
        q = np.linalg.inv(T) @ np.r_[top, 1.0]
        u, v = int(round(intr.fx * q[0] / q[2] + intr.cx)), int(round(intr.fy * q[1] / q[2] + intr.cy))
        zz = depth[v - 2:v + 3, u - 2:u + 3]
        assert abs(float(np.median(zz[zz > 0])) - q[2]) < 0.02


def test_neura_medium_boxes():
    depth, intr, T, color, masks, size = neura("medium_box")
    assert len(masks) == 2 and np.allclose(size, (0.3544, 0.2706, 0.0993), atol=0.002)
    dets = detect_boxes(depth, intr, size, T_base_camera=T, color=color)
    hits = masks_hit(dets, T, intr, masks)
    # the fully seen medium carton (mask 0) is found exactly once
    assert sum(1 for h in hits if h == [0]) == 1
    assert all(np.allclose(d.size, size) for d in dets)
    # small cartons are not reported as medium ones where both edges of the face are seen
    small_masks = neura("small_box")[4]
    on_small = [h for h in masks_hit(dets, T, intr, small_masks) if h]
    assert len(on_small) <= 1


def table_frame(P, lab):
    """T_table_camera from the labelled table plane (z up, origin on the table)."""
    ok = np.isfinite(P).all(1) & (lab >= 1) & (lab <= 9)
    n, c, _, _ = _fit_plane(P[ok][::10])
    if n[2] > 0:
        n, c = -n, -c
    x = np.cross([0.0, 1.0, 0.0], n)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(n, x), n])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ (n * c)
    return T


def test_mosd_upright_box_on_a_table():
    import open3d as o3d

    path = data_dir("pcl-data/mOSD") / "learn0.pcd"
    pc = o3d.t.io.read_point_cloud(str(path))
    P = pc.point.positions.numpy().astype(np.float64)
    lab = pc.point.label.numpy().ravel()
    T = table_frame(P, lab)
    ok = np.isfinite(P).all(1)
    # size of object 2 from its labelled points: top-face rectangle and height above the table
    Q = P[ok & (lab // 10 == 2)] @ T[:3, :3].T + T[:3, 3]
    H = float(np.percentile(Q[:, 2], 98))
    top = Q[Q[:, 2] > H - 0.01]
    (_, _), (a, b), _ = cv2.minAreaRect(top[:, :2].astype(np.float32))
    size = (max(a, b), min(a, b), H)
    idx = np.flatnonzero(ok)
    dets = detect_boxes_in_cloud(P[ok], size, T_base_cloud=T, organized=(480, 640, idx))
    # the box is found exactly once: one detection with the object's centre (seen through its
    # front face: the Kinect looks at the table obliquely and the 6 cm top is barely seen)
    centre = np.r_[0.5 * (Q[:, :2].min(0) + Q[:, :2].max(0)), H / 2]
    near = [d for d in dets if np.linalg.norm(d.T[:3, 3] - centre) < 0.03]
    assert len(near) == 1
    d = near[0]
    assert abs(d.T[2, 3] - H / 2) < 0.01 and d.T[2, 2] > 0.99
    assert all(np.allclose(x.size, size) for x in dets)
