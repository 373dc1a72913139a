"""Real data: NEURA pallet RGB-D capture (masks of 11 small and 2 medium cartons) and PCL mOSD."""
import json

import cv2
import numpy as np

from cellctl.frame import Intrinsics
from cellctl.vision.boxes import _fit_plane, detect_boxes, detect_boxes_in_cloud

from conftest import cli, data_dir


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
    # no medium box on the small cartons (the other capture's masks, same arrangement); medium
    # mask 1 covers two of them (small_box_mask_0.png and _7.png: two cartons with a colour seam between)
    small_masks = neura("small_box")[4]
    on_small = [h for h in masks_hit(dets, T, intr, small_masks) if h]
    assert not on_small, on_small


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


def mosd(name):
    """PCL mOSD cloud: the file, the camera-frame points, per-point object labels (table 1, object k
    as 10 k + part), T_table_camera and each object's labelled points in the table frame."""
    import open3d as o3d

    path = data_dir("pcl-data/mOSD") / f"{name}.pcd"
    pc = o3d.t.io.read_point_cloud(str(path))
    P = pc.point.positions.numpy().astype(np.float64)
    lab = pc.point.label.numpy().ravel()
    T = table_frame(P, lab)
    ok = np.isfinite(P).all(1)
    objs = {int(k): P[ok & (lab // 10 == k)] @ T[:3, :3].T + T[:3, 3] for k in sorted(set(lab[ok] // 10) - {0})}
    return path, T, objs


def measured_box(Q, others):
    """Size (L, W, H) and centre (table frame) of a box from its labelled points: the footprint
    is the rectangle of its top (points within 1 cm of the top height), or of all its points
    when the top is mostly hidden (a box lying on it); the height is the top above what it
    stands on (the highest labelled surface of a lower object under its footprint, else the table)."""
    top_z = float(np.percentile(Q[:, 2], 98))
    top = Q[Q[:, 2] > top_z - 0.01]
    rect = cv2.minAreaRect(top[:, :2].astype(np.float32))
    rect_all = cv2.minAreaRect(Q[:, :2].astype(np.float32))
    if rect[1][0] * rect[1][1] < 0.7 * rect_all[1][0] * rect_all[1][1]:
        rect = rect_all
    (cx, cy), (a, b), ang = rect
    poly = cv2.boxPoints(((cx, cy), (a + 0.04, b + 0.04), ang))
    bottom = 0.0
    for K in others:
        if np.median(K[:, 2]) < np.median(Q[:, 2]):
            under = np.array([cv2.pointPolygonTest(poly, (float(x), float(y)), False) >= 0 for x, y in K[::5, :2]])
            if under.sum() > 20:
                bottom = max(bottom, float(np.percentile(K[::5][under, 2], 98)))
    return (max(a, b), min(a, b), top_z - bottom), np.array([cx, cy, 0.5 * (top_z + bottom)])


def detect_mosd(path, T, size, tmp_path):
    """`cellctl detect-boxes --cloud PCD --cam-to-base T.json` (the CLI path: organized cloud,
    detector, support check) -> list of (T_table_box, size)."""
    extr = tmp_path / "table.json"
    extr.write_text(json.dumps({"T_base_camera": T.tolist()}))
    rc, out, err = cli("--cloud", path, "--box-size", *size, "--cam-to-base", extr, "--json")
    assert rc == 0, err
    return [(np.array(b["T"]), np.array(b["size"])) for b in json.loads(out)["boxes"]]


def on_object(Tb, sz, objs):
    """The object most of whose labelled points lie inside the detected box (1.5 cm margin), or None."""
    half = np.asarray(sz) / 2 + 0.015
    frac = {k: float(np.mean(np.all(np.abs((Q - Tb[:3, 3]) @ Tb[:3, :3]) <= half, axis=1))) for k, Q in objs.items()}
    k = max(frac, key=frac.get)
    return k if frac[k] > 0.5 else None


def test_mosd_learn0_upright_box_on_a_table(tmp_path):
    path, T, objs = mosd("learn0")
    assert sorted(objs) == [2, 3]
    # object 2, upright, in front: found exactly once, at the right height, through its front
    # face (the Kinect looks at the table obliquely and the 6 cm top is barely seen)
    size, centre = measured_box(objs[2], [objs[3]])
    dets = detect_mosd(path, T, size, tmp_path)
    assert [on_object(Tb, sz, objs) for Tb, sz in dets] == [2]
    Tb, sz = dets[0]
    assert np.linalg.norm(Tb[:3, 3] - centre) < 0.015
    assert abs(Tb[2, 3] - size[2] / 2) < 0.01 and Tb[2, 2] > 0.99
    assert np.allclose(sz, size, atol=1e-4)
    # object 3 stands behind it, its front face two thirds hidden and half its top too (under
    # the 60 % a face must show): no box of its size anywhere else
    size3, _ = measured_box(objs[3], [objs[2]])
    assert all(on_object(Tb, sz, objs) == 3 for Tb, sz in detect_mosd(path, T, size3, tmp_path))


def test_mosd_test16_stacked_boxes(tmp_path):
    """A flat box on the table, a narrow upright box standing on it (top hidden), a box lying on
    that one: each found exactly once with its measured size, and no box of its size elsewhere
    (the flat top is not tiled by the smaller top, the narrow front is not taken for a wider one)."""
    path, T, objs = mosd("test16")
    assert sorted(objs) == [2, 3, 4]
    for k in objs:
        size, centre = measured_box(objs[k], [Q for j, Q in objs.items() if j != k])
        dets = detect_mosd(path, T, size, tmp_path)
        assert [on_object(Tb, sz, objs) for Tb, sz in dets] == [k], (k, size)
        Tb, sz = dets[0]
        assert np.linalg.norm(Tb[:3, 3] - centre) < 0.015, (k, Tb[:3, 3], centre)
        assert Tb[2, 2] > 0.99 and np.allclose(sz, size, atol=1e-4)
