"""Physical plausibility of detected boxes: a box of height H must stand on something at its bottom, and the drop seen beside its sides must fit H.

A detection reports a box whose top face is seen; its bottom lies the box height H below. This
module looks at the measured surface just outside each side of the box footprint (the "drop"
beside a free edge) and decides, per side:

- ``support``: a surface at the box's bottom (drop = H): floor, pallet deck or the layer below;
- ``consistent``: a lower surface explained by what a box of height H can stand on that is
  hidden under it — a stack of k boxes of the same height (drop = (k + 1) H), or, on the floor,
  a pallet (drop = k H + a pallet height);
- ``penetrates``: the floor (the lowest large horizontal surface) is seen beside the box above
  the box's bottom — a box of that height would reach through the floor (e.g. a solid pallet top
  tiled as box tops);
- ``floating``: the surface beside is lower than the bottom by an amount no support explains —
  the carton is taller than H (e.g. a 0.35 m carton reported as a 0.25 m one);
- ``step``: the surface beside is the top of another detected box, lower by more than the
  tolerance and less than H, and no touching detected box shares this box's top height: two
  boxes of height H side by side on one stacking surface cannot differ so, and this one is the
  odd one out (a taller carton among requested ones); counted with the floating sides;
- ``hidden`` (a neighbour or occluder at the top's height), ``unseen`` (too few points),
  ``unclear`` (no dominant surface level, or a shorter neighbour).

A carton is solid: given a depth image, no ray of the camera can pass through the box's volume
and return from a surface behind it. A box into whose inner volume (shrunk by 2 cm on every side:
pose errors, edge noise, flying pixels) more than 2 % of the rays run on to a surface behind is
rejected whatever its sides show (e.g. an empty pallet's deck tiled as the tops of flat cartons
standing on its bottom boards, seen from the front: the fork openings under the deck show the
floor through the claimed cartons).

A box with a ``support`` side is kept, so is one with ``consistent`` sides unless at least
``min_floating_sides`` sides, and more than the consistent ones, are ``floating`` or ``step``
(the hidden stack that makes a side consistent is indirect evidence); a box with only
``penetrates``, ``floating`` or ``step`` evidence is rejected. Boxes whose sides are all hidden (interior boxes of a layer)
follow their layer: a layer (touching boxes with the same top height) none of whose boxes shows
a good side, and in which at least one box was rejected, is rejected as a whole.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

DEFAULTS = {
    "tol": 0.03,                   # height agreement (m); grows to 3 sigma of the depth noise
    "band": (0.015, 0.06),         # outward band beside a side in which the drop is measured (m)
    "edge_margin": 0.02,           # band shortened at both ends of a side (m), corners excluded
    "min_band_points": 25,         # fewer points beside a side: the side is unseen
    "min_band_coverage": 0.3,      # fraction of the side's length the band points must span
    "high_frac": 0.3,              # fraction of band points at the top's height: a neighbour
    "level_frac": 0.2,             # fraction of band points a surface level needs to count
    "ground_frac": 0.03,           # fraction of all points the floor's height bin needs
    "pallet_height": (0.10, 0.17),  # pallet heights (noise included) under a stack whose deck is hidden (m)
    "stack_prior": True,           # layers with no side seen: bottom = k H above the floor or a pallet
    "min_floating_sides": 2,       # floating sides (of a box, or of its layer) needed to reject
    "max_points": 40000,          # depth images are subsampled to about this many points
    "solid_margin": 0.02,          # a box's inner volume: the box shrunk by this on every side (m)
    "see_through_frac": 0.02,      # rays into the inner volume that reach a surface behind it: more rejects
    "see_through_min": 20,         # ... and at least this many of them (a box sampled with at most ~2500 rays)
}


@dataclass
class SupportCheck:
    """Result of :func:`verify_support`.

    ``kept``: detections that are physically plausible (input order). ``rejected``: list of
    (detection, reason). ``ground``: height (m, along "up") of the floor found in the scene, or
    None. ``up``: the unit "up" vector of the frame the detections are in.
    """

    kept: list
    rejected: list = field(default_factory=list)
    ground: float | None = None
    up: np.ndarray | None = None


def _sigma(z):
    """ToF-like depth noise model (m) at range z (m), as in the detector."""
    return 0.001 + 0.0015 * z


def _mul(P, M):
    """P (N x 3) @ M (3 x k) without BLAS (its thread pool stalls on a loaded machine for this shape)."""
    return P[:, 0:1] * M[0] + P[:, 1:2] * M[1] + P[:, 2:3] * M[2]


def _points_from_depth(depth, intr, max_points):
    z = np.asarray(depth, dtype=np.float32)
    if z.ndim != 2:
        raise ValueError(f"depth must be a 2-D image, got shape {z.shape}")
    if z.shape != (intr.height, intr.width):
        raise ValueError(f"depth image is {z.shape[1]}x{z.shape[0]} but intrinsics say {intr.width}x{intr.height}")
    step = max(1, math.ceil(math.sqrt(z.size / max_points)))
    zz = z[::step, ::step]
    ok = np.isfinite(zz) & (zz > 0)
    # pixel coordinates of the valid samples, in raster order
    v, u = np.nonzero(ok)
    v, u = v * step, u * step
    zz = np.compress(ok.ravel(), zz.ravel()).astype(np.float64)
    return np.stack([(u - intr.cx) / intr.fx * zz, (v - intr.cy) / intr.fy * zz, zz], 1)


def _see_through(T_cam_box, size, depth, intr, margin, max_px=2500):
    """Rays of the depth image through the box (pose ``T_cam_box`` in the camera frame) shrunk by
    ``margin``: (rays whose measured point lies more than 1 cm past their entry into that inner
    volume, valid rays that enter it). Sampled with a stride to at most about ``max_px`` pixels."""
    half = 0.5 * np.asarray(size, float) - margin
    if np.any(half <= 0.005):
        return 0, 0
    R, c = T_cam_box[:3, :3], T_cam_box[:3, 3]
    X = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float) * half @ R.T + c
    if np.any(X[:, 2] <= 0.05):
        return 0, 0
    u = intr.fx * X[:, 0] / X[:, 2] + intr.cx
    v = intr.fy * X[:, 1] / X[:, 2] + intr.cy
    u0, u1 = max(0, int(math.floor(u.min()))), min(intr.width - 1, int(math.ceil(u.max())))
    v0, v1 = max(0, int(math.floor(v.min()))), min(intr.height - 1, int(math.ceil(v.max())))
    if u1 < u0 or v1 < v0:
        return 0, 0
    st = max(1, math.ceil(math.sqrt((u1 - u0 + 1) * (v1 - v0 + 1) / max_px)))
    vv, uu = np.mgrid[v0:v1 + 1:st, u0:u1 + 1:st]
    zz = np.asarray(depth[vv, uu], dtype=np.float64)
    ok = np.isfinite(zz) & (zz > 0)
    uu, vv, zz = uu[ok], vv[ok], zz[ok]
    P = np.stack([(uu - intr.cx) / intr.fx * zz, (vv - intr.cy) / intr.fy * zz, zz], 1)
    # the segment camera -> measured point, in box coordinates (slab test)
    o = -(c @ R)
    dv = _mul(P - c, R) - o
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dv
        t1, t2 = (-half - o) * inv, (half - o) * inv
    t_in = np.nanmax(np.minimum(t1, t2), axis=1)
    t_out = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = t_out > np.maximum(t_in, 0.0)
    through = hit & ((1.0 - t_in) * np.linalg.norm(dv, axis=1) > 0.01)
    return int(np.count_nonzero(through)), int(np.count_nonzero(hit))


def _touching(ci, cj, si, sj, up) -> bool:
    """Two boxes (centres, sizes) whose footprints touch: horizontal distance of the centres
    within half their longer sides each, plus 3 cm."""
    dv = cj - ci
    return bool(np.linalg.norm(dv - (dv @ up) * up) <= 0.5 * (max(si[:2]) + max(sj[:2])) + 0.03)


def _ground_height(h, frac):
    """Height of the lowest horizontal surface holding at least ``frac`` of the points (1 cm bins)."""
    if len(h) < 100:
        return None
    lo, hi = np.percentile(h, [0.1, 99.9])
    if not hi > lo:
        return float(np.median(h))
    edges = np.arange(lo - 0.01, hi + 0.02, 0.01)
    cnt, _ = np.histogram(h, edges)
    c3 = np.convolve(cnt, np.ones(3), mode="same")
    need = max(50.0, frac * len(h))
    idx = np.flatnonzero(c3 >= need)
    if len(idx) == 0:
        return None
    # the local maximum of the first dense run
    i = int(idx[0])
    while i + 1 < len(c3) and c3[i + 1] >= c3[i]:
        i += 1
    # the points c3[i] counted (bins i-1..i+1): never empty, also when every point lies on one
    # bin edge (a noise-free, exactly level floor)
    sel = (h >= edges[max(i - 1, 0)]) & (h <= edges[min(i + 2, len(edges) - 1)])
    return float(np.median(h[sel]))


def _box_up(dets):
    zs = np.array([np.asarray(d.T, float)[:3, 2] for d in dets])
    m = zs.sum(axis=0)
    return m / max(np.linalg.norm(m), 1e-12)


def _side_verdicts(Ploc, Hw, size, opts, tol, ground, supports_at_bottom):
    """Per-side verdicts of one box: list of (side name, verdict, drop in m or None)."""
    l, w, h = size
    zt = h / 2
    e0, e1 = opts["band"]
    tol_n = max(0.02, 0.6 * tol)
    out = []
    for a, half, other, names in ((0, l / 2, w / 2, ("+x", "-x")), (1, w / 2, l / 2, ("+y", "-y"))):
        for sgn, name in zip((1.0, -1.0), names):
            s = sgn * Ploc[:, a] - half
            t = Ploc[:, 1 - a]
            tmax = other - opts["edge_margin"] if other > 2 * opts["edge_margin"] else other
            sel = (s >= e0) & (s <= e1) & (np.abs(t) <= tmax)
            n = int(sel.sum())
            if n < opts["min_band_points"]:
                out.append((name, "unseen", None))
                continue
            z, zw, tt = np.compress(sel, Ploc[:, 2]), np.compress(sel, Hw), np.compress(sel, t)
            nbins = max(1, math.ceil(2 * tmax / 0.02))
            n_occ = np.count_nonzero(np.bincount(np.clip(((tt + tmax) / 0.02).astype(int), 0, nbins - 1), minlength=nbins))
            if n_occ < opts["min_band_coverage"] * nbins:
                out.append((name, "unseen", None))
                continue
            if np.mean(z >= zt - tol_n) >= opts["high_frac"]:
                out.append((name, "hidden", None))
                continue
            low = z < zt - tol_n
            zl = np.compress(low, z)
            if len(zl) < opts["level_frac"] * n:
                out.append((name, "unclear", None))
                continue
            edges = np.arange(zl.min() - 0.01, zl.max() + 0.02, 0.01)
            cnt, _ = np.histogram(zl, edges)
            c3 = np.convolve(cnt, np.ones(3), mode="same")
            idx = np.flatnonzero(c3 >= opts["level_frac"] * n)
            if len(idx) == 0:
                out.append((name, "unclear", None))
                continue
            i = int(idx[-1])                       # the highest dense level beside the box
            while i - 1 >= 0 and c3[i - 1] > c3[i]:
                i -= 1
            centre = 0.5 * (edges[i] + edges[i + 1])
            # the points c3[i] counted (bins i-1..i+1): never empty, also when every point lies
            # on one bin edge (a noise-free, exactly level surface)
            lv = (zl >= edges[max(i - 1, 0)]) & (zl <= edges[min(i + 2, len(edges) - 1)])
            z_s = float(np.median(np.compress(lv, zl)))
            zw_s = float(np.median(np.compress(lv, np.compress(low, zw))))
            d = zt - z_s
            on_ground = ground is not None and abs(zw_s - ground) <= tol
            if abs(d - h) <= tol:
                verdict = "support"
            elif d < h - tol:
                verdict = "penetrates" if on_ground else "unclear"
            else:
                g = d - h
                k = max(1, round(g / h))
                stacked = abs(g - k * h) <= tol
                pal_lo, pal_hi = opts["pallet_height"]
                on_pallet = on_ground and any(pal_lo <= g - j * h <= pal_hi for j in range(int(g // h) + 1))
                verdict = "consistent" if (stacked or on_pallet or supports_at_bottom) else "floating"
            out.append((name, verdict, round(d, 4)))
    return out


def verify_support(detections, depth=None, intr=None, *, points=None, T_base_camera=None, box_size=None,
                   **opts) -> SupportCheck:
    """Keep the detected boxes that can physically be boxes of the given height where they are.

    ``detections``: objects with ``T`` (4x4 box pose: origin at the centre, z up, in the base
    frame when ``T_base_camera`` is given, else in the camera frame) and ``size`` [l, w, h] (m),
    e.g. :class:`cellctl.vision.boxes.BoxDetection`. The scene is given either as ``depth`` (H x W
    metres along z, 0/NaN invalid) with ``intr`` (:class:`cellctl.frame.Intrinsics`), or as
    ``points`` (N x 3, metres, camera frame — or the cloud's frame that ``T_base_camera`` maps to
    the base). ``T_base_camera``: optional 4x4, p_base = T p_camera; "up" is then base +z, else
    the mean z axis of the detections (the detector's seen top-face normal). ``box_size``:
    optional (L, W, H) m overriding each detection's size. ``opts``: see DEFAULTS.

    Pure function: the detections are not modified except that ``det.info["support"]`` (when the
    detection has an ``info`` dict) receives the per-side verdicts. Returns a
    :class:`SupportCheck` with the kept detections (input order) and the rejected ones with a
    reason.
    """
    o = dict(DEFAULTS)
    unknown = set(opts) - set(DEFAULTS)
    if unknown:
        raise ValueError(f"unknown verify_support options: {', '.join(sorted(unknown))}")
    o.update(opts)
    dets = list(detections)
    if not dets:
        return SupportCheck(kept=[], rejected=[])
    if points is not None:
        P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        P = P[np.all(np.isfinite(P), axis=1)]
        if len(P) > o["max_points"]:
            P = P[:: math.ceil(len(P) / o["max_points"])]
    elif depth is not None and intr is not None:
        P = _points_from_depth(depth, intr, o["max_points"])
    else:
        raise ValueError("verify_support needs depth with intrinsics, or points")
    if T_base_camera is not None:
        T = np.asarray(T_base_camera, float)
        if T.shape != (4, 4):
            raise ValueError("T_base_camera must be 4x4")
        P = _mul(P, T[:3, :3].T) + T[:3, 3]
        cam = T[:3, 3].copy()
        up = np.array([0.0, 0.0, 1.0])
    else:
        cam = np.zeros(3)
        up = _box_up(dets)
    Hw = _mul(P, up[:, None])[:, 0]
    # two horizontal axes: the prefilter of the points beside each box
    a0 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    a0 /= np.linalg.norm(a0)
    E = np.stack([a0, np.cross(up, a0)], 1)
    Ph = _mul(P, E)
    ground = _ground_height(Hw, o["ground_frac"])

    sizes, tops, bottoms, centres, verdicts = [], [], [], [], []
    for d in dets:
        sz = np.asarray(box_size if box_size is not None else d.size, float)
        Td = np.asarray(d.T, float)
        zax = Td[:3, 2]
        sizes.append(sz)
        centres.append(Td[:3, 3])
        tops.append(float((Td[:3, 3] + zax * sz[2] / 2) @ up))
        bottoms.append(float((Td[:3, 3] - zax * sz[2] / 2) @ up))
    off_floor: dict[int, float] = {}
    for i, d in enumerate(dets):
        Td = np.asarray(d.T, float)
        sz = sizes[i]
        c = centres[i]
        r = 0.5 * math.hypot(sz[0], sz[1]) + o["band"][1] + 0.01
        ch = c @ E
        near = np.flatnonzero((np.abs(Ph[:, 0] - ch[0]) <= r) & (np.abs(Ph[:, 1] - ch[1]) <= r))
        Ploc = _mul(P.take(near, axis=0) - c, Td[:3, :3])
        e0, e1 = o["band"]
        ax, ay = np.abs(Ploc[:, 0]), np.abs(Ploc[:, 1])
        ring = ((ax <= sz[0] / 2 + e1) & (ay <= sz[1] / 2 + e1)
                & ((ax >= sz[0] / 2 + e0) | (ay >= sz[1] / 2 + e0)) & (Ploc[:, 2] <= sz[2] + 0.5))
        near, Ploc = np.compress(ring, near), np.compress(ring, Ploc, axis=0)
        rng = float(np.linalg.norm(c - cam))
        tol = max(o["tol"], 3.0 * _sigma(rng))
        # a detected box below this one whose top is at this box's bottom (interlocked layers)
        below = any(j != i and abs(tops[j] - bottoms[i]) <= tol
                    and np.linalg.norm((centres[j] - c) - ((centres[j] - c) @ up) * up)
                    < 0.5 * (math.hypot(*sz[:2]) + math.hypot(*sizes[j][:2]))
                    for j in range(len(dets)))
        v = _side_verdicts(Ploc, Hw.take(near), sz, o, tol, ground, below)
        # a side that drops onto the top of another detected box by less than H (and more than the
        # tolerance): two boxes of height H side by side whose bottoms differ by that much, on
        # one stacking surface, cannot both be of the requested size ("step"). It tells against
        # this box only when no touching detected box shares its top height (the odd one out:
        # a taller carton among requested ones; beside a shorter carton tiled as a requested
        # top, the requested boxes around it share their level and that one is the odd one)
        def touching(j, i=i):
            return _touching(centres[i], centres[j], sizes[i], sizes[j], up)

        alone = not any(j != i and abs(tops[j] - tops[i]) <= tol and touching(j) for j in range(len(dets)))
        for s_i, (name, verdict, drop) in enumerate(v):
            if alone and verdict == "unclear" and drop is not None and tol < drop < sz[2] - tol and any(
                    j != i and abs(tops[j] - (tops[i] - drop)) <= tol and touching(j) for j in range(len(dets))):
                v[s_i] = (name, "step", drop)
        verdicts.append(v)
        # bottom height above the floor: a whole number of box heights, on the floor or on a pallet
        lift = None if ground is None else bottoms[i] - ground
        if lift is not None and o["stack_prior"] and not below:
            ks = range(int(max(lift, 0.0) // sz[2]) + 2)
            pal_lo, pal_hi = o["pallet_height"]
            if not any(abs(lift - k * sz[2]) <= tol or pal_lo <= lift - k * sz[2] <= pal_hi for k in ks):
                off_floor[i] = lift
        if isinstance(getattr(d, "info", None), dict):
            d.info["support"] = {name: (verdict, drop) for name, verdict, drop in v}

    # a box whose front face was seen from its lower to its upper edge has its height measured
    # (``info["height_measured"]``): it is no taller carton, so surfaces far below beside it (it
    # stands on something hidden under it, narrower than itself) do not make it float, nor does
    # its height above the floor
    measured = [bool(getattr(d, "info", None) and d.info.get("height_measured")) for d in dets]
    for i in range(len(dets)):
        if measured[i]:
            verdicts[i] = [x for x in verdicts[i] if x[1] not in ("floating", "step")]
            off_floor.pop(i, None)
    # a solid box: rays of the depth image that run through its inner volume to a surface behind
    see: dict[int, tuple[int, int]] = {}
    if points is None:
        T_cb = np.linalg.inv(np.asarray(T_base_camera, float)) if T_base_camera is not None else np.eye(4)
        z = np.asarray(depth)
        for i, d in enumerate(dets):
            n_t, n_h = _see_through(T_cb @ np.asarray(d.T, float), sizes[i], z, intr, o["solid_margin"])
            if n_t >= o["see_through_min"] and n_t > o["see_through_frac"] * n_h:
                see[i] = (n_t, n_h)
    # a side "consistent" only through a stack hidden under the box is indirect evidence: it does
    # not outweigh more sides (at least min_floating_sides) whose drop no box of height H explains
    def _good(v):
        if any(x[1] == "support" for x in v):
            return True
        n_c = sum(x[1] == "consistent" for x in v)
        n_f = sum(x[1] in ("floating", "step") for x in v)
        return n_c > 0 and n_f < max(o["min_floating_sides"], n_c + 1)

    good = [_good(v) and i not in see for i, v in enumerate(verdicts)]
    n_bad = [sum(x[1] in ("penetrates", "floating", "step") for x in v) for v in verdicts]
    strong = [any(x[1] == "penetrates" for x in v) or nb >= o["min_floating_sides"]
              for v, nb in zip(verdicts, n_bad)]
    reason: dict[int, str] = {}
    explain: dict[int, str] = {}
    for i, v in enumerate(verdicts):
        if good[i]:
            continue
        bad = [x for x in v if x[1] in ("penetrates", "floating", "step")]
        if bad:
            name, verdict, drop = min(bad, key=lambda x: (x[1] != "penetrates", x[1] != "floating"))
            h = sizes[i][2]
            if verdict == "penetrates":
                explain[i] = (f"the floor is seen {drop:.3f} m below the top beside side {name}: a box "
                              f"{h:.3f} m high would reach {h - drop:.3f} m through it")
            elif verdict == "step":
                explain[i] = (f"beside side {name} the top of another box is {drop:.3f} m lower: boxes "
                              f"{h:.3f} m high standing side by side cannot differ by that much")
            else:
                explain[i] = (f"the surface beside side {name} is {drop:.3f} m below the top; a box "
                              f"{h:.3f} m high would float {drop - h:.3f} m above it (the carton is taller)")
            if strong[i]:
                reason[i] = explain[i]
        elif i in off_floor:
            # no side seen: the layer's height above the floor must still fit a stack of such boxes
            explain[i] = (f"its bottom would be {off_floor[i]:.3f} m above the floor, which is no whole "
                          f"number of {sizes[i][2]:.3f} m box heights on the floor or on a pallet")
    for i, (n_t, n_h) in see.items():
        reason[i] = (f"{n_t} of the {n_h} sampled rays into its inner volume reach a surface behind it: "
                     f"no solid box stands there")
    # layers: touching boxes with the same top height share their outer sides' evidence
    n = len(dets)
    parent = list(range(n))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for i in range(n):
        for j in range(i + 1, n):
            tol = max(o["tol"], 3.0 * _sigma(float(np.linalg.norm(centres[i] - cam))))
            if abs(tops[i] - tops[j]) > tol:
                continue
            if _touching(centres[i], centres[j], sizes[i], sizes[j], up):
                parent[find(i)] = find(j)
    comps: dict[int, list[int]] = {}
    for i in range(n):
        comps.setdefault(find(i), []).append(i)
    for members in comps.values():
        if any(good[i] for i in members):
            continue
        side_bad = any(strong[i] for i in members) or sum(n_bad[i] for i in members) >= o["min_floating_sides"]
        # no side of the layer seen: the layer's height above the floor decides (all its boxes agree)
        off = all(i in off_floor for i in members)
        if not (side_bad or off):
            continue
        first = next(i for i in members if i in explain)
        for i in members:
            reason.setdefault(i, f"its layer's outer sides contradict the box height ({explain[first]})")
    kept = [d for i, d in enumerate(dets) if i not in reason]
    rejected = [(d, reason[i]) for i, d in enumerate(dets) if i in reason]
    return SupportCheck(kept=kept, rejected=rejected, ground=ground, up=up)
