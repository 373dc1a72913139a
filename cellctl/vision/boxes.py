"""Box detection on pallets: every visible box of a known size in an organized depth image, as 6-DoF poses.

Method (see docs/boxes.md):
1. per-pixel normals from a smoothed depth image; pixels whose normal points "up" (top faces) or
   horizontally towards the camera (front faces) and that are not on a depth step become seeds;
2. seeds split at depth steps into connected planar regions; coplanar regions merge into one layer
   plane (boxes touching without a gap form one region);
3. each layer plane is rasterised in its own plane coordinates (aligned with the dominant edge
   direction) by projecting every cell into the depth image: a cell is *on* the plane, *free*
   (the ray sees something behind it: a gap, a drop, the floor), *occluded* (something in front)
   or *unknown* (no depth, outside the image);
4. rectangles of the known face size are placed greedily where they are covered by the plane,
   contain no free cells and are bounded by free space, already placed boxes or seams; partial
   boxes are accepted where the missing part is occluded or unknown; boxes next to unexplained
   plane area (a bigger box) or whose measured edges disagree with the size are refused;
5. each accepted box is refined on the raw points: plane refit (tilt), edge lines (yaw, centre).
"""
from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from cellctl.frame import Intrinsics

DEFAULTS = {
    "max_tilt_deg": 25.0,      # face normal vs. expected direction (up / front), degrees
    "min_visible": 0.6,        # fraction of a face that must be seen
    "max_free": 0.05,          # fraction of a placed face that may see through (gaps, noise)
    "min_support": 0.3,        # fraction of a face's free outline bounded by edges/neighbours/seams
    "view": "auto",            # "auto" | "top" | "front"
    "cell": None,              # raster cell (m); default from the pixel footprint
    "plane_tol": 0.008,        # minimum on-plane tolerance (m); grows with the noise model
    "size_tol": 0.02,          # measured edge length vs. requested size (m), plus 4 %
    "max_range": 6.0,          # ignore depth beyond this (m)
    "roi_base": None,          # optional [[xmin,ymin,zmin],[xmax,ymax,zmax]] crop in the base frame
    "max_width": 800,          # images wider than this are processed at half resolution
    "seams": True,             # use color / intensity edges as seams between touching boxes
    "shrink": 0.01,            # also try faces up to 2 x this (or 8 %) smaller than nominal (m); 0 = off
}


@dataclass
class BoxDetection:
    """One detected box.

    ``T``: 4x4 pose of the box frame (origin at the geometric centre, x along the length edge,
    y along the width edge, z along the height edge pointing up) in the base frame when a
    T_base_camera was given, else in the camera frame. ``size``: [l, w, h] metres. ``score`` in
    [0, 1]. ``visible_fraction``: seen part of the detected face. ``face``: "top" or "front".
    """

    T: np.ndarray
    size: np.ndarray
    score: float
    visible_fraction: float = 1.0
    face: str = "top"
    frame: str = "camera"
    info: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"T": [[float(v) for v in row] for row in np.asarray(self.T)],
                "size": [float(v) for v in self.size], "score": float(round(self.score, 4))}


def _sigma(z):
    """ToF-like depth noise model (m) at range z (m)."""
    return 0.001 + 0.0015 * z


def _size_tol(size_tol, a, absolute=1.0):
    """Tolerance (m) of a measured face side against the requested side ``a``: ``size_tol`` plus
    4 %, the absolute part at most 15 % of the side (small boxes: 2 cm is a third of a 6 cm side)
    and scaled by ``absolute``."""
    return absolute * min(size_tol, 0.15 * a) + 0.04 * a


def check_box_size(box_size) -> tuple[float, float, float]:
    """Validate (L, W, H) in metres, L >= W > 0, H > 0; raise ValueError otherwise."""
    try:
        L, W, H = (float(v) for v in box_size)
    except (TypeError, ValueError):
        raise ValueError("box size must be three numbers L W H (metres)") from None
    if not all(math.isfinite(v) and v > 0 for v in (L, W, H)):
        raise ValueError(f"box size must be positive, got {L} {W} {H}")
    if L < W:
        raise ValueError(f"box size needs L >= W, got L={L} W={W}")
    return L, W, H


# ----------------------------------------------------------------------------- image geometry

class _View:
    """Depth image with rays, points, smoothed normals and edge maps (camera frame)."""

    def __init__(self, depth, intr: Intrinsics, opts, gray=None):
        z = np.asarray(depth, dtype=np.float32)
        # NaN, infinite, negative and out-of-range depths are invalid (NaN fails both tests)
        ok = z >= 0
        ok &= z <= opts["max_range"]
        z = np.where(ok, z, np.float32(0))
        self.intr = intr
        self.h, self.w = z.shape
        self.fx, self.fy, self.cx, self.cy = intr.fx, intr.fy, intr.cx, intr.cy
        u = (np.arange(self.w, dtype=np.float32) - self.cx) / self.fx
        v = (np.arange(self.h, dtype=np.float32) - self.cy) / self.fy
        # ray directions per pixel (read-only broadcast views: rx varies along a row, ry down a column)
        self.rx = np.broadcast_to(u[None, :], (self.h, self.w))
        self.ry = np.broadcast_to(v[:, None], (self.h, self.w))
        self.z = z
        self.valid = z > 0
        # 3x3 median: removes most flying pixels and speckle, keeps steps
        zm = cv2.medianBlur(z, 3)
        np.multiply(zm, self.valid, out=zm)
        self.zm = zm
        # smoothed depth by normalised box filter, then normals from central differences
        k = 5 if self.w <= 800 else 7
        wv = self.valid.astype(np.float32)
        num = cv2.boxFilter(z, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
        den = cv2.boxFilter(wv, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
        with np.errstate(divide="ignore", invalid="ignore"):
            zs = num / den
        zs[den <= 0.7 * k * k] = 0
        # central differences per component (filter2D: -p[u-2] + p[u+2]), normal = d/dy x d/dx
        s = 2
        kx = np.array([[-1, 0, 0, 0, 1]], np.float32)
        # (x = rx z, y = ry z, z): rx is constant along a column and ry along a row, so
        # d(rx z)/dv = rx dz/dv and d(ry z)/du = ry dz/du
        dzx = cv2.filter2D(zs, -1, kx, borderType=cv2.BORDER_CONSTANT)
        dzy = cv2.filter2D(zs, -1, kx.T, borderType=cv2.BORDER_CONSTANT)
        dxs = [cv2.filter2D(self.rx * zs, -1, kx, borderType=cv2.BORDER_CONSTANT), self.ry * dzx, dzx]
        dys = [self.rx * dzy, cv2.filter2D(self.ry * zs, -1, kx.T, borderType=cv2.BORDER_CONSTANT), dzy]
        tmp = np.empty_like(zs)
        nx = np.multiply(dys[1], dxs[2])
        nx -= np.multiply(dys[2], dxs[1], out=tmp)
        ny = np.multiply(dys[2], dxs[0])
        ny -= np.multiply(dys[0], dxs[2], out=tmp)
        nz = np.multiply(dys[0], dxs[1])
        nz -= np.multiply(dys[1], dxs[0], out=tmp)
        nn = np.multiply(nx, nx)
        nn += np.multiply(ny, ny, out=tmp)
        nn += np.multiply(nz, nz, out=tmp)
        np.sqrt(nn, out=nn)
        zp = zs > 0
        ok = zp & (nn > 1e-12)
        ok[:, :s] = ok[:, -s:] = False
        ok[:s, :] = ok[-s:, :] = False
        ok[:, s:-s] &= zp[:, 2 * s:] & zp[:, :-2 * s]
        ok[s:-s, :] &= zp[2 * s:, :] & zp[:-2 * s, :]
        inv = 1.0 / np.maximum(nn, 1e-12)
        self.n = cv2.merge([np.multiply(nx, inv, out=nx), np.multiply(ny, inv, out=ny), np.multiply(nz, inv, out=nz)])
        self.nvalid = ok
        # depth steps: local 3x3 range of the median depth above a noise-dependent threshold
        # (zm is 0 wherever the depth is invalid)
        big = np.where(self.valid, zm, np.float32(1e3))
        kern = np.ones((3, 3), np.uint8)
        rng = cv2.dilate(zm, kern)
        rng -= cv2.erode(big, kern)
        # above max(12 mm, 4 sigma): the noise term only where the range exceeds 12 mm
        self.step = rng > 0.012
        at = np.flatnonzero(self.step)
        self.step.ravel()[at] = rng.ravel().take(at) > 4 * _sigma(zm.ravel().take(at))
        self.rng = rng
        self.seam = None
        if gray is not None and opts.get("seams", True):
            g = np.asarray(gray)
            if g.ndim == 3:
                g = cv2.cvtColor(g.astype(np.uint8), cv2.COLOR_BGR2GRAY)
            if g.dtype != np.uint8:
                g = cv2.normalize(g.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
            g = cv2.GaussianBlur(g, (3, 3), 0)
            med = float(np.median(g))
            self.seam = cv2.Canny(g, max(10, 0.4 * med), max(30, 0.9 * med)) > 0

    @functools.cached_property
    def P(self):
        """H x W x 3 camera-frame points (float32, m), built on first use (most callers need a
        few pixels only: ``points``, ``points_box``)."""
        return cv2.merge([self.rx * self.z, self.ry * self.z, self.z])

    def points(self, pix):
        """Camera-frame points (N x 3 float32, m) at the flat pixel indices ``pix``: the rows
        of ``P`` there, computed from the depth at those pixels only."""
        if "P" in self.__dict__:
            return self.P.reshape(-1, 3).take(pix, axis=0)
        v, u = np.divmod(pix, self.w)
        z = self.z.ravel().take(pix)
        out = np.empty((len(z), 3), np.float32)
        np.multiply(self.rx[0].take(u), z, out=out[:, 0])
        np.multiply(self.ry[:, 0].take(v), z, out=out[:, 1])
        out[:, 2] = z
        return out

    def points_box(self, v0, v1, u0, u1):
        """Camera-frame points (N x 3 float32, m) of the pixel rows [v0, v1) and columns
        [u0, u1) in raster order: ``P[v0:v1, u0:u1]`` flattened."""
        z = self.z[v0:v1, u0:u1]
        return cv2.merge([self.rx[v0:v1, u0:u1] * z, self.ry[v0:v1, u0:u1] * z, np.ascontiguousarray(z)]).reshape(-1, 3)

    def thin_at(self, pix):
        """Thin seams at the flat pixel indices ``pix``: a gap of a few mm between touching
        cartons is a line of single pixels that see deep into it; the median removes it, the
        raw depth keeps it (raw depth more than max(15 mm, 4 sigma) behind the median)."""
        z, zm = self.z.ravel().take(pix), self.zm.ravel().take(pix)
        return (z > 0) & (zm > 0) & ((z - zm) > np.maximum(0.015, 4 * _sigma(zm)))

    def project(self, X):
        """N x 3 camera points -> integer pixel (u, v) and an in-image mask."""
        Z = X[:, 2]
        okz = Z > 1e-6
        Zs = np.where(okz, Z, 1.0)
        u = np.rint(self.fx * X[:, 0] / Zs + self.cx).astype(np.int64)
        v = np.rint(self.fy * X[:, 1] / Zs + self.cy).astype(np.int64)
        ok = okz & (u >= 0) & (u < self.w) & (v >= 0) & (v < self.h)
        return np.where(ok, u, 0), np.where(ok, v, 0), ok


def _fit_plane(P, iters=2):
    """Least-squares plane through N x 3 points with residual trimming -> (n, c, rms, inlier mask)."""
    keep = np.ones(len(P), bool)
    # the first pass uses every point: P itself when it is C-ordered (a compressed copy is)
    every = P.flags.c_contiguous
    for it in range(iters + 1):
        Q = P if it == 0 and every else np.compress(keep, P, axis=0)
        m = Q.mean(axis=0)
        D = Q - m
        # normal: eigenvector of the smallest eigenvalue of the 3 x 3 scatter matrix
        n = np.linalg.eigh(D.T @ D)[1][:, 0]
        r = (P - m) @ n
        ar = np.abs(r)
        mad = r.dtype.type(_median(ar if it == 0 else np.compress(keep, ar))) + 1e-6
        new = ar < max(3.0 * 1.4826 * mad, 0.002)
        if new.sum() < 10 or np.array_equal(new, keep):
            break
        keep = new
    r = (np.compress(keep, P, axis=0) - m) @ n
    return n, float(n @ m), float(np.sqrt(np.mean(r ** 2))), keep


def _cand_normals(n, cand):
    """The normals of ``n`` (H x W x 3) where ``cand``, subsampled to at most ~40000."""
    N = np.compress(np.ravel(cand), n.reshape(-1, 3), axis=0)
    return N[:: len(N) // 40000 + 1] if len(N) > 40000 else N


def _dominant_dir(n, cand, init, thr_deg=20.0, N=None):
    """Mean direction of the normals in ``cand`` near ``init`` (mode seeking); ``N``: those
    normals already taken (``_cand_normals``)."""
    d = np.asarray(init, float)
    if N is None:
        N = _cand_normals(n, cand)
    for _ in range(6):
        sel = N @ d > math.cos(math.radians(thr_deg))
        if sel.sum() < 20:
            break
        m = np.compress(sel, N, axis=0).mean(axis=0)
        d = m / np.linalg.norm(m)
    return d


def _top_normal(n, cand):
    """Without a camera pose: the normal of the tops (and the floor they parallel) among the
    camera-facing normals ``cand``: the most supported of the modes found from straight ahead and
    from eight directions 35 deg off it (from straight ahead alone, an oblique camera's mode
    seeking ends on the box sides that face it)."""
    N = _cand_normals(n, cand)
    c12 = math.cos(math.radians(12.0))
    best, best_count = None, -1
    inits = [np.array([0.0, 0.0, -1.0])]
    s35, c35 = math.sin(math.radians(35.0)), math.cos(math.radians(35.0))
    inits += [np.array([s35 * math.cos(a), s35 * math.sin(a), -c35]) for a in np.arange(8) * (math.pi / 4)]
    for k, d0 in enumerate(inits):
        d = _dominant_dir(n, cand, d0, 25.0, N)
        d = _dominant_dir(n, cand, d, 12.0, N)
        count = int(np.count_nonzero(N @ d > c12))
        # straight ahead wins ties (the overhead view's answer before the other starts existed)
        if count > best_count * (1.0 if k == 0 else 1.05):
            best, best_count = d, count
        if k == 0 and count > 0.5 * len(N):
            break                       # most of what faces the camera is this one plane direction
    return best


# ----------------------------------------------------------------------------- layer planes

@dataclass
class _Layer:
    n: np.ndarray          # outward normal (camera frame)
    c: float               # n . p = c on the plane
    pix: np.ndarray        # flat pixel indices of the seed regions
    kind: str              # "top" | "front"


def _steps_for(view: _View, seed, d_face):
    """Depth steps among the seed pixels of faces facing ``d_face``: ``view.step``, where the
    3 x 3 depth range must also exceed twice the range a plane facing ``d_face`` has there by its
    slope alone. A top seen obliquely from the front rises by a pixel footprint x tan(angle) per
    image row (12-25 mm at 2-3 m and 65-70 deg), which the plain test (12 mm, 4 sigma) took for a
    step on nearly every pixel of it: no seeds, the back rows' tops not found. Where the slope
    range is under half the plain threshold (a top seen up to about 45 deg off its normal from
    1.4-2.6 m at VGA) nothing changes."""
    at = np.flatnonzero(seed & view.step)
    if not len(at):
        return view.step
    v, u = np.divmod(at, view.w)
    rx, ry = view.rx[0].take(u), view.ry[:, 0].take(v)
    d = np.asarray(d_face, np.float32)
    nr = np.abs(d[0] * rx + d[1] * ry + d[2])
    z = view.zm.ravel().take(at)
    # over a 3 x 3 window a plane's depth spans 2 (|dz/du| + |dz/dv|), dz/du = -z d_x / (fx d.r)
    slope = 2.0 * z * (abs(float(d[0])) / view.fx + abs(float(d[1])) / view.fy) / np.maximum(nr, 0.05)
    thr = np.maximum(0.012, 4 * _sigma(z))
    # not beyond _SLOPE_MAX_DEG off the face direction: a face seen more obliquely is sampled
    # too coarsely (a pixel covers over 3 footprints of it) to be tiled and measured
    steep = nr < _SLOPE_COS * np.sqrt(rx * rx + ry * ry + 1.0)
    keep = steep | (view.rng.ravel().take(at) > np.maximum(thr, _SLOPE_MARGIN * slope))
    if keep.all():
        return view.step
    out = view.step.copy()
    out.ravel()[at[~keep]] = False
    return out


_SLOPE_MARGIN = 2.0
_SLOPE_MAX_DEG = 72.0
_SLOPE_COS = math.cos(math.radians(_SLOPE_MAX_DEG))
_GRAZING_COS = math.cos(math.radians(60.0))


def _layers(view: _View, d_face, kind, up, opts, face_min_area):
    """Connected seed regions with normals near ``d_face`` -> merged coplanar layer planes."""
    cos_t = math.cos(math.radians(opts["max_tilt_deg"]))
    if kind == "top":
        seed = view.nvalid & ((view.n @ d_face.astype(np.float32)) > cos_t)
    else:
        seed = view.nvalid & ((view.n @ d_face.astype(np.float32)) > cos_t)
    # tops: a plane seen obliquely is no depth step (front faces keep the plain test)
    seed &= ~_steps_for(view, seed, d_face) if kind == "top" else ~view.step
    if opts.get("_roi_mask") is not None:
        seed &= opts["_roi_mask"]
    ncomp, lab, stats, _ = cv2.connectedComponentsWithStats(seed.astype(np.uint8), connectivity=4)
    zmed = view.zm
    comps = []
    for i in range(1, ncomp):
        area = stats[i, cv2.CC_STAT_AREA]
        if area < 30:
            continue
        bx, by, bw, bh = (int(v) for v in stats[i, :4])
        # the median depth below is at most the largest depth in the bounding box: a component
        # too small even at that depth is dropped before its pixels are gathered
        fp = float(zmed[by:by + bh, bx:bx + bw].max()) / view.fx
        if area * fp * fp < 0.2 * face_min_area:
            continue
        # the component's flat pixel indices in raster order, found inside its bounding box
        rr, cc = np.nonzero(lab[by:by + bh, bx:bx + bw] == i)
        pix = (rr + by) * view.w + (cc + bx)
        zc = _median(zmed.ravel().take(pix[:: max(1, len(pix) // 200)]))
        fp = zc / view.fx
        if area * fp * fp < 0.2 * face_min_area:
            continue
        sub = pix[:: max(1, len(pix) // 3000)]
        P = view.points(sub)
        P = np.compress(P[:, 2] > 0, P, axis=0)
        if len(P) < 20:
            continue
        nrm, c, rms, _ = _fit_plane(P)
        if nrm @ d_face < 0:
            nrm, c = -nrm, -c
        if nrm @ d_face < cos_t:
            continue
        comps.append([nrm, c, pix, P.mean(axis=0), area])
    comps.sort(key=lambda t: -t[4])
    layers: list[list] = []
    for nrm, c, pix, cen, area in comps:
        tol = max(opts["plane_tol"], 3 * _sigma(cen[2]))
        for L in layers:
            if L[0] @ nrm > math.cos(math.radians(4.0)) and abs(L[0] @ cen - L[1]) < tol:
                L[2].append(pix)
                break
        else:
            layers.append([nrm, c, [pix]])
    out = []
    for nrm, c, pixs in layers:
        pix = np.concatenate(pixs)
        if len(pixs) > 1:
            sub = pix[:: max(1, len(pix) // 4000)]
            Ps = view.points(sub)
            nrm2, c2, _, _ = _fit_plane(np.compress(Ps[:, 2] > 0, Ps, axis=0))
            if nrm2 @ nrm < 0:
                nrm2, c2 = -nrm2, -c2
            nrm, c = nrm2, c2
        out.append(_Layer(nrm, c, pix, kind))
    return out


# ----------------------------------------------------------------------------- raster + tiling

def _edge_angle(mask):
    """Dominant edge direction (radians, modulo 90 deg) of a binary raster."""
    f = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 2.5)
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.hypot(gx, gy)
    sel = mag > 0.1 * mag.max() if mag.max() > 0 else mag > 0
    sel = sel.ravel()
    ang = np.arctan2(np.compress(sel, gy.ravel()), np.compress(sel, gx.ravel()))
    w = np.compress(sel, mag.ravel())
    nb = 180
    a4 = np.mod(ang, np.pi / 2)
    hist = np.bincount((a4 / (np.pi / 2) * nb).astype(int) % nb, weights=w, minlength=nb)
    hist = np.convolve(np.r_[hist[-3:], hist, hist[:3]], np.ones(5) / 5, mode="same")[3:-3]
    th0 = (int(np.argmax(hist)) + 0.5) / nb * (np.pi / 2)
    # refine: circular mean of 4*angle over gradients near the peak
    for win in (math.radians(8), math.radians(4)):
        d = np.mod(ang - th0 + np.pi / 4, np.pi / 2) - np.pi / 4
        near = np.abs(d) < win
        if near.sum() < 10:
            break
        th0 = th0 + float(np.average(np.compress(near, d), weights=np.compress(near, w)))
    return float(np.mod(th0, np.pi / 2))


def _median(a):
    """Median of a 1-D array (the value np.median gives, without its overhead)."""
    n = len(a)
    k0, k1 = (n - 1) // 2, n // 2
    if n > 2:
        a = np.sort(a)          # (vectorised sorts beat np.partition at every size here)
    return float(a[k0] + a[k1]) / 2


def _integral(a):
    return cv2.integral(a.astype(np.uint8) if a.dtype == bool else a, sdepth=cv2.CV_32S)


class _Raster:
    """A layer plane rasterised in plane coordinates, each cell classified from the depth image."""

    ON, FREE, OCC, UNK, OUT = 1, 2, 3, 0, 4

    def __init__(self, view: _View, o, e1, e2, n, s_rng, t_rng, g, tol_fn, unknown_free=False, thin=False):
        self.o, self.e1, self.e2, self.n, self.g = o, e1, e2, n, g
        self.s0, self.t0 = s_rng[0], t_rng[0]
        nx = max(1, int(math.ceil((s_rng[1] - s_rng[0]) / g)))
        ny = max(1, int(math.ceil((t_rng[1] - t_rng[0]) / g)))
        self.nx, self.ny = nx, ny
        s = self.s0 + (np.arange(nx) + 0.5) * g
        t = self.t0 + (np.arange(ny) + 0.5) * g
        # cell centres in the camera frame, one coordinate at a time: (o + s e1) + t e2 as an
        # outer sum of the row and column terms (flattened in raster order)
        X0, X1, Z = (((o[k] + s * e1[k])[None, :] + (t * e2[k])[:, None]).ravel() for k in range(3))
        okz = Z > 1e-6
        Zs = np.where(okz, Z, 1.0)
        u = np.rint(view.fx * X0 / Zs + view.cx).astype(np.int64)
        v = np.rint(view.fy * X1 / Zs + view.cy).astype(np.int64)
        ok = okz & (u >= 0) & (u < view.w) & (v >= 0) & (v < view.h)
        u, v = np.where(ok, u, 0), np.where(ok, v, 0)
        pix = v * view.w + u
        zm = view.zm.ravel().take(pix)
        if thin:
            # thin seams (single pixels seeing into a gap of a few mm) count as seen gaps
            zm = np.where(view.thin_at(pix), view.z.ravel().take(pix), zm)
        zmeas = np.where(ok, zm, 0)
        tol = tol_fn(Z)
        good = ok & (zmeas > 0)
        dz = zmeas - Z
        u8 = np.uint8
        st = np.where(dz > tol, u8(self.FREE), np.where(dz < -tol, u8(self.OCC), u8(self.ON)))
        st = np.where(good, st, u8(self.UNK))
        if unknown_free:
            st = np.where(ok & (zmeas <= 0), u8(self.FREE), st)
        st = np.where(ok, st, u8(self.OUT))
        self.status = st.reshape(ny, nx)
        self.dz = np.where(st == self.ON, dz, np.nan).reshape(ny, nx).astype(np.float32)
        self.seam = None
        if view.seam is not None:
            self.seam = (view.seam.ravel().take(pix) & ok).reshape(ny, nx)
        self.pix_u, self.pix_v = u.reshape(ny, nx), v.reshape(ny, nx)

    def cell_to_plane(self, x, y):
        return self.s0 + x * self.g, self.t0 + y * self.g


def _row_profile(R, r0, r1, x0, x1):
    """A wall row's depth-residual profile over raster rows r0..r1 and columns x0..x1: per
    column the mean residual where at least half the rows are seen, NaN elsewhere; None when the
    block is empty."""
    blk = R.dz[max(0, r0):max(0, r1), max(0, x0):max(0, x1)]
    if blk.size == 0:
        return None
    cnt = np.isfinite(blk).sum(axis=0)
    with np.errstate(invalid="ignore"):
        return np.where(cnt >= 0.5 * blk.shape[0], np.nansum(blk, axis=0) / np.maximum(cnt, 1), np.nan)


def _seam_fit_cost(prof, cuts):
    """Cost of explaining a wall row's depth-residual profile (per column, NaN = unseen) by one
    straight line per face between the seam columns ``cuts``: chi-square of the fits (noise from
    the profile's column-to-column differences) plus a BIC penalty of 2 ln(n) per face. Touching
    cartons are never exactly coplanar, so the true seams fit better than seams a face off."""
    if prof is None:
        return None
    x = np.flatnonzero(np.isfinite(prof))
    if len(x) < 20:
        return None
    y = prof[x].astype(np.float64)
    dif = np.diff(y)[np.diff(x) == 1]
    if len(dif) < 10:
        return None
    sig2 = max(float(np.median(dif * dif)) / (2 * 0.455), 1e-10)     # median of chi2(1) = 0.455
    edges = [x[0] - 1] + sorted(cuts) + [x[-1] + 1]
    chi = 0.0
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (x > lo + 1) & (x < hi - 1)
        if sel.sum() < 4:
            continue
        xs, ys = x[sel].astype(np.float64), y[sel]
        A = np.stack([xs, np.ones_like(xs)], axis=1)
        coef, *_ = np.linalg.lstsq(A, ys, rcond=None)
        chi += float(((A @ coef - ys) ** 2).sum()) / sig2
    return chi + 2 * (len(edges) - 1) * math.log(len(x))


def _true_bbox(mask):
    """(row0, row1, col0, col1), end-exclusive, of the True cells of a 2-D mask; None when none is."""
    ys = np.flatnonzero(mask.any(axis=1))
    if not len(ys):
        return None
    xs = np.flatnonzero(mask.any(axis=0))
    return int(ys[0]), int(ys[-1]) + 1, int(xs[0]), int(xs[-1]) + 1


def _rs(I, ya, yb, xa, xb, dy0, dx0, dy1, dx1):
    """Sums over [Y+dy0:Y+dy1, X+dx0:X+dx1] for all Y in [ya, yb), X in [xa, xb) (integral image I)."""
    out = I[ya + dy1:yb + dy1, xa + dx1:xb + dx1] - I[ya + dy0:yb + dy0, xa + dx1:xb + dx1]
    out -= I[ya + dy1:yb + dy1, xa + dx0:xb + dx0]
    out += I[ya + dy0:yb + dy0, xa + dx0:xb + dx0]
    return out


_CUT_FRAC = 0.25     # overhead: share of a top's width a seen cut of the other orientation needs
_CUT_TOL = 4         # cells either side of that cut's nominal position
_LINE_FRAC = 0.2     # overhead: share of a side along which a line of free cells (a seam) bounds it


def _tile(R: _Raster, options, opts, face_areas):
    """Greedy placement of face rectangles (cells) on the raster -> list of placements."""
    R.seen_strip = False     # set below: a front wall's strip excused only by what is below / above it
    st = R.status
    on = st == R.ON
    # fill isolated single-cell holes (noise) of the on mask, but never over free cells
    on = (cv2.morphologyEx(on.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)) > 0) & (st != R.FREE) | on
    free = st == R.FREE
    neutral = (st == R.OCC) | (st == R.UNK) | (st == R.OUT)
    bw = 2
    pad = bw + 1          # the raster already has a margin of half a face around the plane region
    def P(a, val=0):
        return cv2.copyMakeBorder(a.astype(np.uint8), pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=val)
    onP, freeP, neutP = P(on), P(free), P(neutral, 1)
    occoutP = P((st == R.OCC) | (st == R.OUT), 1)
    I_unk = _integral(P(st == R.UNK))
    # top views of square cartons: the foot of a box standing on the layer, on a side of it the
    # camera sees, is a straight occlusion edge, and square cartons on a square grid (turned
    # or not) have their seams under it. Not for oblong cartons: an interlocked layer above
    # (turned 90 deg) has its feet across the seams below.
    square = len({(o[0], o[1]) for o in options if not o[4]}) == 1 and not opts.get("_one_kind")
    foot = (not opts.get("_front", False)) and square
    if foot:
        I_occ = _integral(P(st == R.OCC))
        I_occ_d = _integral(cv2.dilate(P(st == R.OCC), np.ones((5, 5), np.uint8)))
        I_on1 = _integral(P(on))
        xc = (-(R.o @ R.e1) - R.s0) / R.g + pad
        yc = (-(R.o @ R.e2) - R.t0) / R.g + pad
    # free cells that are part of a line or an area (not isolated noise) block runs
    nfree = cv2.boxFilter(freeP.astype(np.float32), -1, (3, 3), normalize=False)
    hardfree = (freeP > 0) & (nfree >= 3)
    seamP = P(R.seam & ~free) if R.seam is not None else None
    # overhead: free cells as lines along the sides. A seam between touching cartons seen from
    # afar is a dotted line one cell wide (single pixels into a gap of a few mm): it fills at
    # most half of a side's band, so it bounds nothing by area; counted as a line (a free cell
    # anywhere across three cells, along _LINE_FRAC of the side) it does. Only in a second
    # tiling of a layer the first one left open (``_retile_on_lines``)
    I_lny = I_lnx = None
    if opts.get("_seam_lines", False) and not opts.get("_front", False):
        fy_, fx_ = freeP.copy(), freeP.copy()
        for k in range(1, bw + 1):
            fy_[:-k] |= freeP[k:]
            fx_[:, :-k] |= freeP[:, k:]
        I_lny, I_lnx = _integral(fy_), _integral(fx_)
    taken = np.zeros_like(onP)
    I_on, I_free, I_neut = _integral(onP), _integral(freeP), _integral(neutP)
    I_seam = _integral(seamP) if seamP is not None else None
    # colour seams as lines, overhead views: dilated across (5 cells, for seams a little oblique
    # to the raster); integrals of the seams spread along y (lines along x) and along x
    I_sy = I_sx = None
    if seamP is not None and not opts.get("_front", False):
        sp_ = seamP.astype(np.uint8)
        I_sy = _integral(cv2.dilate(sp_, np.ones((5, 1), np.uint8)))
        I_sx = _integral(cv2.dilate(sp_, np.ones((1, 5), np.uint8)))
    H, W = onP.shape
    placements = []
    min_vis, max_free, min_sup = opts["min_visible"], opts["max_free"], opts["min_support"]
    # position ranges (top-left corners in padded coordinates) per option
    ranges = []
    for wx, wy, *_ in options:
        ranges.append((max(bw, pad - wy), min(H - wy - bw, H - pad) + 1, max(bw, pad - wx), min(W - wx - bw, W - pad) + 1))

    # seen fraction of every position per option; a layer where no face can be seen enough
    # anywhere holds no box (every placement needs it, in both phases)
    vis_all = {}
    for oi, (wx, wy, *_) in enumerate(options):
        ya, yb, xa, xb = ranges[oi]
        if yb > ya and xb > xa:
            vis_all[oi] = _rs(I_on, ya, yb, xa, xb, 0, 0, wy, wx) / (wx * wy)
    if not any((v >= min_vis).any() for v in vis_all.values()):
        return []

    m_min = min(min(o[0], o[1]) for o in options if not o[4])
    # lengths (cells) a row or column of boxes can take along x and along y
    def combos(dims):
        dims = sorted(set(dims))
        out = {0.0}
        lim = max(H, W)
        frontier = [0.0]
        while frontier:
            nxt = []
            for v in frontier:
                for d in dims:
                    u = v + d
                    if u <= lim and u not in out:
                        out.add(u)
                        nxt.append(u)
            frontier = nxt
        return np.array(sorted(out))
    comb_x = combos([o[0] for o in options if not o[4]])
    comb_y = combos([o[1] for o in options if not o[4]])
    slack = 0.005 / R.g

    hh, ww = H, W
    itype = np.int16 if max(hh, ww) < 32000 else np.int32
    yy = np.arange(hh, dtype=itype)[:, None].repeat(ww, 1)
    xx = np.arange(ww, dtype=itype)[None, :].repeat(hh, 0)

    def run_maps(taken, box=None):
        """Run lengths towards -y, +y, -x, +x of cells not blocked (by free space or boxes), and
        of cells not blocked by anything (also occluded / unknown): a shorter second run means
        the strip ends at an occluder or the image border (open-ended). With ``box`` (y0, y1,
        x0, x1, the newly taken cells) only the columns and rows through it are updated: a
        run crossing the new box now ends at its near side."""
        if box is not None:
            y0, y1, x0, x1 = box
            cols, rows = slice(x0, x1), slice(y0, y1)
            below = np.arange(1, hh - y1 + 1, dtype=itype)[:, None]      # rows y1.. from row y1 - 1
            above = np.arange(y0, 0, -1, dtype=itype)[:, None]           # rows ..y0 - 1 to row y0
            right = np.arange(1, ww - x1 + 1, dtype=itype)[None, :]
            left = np.arange(x0, 0, -1, dtype=itype)[None, :]
            for m in runs[0]:
                np.minimum(m[0][y1:, cols], below, out=m[0][y1:, cols])
                np.minimum(m[1][:y0, cols], above, out=m[1][:y0, cols])
                np.minimum(m[2][rows, x1:], right, out=m[2][rows, x1:])
                np.minimum(m[3][rows, :x0], left, out=m[3][rows, :x0])
                for k in range(4):
                    m[k][rows, cols] = 0
            return runs[0]
        out = [[np.zeros((hh, ww), itype) for _ in range(4)] for _ in range(2)]
        cols, rows = slice(0, ww), slice(0, hh)
        for m, blocked in zip(out, (hardfree | (taken > 0), hardfree | (taken > 0) | (occoutP > 0))):
            bc, yc = blocked[:, cols], yy[:, cols]
            last_up = np.maximum.accumulate(np.where(bc, yc, -1), axis=0)
            next_dn = np.minimum.accumulate(np.where(bc, yc, hh)[::-1], axis=0)[::-1]
            m[0][:, cols] = yc - last_up
            m[1][:, cols] = next_dn - yc
            br, xr = blocked[rows], xx[rows]
            last_lf = np.maximum.accumulate(np.where(br, xr, -1), axis=1)
            next_rt = np.minimum.accumulate(np.where(br, xr, ww)[:, ::-1], axis=1)[:, ::-1]
            m[2][rows] = xr - last_lf
            m[3][rows] = next_rt - xr
        return out

    def sliver(runs, oi, y, x):
        """Number of sides beyond which the plane strip up to the next edge or box cannot be
        filled by whole boxes (the placement would leave an unexplainable remainder)."""
        wx, wy, *_ = options[oi]
        hard, anyb = runs
        bad = 0
        sides = ((0, (y - 1, slice(x, x + wx)), comb_y), (1, (y + wy, slice(x, x + wx)), comb_y),
                 (2, (slice(y, y + wy), x - 1), comb_x), (3, (slice(y, y + wy), x + wx), comb_x))
        for k, ix, comb in sides:
            if k == 0 and front:
                continue      # front views: below a face may be its coplanar support (pallet deck, blocks)
            rh = _median(hard[k][ix])
            ra = _median(anyb[k][ix])
            if ra < rh - 2:
                continue      # open-ended: the strip runs into an occluder / unknown area
            if rh <= 3:
                continue
            tol = 2 + slack * (rh / max(1, m_min))
            if np.min(np.abs(comb - rh)) > tol:
                bad += 1
        return bad

    # the run maps are computed on first use (a layer where no position scores needs none):
    # ``taken`` is still empty then, as a placement needs a candidate scored with them first
    runs, runs0 = [None], []

    def initial_runs():
        """The run maps (see run_maps), and the runs over free space only (before any
        placement) kept for the counted sides (not in front views)."""
        if runs[0] is None:
            runs[0] = run_maps(taken)
            if not opts.get("_front", False):
                runs0.extend([a.copy() for a in m] for m in runs[0])
        return runs[0]

    # sides fixed by counting: where the plane strip beyond a side runs, unoccluded, to free
    # space, and its length is a whole number (1..2) of box sides, whole boxes fill it exactly
    # and the side is a seam even if none is seen (the layer's outer edge bounds the row)
    def count_maps():
        initial_runs()
        hard, anyb = runs0
        ys, xs = np.flatnonzero(onP.any(axis=1)), np.flatnonzero(onP.any(axis=0))
        if not len(ys):
            return None
        box = (slice(max(0, ys[0] - 2), ys[-1] + 3), slice(max(0, xs[0] - 2), xs[-1] + 3))
        n = np.arange(max(hh, ww) * 2 + 2, dtype=np.float64)
        tol = 2 + slack * (n / max(1, m_min))
        out = []
        for k in range(4):
            comb = comb_y if k < 2 else comb_x
            dims = sorted({o[1] if k < 2 else o[0] for o in options if not o[4]})
            # run lengths (cells) that are a whole number of box sides, up to two long sides
            m_run = int(min(len(n), 2.05 * dims[-1] + 1))
            near = np.min(np.abs(comb[None, :] - n[:m_run, None]), axis=1)
            run_ok = np.zeros(len(n), bool)
            run_ok[:m_run] = (near <= tol[:m_run]) & (n[:m_run] <= 2.05 * dims[-1]) & (n[:m_run] > 3)
            # the whole strip between the two free boundaries must split into box sides in one
            # way only (e.g. 1.2 m = 3 x 0.4 = 4 x 0.3 does not fix where the seams are)
            n_ways = np.zeros(len(n), np.int16)
            for i in range(int(n[-1] // dims[-1]) + 2):
                rest = n - i * dims[-1]
                j = np.round(rest / dims[0])
                n_ways += (j >= 0) & (np.abs(rest - j * dims[0]) <= tol)
                if len(dims) == 1:
                    break
            k2 = k ^ 1                       # the opposite direction along the same axis
            # only lines next to plane cells matter (the sides of placeable rectangles)
            rh, rh2 = hard[k][box], hard[k2][box]
            closed = np.zeros((hh, ww), bool)
            match = np.zeros((hh, ww), bool)
            closed[box] = (anyb[k][box] >= rh - 2) & (anyb[k2][box] >= rh2 - 2) & (rh > 3)
            match[box] = closed[box] & run_ok[rh] & (n_ways[rh + rh2 - 1] == 1)
            out.append((_integral(match), _integral(closed)))
        return out
    # runs over free space only (before any placement); counted sides are needed only in the
    # second phase and are computed then
    I_count = []

    def sides_off(wx, wy):
        """Outline bands (dy0, dx0, dy1, dx1) of a wx x wy rectangle: -y, +y, -x, +x."""
        return ((-bw, 0, 0, wx), (wy, 0, wy + bw, wx), (0, -bw, wy, 0), (0, wx, wy, wx + bw))

    static = {}

    def static_terms(oi):
        """Score terms that do not depend on the placed boxes, over the option's whole range
        (evaluated only over the bounding box of the positions seen enough to be placed)."""
        if oi in static:
            return static[oi]
        wx, wy, *_ = options[oi]
        ya, yb, xa, xb = ranges[oi]
        vis = vis_all[oi]
        shape = vis.shape
        seen = vis >= min_vis
        ys, xs = np.flatnonzero(seen.any(axis=1)), np.flatnonzero(seen.any(axis=0))
        if len(ys):
            by0, by1, bx0, bx1 = int(ys[0]), int(ys[-1]) + 1, int(xs[0]), int(xs[-1]) + 1
        else:
            by0 = by1 = bx0 = bx1 = 0
        ya, yb, xa, xb = ya + by0, ya + by1, xa + bx0, xa + bx1
        sub = (slice(by0, by1), slice(bx0, bx1))
        # the terms below are kept over that bounding box only (``sub``; scores index them
        # relative to its corner): outside it no position passes the visibility test
        fr = _rs(I_free, ya, yb, xa, xb, 1, 1, wy - 1, wx - 1) / max(1, (wx - 2) * (wy - 2))
        cnt = np.zeros(fr.shape, np.float32)
        side = []
        sbound = []
        occ_side = []
        lines = []
        for si, (dy0, dx0, dy1, dx1) in enumerate(sides_off(wx, wy)):
            tot = (dy1 - dy0) * (dx1 - dx0)
            if foot:
                # an occluder within 4 cells beyond the side along 80 % of it
                occ_side.append(_rs(I_occ_d, ya, yb, xa, xb, dy0, dx0, dy1, dx1) >= 0.8 * tot)
            ne = _rs(I_neut, ya, yb, xa, xb, dy0, dx0, dy1, dx1)
            bd = _rs(I_free, ya, yb, xa, xb, dy0, dx0, dy1, dx1).astype(np.float32)
            if I_seam is not None:
                bd = bd + np.float32(0.5) * _rs(I_seam, ya, yb, xa, xb, dy0, dx0, dy1, dx1)
            if I_lny is not None:
                # a free cell anywhere across the band and the face's own outermost cell (three
                # cells: a dotted seam a little oblique to the raster, a face a cell longer or
                # shorter than the carton), counted along the side
                if si < 2:
                    r0_ = dy0 if si == 0 else dy0 - 1
                    ln = _rs(I_lny, ya, yb, xa, xb, r0_, dx0, r0_ + 1, dx1)
                    n_ln = dx1 - dx0
                else:
                    c0_ = dx0 if si == 2 else dx0 - 1
                    ln = _rs(I_lnx, ya, yb, xa, xb, dy0, c0_, dy1, c0_ + 1)
                    n_ln = dy1 - dy0
                lines.append(np.where(ln >= _LINE_FRAC * n_ln, np.float32(0.5 * tot), np.float32(0)))
            if foot:
                occ = _rs(I_occ, ya, yb, xa, xb, dy0, dx0, dy1, dx1)
                inner = ((0, 0, 1, wx), (wy - 1, 0, wy, wx), (0, 0, wy, 1), (0, wx - 1, wy, wx))[si]
                n_line = wx if si < 2 else wy
                on_in = _rs(I_on1, ya, yb, xa, xb, *inner)
                Y = np.arange(ya, yb)[:, None]
                X = np.arange(xa, xb)[None, :]
                seen = (yc > Y, yc < Y + wy, xc > X, xc < X + wx)[si]
                at_foot = (occ >= 0.8 * tot) & (on_in >= 0.8 * n_line) & seen
                bd = bd + np.where(at_foot, np.float32(0.5 * tot), np.float32(0))
                ne = np.where(at_foot, 0, ne)
            if front:
                # front views: no return (nothing behind the stack) bounds a face on any side;
                # below a face is what it stands on (the pallet sticks out in front)
                un = _rs(I_unk, ya, yb, xa, xb, dy0, dx0, dy1, dx1)
                add = ne if si < 2 else un
                bd = bd + add.astype(np.float32)
                ne = ne - add
            cap = (tot - ne).astype(np.float32)
            cnt += cap
            side.append((bd, cap, 0.5 * tot))
            if I_sy is not None:
                # a colour seam along 70 % of the side bounds it (two cartons touching there;
                # second phase only: partly seen faces)
                sbound.append(_rs(I_sy if si < 2 else I_sx, ya, yb, xa, xb, dy0, dx0, dy1, dx1) >= 0.7 * tot)
        # prefer length faces (front views) and nominal sizes over the shrunk ones
        bonus = (0.02 if options[oi][3] == 0 else 0.0) + (0.0 if options[oi][4] else 0.1)
        base = (0.5 * vis[sub] + 0.1 * (1 - fr) + 1.0 + bonus).astype(np.float32)
        ok0 = np.zeros(shape, bool)
        if by1 > by0 and bx1 > bx0:
            ok0[sub] = fr <= max_free
        # square cartons, overhead views: a face seen whole (95 %) between two boxes standing on
        # the layer, one on each side of an axis (within 4 cells), fills that window exactly
        # (the layer above stands on the seams of a square grid, turned or not): anchored on
        # that axis. Not for oblong cartons: a window left by a missing upper box is one box
        # wide, the boxes under it turned 90 deg and across it (tried: 5 false boxes in 60
        # partial scenes)
        occ_ax = None
        if occ_side:
            v95 = vis[sub] >= 0.95
            occ_ax = (v95 & occ_side[0] & occ_side[1], v95 & occ_side[2] & occ_side[3])
        static[oi] = (vis, np.maximum(cnt, 1), side, base, ok0, vis >= 0.85, (ya, yb, xa, xb), (by0, bx0), sbound, occ_ax,
                      lines)
        return static[oi]

    uncrossed_cache = {}

    def uncrossed(oi):
        """Positions of option ``oi`` with no free cells inside and not crossed by a line of
        free cells (see crossed), over the option's whole range (computed on first use)."""
        if oi not in uncrossed_cache:
            ok0 = static_terms(oi)[4].copy()
            ya, yb, xa, xb = static_terms(oi)[6]
            by0, bx0 = static_terms(oi)[7]
            if yb > ya and xb > xa:
                ok0[by0:by0 + yb - ya, bx0:bx0 + xb - xa] &= ~crossed(oi, ya, yb, xa, xb)
            uncrossed_cache[oi] = ok0
        return uncrossed_cache[oi]

    counted_cache = {}

    def counted_terms(oi):
        """Per side, positions whose side is fixed by counting (see count_maps)."""
        if oi in counted_cache:
            return counted_cache[oi]
        if opts.get("_front", False):
            counted_cache[oi] = ()
            return ()
        if not I_count:
            I_count.append(count_maps())
        wx, wy, *_ = options[oi]
        ya, yb, xa, xb = static_terms(oi)[6]
        counted = []
        if I_count[0] is not None:
            lines = ((-1, 0, 0, wx), (wy, 0, wy + 1, wx), (0, -1, wy, 0), (0, wx, wy, wx + 1))
            for (Im, Ic), off, n_line in zip(I_count[0], lines, (wx, wx, wy, wy)):
                nm = _rs(Im, ya, yb, xa, xb, *off)
                nc = _rs(Ic, ya, yb, xa, xb, *off)
                counted.append((nm >= max(3, 0.1 * n_line)) & (nm >= 0.7 * nc))
        counted_cache[oi] = counted
        return counted

    def scores(oi, I_tk, ya, yb, xa, xb):
        """Score, visibility and support maps of option ``oi`` over the positions [ya, yb) x
        [xa, xb). Score -1 marks a refused position; the support is only filled where the
        cheap tests (seen, no free cells inside, not crossed, not taken) pass."""
        wx, wy, *_ = options[oi]
        A = wx * wy
        r0, c0 = ranges[oi][0], ranges[oi][2]
        win = (slice(ya - r0, yb - r0), slice(xa - c0, xb - c0))
        vis = vis_all[oi][win]
        out_sc = np.full(vis.shape, -1.0, np.float32)
        out_su = np.zeros(vis.shape, np.float32)
        ok = vis >= phase_vis[0]
        if not ok.any():
            return out_sc, vis, out_su
        vis0, cntm0, side0, base0, ok_free, vis85, _, (by0, bx0), sbound, occ_ax, lines0 = static_terms(oi)
        # nothing placed yet: the taken terms are zero (skipped), and the crossed-seam test
        # waits for the support test (a layer where no position has the support needs none)
        none_taken = not tk_any[0]
        ok &= (ok_free if none_taken else uncrossed(oi))[win]
        box = _true_bbox(ok)
        if box is None:
            return out_sc, vis, out_su

        def narrow(box, ya, xa):
            """The positions' window moved to ``box`` (rows / columns from ``ya`` / ``xa``):
            (ya, yb, xa, xb, win, swin), swin the same window in the static terms, which are
            kept over their own bounding box (see static_terms)."""
            b0, b1, a0, a1 = box
            ya, yb, xa, xb = ya + b0, ya + b1, xa + a0, xa + a1
            return (ya, yb, xa, xb, (slice(ya - r0, yb - r0), slice(xa - c0, xb - c0)),
                    (slice(ya - r0 - by0, yb - r0 - by0), slice(xa - c0 - bx0, xb - c0 - bx0)))

        # the remaining terms only over the bounding box of the positions still possible
        y0, y1, x0, x1 = box
        sub = (slice(y0, y1), slice(x0, x1))
        ok = ok[sub]
        ya, yb, xa, xb, win, swin = narrow(box, ya, xa)
        if not none_taken:
            ok &= _rs(I_tk, ya, yb, xa, xb, 0, 0, wy, wx) <= 0.03 * A
            if not ok.any():
                return out_sc, vis, out_su
        # second phase (partly seen faces): a placed neighbour bounds a side also across a seam
        # gap of up to two cells (the greedy raster positions are a cell or two off; the
        # refinement solves them), and counted sides bound
        partly = phase_vis[0] <= min_vis
        offs = sides_off(wx, wy)

        def bounded(k, I, ya, yb, xa, xb, swin):
            """Outline cells of side ``k`` that bound (free, seam, edge or a box of ``I``), capped."""
            bd0, cap, half = side0[k]
            if none_taken:
                return np.minimum(bd0[swin], cap[swin])
            return np.minimum(bd0[swin] + _rs(I, ya, yb, xa, xb, *offs[k]), cap[swin])

        def with_lines(bds, swin):
            """The sides' bounding cells counting a seam line along a side as bounding it."""
            return [np.maximum(bd, lines0[k][swin]) for k, bd in enumerate(bds)] if lines0 else bds

        bds = [bounded(k, I_tkd[0] if partly else I_tk, ya, yb, xa, xb, swin) for k in range(4)]
        bds_l = with_lines(bds, swin)
        if none_taken:
            # the support is that of these sides: its test first, and the counted sides (second
            # phase) are not needed where no position has the support. Seam lines count for the
            # test, not for the score (which decides between positions a cell apart, where a
            # dotted line's count is noise)
            support = (((bds[0] + bds[1]) + bds[2]) + bds[3]) / cntm0[swin]
            ok &= ((((bds_l[0] + bds_l[1]) + bds_l[2]) + bds_l[3]) / cntm0[swin] >= min_sup) if lines0 else (support >= min_sup)
            if not ok.any():
                return out_sc, vis, out_su
            ok &= uncrossed(oi)[win]
        bnd = [bd >= side0[k][2] for k, bd in enumerate(bds)]
        if lines0:
            # a seam line bounds a side of an oblong face when the opposite side is bounded too
            # (by anything, or a line): the face fits between two seen boundaries. A single
            # dotted line with an occluder opposite also fits a face of the other orientation laid
            # into the seen part of partly hidden cartons
            ln = [lines0[k][swin] > 0 for k in range(4)]
            if square:
                # (a square face has no other orientation)
                bnd = [b | ln[k] for k, b in enumerate(bnd)]
            else:
                bnd = [b | (ln[k] & (bnd[k ^ 1] | ln[k ^ 1])) for k, b in enumerate(bnd)]
        for k, sb in enumerate(sbound if partly else ()):
            bnd[k] = bnd[k] | sb[swin]
        for k, c in enumerate(counted_terms(oi) if partly else ()):
            bnd[k] = bnd[k] | c[swin]
        # the position must be anchored along both axes: an edge, a neighbour or a seam on one side
        if occ_ax is not None:
            ok &= (bnd[0] | bnd[1] | occ_ax[0][swin]) & (bnd[2] | bnd[3] | occ_ax[1][swin])
        else:
            ok &= (bnd[0] | bnd[1]) & (bnd[2] | bnd[3])
        # a partly seen face needs bounds on three sides (else it may be a strip of pallet deck)
        n_bound = bnd[0].astype(np.int8) + bnd[1] + bnd[2] + bnd[3]
        ok &= vis85[win] | (n_bound >= 3)
        # the support (and the score) only over the positions still possible: every term is per
        # position, the values are those of the whole window; outside it the support map is not
        # read (only a placed position's is)
        box = _true_bbox(ok)
        if box is None:
            return out_sc, vis, out_su
        q0, q1, p0, p1 = box
        cut = (slice(q0, q1), slice(p0, p1))
        ok = ok[cut]
        sub = (slice(y0 + q0, y0 + q1), slice(x0 + p0, x0 + p1))
        ya, yb, xa, xb, win, swin = narrow(box, ya, xa)
        if none_taken:
            support = support[cut]
        else:
            if partly:
                bds = [bounded(k, I_tk, ya, yb, xa, xb, swin) for k in range(4)]
            else:
                bds = [bd[cut] for bd in bds]
            bds_l = with_lines(bds, swin)
            # bd <= cap: where no outline cell can bound (cnt == 0) the support is 0
            support = (((bds[0] + bds[1]) + bds[2]) + bds[3]) / cntm0[swin]
            ok &= ((((bds_l[0] + bds_l[1]) + bds_l[2]) + bds_l[3]) / cntm0[swin] >= min_sup) if lines0 else (support >= min_sup)
        out_sc[sub] = np.where(ok, support + base0[swin], -1.0)
        out_su[sub] = support
        return out_sc, vis, out_su

    # rectangles crossed by a line of free cells (a visible seam between two boxes) are refused
    fr2 = np.maximum(freeP, np.maximum(np.roll(freeP, 1, 0), np.roll(freeP, 1, 1))).astype(np.int32)
    Ivert = np.concatenate([np.zeros((1, W), np.int32), np.cumsum(fr2, 0)], 0)
    Ihorz = np.concatenate([np.zeros((H, 1), np.int32), np.cumsum(fr2, 1)], 1)
    # overhead: the same seam lines that bound a side (a free cell across three cells, along
    # _LINE_FRAC of the extent) refuse a face they run straight through, 4 cells or more inside
    # its sides (a face laid across the seam between two cartons, the dotted seam of a far camera)
    Ivln = Ihln = None
    if I_lny is not None:
        Ivln = np.concatenate([np.zeros((1, W), np.int32), np.cumsum(fx_.astype(np.int32), 0)], 0)
        Ihln = np.concatenate([np.zeros((H, 1), np.int32), np.cumsum(fy_.astype(np.int32), 1)], 1)
    # colour seams across the raster's columns / rows (cumulative sums along the line)
    seam_cross = None
    # overhead views: the nominal face's short and long side (cells) per face, for the cut of
    # the other orientation (``crossed``)
    turned_cut = not opts.get("_front", False)
    cut_nom = {op[3]: (min(op[0], op[1]), max(op[0], op[1])) for op in options if not op[4]}
    if I_sx is not None:
        seam_cross = (I_sx[:, 1:] - I_sx[:, :-1], I_sy[1:, :] - I_sy[:-1, :])

    def crossed(oi, ya, yb, xa, xb):
        """Positions [ya, yb) x [xa, xb) of option ``oi`` whose rectangle a line of free cells
        crosses: a column (row) of the rectangle, 4 cells or more inside its sides, with free
        cells over more than half its height (width); windowed counts by cumulative sums."""
        wx, wy, *_ = options[oi]
        m = 4
        nyy, nxx = yb - ya, xb - xa
        L = max(1, wx - 2 * m)
        colsum = Ivert[ya + wy:yb + wy, xa + m:xb + m + L - 1] - Ivert[ya:yb, xa + m:xb + m + L - 1]
        cs = np.zeros((nyy, nxx + L), np.int32)
        np.cumsum(colsum > 0.5 * wy, axis=1, out=cs[:, 1:])
        cross_c = (cs[:, L:] - cs[:, :nxx]) > 0
        L = max(1, wy - 2 * m)
        rowsum = Ihorz[ya + m:yb + m + L - 1, xa + wx:xb + wx] - Ihorz[ya + m:yb + m + L - 1, xa:xb]
        cs = np.zeros((nyy + L, nxx), np.int32)
        np.cumsum(rowsum > 0.5 * wx, axis=0, out=cs[1:])
        cross_r = (cs[L:] - cs[:nyy]) > 0
        if turned_cut and wx != wy:
            # overhead, oblong top: a line of free cells across its length at one short side's
            # distance from either end (of the nominal face: a smaller variant's ends lie up to
            # its shortfall inside the carton's; within _CUT_TOL cells), over _CUT_FRAC of its
            # width, is the cut of the other orientation: a face laid across a carton and a
            # strip of its neighbour (a lower layer seen between the boxes of the layer above,
            # its seam seen over a part of its length only)
            lx = wx > wy
            n_l, n_w = (wx, wy) if lx else (wy, wx)
            w_nom, l_nom = cut_nom[options[oi][3]]
            short = max(0, l_nom - n_l)
            need = _CUT_FRAC * n_w
            for lo, hi in ((w_nom - _CUT_TOL - short, w_nom + _CUT_TOL),
                           (n_l - w_nom - _CUT_TOL, n_l - w_nom + _CUT_TOL + short)):
                lo, hi = max(lo, m), min(hi, n_l - m - 1)
                if hi < lo:
                    continue
                Lw = hi - lo + 1
                if lx:
                    lsum = Ivert[ya + wy:yb + wy, xa + lo:xb + hi] - Ivert[ya:yb, xa + lo:xb + hi]
                    cs = np.zeros((nyy, nxx + Lw), np.int32)
                    np.cumsum(lsum >= need, axis=1, out=cs[:, 1:])
                    cross_c |= (cs[:, Lw:] - cs[:, :nxx]) > 0
                else:
                    lsum = Ihorz[ya + lo:yb + hi, xa + wx:xb + wx] - Ihorz[ya + lo:yb + hi, xa:xb]
                    cs = np.zeros((nyy + Lw, nxx), np.int32)
                    np.cumsum(lsum >= need, axis=0, out=cs[1:])
                    cross_r |= (cs[Lw:] - cs[:nyy]) > 0
        if seam_cross is not None and options[oi][0] != options[oi][1]:
            # a colour seam straight across an oblong top, away from its ends: two cartons side
            # by side, the face laid across them (a seam along the length may be tape)
            along_x = options[oi][2] == "L"
            I_s, n_len = seam_cross[0 if along_x else 1], (wx if along_x else wy)
            ms = max(m + 2, int(round(0.25 * n_len)))
            L = max(1, n_len - 2 * ms)
            if along_x:
                ssum = I_s[ya + wy:yb + wy, xa + ms:xb + ms + L - 1] - I_s[ya:yb, xa + ms:xb + ms + L - 1]
                cs = np.zeros((nyy, nxx + L), np.int32)
                np.cumsum(ssum >= 0.7 * wy, axis=1, out=cs[:, 1:])
                cross_c |= (cs[:, L:] - cs[:, :nxx]) > 0
            else:
                ssum = I_s[ya + ms:yb + ms + L - 1, xa + wx:xb + wx] - I_s[ya + ms:yb + ms + L - 1, xa:xb]
                cs = np.zeros((nyy + L, nxx), np.int32)
                np.cumsum(ssum >= 0.7 * wx, axis=0, out=cs[1:])
                cross_r |= (cs[L:] - cs[:nyy]) > 0
        if Ivln is not None:
            L = max(1, wx - 2 * m - 1)
            colsum = Ivln[ya + wy:yb + wy, xa + m:xb + m + L - 1] - Ivln[ya:yb, xa + m:xb + m + L - 1]
            cs = np.zeros((nyy, nxx + L), np.int32)
            np.cumsum(colsum >= _LINE_FRAC * wy, axis=1, out=cs[:, 1:])
            cross_c |= (cs[:, L:] - cs[:, :nxx]) > 0
            L = max(1, wy - 2 * m - 1)
            rowsum = Ihln[ya + m:yb + m + L - 1, xa + wx:xb + wx] - Ihln[ya + m:yb + m + L - 1, xa:xb]
            cs = np.zeros((nyy + L, nxx), np.int32)
            np.cumsum(rowsum >= _LINE_FRAC * wx, axis=0, out=cs[1:])
            cross_r |= (cs[L:] - cs[:nyy]) > 0
        return cross_c | cross_r

    phase_vis = [max(min_vis, 0.95)]

    def full_map(oi):
        """Score maps of one option over its whole range; positions seen less than the phase's
        visibility (outside the bounding box of the others) score -1 without being evaluated."""
        vis0 = vis_all[oi]
        seen = vis0 >= phase_vis[0]
        ys, xs = np.flatnonzero(seen.any(axis=1)), np.flatnonzero(seen.any(axis=0))
        out = [np.full(vis0.shape, -1.0, np.float32), np.zeros(vis0.shape), np.zeros(vis0.shape, np.float32)]
        if len(ys) and len(xs):
            ya, xa = ranges[oi][0], ranges[oi][2]
            y0, y1, x0, x1 = ys[0], ys[-1] + 1, xs[0], xs[-1] + 1
            for arr, val in zip(out, scores(oi, I_tk, ya + y0, ya + y1, xa + x0, xa + x1)):
                arr[y0:y1, x0:x1] = val
        return out

    front = bool(opts.get("_front", False))
    I_tk = cv2.integral(taken, sdepth=cv2.CV_32F)
    tk_any = [False]
    k_gap = np.ones((5, 5), np.uint8)
    I_tkd = [I_tk]
    maps = []
    for oi in range(len(options)):
        ya, yb, xa, xb = ranges[oi]
        if yb <= ya or xb <= xa:
            maps.append(None)
            continue
        maps.append(full_map(oi))
    for _ in range(400):
        # lazy greedy: the sliver penalty only lowers a score, so evaluate it on the best first
        c_sc, c_oi, c_j = [], [], []
        for oi, m in enumerate(maps):
            if m is None:
                continue
            flat = m[0].ravel()
            # the (at most 3000) best positive positions, in raster order among equal scores
            idx = np.flatnonzero(flat > 0)
            if len(idx) > 3000:
                idx = np.sort(idx[np.argpartition(-flat[idx], 2999)[:3000]])
            c_sc.append(flat.take(idx))
            c_oi.append(np.full(len(idx), oi))
            c_j.append(idx)
        best = None
        if c_sc:
            c_sc, c_oi, c_j = np.concatenate(c_sc), np.concatenate(c_oi), np.concatenate(c_j)
            order = np.argsort(-c_sc, kind="stable")
            cand_iter = ((float(c_sc[q]), int(c_oi[q]), int(c_j[q])) for q in order)
        else:
            cand_iter = iter(())
        for sc0, oi, j in cand_iter:
            if best is not None and sc0 <= best[0]:
                break
            ya, yb, xa, xb = ranges[oi]
            ky, kx = divmod(j, maps[oi][0].shape[1])
            y, x = ky + ya, kx + xa
            pen = 0.6 * sliver(initial_runs(), oi, y, x)
            if best is None or sc0 - pen > best[0]:
                best = (sc0 - pen, oi, y, x, float(maps[oi][1][ky, kx]), float(maps[oi][2][ky, kx]))
        if best is None:
            if phase_vis[0] > min_vis:
                # second phase: partly visible boxes, once every fully visible one is placed
                phase_vis[0] = min_vis
                I_tkd[0] = cv2.integral(cv2.dilate(taken, k_gap), sdepth=cv2.CV_32F)
                for oi in range(len(options)):
                    ya, yb, xa, xb = ranges[oi]
                    if maps[oi] is not None:
                        maps[oi] = full_map(oi)
                continue
            break
        _, oi, y, x, vis, support = best
        wx, wy, kind, fi, _shr = options[oi]
        taken[y:y + wy, x:x + wx] = 1
        tk_any[0] = True
        placements.append({"opt": fi, "x": x - pad, "y": y - pad, "wx": wx, "wy": wy, "kind": kind,
                           "vis": vis, "support": support})
        I_tk = cv2.integral(taken, sdepth=cv2.CV_32F)
        gm = 0
        if phase_vis[0] <= min_vis:
            I_tkd[0] = cv2.integral(cv2.dilate(taken, k_gap), sdepth=cv2.CV_32F)
            gm = 2
        runs[0] = run_maps(taken, (y, y + wy, x, x + wx))
        # only positions whose rectangle or band touches the new box (or its seam-gap margin) change
        for oj, m in enumerate(maps):
            if m is None:
                continue
            wxj, wyj, *_ = options[oj]
            ya, yb, xa, xb = ranges[oj]
            y0, y1 = max(ya, y - wyj - bw - gm), min(yb, y + wy + bw + 1 + gm)
            x0, x1 = max(xa, x - wxj - bw - gm), min(xb, x + wx + bw + 1 + gm)
            if y1 <= y0 or x1 <= x0:
                continue
            # positions whose rectangle overlaps the new box by >= 20 % along both axes are
            # covered more than 3 % (taken only grows): refused for good, no need to rescore
            ky, kx = math.ceil(0.2 * wyj), math.ceil(0.2 * wxj)
            iy0, iy1 = max(y0, y - wyj + ky), min(y1, y + wy - ky + 1)
            ix0, ix1 = max(x0, x - wxj + kx), min(x1, x + wx - kx + 1)
            if ky <= min(wy, wyj) and kx <= min(wx, wxj) and iy1 > iy0 and ix1 > ix0:
                m[0][iy0 - ya:iy1 - ya, ix0 - xa:ix1 - xa] = -1.0
                strips = ((y0, iy0, x0, x1), (iy1, y1, x0, x1), (iy0, iy1, x0, ix0), (iy0, iy1, ix1, x1))
            else:
                strips = ((y0, y1, x0, x1),)
            for sy0, sy1, sx0, sx1 in strips:
                if sy1 <= sy0 or sx1 <= sx0:
                    continue
                sc, vi, su = scores(oj, I_tk, sy0, sy1, sx0, sx1)
                m[0][sy0 - ya:sy1 - ya, sx0 - xa:sx1 - xa] = sc
                m[1][sy0 - ya:sy1 - ya, sx0 - xa:sx1 - xa] = vi
                m[2][sy0 - ya:sy1 - ya, sx0 - xa:sx1 - xa] = su
    # boxes next to unexplained plane area (part of a bigger box, or a wrong-size box) are refused
    tk = taken[pad:-pad, pad:-pad].astype(bool)
    left = on & ~tk
    # strips narrower than a quarter of the smallest face side are edge effects, not boxes
    kk = max(5, int(round(min(0.25 * m_min, 0.04 / R.g))) | 1)
    left = cv2.morphologyEx(left.astype(np.uint8), cv2.MORPH_OPEN, np.ones((kk, kk), np.uint8)) > 0
    nl, lab, stats, _ = cv2.connectedComponentsWithStats(left.astype(np.uint8), connectivity=4)
    bad = np.zeros_like(left)
    amin = min(face_areas) / (R.g * R.g)
    neutral = ((st == R.OCC) | (st == R.OUT)).astype(np.uint8)
    neutral_d = cv2.dilate(neutral, np.ones((5, 5), np.uint8)) > 0
    front_tile = bool(opts.get("_front", False))
    if front_tile:
        neutral_h = cv2.dilate(neutral, np.ones((1, 5), np.uint8)) > 0
        face_h = min(o[1] for o in options if not o[4])
    for i in range(1, nl):
        if stats[i, cv2.CC_STAT_AREA] < 0.08 * amin:
            continue
        comp = lab == i
        if (comp & neutral_d).sum() > 0.02 * comp.sum():
            # may be an occluded box: explained. In a front wall, area seen from a face's lower
            # to its upper edge with nothing in front of it beside it along its row (only below
            # or above it: a lower layer or the pallet standing proud) is noted: a tiling that
            # leaves it may have put one face kind across two of the other (``_detect_on_layer``)
            if (front_tile and stats[i, cv2.CC_STAT_HEIGHT] >= face_h
                    and (comp & neutral_h).sum() <= 0.02 * comp.sum()):
                R.seen_strip = True
            continue
        bad |= comp
    if bad.any():
        # the whole seamless plane region holding unexplained area is refused: its tiling by the
        # requested size is not the true one (boxes of another size, or merged boxes). In front
        # views (stacked layers form one wall) only the boxes touching that area are refused.
        solid = (on & ~hardfree[pad:-pad, pad:-pad]).astype(np.uint8)
        ncs, clab = cv2.connectedComponents(solid, connectivity=4)
        bad_labels = set(np.unique(clab[bad & (clab > 0)]).tolist())
        region_wide = not opts.get("_front", False)
        w_max = max(o[0] for o in options)
        badd = cv2.dilate(bad.astype(np.uint8), np.ones((2 * bw + 1, 2 * bw + 1), np.uint8)) > 0
        keep = []
        for p in placements:
            x, y, wx, wy = p["x"], p["y"], p["wx"], p["wy"]
            if region_wide:
                blk = clab[max(0, y):y + wy, max(0, x):x + wx]
                labs, cnts = np.unique(blk[blk > 0], return_counts=True)
                if len(labs) and int(labs[np.argmax(cnts)]) in bad_labels:
                    continue
            else:
                # a front wall's rows stand on each other: unexplained area belongs to the row it
                # lies in, so only the bands beside a face (left / right, within its rows) count;
                # a box below or above a wrong-size face is not refused for it
                m_row = max(bw + 1, wy // 4)
                ring = badd[max(0, y + m_row):y + wy - m_row, max(0, x - bw):x + wx + bw].sum()
                if ring > 0.1 * 2 * (wy - 2 * m_row) * bw:
                    q = _slide_onto_strip(p, placements, bad, on, m_row, bw, int(0.25 * m_min), kk)
                    if q is None:
                        # the face and the strip together as wide as the other face kind (a
                        # width face put where a length face stands): that face there instead
                        other = [o for o in options if not o[4] and o[2] != p["kind"] and o[1] == wy]
                        if other:
                            q = _slide_onto_strip(p, placements, bad, on, m_row, bw, w_max, kk,
                                                  grow_to=other[0], tol=max(2, int(round(0.02 / R.g))))
                    if q is None:
                        continue
                    p = q
            keep.append(p)
        # kept on the raster for diagnostics (what was placed before the refusal)
        R.all_placements, R.unexplained = placements, bad
        placements = keep
    return placements


def _slide_onto_strip(p, placements, bad, on, m_row, bw, k_max, kk, grow_to=None, tol=0):
    """A front face refused for unexplained plane area beside it, when that area is a strip on
    one side only, at most ``k_max`` cells wide (under a quarter of the narrowest face): the
    greedy tiling placed the face that far off its carton (anchored on a neighbour itself a few
    cells off). The face slides onto the strip when it then overlaps no other placement (beyond
    ``bw`` cells) and leaves no strip of ``kk`` columns or more uncovered on its other side.
    With ``grow_to`` (the other face kind's option) the face and the strip together must be as
    wide as that face (within ``tol`` cells), which then takes the face's place. Returns the
    moved placement, or None (refused)."""
    orig = p
    x, y, wx, wy = p["x"], p["y"], p["wx"], p["wy"]
    h, w = bad.shape
    r0, r1 = max(0, y + m_row), min(h, y + wy - m_row)
    if r1 <= r0:
        return None
    col = bad[r0:r1].mean(axis=0) >= 0.5

    def run(start, step):
        k, n = start, 0
        while 0 <= k < w and col[k] and n <= k_max:
            k += step
            n += 1
        return n

    left = max(run(x - 1 - d, -1) + d for d in range(bw + 1)) if x - 1 >= 0 else 0
    right = max(run(x + wx + d, 1) + d for d in range(bw + 1)) if x + wx < w else 0
    left = left if left > bw else 0
    right = right if right > bw else 0
    if (left > 0) == (right > 0) or max(left, right) > k_max:
        return None
    if grow_to is not None:
        # ``grow_to`` = the other face kind's option (wx, wy, tag, face index, shrunk): the face
        # and the strip must be as wide as it (within ``tol`` cells); it replaces the face
        wx2 = grow_to[0]
        if abs(wx + max(left, right) - wx2) > tol:
            return None
        nx = x - (wx2 - wx) if left else x
        p = dict(p, wx=wx2, opt=grow_to[3], kind=grow_to[2])
        x, wx = nx, wx2
        left = right = 0
    else:
        nx = x - left if left else x + right
    for q in placements:
        if q is orig:
            continue
        ox = min(nx + wx, q["x"] + q["wx"]) - max(nx, q["x"])
        oy = min(y + wy, q["y"] + q["wy"]) - max(y, q["y"])
        if ox > bw and oy > bw:
            return None
    # the columns the face leaves must not become a strip of plane left unexplained
    lo, hi = (nx + wx, x + wx) if left else (x, nx)
    lo, hi = max(0, lo), min(w, hi)
    if hi > lo:
        free_on = on[r0:r1, lo:hi].copy()
        for q in placements:
            if q is not orig:
                free_on[max(0, q["y"] - r0):max(0, q["y"] + q["wy"] - r0),
                        max(0, q["x"] - lo):max(0, q["x"] + q["wx"] - lo)] = False
        if int((free_on.mean(axis=0) >= 0.5).sum()) >= kk:
            return None
    return dict(p, x=nx)


# ----------------------------------------------------------------------------- refinement

def _edge_profile(s, t, side, fp):
    """Per-bin extreme of s along t for one side: (t_bins, s_extreme)."""
    if len(s) < 10:
        return None
    tb = np.floor(t / fp).astype(np.int64)
    tb -= tb.min()
    # stable sort by bin (16-bit keys take numpy's radix sort; the same order)
    key = np.argsort(tb.astype(np.int16) if tb.max() < 32767 else tb, kind="stable")
    tb, ss, tt = tb.take(key), s.take(key), t.take(key)
    # first index of each bin in the sorted order
    start = np.concatenate(([0], np.flatnonzero(tb[1:] != tb[:-1]) + 1))
    if len(start) < 5:
        return None
    ext = np.maximum.reduceat(ss, start) if side > 0 else np.minimum.reduceat(ss, start)
    tm = np.add.reduceat(tt, start) / np.diff(np.concatenate((start, [len(tt)])))
    return tm, ext


def _robust_line(t, s):
    """s = a + b t, robust to outliers -> (a, b, inlier count)."""
    t = np.asarray(t, np.float64)
    s = np.asarray(s, np.float64)
    keep = np.ones(len(t), bool)
    a = b = 0.0
    for _ in range(3):
        if keep.sum() < 4:
            break
        # closed-form least squares of the kept points
        tk, sk = np.compress(keep, t), np.compress(keep, s)
        tm, sm = tk.mean(), sk.mean()
        var = float(((tk - tm) ** 2).sum())
        b = float(((tk - tm) * (sk - sm)).sum() / var) if var > 1e-12 else 0.0
        a = float(sm - b * tm)
        r = s - (a + b * t)
        mad = _median(np.abs(np.compress(keep, r))) + 1e-5
        keep = np.abs(r) < 3 * 1.4826 * mad + 1e-4
    return a, b, int(keep.sum())


def _image_window(view: _View, corners: np.ndarray):
    """(v0, v1, u0, u1): the image rows and columns (end exclusive, clipped to the image) that
    hold the projections of ``corners`` (camera frame, all in front of the camera); None when
    fewer than three rows or columns."""
    uu = view.fx * corners[:, 0] / corners[:, 2] + view.cx
    vv = view.fy * corners[:, 1] / corners[:, 2] + view.cy
    u0, u1 = int(max(0, np.floor(uu.min()))), int(min(view.w, np.ceil(uu.max()) + 1))
    v0, v1 = int(max(0, np.floor(vv.min()))), int(min(view.h, np.ceil(vv.max()) + 1))
    if u1 - u0 < 3 or v1 - v0 < 3:
        return None
    return v0, v1, u0, u1


def _window_rays(view: _View, v0, v1, u0, u1):
    """Per pixel of the window, row-major: the ray's x / z and y / z, and the measured depth."""
    rx = np.broadcast_to(view.rx[v0:v1, u0:u1], (v1 - v0, u1 - u0)).ravel()
    ry = np.broadcast_to(view.ry[v0:v1, u0:u1], (v1 - v0, u1 - u0)).ravel()
    return rx, ry, view.zm[v0:v1, u0:u1].ravel()


def _refine_box(view: _View, R: _Raster, p, dims, layer_n, tol_fn, opts, taken_rects):
    """Refine one placement on raw points; returns a dict with the face frame or None to refuse."""
    g = R.g
    a, b = dims                       # face extent along e1 (s) and e2 (t), metres
    s_lo, t_lo = R.cell_to_plane(p["x"], p["y"])
    s_c, t_c = s_lo + p["wx"] * g / 2, t_lo + p["wy"] * g / 2
    e1, e2, n, o = R.e1, R.e2, layer_n, R.o
    # raw on-plane pixels inside the rectangle's image footprint (plus a margin)
    mg = (max(3, round(0.02 / g)) + 3) * g
    corners = np.array([o + (s_c + da * (a / 2 + mg)) * e1 + (t_c + db * (b / 2 + mg)) * e2
                        for da in (-1, 1) for db in (-1, 1)])
    if np.any(corners[:, 2] <= 0):
        return None
    win = _image_window(view, corners)
    if win is None:
        return None
    v0, v1, u0, u1 = win
    Pz = P_win = view.points_box(v0, v1, u0, u1)
    zc = Pz[:, 2]
    dist = Pz @ n - (n @ o)
    Pz = np.compress((zc > 0) & (np.abs(dist) <= tol_fn(zc)), Pz, axis=0)
    if len(Pz) < 30:
        return None
    # which sides are real edges (free band beyond them)? The band is searched up to 2 cm either
    # side of the placed outline (greedy placements drift by a cell or two per box)
    st = R.status
    x, y, wx, wy = p["x"], p["y"], p["wx"], p["wy"]
    front = bool(opts.get("_front", False))
    kd = max(3, round(0.02 / g))
    # cells that bound a side: free space; in front views also no return beside or above a face
    # (nothing behind the stack), and something in front right below it (the surface it stands
    # on, seen from above)
    if getattr(R, "_bound_masks", None) is None or R._bound_masks[0] != front:
        fr = st == R.FREE
        R._bound_masks = (front, fr | (st == R.UNK) if front else fr, fr | (st == R.OCC) if front else fr)
    _, m_side, m_below = R._bound_masks
    masks = {"s-": m_side, "s+": m_side, "t-": m_below, "t+": m_side}

    def band_counts(key, lo, hi):
        """Bounding and total cell counts per line across the side, lines lo..hi-1 (outwards)."""
        m = masks[key]
        if key[0] == "s":
            r0, r1 = max(0, y), min(R.ny, y + wy)
            cl, ch = max(0, lo), min(R.nx, hi)
            blk = m[r0:r1, cl:ch].sum(axis=0) if ch > cl and r1 > r0 else np.zeros(0)
            tot = r1 - r0
        else:
            r0, r1 = max(0, x), min(R.nx, x + wx)
            cl, ch = max(0, lo), min(R.ny, hi)
            blk = m[cl:ch, r0:r1].sum(axis=1) if ch > cl and r1 > r0 else np.zeros(0)
            tot = r1 - r0
        cnt = np.zeros(hi - lo)
        den = np.zeros(hi - lo)
        if len(blk):
            cnt[cl - lo:ch - lo] = blk
            den[cl - lo:ch - lo] = max(tot, 0)
        return cnt, den

    offs = {}
    for key in ("s-", "s+", "t-", "t+"):
        # front views: not outwards below a face (a coplanar support's lower edge is no box edge)
        hi = 1 if front and key == "t-" else kd
        if key == "s-":
            lo_line, ref = x - 3 - kd, x      # band for offset d: lines [ref - 3 - d, ref - d)
        elif key == "t-":
            lo_line, ref = y - 3 - kd, y
        elif key == "s+":
            lo_line, ref = x + wx - kd, x + wx     # band for d: [ref + d, ref + d + 3)
        else:
            lo_line, ref = y + wy - kd, y + wy
        cnt, den = band_counts(key, lo_line, lo_line + 2 * kd + 3)
        c3 = np.convolve(cnt, np.ones(3), "valid")
        d3 = np.convolve(den, np.ones(3), "valid")
        frac = np.where(d3 > 0, c3 / np.maximum(d3, 1), 0.0)
        for d in sorted(range(-kd, hi + 1), key=lambda v: (abs(v), -v)):
            start = (ref - 3 - d if key[1] == "-" else ref + d) - lo_line
            if frac[start] >= 0.5:
                offs[key] = d
                break
    # the point window: the nominal face around the placement, widened or cut to a found edge
    s0, s1 = s_c - a / 2 - 1.5 * g, s_c + a / 2 + 1.5 * g
    t0, t1 = t_c - b / 2 - 1.5 * g, t_c + b / 2 + 1.5 * g
    def lim(d):
        return d * g + (1.5 if d >= 0 else 0.5) * g
    # a side bounded by a free band ends at that band (the nominal extent beyond it would take
    # in a neighbour across a wide seam, e.g. next to a smaller carton)
    if "s-" in offs:
        s0 = s_lo - lim(offs["s-"])
    if "s+" in offs:
        s1 = s_lo + wx * g + lim(offs["s+"])
    if "t-" in offs:
        t0 = t_lo - lim(offs["t-"])
    if "t+" in offs:
        t1 = t_lo + wy * g + lim(offs["t+"])
    rel = Pz - o
    s = rel @ e1
    t = rel @ e2
    inside = (s >= s0) & (s <= s1) & (t >= t0) & (t <= t1)
    # other placed rectangles (touching neighbours) are not part of this box
    for (os_c, ot_c, oa, ob) in taken_rects:
        if os_c + oa / 2 < s0 or os_c - oa / 2 > s1 or ot_c + ob / 2 < t0 or ot_c - ob / 2 > t1:
            continue      # no overlap with the window
        inside &= ~((np.abs(s - os_c) < oa / 2 - 0.5 * g) & (np.abs(t - ot_c) < ob / 2 - 0.5 * g))
    s, t, Pin = np.compress(inside, s), np.compress(inside, t), np.compress(inside, Pz, axis=0)
    if len(s) < 30:
        return None
    # plane refit on the inner part (tilt)
    core = (np.abs(s - s_c) <= 0.4 * a) & (np.abs(t - t_c) <= 0.4 * b)
    Pc = np.compress(core, Pin, axis=0) if core.sum() >= 30 else Pin
    if len(Pc) > 1500:
        Pc = Pc[:: len(Pc) // 1500 + 1]
    nb, cb, rms, _ = _fit_plane(Pc)
    if nb @ n < 0:
        nb, cb = -nb, -cb
    z_med = _median(Pin[:, 2])
    fp = z_med / view.fx
    # edge points: on the refitted face plane within the depth noise (the on-plane tolerance of
    # the raster also admits a surface set back a little behind an edge, which shifts the edge)
    tight = np.abs(Pin @ nb - cb) <= np.maximum(0.5 * tol_fn(Pin[:, 2]), 3.0 * _sigma(Pin[:, 2]))
    if tight.sum() >= 30:
        s, t = np.compress(tight, s), np.compress(tight, t)
    edges = {}
    folds = set()
    phis, wts = [], []
    ray_c = o + s_c * e1 + t_c * e2
    ray_c = ray_c / max(float(np.linalg.norm(ray_c)), 1e-9)
    side_pts = []

    def fold_at(key, side, ia, ib, along0, off0, reach):
        """A fold edge: the side face below this edge is seen (camera beside it, above the
        layer). Its returns lie on the side plane, so the edge is where they are: their median
        offset from the line ia + ib (along - along0), free of the top's pixel sampling and of
        the mixed returns at occluding edges, which move the extreme of the top's returns by a
        pixel or more (outwards on a fold, inwards where the face occludes what is behind).
        Returns the offset, or None when no such side is seen."""
        if not side_pts:
            zw = P_win[:, 2]
            dz = (P_win @ nb - cb) * (1.0 if cb > 0 else -1.0)     # depth below the face plane
            keep_w = (zw > 0) & (dz >= np.maximum(0.008, 3.0 * _sigma(zw))) & (dz <= min(0.04, 0.4 * min(a, b)))
            Pw = np.compress(keep_w, P_win, axis=0)
            relw = Pw - o
            side_pts.append((relw @ e1, relw @ e2))
        sw_, tw_ = side_pts[0]
        if len(sw_) < 20:
            return None
        ax = e1 if key[0] == "s" else e2
        across, along_w = (sw_, tw_) if key[0] == "s" else (tw_, sw_)
        mid_w, half_w = (t_c, b / 2) if key[0] == "s" else (s_c, a / 2)
        at = ia + off0
        edge_pt = o + (at if key[0] == "s" else s_c) * e1 + (t_c if key[0] == "s" else at) * e2
        if float(side * ax @ (-edge_pt)) < 0.1 * float(np.linalg.norm(edge_pt)):
            return None           # the side faces away from the camera (or is seen edge-on)
        r_w = across - (ia + ib * (along_w - along0))
        m_w = (np.abs(r_w - off0) <= 0.015) & (np.abs(along_w - mid_w) <= 0.8 * half_w)
        if m_w.sum() < 20:
            return None
        aw = np.compress(m_w, along_w)
        if float(aw.max() - aw.min()) < 0.8 * half_w:
            return None           # seen along too little of the side
        rr = np.compress(m_w, r_w)
        med = _median(rr)
        spread = 1.4826 * _median(np.abs(rr - med))
        if spread > max(0.003, 1.5 * float(_sigma(float(edge_pt[2])))) or abs(med - off0) > reach:
            return None
        return float(med)
    # sides: along s (edge lines parallel to e2) and along t (parallel to e1)
    for key, side in (("s-", -1), ("s+", 1), ("t-", -1), ("t+", 1)):
        if key not in offs:
            continue
        # only the stretches of the side where the band beyond sees free space (not where an
        # occluder, a neighbour or the image border bounds it)
        d = offs[key]
        if key[0] == "s":
            xb0 = x - 3 - d if side < 0 else x + wx + d
            blk = m_side[max(0, y):min(R.ny, y + wy), max(0, xb0):max(0, min(R.nx, xb0 + 3))]
            row_ok = blk.sum(axis=1) >= 2
            idx = np.floor((t - R.t0) / g).astype(np.int64) - max(0, y)
            ok_t = row_ok[np.clip(idx, 0, len(row_ok) - 1)] if len(row_ok) else np.zeros(len(t), bool)
            sel = (np.abs(t - t_c) <= 0.4 * b) & ok_t
            near = (s - s_c) * side > 0
            m_sn = sel & near
            prof = _edge_profile(np.compress(m_sn, s), np.compress(m_sn, t), side, fp)
        else:
            yb0 = y - 3 - d if side < 0 else y + wy + d
            blk = masks[key][max(0, yb0):max(0, min(R.ny, yb0 + 3)), max(0, x):min(R.nx, x + wx)]
            col_ok = blk.sum(axis=0) >= 2
            idx = np.floor((s - R.s0) / g).astype(np.int64) - max(0, x)
            ok_s = col_ok[np.clip(idx, 0, len(col_ok) - 1)] if len(col_ok) else np.zeros(len(s), bool)
            sel = (np.abs(s - s_c) <= 0.4 * a) & ok_s
            near = (t - t_c) * side > 0
            m_sn = sel & near
            prof = _edge_profile(np.compress(m_sn, t), np.compress(m_sn, s), side, fp)
        if prof is None:
            continue
        along, ext = prof
        ia, ib, cnt = _robust_line(along - along.mean(), ext)
        if cnt < 5:
            continue
        edges[key] = ia + side * 0.5 * _plane_footprint(fp, e1 if key[0] == "s" else e2, nb, ray_c, front)
        if not front:
            med = fold_at(key, side, ia, ib, along.mean(), side * 0.5 * fp, 0.01)
            if med is not None:
                edges[key] = ia + med
                folds.add(key)
        phis.append(-math.atan(ib) if key[0] == "s" else math.atan(ib))
        wts.append(cnt)
    phi = float(np.average(phis, weights=wts)) if phis else 0.0
    tol = tol_fn(np.array([z_med]))[0]
    fit = max(0.0, 1.0 - rms / tol)
    return {"edges": edges, "folds": folds, "phi": phi, "n": nb, "c": cb, "rms": rms, "fit": fit}


def _plane_footprint(fp, ax, n, ray, front):
    """Twice the outward shift of an edge line past the extreme returns: the pixel footprint
    ``fp`` (across the ray; half a pixel outward), or, for a top seen more than 60 deg off its
    normal (``_GRAZING_COS``), twice the footprint on the plane along the in-plane axis ``ax``
    across the edge, fp / sqrt(1 - (ax . ray)^2) (about 3 fp along the view at 70 deg): a whole
    footprint outward, the shortfall round 19 measured on edges seen straight (the half pixel
    of sampling, and the return lost or mixed beside the edge: 1.1-1.4 footprints), which at
    that angle is 10-15 mm along the view."""
    if front or abs(float(n @ ray)) >= _GRAZING_COS:
        return fp
    return 2.0 * fp / math.sqrt(max(1.0 - float(ax @ ray) ** 2, 0.1))


def _solve_centres(placements, meas, faces, R, front=False, size_tol=0.02):
    """Least-squares face centres (s, t) of the boxes of one layer from measured edges, touching
    neighbours (shared seams) and the raster positions -> (centres n x 2, per axis (touching pairs,
    seam gap)). ``front``: a wall of front faces, whose
    rows stand on each other (no gap along the vertical axis t)."""
    n = len(placements)
    out = np.zeros((n, 2))
    chains = []
    tol_c = max(3, int(round(0.03 / R.g)))
    for axis, (lo_key, hi_key) in enumerate((("s-", "s+"), ("t-", "t+"))):
        rows, rhs, wts = [], [], []
        for i, p in enumerate(placements):
            a = faces[p["opt"]][axis]
            c0 = R.cell_to_plane(p["x"], p["y"])[axis] + (p["wx"] if axis == 0 else p["wy"]) * R.g / 2
            e = meas[i]["edges"]
            row = np.zeros(n)
            row[i] = 1
            rows.append(row); rhs.append(c0); wts.append(0.05)
            # a fold edge (measured on the side face seen below it) fixes the centre with the
            # size; the opposite edge, an occluding one, is then left out (its returns end a
            # pixel or more short of it where mixed returns replace the last ones)
            fo = meas[i].get("folds", ())
            one_fold = lo_key in e and hi_key in e and ((lo_key in fo) != (hi_key in fo))
            if lo_key in e and not (one_fold and lo_key not in fo):
                rows.append(row); rhs.append(e[lo_key] + a / 2); wts.append(1.0)
            if hi_key in e and not (one_fold and hi_key not in fo):
                rows.append(row); rhs.append(e[hi_key] - a / 2); wts.append(1.0)
        # touching neighbours along this axis: centre distance = half sizes sum + the layer's gap
        # (the median of the gaps measured where both edges of a seam are seen, else 0)
        adj, gaps = [], []
        for i, p in enumerate(placements):
            for j, q in enumerate(placements):
                if i == j:
                    continue
                if axis == 0:
                    touch = abs(p["x"] + p["wx"] - q["x"]) <= tol_c
                    ov = min(p["y"] + p["wy"], q["y"] + q["wy"]) - max(p["y"], q["y"])
                    span = min(p["wy"], q["wy"])
                else:
                    touch = abs(p["y"] + p["wy"] - q["y"]) <= tol_c
                    ov = min(p["x"] + p["wx"], q["x"] + q["wx"]) - max(p["x"], q["x"])
                    span = min(p["wx"], q["wx"])
                if not touch or ov < 0.3 * span:
                    continue
                ei, ej = meas[i]["edges"], meas[j]["edges"]
                if hi_key in ei and lo_key in ej:
                    gaps.append(ej[lo_key] - ei[hi_key])
                    continue      # a visible gap: both edges measured, no seam constraint
                adj.append((i, j))
        # the layer's seam gap is one more unknown (seen gaps measure it, chains anchored at both
        # ends constrain it); a weak prior keeps it at the seen median (or 0)
        gap0 = float(np.clip(np.median(gaps), 0.0, 0.01)) if gaps else 0.0
        rows = [np.r_[r, 0.0] for r in rows]
        def extent(i):
            # a face measured across (both edges) off the requested size by more than the size
            # tolerance is a carton of another size: its neighbours sit at its measured extent
            a = faces[placements[i]["opt"]][axis]
            e = meas[i]["edges"]
            if lo_key in e and hi_key in e and abs(e[hi_key] - e[lo_key] - a) > _size_tol(size_tol, a):
                return e[hi_key] - e[lo_key]
            return a
        for i, j in adj:
            ai, aj = extent(i), extent(j)
            row = np.zeros(n + 1)
            row[j], row[i], row[n] = 1, -1, -1
            rows.append(row); rhs.append((ai + aj) / 2); wts.append(0.5)
        if front and axis == 1:
            # boxes side by side in a wall's row stand on the same surface: same height
            for i, j in chains[0][0]:
                row = np.zeros(n + 1)
                row[j], row[i] = 1, -1
                rows.append(row); rhs.append(0.0); wts.append(0.5)
        row = np.zeros(n + 1)
        row[n] = 1
        rows.append(row); rhs.append(0.0 if front and axis == 1 else gap0)
        wts.append(100.0 if front and axis == 1 else (0.2 if gaps else 0.05))
        A = np.array(rows) * np.array(wts)[:, None]
        bvec = np.array(rhs) * np.array(wts)
        sol, *_ = np.linalg.lstsq(A, bvec, rcond=None)
        if not (0.0 <= sol[n] <= 0.012):
            # gap out of range: fix it at the nearest bound and solve again
            row = np.zeros(n + 1)
            row[n] = 1
            A = np.vstack([A, row * 100.0])
            bvec = np.r_[bvec, 100.0 * float(np.clip(sol[n], 0.0, 0.012))]
            sol, *_ = np.linalg.lstsq(A, bvec, rcond=None)
        chains.append((adj, float(sol[n])))
        sol = sol[:n]
        out[:, axis] = sol
    return out, chains


def _bad_chains(placements, meas, faces, chains, size_tol):
    """Indices of boxes in rows of seamless touching faces whose measured total extent (the outer
    edges of the row's end faces) disagrees with the sum of the requested sizes (less the
    shortfall of the layer's fully measured faces): one bigger box (or boxes of another size)
    tiled by several requested faces."""
    # real cartons look smaller than nominal (rounded, blurred edges): the shortfall of the faces
    # of this layer whose two opposite edges are both measured, per face
    short = []
    for i, m in enumerate(meas):
        for axis, (lo, hi) in enumerate((("s-", "s+"), ("t-", "t+"))):
            if lo in m["edges"] and hi in m["edges"]:
                a = faces[placements[i]["opt"]][axis]
                d = a - (m["edges"][hi] - m["edges"][lo])
                # a face refused by its own size (a carton of another size) tells nothing of
                # the shortfall of the requested ones
                if abs(d) <= _size_tol(size_tol, a):
                    short.append(float(np.clip(d, 0.0, 0.08 * a)))
    shrink = _median(np.array(short)) if short else 0.0
    bad = set()
    for axis, (adj, gap) in enumerate(chains):
        lo_key, hi_key = ("s-", "s+") if axis == 0 else ("t-", "t+")
        nxt, prv = {}, {}
        for i, j in adj:
            nxt.setdefault(i, []).append(j)
            prv.setdefault(j, []).append(i)
        # every row from a face with no neighbour before it to one with none after it; where a
        # face touches two neighbours on one side (a face across two rows of the other kind)
        # each path through it is a row of its own
        paths = []
        stack = [[i] for i in nxt if i not in prv]
        while stack and len(paths) < 200:
            row = stack.pop()
            if row[-1] in nxt:
                stack.extend(row + [j] for j in nxt[row[-1]] if j not in row)
            else:
                paths.append(row)
        for row in paths:
            e0, e1 = meas[row[0]]["edges"], meas[row[-1]]["edges"]
            if lo_key not in e0 or hi_key not in e1:
                continue
            sizes = [faces[placements[i]["opt"]][axis] for i in row]
            # a face of the row whose two edges are measured takes its measured length (a
            # wrong-size carton there is refused by itself, not the row with it)
            both = [lo_key in meas[i]["edges"] and hi_key in meas[i]["edges"] for i in row]
            measured = sum(meas[i]["edges"][hi_key] - meas[i]["edges"][lo_key] for i, b in zip(row, both) if b)
            rest = sum(a for a, b in zip(sizes, both) if not b)
            n_rest = len(row) - sum(both)
            tol = _size_tol(size_tol, max(sizes), 0.5 if short else 1.0)
            ext = e1[hi_key] - e0[lo_key] - measured - rest - (len(row) - 1) * max(gap, 0.0)
            # the row fits when its extent is the sum of the sizes, either nominal (cartons
            # true to size) or less the layer's shortfall (the shortfall itself may be
            # misjudged from a few wrong-size cartons of the layer)
            if min(abs(ext), abs(ext + n_rest * shrink)) > tol:
                bad.update(row)
    return bad


# ----------------------------------------------------------------------------- main entry

def _up_in_camera(T_base_camera):
    return np.asarray(T_base_camera, float)[:3, :3].T @ np.array([0.0, 0.0, 1.0])


def _gravity_frame(depth_m, intr: Intrinsics, o, floor_share=None) -> np.ndarray | None:
    """Rotation camera -> a z-up frame for a camera of unknown pose looking at a wall of boxes:
    up is the mean normal of the surfaces facing within 40 deg of the image's up (or down)
    direction (floor, pallet, box tops) when there are enough of them, else the image's up
    direction; then made perpendicular to the box fronts. With ``floor_share``, None unless more
    than that share of the valid pixels faces that way (a camera looking down at a floor in front
    of it, not down onto the stack)."""
    view = _View(np.asarray(depth_m), intr, o)
    # upward surfaces are seen whenever the camera is above them, downward ones hardly ever: of
    # the image's up and down directions, the one more surface faces is up (a camera mounted
    # upside down sees the floor and the tops towards the image's bottom)
    cos40 = math.cos(math.radians(40.0))
    img_up = np.array([0.0, -1.0, 0.0])
    cand = view.nvalid & ((view.n @ img_up.astype(np.float32)) > cos40)
    cand_dn = view.nvalid & ((view.n @ (-img_up).astype(np.float32)) > cos40)
    if cand_dn.sum() > cand.sum():
        img_up, cand = -img_up, cand_dn
    up = img_up
    if floor_share is not None and cand.sum() <= floor_share * view.nvalid.sum():
        return None
    if cand.sum() > 0.02 * view.nvalid.sum() and cand.sum() > 200:
        up = _dominant_dir(view.n, cand, img_up, 25.0)
        up = _dominant_dir(view.n, cand, up, 12.0)
        up /= np.linalg.norm(up)
    # the box fronts are vertical: up is made perpendicular to the dominant camera-facing normal
    facing = view.nvalid & ((view.n @ np.array([0.0, 0.0, -1.0], np.float32)) > math.cos(math.radians(45.0)))
    if facing.sum() > 200:
        f = _dominant_dir(view.n, facing, np.array([0.0, 0.0, -1.0]), 20.0)
        f = _dominant_dir(view.n, facing, f, 8.0)
        f /= np.linalg.norm(f)
        if abs(f @ up) < math.sin(math.radians(30.0)):
            up = up - (up @ f) * f
            up /= np.linalg.norm(up)
    ex = np.array([1.0, 0.0, 0.0]) - up[0] * up
    ex /= np.linalg.norm(ex)
    return np.stack([ex, np.cross(up, ex), up])


def detect_boxes(depth_m, intr: Intrinsics, box_size, *, T_base_camera=None, color=None,
                 intensity=None, **opts) -> list[BoxDetection]:
    """Detect every visible box of size ``box_size`` = (L, W, H) metres (L >= W) in a depth image.

    ``depth_m``: organized H x W depth in metres along z (0 or NaN invalid); ``intr``: its pinhole
    intrinsics (must match the image size); ``T_base_camera``: optional 4x4 camera pose in the
    robot base frame (z up) -> poses in the base frame, "up" = base +z; without it poses are in
    the camera frame and "up" is the normal of the seen top faces (towards the camera), or, with
    ``view="front"``, the normal of the floor / top faces seen near the image's up direction.
    ``color`` (H x W x 3 BGR) or ``intensity`` (H x W): optional, their edges help split touching
    boxes. ``opts``: see DEFAULTS. Returns detections sorted by descending height, then score.
    """
    o = dict(DEFAULTS)
    unknown = {k for k in opts if k not in DEFAULTS and not k.startswith("_")}
    if unknown:
        raise ValueError(f"unknown detect_boxes options: {', '.join(sorted(unknown))}")
    o.update(opts)
    L, W, H = check_box_size(box_size)
    depth = np.asarray(depth_m)
    if depth.ndim != 2:
        raise ValueError(f"depth must be a 2-D image, got shape {depth.shape}")
    if depth.shape != (intr.height, intr.width):
        raise ValueError(f"depth image is {depth.shape[1]}x{depth.shape[0]} but intrinsics say "
                         f"{intr.width}x{intr.height}")
    if not all(math.isfinite(v) for v in (intr.fx, intr.fy, intr.cx, intr.cy)) or intr.fx <= 0 or intr.fy <= 0:
        raise ValueError(f"intrinsics need finite fx, fy, cx, cy with fx, fy > 0, got "
                         f"{(intr.fx, intr.fy, intr.cx, intr.cy)}")
    gray = color if color is not None else intensity
    if gray is not None and np.asarray(gray).shape[:2] != depth.shape:
        raise ValueError("color/intensity image size does not match the depth image")
    R_level = None
    if T_base_camera is None and o["view"] == "front":
        R_level = _gravity_frame(depth_m, intr, o)
    elif T_base_camera is None and o["view"] == "auto":
        # no camera pose and no view named: a camera whose image is mostly floor and box tops
        # seen from the side (more than 15 % of the surfaces face the image's up direction;
        # looking down onto a stack, even tilted 30 deg, it is under 5 %) looks at the stack from
        # the front, as a mobile manipulator does; "up" is then taken from that floor, and the
        # view decided in that frame as with a known pose (front faces, and tops when seen)
        R_level = _gravity_frame(depth_m, intr, o, floor_share=0.15)
    if R_level is not None:
        # "up" from the floor / top faces seen (``_gravity_frame``); detect in that frame and hand
        # the poses back in the camera frame
        T_level = np.eye(4)
        T_level[:3, :3] = R_level
        dets = detect_boxes(depth_m, intr, box_size, T_base_camera=T_level, color=color, intensity=intensity, **opts)
        for d in dets:
            d.T = np.linalg.inv(T_level) @ d.T
            d.frame = "camera"
        return dets
    T_bc = None
    if T_base_camera is not None:
        T_bc = np.asarray(T_base_camera, float)
        if T_bc.shape != (4, 4):
            raise ValueError("T_base_camera must be 4x4")
    t0 = time.perf_counter()
    # large images: every second pixel (exact intrinsics for the subsampled grid)
    if depth.shape[1] > o["max_width"]:
        depth = depth[::2, ::2]
        intr = Intrinsics(depth.shape[1], depth.shape[0], intr.fx / 2, intr.fy / 2, intr.cx / 2, intr.cy / 2)
        if gray is not None:
            gray = np.asarray(gray)[::2, ::2]
    view = _View(depth, intr, o, gray)
    if o["roi_base"] is not None and T_bc is not None:
        lo, hi = (np.asarray(v, float) for v in o["roi_base"])
        Pb = view.P.reshape(-1, 3) @ T_bc[:3, :3].T + T_bc[:3, 3]
        o["_roi_mask"] = np.all((Pb >= lo) & (Pb <= hi), axis=1).reshape(view.h, view.w)
    # on-plane tolerance: the noise model, and a fifth of the box height for real cartons (bulging, tilted lids)
    tol_h = float(np.clip(0.2 * H, o["plane_tol"], 0.025))
    tol_fn = lambda Z: np.maximum(tol_h, 3.0 * _sigma(np.asarray(Z)))  # noqa: E731

    # which faces to look for
    jobs = []
    if T_bc is not None:
        up = _up_in_camera(T_bc)
        axis_angle = math.degrees(math.acos(np.clip(-up[2], -1, 1)))   # optical axis vs. straight down
        view_mode = o["view"]
        if view_mode == "auto":
            view_mode = "top" if axis_angle < 40 else "both"
        if view_mode in ("top", "both"):
            jobs.append(("top", up))
        if view_mode in ("front", "both"):
            horiz = view.nvalid & (np.abs(view.n @ up.astype(np.float32)) < math.sin(math.radians(o["max_tilt_deg"])))
            f0 = np.array([0.0, 0.0, -1.0])
            f0 = f0 - (f0 @ up) * up
            if np.linalg.norm(f0) > 1e-6 and horiz.sum() > 100:
                f = _dominant_dir(view.n, horiz, f0 / np.linalg.norm(f0), 30.0)
                f = f - (f @ up) * up
                jobs.append(("front", f / np.linalg.norm(f)))
    else:
        up = None
        cand = view.nvalid & (view.n[..., 2] < -0.3)
        if cand.sum() < 100:
            return []
        jobs.append(("top", _top_normal(view.n, cand)))

    dets: list[BoxDetection] = []
    for kind, d_face in jobs:
        if kind == "top":
            faces = [(L, W, "L")] if L == W else [(L, W, "L"), (W, L, "W")]
            depth_off = {"L": H, "W": H}
            face_areas = [L * W]
        else:
            faces = [(L, H, "L"), (W, H, "W")] if L != W else [(L, H, "L")]
            depth_off = {"L": W, "W": L}
            face_areas = [L * H, W * H]
        layers = _layers(view, d_face, kind, up, o, min(face_areas))
        # floor: the lowest plane, when it is large (metric area) and below all the others (a
        # plane a fifth its size or less within 5 cm above it does not count: the pallet's bottom
        # boards, 22 mm high, seen from the side). Seen from the side, also when it is the only
        # top plane (the stack's tops not seen): none is a carton top, and tiling metres of floor
        # costs time
        side_view = kind == "top" and up is not None and len(jobs) == 2
        if kind == "top" and (len(layers) > 1 or (side_view and layers)):
            ref_up = up if up is not None else d_face
            hts, areas = [], []
            for ly in layers:
                sub = view.points(ly.pix[:: max(1, len(ly.pix) // 500)])
                hts.append(_median(sub @ ref_up))
                fpx = _median(sub[:, 2]) / view.fx
                # seen from the side, the area on the plane (a pixel covers its footprint / cos
                # of its incidence there: the floor seen obliquely is larger than its image)
                if side_view and len(sub):
                    cosi = np.maximum(np.abs(sub @ ly.n) / np.maximum(np.linalg.norm(sub, axis=1), 1e-9), 0.25)
                    areas.append(len(ly.pix) * float(np.mean(sub[:, 2] ** 2 / cosi)) / (view.fx * view.fx))
                else:
                    areas.append(len(ly.pix) * fpx * fpx)
            hts, areas = np.array(hts), np.array(areas)
            k = int(np.argmin(hts))
            if len(layers) == 1:
                # more than the top of a loaded EUR pallet (1.22 x 0.82 m with overhang)
                if areas[k] > 1.1:
                    layers.pop(k)
            else:
                lower = hts[k] < np.sort(hts)[1] - 0.05
                if not lower and side_view:
                    rest = [i for i in range(len(layers)) if i != k and areas[i] > 0.2 * areas[k]]
                    lower = all(hts[k] < hts[i] - 0.05 for i in rest)
                if lower and (areas[k] > 1.2 or areas[k] > 0.3 * areas.sum()):
                    layers.pop(k)
        for ly in layers:
            got = _detect_on_layer(view, ly, faces, depth_off, d_face, up, kind, o, tol_fn, face_areas)
            if kind == "front" and got:
                # per front face: its layer, and its surface's offset from the layer plane less
                # the layer's median offset (a plane fitted over rows standing a little apart
                # leaves every face of it off by as much; that says nothing of one face)
                med = _median(np.array([dd.info["layer"][1] for dd in got]))
                for dd in got:
                    dd.info["layer"] = (len(dets), dd.info["layer"][1] - med)
            dets.extend(got)
    # one box seen through two faces (front + top), or placed twice from two layer planes: the
    # better one is kept. Two boxes cannot share space: a box whose volume lies more than a
    # quarter inside a kept one is dropped (sampled on a 4 x 4 x 4 grid of its interior)
    # In views with front faces, a top seen more than 60 deg off its normal (from the side, over
    # a front wall; _GRAZING_COS) is sampled over two footprints per pixel along the view: it
    # comes after every other detection whatever its score, so where it clashes with a front
    # face the front face (its depth measured across the face) is kept. And in such views, a
    # top seen more than _SLOPE_MAX_DEG off its normal (at its centre) is not reported: only its
    # near part had seeds (``_steps_for``), and it was placed up to 5 cm off along the view
    fronts = any(d.face == "front" for d in dets)

    def top_cos(d):
        c = np.asarray(d.info["face_centre"], float)
        return abs(float(d.T[:3, 2] @ c)) / max(float(np.linalg.norm(c)), 1e-9)
    if fronts:
        dets = [d for d in dets if d.face != "top" or top_cos(d) >= _SLOPE_COS]
    dets.sort(key=lambda d: (fronts and d.face == "top" and top_cos(d) < _GRAZING_COS, -d.score))
    half = 0.5 * np.array([L, W, H])
    g4 = (np.arange(4) + 0.5) / 4 - 0.5
    grid = np.stack(np.meshgrid(g4, g4, g4, indexing="ij"), -1).reshape(-1, 3) * (2 * half)
    kept: list[BoxDetection] = []
    for dd in dets:
        X = grid @ dd.T[:3, :3].T + dd.T[:3, 3]
        clash = [k for k in kept if np.linalg.norm(dd.T[:3, 3] - k.T[:3, 3]) <= 0.5 * min(W, H)
                 or np.mean(np.all(np.abs((X - k.T[:3, 3]) @ k.T[:3, :3]) <= half, axis=1)) > 0.25]
        if clash:
            # front faces placed from two wall planes: a face tiled on the raster of another
            # row's plane (its surface off that plane, the layer's other faces on it) gives way to
            # a face tiled on the plane its surface lies on (round 14: a width face of a lower row
            # tiled on the plane of the row above, 2 cm in front, beside that row's length faces)
            if dd.face == "front" and all(_off_plane(k, dd, 0.5 * tol_h) for k in clash):
                kept = [k for k in kept if all(k is not c for c in clash)]
            else:
                continue
        kept.append(dd)
    for dd in kept:
        dd.size = np.array([L, W, H])
        if T_bc is not None:
            dd.T = T_bc @ dd.T
            dd.frame = "base"
        dd.info["time_ms"] = (time.perf_counter() - t0) * 1e3
    ref_up = np.array([0.0, 0.0, 1.0]) if T_bc is not None else None
    kept.sort(key=lambda d: (-(d.T[:3, 3] @ ref_up) if ref_up is not None else d.T[2, 3], -d.score))
    return kept


def _off_plane(k, dd, margin):
    """Front faces ``k`` and ``dd`` come from different layer planes, and ``k``'s surface lies off
    its plane (relative to the plane's other faces) by more than ``dd``'s off its own plus
    ``margin``."""
    if k.face != "front" or "layer" not in k.info or "layer" not in dd.info:
        return False
    (ck, ok_), (cd, od) = k.info["layer"], dd.info["layer"]
    return ck != cd and abs(ok_) > abs(od) + margin


def _enum_faces(faces):
    """(index, face) of the face options in use (None marks an option ruled out)."""
    return [(i, f) for i, f in enumerate(faces) if f is not None]


def _front_orientation(view, pts, n, c, up, e1, s, depth_off):
    """Which front face ("L": the length face, box depth W; "W": box depth L) a wall of front faces
    shows, judged from the top surface seen behind the wall's upper edge (a camera above the
    stack): its depth must be a whole number of box depths. None when the top is not seen well
    enough or both fit."""
    h = pts @ up
    h_top = float(np.percentile(h, 99.5))
    # valid points and their heights, shared by the walls of one view
    key = tuple(np.round(up, 12))
    cache = getattr(view, "_heights", None)
    if cache is None or cache[0] != key:
        P = view.P.reshape(-1, 3)
        P = np.compress(P[:, 2] > 0, P, axis=0)
        cache = view._heights = (key, P, P @ up)
    _, P, ph = cache
    zr = float(np.median(pts[:, 2]))
    tol = max(0.012, 3 * _sigma(zr))
    near = np.abs(ph - h_top) < tol
    if near.sum() < 30:
        return None
    Q = np.compress(near, P, axis=0)
    behind = c - Q @ n                       # distance behind the wall plane (m)
    lat = Q @ e1 - float(np.mean(pts @ e1)) + float(np.mean(s))
    keep = (behind > -0.01) & (behind < 2.5) & (lat >= s.min()) & (lat <= s.max())
    bh = np.compress(keep, behind)
    if len(bh) < 30:
        return None
    order = np.argsort(bh)
    bh, bl = bh[order], np.compress(keep, lat)[order]
    hb = np.compress(keep, np.compress(near, ph))[order]
    # heights are relative to the camera: h_top < 0 when the camera is above the top; at a
    # grazing view the image rows sample the top surface every r^2 / (f dh) metres
    if h_top >= 0:
        return None
    r_far = float(np.max(np.compress(keep, Q[:, 2]))) + 0.5
    spacing = r_far * r_far / (view.fy * -h_top)
    if spacing > 0.1:
        return None
    # the surface seen from the front edge backwards, up to the first gap wider than the sampling;
    # its far end must be seen across more than two pixel footprints sideways: returns in one or
    # two image columns (seen past a layer above that stands set back on this top) do not carry
    # the run on
    w_min = 2.0 * zr / view.fx
    for _ in range(8):
        tail = bh > bh[-1] - 2 * spacing
        if np.ptp(np.compress(tail, bl)) > w_min or tail.all():
            break
        bh, bl, hb = bh[~tail], bl[~tail], hb[~tail]
    gaps = np.flatnonzero(np.diff(bh) > max(0.06, 1.5 * spacing))
    if len(gaps) and bh[gaps[0]] < 0.05:
        return None                          # nothing attached to the front edge
    # the run's end, and the same without the flying pixels past the far edge (sinking below the
    # top): the true end lies between, and the decision must hold for both
    i_end = int(gaps[0]) if len(gaps) else len(bh) - 1
    decision = set()
    for D in {float(bh[i_end]), float(bh[_flying_tail(bh, hb, i_end)])}:
        err = {}
        for tag, depth in depth_off.items():
            k = max(1, round(D / depth))
            err[tag] = abs(D - k * depth - (k - 1) * 0.004)
        tags = sorted(err, key=err.get)
        decision.add(tags[0] if err[tags[0]] < 0.03 and err[tags[1]] > 0.06 else None)
    return decision.pop() if len(decision) == 1 else None


def _heights_of(view, up, raw: bool = False):
    """Valid points of the median-filtered depth (camera frame; no flying pixels), or of the raw
    depth with ``raw``, their heights along ``up`` and their pixel indices (cached per view)."""
    attr = "_heights_raw" if raw else "_heights_m"
    key = tuple(np.round(up, 12))
    cache = getattr(view, attr, None)
    if cache is None or cache[0] != key:
        z = (view.z if raw else view.zm).ravel()
        ok = z > 0
        zk = np.compress(ok, z)
        P = np.stack([np.compress(ok, view.rx.ravel()) * zk, np.compress(ok, view.ry.ravel()) * zk, zk], axis=1)
        cache = (key, P, P @ up, np.flatnonzero(ok))
        setattr(view, attr, cache)
    return cache[1], cache[2], cache[3]


def _view_heights(view, up):
    """Valid points of the median-filtered depth and their heights along ``up``."""
    P, h, _ = _heights_of(view, up)
    return P, h


def _flying_tail(bh, hk, i_end):
    """Index of the last point of a top-surface run (``bh`` distances behind the face, sorted,
    ``hk`` heights, metres) once the flying pixels beyond its far edge are dropped: seen at a
    grazing angle they lie on the rays past the edge, within the height band but sinking
    steadily below the top. Height is fitted linearly over the inner 70 % of the run (trimmed);
    trailing points more than max(4 mm, 2 sigma) below the fit go, at most 8 cm of the run."""
    b, h = bh[:i_end + 1], hk[:i_end + 1]
    inner = b < 0.7 * b[-1]
    if inner.sum() < 20:
        return i_end
    A = np.stack([np.ones(int(inner.sum())), b[inner]], axis=1)
    hi = h[inner]
    coef = np.linalg.lstsq(A, hi, rcond=None)[0]
    r = hi - A @ coef
    sd = float(np.std(r))
    ok = np.abs(r) < 3 * sd + 1e-6
    if ok.sum() >= 10:
        coef = np.linalg.lstsq(A[ok], hi[ok], rcond=None)[0]
        sd = float(np.std(hi[ok] - A[ok] @ coef))
    thr = max(0.004, 2 * sd)
    res = h - (coef[0] + coef[1] * b)
    j = i_end
    while j > 0 and res[j] < -thr and b[i_end] - b[j - 1] < 0.08:
        j -= 1
    return j if res[j] >= -thr else i_end


def _front_depth_error(view, face_c, n_out, lat, half_w, up, depth, face_h):
    """How far (m) the top surface seen behind one front face's upper edge (camera above it),
    from the face back to its first gap or drop, is from a whole number of box depths ``depth``
    (m): (error, tolerance), or None when the top is not seen well enough to tell. ``face_c``: face centre,
    ``n_out``: outward face normal, ``lat``: horizontal in-plane axis, ``half_w``: half the face
    width, ``up``: up (all camera frame, metres). A carton of the requested face but another depth
    (or a face of the other orientation) shows a top of the wrong depth."""
    h_top = float(face_c @ up) + face_h / 2
    if h_top >= -0.05:
        return None                           # camera not above the face's upper edge
    P, ph = _view_heights(view, up)
    tol = max(0.012, 3 * _sigma(float(face_c[2])))
    near = np.abs(ph - h_top) < tol
    if near.sum() < 30:
        return None
    Q = np.compress(near, P, axis=0)
    behind = (face_c - Q) @ n_out
    side = np.abs((Q - face_c) @ lat)
    keep = (behind > -0.01) & (behind < 2.5) & (side < 0.6 * half_w)
    if keep.sum() < 30:
        return None
    Qk, bk, hk = np.compress(keep, Q, axis=0), np.compress(keep, behind), np.compress(keep, ph[near])
    order = np.argsort(bk)
    bh, Qk, hk = bk[order], Qk[order], hk[order]
    if bh[0] > 0.03:
        return None                           # nothing attached to the upper edge
    # image rows sample the top every r^2 / (f dh) metres at range r: the run's end lies up to
    # one sample beyond its last point
    sp = np.einsum("ij,ij->i", Qk, Qk) / (view.fy * -h_top)
    gaps = np.flatnonzero(np.diff(bh) > np.maximum(0.03, 1.5 * sp[1:]))
    i_end = int(gaps[0]) if len(gaps) else len(bh) - 1
    # one or two stray points beyond the run's last image row (noise the median let through,
    # more than 3/4 of a row spacing behind the rest) do not extend the top
    for k in (1, 2):
        if i_end - k >= 0 and bh[i_end - k + 1] - bh[i_end - k] > 0.75 * float(sp[i_end]):
            i_end -= k
            break
    i_end = _flying_tail(bh, hk, i_end)
    spacing = float(sp[i_end])
    # a top sampled more coarsely than every 6 cm tells nothing. From 4 to 6 cm (VGA: a camera
    # 13-19 cm above the upper edge at 2 m) the run still measures a top 8 cm short of its box
    # (a carton of the requested face but 0.8 of its depth) beyond one and a half samples; the
    # gap test above may then run on over a seam, so any surface rising above the top along the
    # run (not only at its end) withholds the judgement there, and the tolerance is 1.5 samples
    coarse = spacing > 0.04
    if spacing > 0.06:
        return None
    D = float(bh[i_end]) + 0.5 * spacing
    if D < 0.05:
        return None                           # the top is hidden (a box stands on it)
    # the run must end at a gap or a drop: a surface rising right behind its end (a box of the
    # layer above, an occluder) may hide the rest of the top
    hi = ph > h_top + tol
    if hi.sum():
        Qh = np.compress(hi, P, axis=0)
        bhh = (face_c - Qh) @ n_out
        sh = np.abs((Qh - face_c) @ lat)
        if np.count_nonzero((bhh > (-0.01 if coarse else D - 0.03)) & (bhh < D + 0.1) & (sh < 0.6 * half_w)) >= 20:
            return None
    # a run ending in the dropouts of a grazing view goes on in the raw depth
    D = _top_runs_on_raw(view, face_c, n_out, lat, half_w, up, h_top, tol, D, spacing)
    k = max(1, round(D / depth))
    err = abs(D - k * depth - (k - 1) * 0.004)
    return err, (1.5 * spacing if coarse else max(0.03, spacing))


def _side_depth_error(view, face_c, n_out, lat, half_w, up, depth, face_h, side):
    """How far (m) the side face seen beside one front face (``side`` -1 / +1 along ``lat``)
    runs short of the box depth ``depth`` (m): (shortfall, tolerance), or None when the side is
    not seen well enough to tell. The camera must stand at least 5 cm beside that side's plane
    (it sees the side face through a gap or past the wall's end). Returns within 1.5 cm of the
    side plane (middle 60 % of the face's height) are binned every 1 cm back from the face's
    edge (bins of three returns or more: a stray return or two bridges nothing); the run from
    the edge ends at the first empty stretch wider than 2 cm or a sample along the side (a
    pixel column steps r^2 / (f c) metres along a side seen from c metres beside its plane at
    range r; sampled coarser than 4 cm, nothing is decided). A short run decides only when it
    ends at a gap seen into: returns resume beyond it, and the rays meeting the side's measured
    plane within the gap return (no dropout band) and none stops in front of it (no occluder
    cutting the side short). A carton of the requested face but less depth (L x 0.8 W x H, its
    top unseen) shows a short side. Same frames and units as ``_front_depth_error``."""
    ns = side * lat
    c = float(-face_c @ ns) - half_w          # the camera's distance beside the side plane
    if c < 0.05:
        return None
    s0 = face_c + ns * half_w
    corners = np.array([s0 - n_out * bb + up * dh + ns * dl for bb in (0.0, depth + 0.1)
                        for dh in (-0.3 * face_h, 0.3 * face_h) for dl in (-0.02, 0.02)])
    if np.any(corners[:, 2] <= 0):
        return None
    win = _image_window(view, corners)
    if win is None:
        return None
    rx, ry, z = _window_rays(view, *win)
    valid = z > 0
    M = np.stack([rx * z, ry * z, z], axis=1) - face_c
    dl = M @ ns - half_w
    bh = -(M @ n_out)
    hh = M @ up
    on = valid & (np.abs(dl) < 0.015) & (np.abs(hh) < 0.3 * face_h) & (bh > -0.02) & (bh < depth + 0.1)
    if on.sum() < 15:
        return None
    # 1 cm bins along the side holding three returns or more (a stray return or two, the median
    # filter's mix across the gap, bridges nothing)
    nb = int(math.ceil((depth + 0.12) / 0.01))
    kb = np.clip(((bh[on] + 0.02) / 0.01).astype(int), 0, nb - 1)
    occ = np.flatnonzero(np.bincount(kb, minlength=nb) >= 3)
    if len(occ) < 3 or occ[0] > 5:
        return None                           # nothing attached to the face's edge
    spacing = float(np.median(z[on]) ** 2 / (view.fx * c))
    if spacing > 0.04:
        return None
    gaps = np.flatnonzero(np.diff(occ) * 0.01 > max(0.02, spacing))
    last = int(occ[gaps[0]]) if len(gaps) else int(occ[-1])
    e = (last + 1) * 0.01 - 0.02
    tol = max(0.03, 1.5 * spacing)
    if e >= depth - tol:
        return max(0.0, depth - e), tol
    # the run must end at a gap seen into: returns resume on the side plane beyond it (a surface
    # behind the gap), and the rays meeting the side's measured plane within the gap return (no
    # dropout band) and none stops in front of it (no occluder cutting the side short)
    if not len(gaps):
        return None
    resume = int(occ[gaps[0] + 1]) * 0.01 - 0.02
    run = on & (bh > 0.02) & (bh < e)
    if run.sum() < 10:
        return None
    s0 = s0 + ns * float(np.median(dl[run]))
    den = rx * ns[0] + ry * ns[1] + ns[2]
    ok = np.abs(den) > 1e-6
    zp = np.where(ok, float(ns @ s0) / np.where(ok, den, 1.0), 0.0)
    X = np.stack([rx * zp, ry * zp, zp], axis=1) - face_c
    bp, hp = -(X @ n_out), X @ up
    cross = ok & (zp > 0) & (np.abs(hp) < 0.3 * face_h) & (bp > e) & (bp < max(min(resume, depth), e + 0.02))
    n_cross = int(cross.sum())
    if n_cross < 10 or np.count_nonzero(cross & valid) < 0.8 * n_cross:
        return None
    thr = max(0.02, 3 * _sigma(float(face_c[2])))
    if np.count_nonzero(cross & valid & (z - zp < -thr)) > 0.2 * n_cross:
        return None
    return depth - e, tol


def _top_runs_on_raw(view, face_c, n_out, lat, half_w, up, h_top, tol, D, spacing):
    """The depth (m) behind a front face of the top seen behind it, given ``D``, where its
    median-filtered run (``_front_depth_error``) ends: seen at a grazing angle a ToF camera loses
    most returns of a far top (more than half the pixels, scattered), the 3 x 3 median turns
    such a stretch into no depth, and the run ends short of the top's true edge. When raw points
    level with the top (within half the height tolerance ``tol``; flying pixels past a true
    edge sink below it) lie beyond the run's end in the face's inner 60 % (over a stretch of 2
    samples ``spacing``, at least 6 cm, from a quarter sample past the end), at least a fifth as
    dense as over the run's last stretch of that length (and 4 points), over pixels more than
    30 % dropouts (raw depth 0), the run is continued over those raw points up to the first gap
    wider than that stretch, and its end (plus half a sample) is returned; else ``D``. No
    return behind the stack gives no raw point."""
    P, ph, idx = _heights_of(view, up, raw=True)
    level = np.abs(ph - h_top) < 0.5 * tol
    if level.sum() < 30:
        return D
    Q = np.compress(level, P, axis=0)
    behind = (face_c - Q) @ n_out
    inner = np.abs((Q - face_c) @ lat) < 0.6 * half_w
    ext = max(2.0 * spacing, 0.06)
    a0 = D + 0.25 * spacing
    past = inner & (behind > a0) & (behind < a0 + ext)
    n_past = int(past.sum())
    if n_past < 4 or n_past < 0.2 * int((inner & (behind > D - ext) & (behind < D)).sum()):
        return D
    # the image pixels over that stretch: mostly dropouts (a top seen whole keeps its run)
    v, u = np.divmod(np.compress(level, idx)[past], view.w)
    if np.mean(view.z[int(v.min()):int(v.max()) + 1, int(u.min()):int(u.max()) + 1] <= 0) <= 0.3:
        return D
    b = np.sort(behind[inner & (behind > D - ext) & (behind < D + 2.5)])
    gaps = np.flatnonzero(np.diff(b) > ext)
    end = float(b[gaps[0]]) if len(gaps) else float(b[-1])
    return max(D, end + 0.5 * spacing)


def _rim_width(view, face_c, n_out, lat, half_w, up, face_h, resume=0):
    """Width (m) of the upper rim of one front face seen from above (camera above its upper
    edge): the 6 mm bins sideways holding three or more points at the rim's height (within
    3 sigma, at least 12 mm) within 2 cm behind the face plane (the face's top strip and the
    first samples of its top) and fewer than three in front of it, followed from the face
    centre each way up to the first of two bins without them. Both ends must be bounds: within three bins beyond, a top at that height
    standing in front (a neighbour's) or a lower surface seen behind the face plane (a drop),
    and nothing higher. None when undecided (camera not above, a run reaching the window of
    8 cm beyond the face's sides, a higher surface or no depth beyond an end). With ``resume``
    > 0 an end whose rim resumes within that many bins beyond it, no neighbour's top in front
    between, is an end only when the face's own plane (its upper half) is missing in one of
    the bins between too (a seam seen into); else (None) it is a dropout across the rim, and
    the lower surface seen past it may be the floor behind the stack. ``face_c``, ``n_out``, ``lat``, ``up``: camera frame;
    ``half_w``, ``face_h``: metres."""
    h_top = float(face_c @ up) + face_h / 2
    if h_top >= -0.05:
        return None
    P, ph = _view_heights(view, up)
    tol = max(0.012, 3 * _sigma(float(face_c[2])))
    win = half_w + 0.08
    # the points beside the face (lateral window), then split by height: at the rim, above, below
    s_all = P @ lat - float(face_c @ lat)
    w = np.flatnonzero(np.abs(s_all) < win)
    s, b, h = s_all[w], float(face_c @ n_out) - P[w] @ n_out, ph[w] - h_top
    bw = 0.006
    nb = int(math.ceil(2 * win / bw))
    k = np.clip(((s + win) / bw).astype(int), 0, nb - 1)
    at = np.abs(h) < tol
    # per bin the points at that height on the face's rim (within 2 cm behind its plane) and
    # in front of it (a neighbour's top); three or more each, so range noise does not make a
    # surface set back 3 cm look like the rim
    n_rim = np.bincount(k[at & (b > -0.008) & (b < 0.02)], minlength=nb)
    n_fwd = np.bincount(k[at & (b < -0.015) & (b > -0.5)], minlength=nb)
    fwd = n_fwd >= 3
    rim = (n_rim >= 3) & ~fwd
    high = np.bincount(k[(h >= tol) & (b > -0.5) & (b < 0.3)], minlength=nb)
    low = np.bincount(k[(h <= -tol) & (b > 0.03) & (b < 2.5)], minlength=nb)
    c0 = int((win) / bw)
    if not rim[c0]:
        return None
    n_face = None           # per bin the points on the face's plane in its upper half
    ends = []
    for step in (-1, 1):
        i = c0
        while 0 <= i + step < nb and (rim[i + step] > 0 or (0 <= i + 2 * step < nb and rim[i + 2 * step] > 0)):
            i += step
        if not (0 <= i + 3 * step < nb):
            return None                       # the rim runs on past the window
        beyond = [i + step, i + 2 * step, i + 3 * step]
        if any(high[j] > 0 for j in beyond):
            return None                       # a higher surface may hide the rest
        if not any(fwd[j] or low[j] > 0 for j in beyond):
            return None                       # no depth there (a dropout): undecided
        gap = []
        for j in range(i + step, i + (resume + 1) * step, step):
            if not 0 <= j < nb or fwd[j]:
                break
            if rim[j]:
                if n_face is None:
                    n_face = np.bincount(k[(h < -tol) & (h > -0.5 * face_h) & (np.abs(b) < tol)], minlength=nb)
                if min(n_face[g] for g in gap) >= 3:
                    return None               # the rim goes on past a dropout
                break
            gap.append(j)
        ends.append(i)
    return (ends[1] - ends[0] + 1) * bw


def _side_run(view, face_c, n_out, lat, half_w, face_h, up, side, reach):
    """Width (m) of the strip of the face's own plane that runs on past one unmeasured side of a
    front face (``side`` -1 / +1 along ``lat``) before the wall ends: per 6 mm bin sideways (the
    pixels' rays cut with the face plane, middle 60 % of the face's height) a bin is on the
    plane with three or more returns within max(8 mm, 3 sigma) of it; the run is followed from
    the side outwards up to the first of two bins off it. The end must be a drop: in the three
    bins beyond, no return in front of the plane and in two or more of them most pixels see
    3 cm or more behind it or nothing. None when undecided or when the run reaches ``reach``
    (m) past the side (room for another face). ``face_c``, ``n_out``, ``lat``, ``up``: camera
    frame (unit vectors); ``half_w``, ``face_h``: metres."""
    bw = 0.006
    corners = np.array([face_c + lat * side * (half_w + dl) + up * dh
                        for dl in (-0.02, reach + 4 * bw) for dh in (-0.3 * face_h, 0.3 * face_h)])
    if np.any(corners[:, 2] <= 0):
        return None
    win = _image_window(view, corners)
    if win is None:
        return None
    rx, ry, z = _window_rays(view, *win)
    nz = float(n_out @ face_c)
    den = n_out[0] * rx + n_out[1] * ry + n_out[2]
    ok = np.abs(den) > 1e-6
    zp = np.where(ok, nz / np.where(ok, den, 1.0), 0.0)          # depth where the ray meets the plane
    X = np.stack([rx * zp, ry * zp, zp], axis=1) - face_c
    h = X @ up
    d = side * (X @ lat) - half_w
    sel = ok & (zp > 0) & (np.abs(h) < 0.3 * face_h) & (d >= 0) & (d < reach + 3 * bw)
    d, z, zp = d[sel], z[sel], zp[sel]
    b = z - zp
    tol = max(0.008, 3 * _sigma(float(face_c[2])))
    nb = int(math.ceil((reach + 3 * bw) / bw))
    k = np.clip((d / bw).astype(int), 0, nb - 1)
    valid = z > 0
    on = np.bincount(k[valid & (np.abs(b) < tol)], minlength=nb) >= 3
    free = np.bincount(k[~valid | (b > 0.03)], minlength=nb)
    tot = np.bincount(k, minlength=nb)
    front = np.bincount(k[valid & (b < -tol)], minlength=nb)
    i = 0
    while i < nb and (on[i] or (i + 1 < nb and on[i + 1])):
        i += 1
    if i * bw >= reach or i + 3 > nb:
        return None
    beyond = range(i, i + 3)
    if any(front[j] > 0 for j in beyond) or sum(tot[j] > 0 and free[j] > 0.5 * tot[j] for j in beyond) < 2:
        return None
    return i * bw


def _thin_seams(view, R, r0, r1, x0, x1, alt, cur, win, min_seen=0):
    """True when raw-depth thin seams (``_View.thin_at``: pixels seeing deep into a gap of a few
    mm) run down the raster columns of the cuts ``alt`` (relative to column x0; rows r0..r1 of a
    wall row) and not down those of ``cur``: per cut, the largest fraction of thin pixels in a
    column within ``win`` cells of it; at least half of the other cuts (and one or more) reach
    25 %, none of these 5 %; with ``min_seen`` > 0, that many of the other cuts suffice. None
    when undecided."""
    r0, r1, x0, x1 = max(0, r0), max(0, r1), max(0, x0), max(0, x1)
    if r1 <= r0 or x1 <= x0 or not alt or not cur:
        return None
    pix = (R.pix_v[r0:r1, x0:x1] * view.w + R.pix_u[r0:r1, x0:x1]).ravel()
    ok = (R.status[r0:r1, x0:x1] != R.OUT).ravel()
    frac = (view.thin_at(pix) & ok).reshape(r1 - r0, x1 - x0).mean(axis=0)

    def peak(c):
        return float(frac[max(0, c - win):c + win + 1].max()) if 0 <= c < len(frac) else 0.0

    seen_alt = sum(peak(c) >= 0.25 for c in alt)
    need = min_seen if min_seen > 0 else max(1, 0.5 * len(alt))
    if seen_alt >= need and all(peak(c) < 0.05 for c in cur):
        return True
    return None


def _touching_rows(placements, tol_c):
    """Chains of wall placements that touch end to end along a row (same row within ``tol_c``
    cells, each starting within ``tol_c`` of the previous one's end), each from its leftmost face;
    every placement is in exactly one chain (lists of indices)."""
    used = set()
    # leftmost first: every chain starts at its row's first face (sorted by row first, a face
    # one cell higher than its left neighbour started the chain and cut the row in two)
    order = sorted(range(len(placements)), key=lambda i: (placements[i]["x"], placements[i]["y"]))
    for i in order:
        if i in used:
            continue
        chain = [i]
        used.add(i)
        while True:
            p = placements[chain[-1]]
            nxt = [j for j in range(len(placements)) if j not in used
                   and abs(placements[j]["y"] - p["y"]) <= tol_c and abs(placements[j]["x"] - (p["x"] + p["wx"])) <= tol_c]
            if not nxt:
                break
            chain.append(nxt[0])
            used.add(nxt[0])
        yield chain


_NEST_GAIN = 40.0     # least cost the other tiling's own cuts remove from this one's fit
_NEST_RATIO = 0.1     # most this tiling's own cuts may remove from the other's fit, as a share of that
_NEST_CHI = 4.0       # most chi-square per degree of freedom the fit with both tilings' cuts may leave


def _other_cuts_nested(prof, cur, alt, tol, c_cur, c_alt):
    """Whether the other tiling's cuts ``alt`` explain a wall row's depth profile and this one's
    ``cur`` add nothing to them: the fit with the cuts of both (the shared ones within ``tol``
    cells taken once) is compared with each alone (``_seam_fit_cost``, BIC-penalised). The other
    tiling's own cuts must remove at least ``_NEST_GAIN`` from this one's cost, and this one's own
    cuts at most ``_NEST_RATIO`` of that from the other's: the steps between cartons' face planes
    at the other cuts are real, those at this tiling's own cuts are not there. Nested models, so
    noise that inflates both costs alike (cartons not flat) inflates neither gain much. A row whose
    true tiling mixes both kinds has real steps at cuts of both and is left alone. ``c_cur`` and
    ``c_alt``: the costs of each alone (None: undecided)."""
    if c_cur is None or c_alt is None or c_alt >= c_cur:
        return False
    own = [a for a in alt if all(abs(a - c) > tol for c in cur)]
    if not own:
        return False
    c_both = _seam_fit_cost(prof, sorted(cur + own))
    if c_both is None:
        return False
    # the fit with both tilings' cuts must leave residuals within twice the noise (chi-square
    # per degree of freedom, the noise from the column-to-column differences): a profile that no
    # set of straight faces explains (a carton's face not flat or not seen whole, 2 x 0.6 m
    # length faces with a reduced chi-square of 11) has steps that do not decide
    n, nseg = int(np.isfinite(prof).sum()), len(cur) + len(own) + 1
    if n <= 2 * nseg or c_both - 2 * nseg * math.log(n) > _NEST_CHI * (n - 2 * nseg):
        return False
    gain_alt, gain_cur = c_cur - c_both, c_alt - c_both
    return gain_alt >= _NEST_GAIN and gain_cur <= _NEST_RATIO * gain_alt


_SEAM_GAIN = 20.0     # profile gain, in the other tiling's cost per seen column, that backs one seen seam


def _check_row_seams(R, placements, options, faces, flip, up, depth_off, view=None):
    """Front walls whose face orientation is open: a seamless row of faces of one kind whose
    extent is also a whole number of the other kind's faces is tested against that tiling by
    the depth profile along the row (``_seam_fit_cost``); when the other seams fit clearly
    better, the row's faces are dropped and the other face is tried there (``flip``)."""
    g = R.g
    tol_c = max(3, int(round(0.03 / g)))
    width = {o[2]: o[0] for o in options if not o[4]}
    if len(width) < 2:
        return placements
    drop = set()
    mixed = []

    def turn(chain, other):
        # drop the row's faces and try the other face at each one's centre
        for j in chain:
            p = placements[j]
            s_lo, t_lo = R.cell_to_plane(p["x"], p["y"])
            c = R.o + (s_lo + p["wx"] * g / 2) * R.e1 + (t_lo + p["wy"] * g / 2) * R.e2
            flip.setdefault(other, []).append((c, R.e1, 0.5 * max(depth_off.values())))
            drop.add(j)

    for chain in _touching_rows(placements, tol_c):
        tags = {placements[j]["kind"] for j in chain}
        if len(tags) != 1:
            # a row tiled with both faces whose extent is a whole number of one kind's faces
            # (1.0 m = 5 x 0.2 m tiled 0.2 + 0.3 + 0.2 + 0.3): that kind alone is tried by the
            # nested test only (its cuts explain the profile, the row's own cuts add nothing)
            x0 = placements[chain[0]]["x"]
            ext = placements[chain[-1]]["x"] + placements[chain[-1]]["wx"] - x0
            p0 = placements[chain[0]]
            r0, r1 = p0["y"] + int(0.15 * p0["wy"]), p0["y"] + int(0.85 * p0["wy"])
            prof = _row_profile(R, r0, r1, x0, x1=x0 + ext)
            cur = [placements[j]["x"] - x0 for j in chain[1:]]
            c_cur = _seam_fit_cost(prof, cur)
            # the row's gaps (seen or not) taken as even: the other tiling has one per seam too
            gap_c = max(0.0, (ext - sum(placements[j]["wx"] for j in chain)) / (len(chain) - 1))
            for other in sorted(width):
                m = int(round((ext + gap_c) / (width[other] + gap_c)))
                if m < 2 or abs(ext - m * width[other] - (m - 1) * gap_c) > tol_c:
                    continue
                alt = [int(round(k * ext / m)) for k in range(1, m)]
                if _other_cuts_nested(prof, cur, alt, tol_c, c_cur, _seam_fit_cost(prof, alt)):
                    mixed.append((chain, other))
                    break
            continue
        tag = tags.pop()
        other = "W" if tag == "L" else "L"
        x0 = placements[chain[0]]["x"]
        x1 = placements[chain[-1]]["x"] + placements[chain[-1]]["wx"]
        ext = x1 - x0
        m = int(round(ext / width[other]))
        if m < 1 or abs(ext - m * width[other]) > tol_c or (m == 1 and len(chain) == 1):
            continue
        p0 = placements[chain[0]]
        r0, r1 = p0["y"] + int(0.15 * p0["wy"]), p0["y"] + int(0.85 * p0["wy"])
        prof = _row_profile(R, r0, r1, x0, x1)
        cur = [placements[j]["x"] - x0 for j in chain[1:]]
        alt = [int(round(k * ext / m)) for k in range(1, m)]
        c_cur, c_alt = _seam_fit_cost(prof, cur), _seam_fit_cost(prof, alt)
        if (c_cur is None or c_alt is None or c_alt > min(c_cur - 10.0, 0.5 * c_cur)) \
                and not _other_cuts_nested(prof, cur, alt, tol_c, c_cur, c_alt):
            # the profile does not decide: seams seen in the raw depth (pixels seeing deep into a
            # gap of a few mm, which the median erases) along the other tiling's cuts and not
            # along this one's do. Half the other cuts seen decide alone; one seen decides with
            # the profile's gain: cartons that are not flat inflate both costs alike (the noise
            # comes from neighbouring columns), so the gain is counted in units of the other
            # tiling's cost per seen column, and 20 of them back a single seen seam (a row of
            # four 0.30 m width faces taken for three 0.40 m faces, its far seams seen obliquely)
            if view is None:
                continue
            weak = 0
            if c_cur is not None and c_alt is not None and c_alt < c_cur:
                n_seen = int(np.isfinite(prof).sum())
                weak = 1 if (c_cur - c_alt) * n_seen >= _SEAM_GAIN * c_alt else 0
            if _thin_seams(view, R, r0, r1, x0, x1, alt, cur, tol_c, min_seen=weak) is not True:
                continue
        turn(chain, other)
    # mixed rows only where every row decided turns to one face (the wall is tiled again with
    # that face alone; two kinds would leave the dropped rows untiled)
    if mixed and len(set(flip) | {k for _, k in mixed}) == 1:
        for chain, other in mixed:
            turn(chain, other)
    return [p for j, p in enumerate(placements) if j not in drop]


def _refuse_other_pitch(R, placements, widths):
    """Front walls: a seamless row of three or more touching faces of one kind is dropped when
    its depth profile is clearly better explained (``_seam_fit_cost``, under half the cost and 10
    less, the test of ``_check_row_seams``) by one carton fewer or one more of equal width over
    the same extent: a row of wider or narrower cartons whose total happens to be a whole number
    of requested faces (4 x 0.375 m = 5 x 0.30 m), each carton's face plane its own. A pitch
    within 3 cm of one or two requested face widths is no other carton: its cuts are those of
    the requested box's other face (``_check_row_seams``'s question) or every other one of them
    (fmix m821f: a row of four width faces tiled with three length faces, whose cuts a 0.6 m
    pitch fits better). ``widths``: the requested box's L and W (m)."""
    g = R.g
    tol_c = max(3, int(round(0.03 / g)))
    drop = set()
    for chain in _touching_rows(placements, tol_c):
        n = len(chain)
        if n < 3 or len({placements[j]["kind"] for j in chain}) != 1:
            continue
        x0 = placements[chain[0]]["x"]
        x1 = placements[chain[-1]]["x"] + placements[chain[-1]]["wx"]
        ext = x1 - x0
        p0 = placements[chain[0]]
        r0, r1 = p0["y"] + int(0.15 * p0["wy"]), p0["y"] + int(0.85 * p0["wy"])
        prof = _row_profile(R, r0, r1, x0, x1)
        c_cur = _seam_fit_cost(prof, [placements[j]["x"] - x0 for j in chain[1:]])
        if c_cur is None:
            continue
        for m in (n - 1, n + 1):
            if any(abs(ext * g / m - k * w) < 0.03 for w in widths for k in (1, 2)):
                continue
            c_alt = _seam_fit_cost(prof, [int(round(k * ext / m)) for k in range(1, m)])
            if c_alt is not None and c_alt <= min(c_cur - 10.0, 0.5 * c_cur):
                drop.update(chain)
                break
    return [p for j, p in enumerate(placements) if j not in drop]


def _groove_seams(R, length=0.1, width=0.008, nsig=4.0):
    """Seams from the depth alone, overhead views: touching cartons (no gap, or one too narrow
    to see into) meet in a shallow groove of their rounded or chamfered top edges, a few mm deep,
    which single pixels do not resolve from the noise but a line of them does. The on-plane
    depth residual of the raster (``R.dz``, behind the plane positive) is averaged along each
    raster axis over ``length`` (m); a cell whose average lies, across the line, above the mean
    of the averages ``width`` (m) either side by more than ``nsig`` robust deviations (MAD of that
    measure over the layer) and is a local maximum there is a groove cell. Returns the groove
    cells (a raster mask) or None."""
    dz = R.dz
    m = np.isfinite(dz)
    if m.sum() < 200:
        return None
    wgt = m.astype(np.float32)
    val = np.where(m, dz, 0).astype(np.float32)
    n_len = max(5, int(round(length / R.g)) | 1)
    k = max(2, int(math.ceil(width / R.g)) + 1)
    grooves = np.zeros(dz.shape, bool)
    for axis in (0, 1):
        ks = (n_len, 1) if axis == 0 else (1, n_len)
        sv = cv2.boxFilter(val, -1, ks, normalize=False, borderType=cv2.BORDER_CONSTANT)
        sw = cv2.boxFilter(wgt, -1, ks, normalize=False, borderType=cv2.BORDER_CONSTANT)
        with np.errstate(invalid="ignore", divide="ignore"):
            a = np.where(sw > 0.8 * n_len, sv / sw, np.nan)
        ap = np.pad(a, [(k, k), (0, 0)] if axis == 0 else [(0, 0), (k, k)], constant_values=np.nan)

        def sh(d):
            return ap[k + d:k + d + a.shape[0], :] if axis == 0 else ap[:, k + d:k + d + a.shape[1]]
        ridge = a - 0.5 * (sh(k) + sh(-k))
        fin = np.isfinite(ridge)
        if fin.sum() < 100:
            continue
        r = ridge[fin]
        mad = 1.4826 * float(np.median(np.abs(r - np.median(r))))
        with np.errstate(invalid="ignore"):
            grooves |= fin & (np.nan_to_num(ridge) > nsig * mad) & (a >= sh(1)) & (a >= sh(-1))
    return grooves if grooves.any() else None


def _groove_crossed(grooves, p, frac=0.5):
    """Whether groove cells run straight across placement ``p``'s interior: a raster column
    (row) at least 15 % of the face's width (height) and 3 cells inside its sides, with groove
    cells (one cell either side) over ``frac`` of its height (width): a seam through the face."""
    x, y, wx, wy = p["x"], p["y"], p["wx"], p["wy"]
    blk = grooves[max(0, y):y + wy, max(0, x):x + wx].astype(np.uint8)
    if blk.size == 0:
        return False
    mx, my = max(3, int(0.15 * wx)), max(3, int(0.15 * wy))
    col = cv2.dilate(blk, np.ones((1, 3), np.uint8)).sum(axis=0)[mx:wx - mx]
    row = cv2.dilate(blk, np.ones((3, 1), np.uint8)).sum(axis=1)[my:wy - my]
    return bool((col >= frac * wy).any() or (row >= frac * wx).any())


def _line_cells(free, on, length, frac):
    """Cells of dotted seam lines along a raster axis: free cells with plane cells on both sides
    across the line (within 2 cells: a gap between two cartons, not the layer's outer edge),
    averaged along that axis over ``length`` cells, at least ``frac`` and a local maximum across
    it (a gap of a few mm seen into by every few pixels only)."""
    out = np.zeros(free.shape, bool)
    on8 = on.astype(np.uint8)
    for axis in (0, 1):
        # plane within 2 cells on each side across the line
        k1 = np.zeros((5, 1) if axis == 0 else (1, 5), np.uint8)
        k2 = k1.copy()
        if axis == 0:
            k1[:2, 0] = 1
            k2[3:, 0] = 1
        else:
            k1[0, :2] = 1
            k2[0, 3:] = 1
        side1 = cv2.dilate(on8, k1, anchor=(0, 2) if axis == 0 else (2, 0)) > 0
        side2 = cv2.dilate(on8, k2, anchor=(0, 2) if axis == 0 else (2, 0)) > 0
        thin = (free & side1 & side2).astype(np.float32)
        ks = (length, 1) if axis == 0 else (1, length)
        a = cv2.boxFilter(thin, -1, ks, borderType=cv2.BORDER_CONSTANT)
        ap = np.pad(a, [(1, 1), (0, 0)] if axis == 0 else [(0, 0), (1, 1)])
        lo = ap[:-2, :] if axis == 0 else ap[:, :-2]
        hi = ap[2:, :] if axis == 0 else ap[:, 2:]
        out |= (a >= frac) & (a >= lo) & (a >= hi)
    return out


def _refuse_by_carton_region(R, options, placements):
    """Overhead views: a layer whose tiling was refused for plane area left unexplained (a
    carton of another size in it) loses every face of its seamless region (``_tile``). Where
    the region is cut into cartons by seams seen only every few pixels (a gap of a few mm:
    dotted lines of free cells, which do not disconnect the region) or by depth grooves, only
    the faces of the cut-out parts holding unexplained area are refused: a seam line (free
    cells over at least 20 % of a 10 cm run along a raster axis, or a groove) is a carton
    boundary, so a bigger carton tiled by a requested face keeps its strip and is refused, and
    its neighbours across the seam stand. A face is kept only when it lies in one such part and
    the part is not more than 15 % larger than the face (the part is its carton). When that keeps
    no more faces, and the unexplained area is one compact patch no bigger than a face
    (``_compact_foreign``: one foreign carton or a stray object), the faces clear of the patch
    whose place outer edges or seams fix along both axes are kept (``_anchored_away_from``).
    Either way the faces are kept only with a compact patch: a layer of cartons all of another
    size leaves strips beside many faces and stays refused whole. Returns the placements (the
    refused tiling's faces kept so) or the given ones."""
    bad = getattr(R, "unexplained", None)
    allp = getattr(R, "all_placements", None)
    if bad is None or not allp or len(placements) >= len(allp):
        return placements
    ids = {id(q) for q in allp}
    if not all(id(p) in ids for p in placements):
        return placements                     # the placements are another tiling's
    n_len = max(5, int(round(0.1 / R.g)) | 1)
    free = R.status == R.FREE
    barrier = free | _line_cells(free, R.status == R.ON, n_len, 0.2)
    grooves = _groove_seams(R)
    if grooves is not None:
        barrier |= grooves
    barrier = cv2.dilate(barrier.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    solid = ((R.status == R.ON) & ~barrier).astype(np.uint8)
    ncs, clab = cv2.connectedComponents(solid, connectivity=4)
    bad_d = cv2.dilate(bad.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    bad_labels = set(np.unique(clab[bad_d & (clab > 0)]).tolist())
    areas = np.bincount(clab.ravel(), minlength=ncs)
    keep = []
    for p in allp:
        blk = clab[max(0, p["y"]):p["y"] + p["wy"], max(0, p["x"]):p["x"] + p["wx"]]
        labs, cnts = np.unique(blk[blk > 0], return_counts=True)
        if not len(labs):
            continue
        main = int(labs[np.argmax(cnts)])
        # the face must lie in one part (90 % of its cells off the seam lines: a seam line across
        # it means the cut does not fit it), and the part must be that face's carton alone (at
        # most 15 % larger than the face: a part of two cartons, or a carton with a strip too
        # narrow to count as unexplained, stays refused)
        if main in bad_labels or cnts.max() < 0.9 * cnts.sum() or areas[main] > 1.15 * p["wx"] * p["wy"]:
            continue
        keep.append(p)
    compact = _compact_foreign(bad, R, options)
    if compact:
        # whichever of the two keeps more faces (the cut frees the cartons its seams
        # disconnect, the anchoring those that seen edges or seams fix)
        anch = _anchored_away_from(bad, R, allp, grooves)
        if len(anch) > len(keep):
            keep = anch
    if len(keep) <= len(placements) or not compact:
        return placements
    return keep


def _anchored_away_from(bad, R, allp, grooves):
    """The faces of a refused tiling that lie clear of its unexplained patch (by two cells) and
    whose place is fixed by what is seen: on one side along each raster axis at least half the
    edge borders seen free space, the raster's border or a groove (the layer's outer edge or a
    seam), so the tiling did not have to guess where they stand."""
    st = R.status
    edge = (st == R.FREE) | (st == R.OUT)
    if grooves is not None:
        edge = edge | grooves
    ny, nx = st.shape
    edge = np.pad(edge, 1, constant_values=True)
    free = np.pad(st == R.FREE, 1, constant_values=False)
    near = cv2.dilate(bad.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    keep = []
    for p in allp:
        x, y, wx, wy = p["x"], p["y"], p["wx"], p["wy"]
        if near[max(0, y):y + wy, max(0, x):x + wx].any():
            continue
        # +1: the padding; the strips one to two cells outside each side
        xs, ys = slice(max(0, y) + 1, min(ny, y + wy) + 1), slice(max(0, x) + 1, min(nx, x + wx) + 1)
        def frac(a):
            return float(a.any(axis=0 if a.shape[0] <= 2 else 1).mean()) if a.size else 1.0

        def frac3(a):
            return float(a.any(axis=0 if a.shape[0] <= 3 else 1).mean()) if a.size else 0.0
        left = frac(edge[xs, max(0, x - 1):max(0, x) + 1])
        right = frac(edge[xs, min(nx, x + wx) + 1:min(nx, x + wx) + 3])
        top = frac(edge[max(0, y - 1):max(0, y) + 1, ys])
        bot = frac(edge[min(ny, y + wy) + 1:min(ny, y + wy) + 3, ys])
        # or seen seams on both sides along the axis: dotted lines of free cells (a gap of a
        # few mm seen from afar, see _tile's seam lines) across three cells (the face's outer
        # cell and two beyond) along _LINE_FRAC of each side; the face fits between them
        lf = frac3(free[xs, max(0, x - 1):max(0, x) + 2])
        rf = frac3(free[xs, min(nx, x + wx):min(nx, x + wx) + 3])
        tf = frac3(free[max(0, y - 1):max(0, y) + 2, ys])
        bf = frac3(free[min(ny, y + wy):min(ny, y + wy) + 3, ys])
        if ((max(left, right) >= 0.5 or min(lf, rf) >= _LINE_FRAC)
                and (max(top, bot) >= 0.5 or min(tf, bf) >= _LINE_FRAC)):
            keep.append(p)
    return keep


def _compact_foreign(bad, R, options):
    """The plane area a refused tiling left unexplained is one compact patch no bigger than a
    face: one connected part (gaps of a cell bridged), of at most one face's area, whose extent
    fits within the face's long side both ways (one foreign carton or a stray object in a layer
    of requested cartons). A layer of cartons all of another size leaves a strip beside many of
    its faces (several parts, or one long one) and stays refused whole."""
    m = cv2.dilate(bad.astype(np.uint8), np.ones((3, 3), np.uint8))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n != 2:
        return False
    nom = [op for op in options if not op[4]]
    a_max = max(op[0] * op[1] for op in nom)
    l_max = max(max(op[0], op[1]) for op in nom)
    return (int(bad.sum()) <= a_max and stats[1, cv2.CC_STAT_WIDTH] <= l_max + 2
            and stats[1, cv2.CC_STAT_HEIGHT] <= l_max + 2)


def _layer_cover(R, placements):
    """The layer's plane cells (``ON``) and the cells its placed faces cover (two masks)."""
    on = R.status == R.ON
    covered = np.zeros(on.shape, bool)
    for p in placements:
        covered[max(0, p["y"]):p["y"] + p["wy"], max(0, p["x"]):p["x"] + p["wx"]] = True
    return on, covered


def _retile_on_lines(R, options, o, face_areas, placements):
    """Overhead views: a layer whose tiling leaves plane area of more than a face uncovered (or
    was refused for unexplained area) is tiled again with the seams seen as dotted lines of free
    cells bounding the faces (``_tile``'s seam lines, ``_LINE_FRAC``): lower-layer tops seen
    between the boxes above, whose sides are the feet of those boxes (which bound nothing for
    oblong cartons) or seams between touching cartons narrower than a pixel at the camera's
    range. As for the grooves, the new tiling is taken only when it leaves no area unexplained
    and places more faces; the first tiling stands wherever it covered the layer (a tiling
    decided by edges and solid seams is not re-decided by dotted ones). Returns the placements."""
    refused = getattr(R, "unexplained", None) is not None
    on, covered = _layer_cover(R, placements)
    a_min = min(op[0] * op[1] for op in options)
    if not (refused or int((on & ~covered).sum()) > a_min):
        return placements
    first = (getattr(R, "unexplained", None), getattr(R, "all_placements", None))
    R.unexplained = None
    o2 = dict(o, _front=False, _seam_lines=True)
    alt = _tile(R, options, o2, face_areas)
    kinds = sorted({op[2] for op in options})
    if getattr(R, "unexplained", None) is not None and len(kinds) == 2:
        best = None
        for tg in kinds:
            R.unexplained = None
            one = _tile(R, [op for op in options if op[2] == tg], dict(o2, _one_kind=True), face_areas)
            if getattr(R, "unexplained", None) is None and one and (best is None or len(one) > len(best)):
                best = one
        if best is not None:
            alt = best
            R.unexplained = None
    if getattr(R, "unexplained", None) is None and len(alt) > len(placements):
        R.all_placements = alt
        return alt
    R.unexplained, R.all_placements = first
    return placements


def _retile_on_grooves(R, options, o, face_areas, placements):
    """Overhead views: the layer tiled again with the depth grooves between touching cartons as
    seams (``_groove_seams``, added to the colour seams), when the tiling without them is
    contradicted or incomplete: its seamless region was refused for plane area left unexplained,
    a groove line runs straight across one of its faces (faces laid half a carton off), or it
    leaves plane area of more than a face uncovered with grooves in it (nothing anchored the
    faces where the true seams are, e.g. a layer running out of the image). As in the first
    tiling, when the new one mixes both orientations and leaves area unexplained, each
    orientation alone is tried. The new tiling is taken when it leaves no area unexplained and
    places more faces (as many: with fewer crossed by a groove); else the first one stands.
    Returns the placements."""
    refused = getattr(R, "unexplained", None) is not None
    on, covered = _layer_cover(R, placements)
    a_min = min(op[0] * op[1] for op in options)
    open_area = int((on & ~covered).sum()) > a_min
    if not (refused or open_area or placements):
        return placements
    grooves = _groove_seams(R)
    if grooves is None:
        return placements
    # grooves away from the gaps seen into (free cells: the seams there are known already) are
    # the new evidence; uncovered plane area, or a refused region, is tiled again only with at
    # least a face side's length of them (in that area): else nothing new anchors faces there
    # (most uncovered area is a lower layer's strip beside the boxes above)
    side_min = min(min(op[0], op[1]) for op in options)
    fresh = grooves & ~(cv2.dilate((R.status == R.FREE).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0)
    open_area = open_area and int((fresh & on & ~covered).sum()) >= side_min
    refused = refused and int(fresh.sum()) >= side_min
    n_cross = sum(_groove_crossed(grooves, p) for p in placements)
    if not (refused or open_area or n_cross):
        return placements
    first = (R.seam, getattr(R, "unexplained", None), getattr(R, "all_placements", None))
    R.seam = grooves if R.seam is None else (R.seam | grooves)
    R.unexplained = None
    # (with the dotted seam lines as in ``_retile_on_lines``: both are the evidence of a second
    # tiling)
    alt = _tile(R, options, dict(o, _front=False, _seam_lines=True), face_areas)
    kinds = sorted({op[2] for op in options})
    if getattr(R, "unexplained", None) is not None and len(kinds) == 2:
        best = None
        for tg in kinds:
            R.unexplained = None
            one = _tile(R, [op for op in options if op[2] == tg], dict(o, _front=False, _one_kind=True, _seam_lines=True),
                        face_areas)
            if getattr(R, "unexplained", None) is None and one and (best is None or len(one) > len(best)):
                best = one
        if best is not None:
            alt = best
            R.unexplained = None
    if getattr(R, "unexplained", None) is None and alt:
        c_alt = sum(_groove_crossed(grooves, p) for p in alt)
        if len(alt) > len(placements) or (len(alt) == len(placements) and c_alt < n_cross):
            return alt
    R.seam, R.unexplained, R.all_placements = first
    return placements


def _row_extent(R, centres, face_h):
    """Seen extent (m) of a wall row along the raster's x: the run of columns mostly on the
    plane over the middle 70 % of the row's height, seams of up to 1.5 cm bridged, that holds
    the middle of the face centres ``centres`` (camera frame)."""
    g = R.g
    xs = [(float((c - R.o) @ R.e1) - R.s0) / g for c in centres]
    yc = (float((centres[0] - R.o) @ R.e2) - R.t0) / g
    r0, r1 = max(0, int(round(yc - 0.35 * face_h / g))), max(0, int(round(yc + 0.35 * face_h / g)))
    band = R.status[r0:r1]
    if band.size == 0:
        return 0.0
    on = (band == R.ON).mean(axis=0) >= 0.5
    x = int(np.clip(round(float(np.median(xs))), 0, R.nx - 1))
    bridge = max(2, int(math.ceil(0.015 / g)))

    def reach(step):
        k, miss = x, 0
        while 0 <= k + step < R.nx and miss <= bridge:
            k += step
            miss = 0 if on[k] else miss + 1
        return k - step * miss

    if not on[x]:
        return 0.0
    return (reach(1) - reach(-1) + 1) * g


def _row_by_profile(R, fits, c, face_h):
    """Two tilings of one wall row (each ``(face width, detections)``, faces of one kind):
    the one whose seams fit the row's depth-residual profile clearly better (``_seam_fit_cost``,
    the test of ``_check_row_seams``: under half the cost and 10 less), as a one-item list; []
    when neither does."""
    g = R.g
    spans = []
    for a, dets in fits:
        sc = sorted(float((d.info["face_centre"] - R.o) @ R.e1) for d in dets)
        spans.append((sc, a))
    lo = min(sc[0] - a / 2 for sc, a in spans)
    hi = max(sc[-1] + a / 2 for sc, a in spans)
    x0, x1 = int(math.floor((lo - R.s0) / g)), int(math.ceil((hi - R.s0) / g))
    yc = (float((c - R.o) @ R.e2) - R.t0) / g
    r0, r1 = int(round(yc - 0.35 * face_h / g)), int(round(yc + 0.35 * face_h / g))
    prof = _row_profile(R, r0, r1, x0, x1)
    if prof is None:
        return []
    costs = []
    for sc, a in spans:
        cuts = [int(round((0.5 * (u + v) - R.s0) / g)) - max(0, x0) for u, v in zip(sc[:-1], sc[1:])]
        costs.append(_seam_fit_cost(prof, cuts))
    if None in costs:
        return []
    k = int(np.argmin(costs))
    if costs[k] <= min(costs[1 - k] - 10.0, 0.5 * costs[1 - k]):
        return [fits[k]]
    return []


def _detect_on_layer(view, ly: _Layer, faces, depth_off, d_face, up, kind, o, tol_fn, face_areas):
    n = ly.n
    faces_in = faces
    pts = view.points(ly.pix[:: max(1, len(ly.pix) // 20000)])
    pts = np.compress(pts[:, 2] > 0, pts, axis=0)
    if len(pts) < 20:
        return []
    o_pt = pts.mean(axis=0)
    o_pt = o_pt - (n @ o_pt - ly.c) * n
    zc = _median(pts[:, 2])
    fp = zc / view.fx
    side_min = min(min(f[0], f[1]) for _, f in _enum_faces(faces))
    g = o["cell"] or float(np.clip(max(1.3 * fp, side_min / 60), 0.003, 0.012))
    # in-plane basis
    if kind == "front":
        e2 = up - (up @ n) * n
        e2 /= np.linalg.norm(e2)
        e1 = np.cross(e2, n)
    else:
        ref = np.array([1.0, 0.0, 0.0])
        e1 = ref - (ref @ n) * n
        if np.linalg.norm(e1) < 1e-3:
            ref = np.array([0.0, 1.0, 0.0])
            e1 = ref - (ref @ n) * n
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
    rel = pts - o_pt
    s, t = rel @ e1, rel @ e2
    both = kind == "front" and len(_enum_faces(faces)) == 2
    min_face_w = min(f[0] for _, f in _enum_faces(faces))     # of every face option, before any is ruled out
    flip = {}
    decided = False
    if both and not o.get("_no_orient"):
        tag = _front_orientation(view, pts, n, ly.c, up, e1, s, depth_off)
        if tag is not None:
            faces = [f if f[2] == tag else None for f in faces]
            both = False
            decided = True
    if kind == "top":
        # dominant edge direction from a coarse raster of the seed points
        gc = max(g, 0.005)
        ix = ((s - s.min()) / gc).astype(int)
        iy = ((t - t.min()) / gc).astype(int)
        if ix.max() * iy.max() > 4e6:
            return []
        M = np.zeros((iy.max() + 1, ix.max() + 1), np.uint8)
        M[iy, ix] = 1
        M = cv2.morphologyEx(M, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
        th = _edge_angle(M)
        e1, e2 = math.cos(th) * e1 + math.sin(th) * e2, -math.sin(th) * e1 + math.cos(th) * e2
        s, t = rel @ e1, rel @ e2
    dmax = max(max(f[0], f[1]) for _, f in _enum_faces(faces))
    s_rng = (float(s.min()) - 0.5 * dmax, float(s.max()) + 0.5 * dmax)
    t_rng = (float(t.min()) - 0.5 * dmax, float(t.max()) + 0.5 * dmax)
    ncell = (s_rng[1] - s_rng[0]) * (t_rng[1] - t_rng[0]) / (g * g)
    if ncell > 300000:
        g = g * math.sqrt(ncell / 300000)
    R = _Raster(view, o_pt, e1, e2, n, s_rng, t_rng, g, tol_fn, o.get("_unknown_free", False),
                thin=(kind == "top"))
    # nominal faces, and faces a little smaller (real cartons: rounded edges, blurred depth edges)
    options = []
    for fi, (a, b, tag) in _enum_faces(faces):
        options.append((max(3, int(round(a / g))), max(3, int(round(b / g))), tag, fi, False))
    shrink = o["shrink"]
    if shrink > 0:
        for fi, (a, b, tag) in _enum_faces(faces):
            da, db = min(max(2 * shrink, 0.08 * a), 0.15 * a), min(max(2 * shrink, 0.08 * b), 0.15 * b)
            options.append((max(3, int(round((a - da) / g))), max(3, int(round((b - db) / g))), tag, fi, True))
    placements = _tile(R, options, dict(o, _front=(kind == "front")), face_areas)
    if (kind == "top" and getattr(R, "unexplained", None) is not None and len({op[2] for op in options}) == 2
            and len(placements) < len(R.all_placements) and len({q["kind"] for q in R.all_placements}) == 2):
        # overhead: the greedy tiling mixed the two orientations and left plane area unexplained,
        # which refused its seamless region. A tiling with one orientation alone that leaves none
        # unexplained and places more faces replaces it (a layer of turned cartons whose inner
        # seams are not seen, where one misplaced face leaves a strip)
        first = (R.unexplained, R.all_placements)
        best = None
        for tg in sorted({op[2] for op in options}):
            R.unexplained = None
            alt = _tile(R, [op for op in options if op[2] == tg], dict(o, _front=False, _one_kind=True), face_areas)
            if getattr(R, "unexplained", None) is None and len(alt) > len(placements) and (best is None or len(alt) > len(best)):
                best = alt
        R.unexplained, R.all_placements = first
        if best is not None:
            placements = best
    if (kind == "front" and R.seen_strip and getattr(R, "unexplained", None) is None
            and len({op[2] for op in options}) == 2 and len({q["kind"] for q in placements}) == 2):
        # front: the tiling mixed the two face kinds and left a strip of the wall seen over a
        # face's whole height unexplained (excused only by what stands proud below or above it):
        # a length face put among width faces, across two of them, leaves such a strip. A tiling
        # with the kind most of the faces have alone replaces it when it leaves no area
        # unexplained, no such strip, and places more faces (the minority kind alone is not
        # tried: where 3 L = 4 W it places more faces on a row of length faces)
        cnt = {}
        for q in placements:
            cnt[q["kind"]] = cnt.get(q["kind"], 0) + 1
        (k1, n1), (k2, n2) = sorted(cnt.items(), key=lambda kv: -kv[1])
        if n1 > n2:
            alt = _tile(R, [op for op in options if op[2] == k1], dict(o, _front=True, _one_kind=True), face_areas)
            clean = getattr(R, "unexplained", None) is None and not R.seen_strip
            R.unexplained = None
            if clean and len(alt) > len(placements):
                placements = alt
    if kind == "top":
        placements = _retile_on_lines(R, options, o, face_areas, placements)
    if kind == "top" and not o.get("_no_grooves"):
        placements = _retile_on_grooves(R, options, o, face_areas, placements)
        placements = _refuse_by_carton_region(R, options, placements)
    if decided and not placements:
        # the wall's orientation, judged from the whole top seen behind it, leaves no face to
        # place (a partial layer: tops of several depths behind faces set back from each other):
        # both faces are tried, each checked by the top behind itself
        return _detect_on_layer(view, ly, faces_in, depth_off, d_face, up, kind, dict(o, _no_orient=True), tol_fn, face_areas)
    depth_refused = False
    if both and placements:
        placements = _check_row_seams(R, placements, options, faces, flip, up, depth_off, view)
    if kind == "front" and placements:
        placements = _refuse_other_pitch(R, placements, {f[0] for f in faces_in if f} | set(depth_off.values()))
    out = []
    rects = []
    for p in placements:
        a, b, tag = faces[p["opt"]]
        s_lo, t_lo = R.cell_to_plane(p["x"], p["y"])
        rects.append((s_lo + p["wx"] * g / 2, t_lo + p["wy"] * g / 2, a, b))
    meas, kept = [], []
    for i, p in enumerate(placements):
        a, b, tag = faces[p["opt"]]
        others = rects[:i] + rects[i + 1:]
        r = _refine_box(view, R, p, (a, b), n, tol_fn, dict(o, _front=(kind == "front")), others)
        if r is not None:
            meas.append(r)
            kept.append(p)
    if not kept and not flip:
        return []
    # the absolute part of the size tolerance is at most 9 pixel footprints at the layer's range
    # (4.5 per measured edge): 2 cm from 1.4 m on at VGA, 1.2 cm for a Kinect at 0.7 m, where
    # 2 cm let a row of two small faces pass 2.5 cm short
    size_tol = min(o["size_tol"], 9.0 * fp)
    centres, chains = _solve_centres(kept, meas, faces, R, front=(kind == "front"), size_tol=size_tol) if kept else ([], [])
    bad = _bad_chains(kept, meas, faces, chains, size_tol)
    # rows of a wall with both faces possible refused for their measured extent: the greedy
    # tiling may have mixed the two faces in a row of one kind (retiled below, one face only)
    bad_rows = []
    for i, (p, r, (s_c, t_c)) in enumerate(zip(kept, meas, centres)):
        if i in bad:
            if both:
                bad_rows.append((R.o + s_c * R.e1 + t_c * R.e2, faces[p["opt"]][0]))
            continue
        a, b, tag = faces[p["opt"]]
        e = r["edges"]
        # measured edge lengths must agree with the requested size
        if "s-" in e and "s+" in e and abs(e["s+"] - e["s-"] - a) > _size_tol(size_tol, a):
            continue
        if "t-" in e and "t+" in e and abs(e["t+"] - e["t-"] - b) > _size_tol(size_tol, b):
            continue
        nb, cb, phi = r["n"], r["c"], r["phi"]
        c1 = R.o + s_c * R.e1 + t_c * R.e2
        c1 = c1 - (nb @ c1 - cb) * nb
        f1 = math.cos(phi) * R.e1 + math.sin(phi) * R.e2
        f1 = f1 - (f1 @ nb) * nb
        f1 /= np.linalg.norm(f1)
        f2 = np.cross(nb, f1)
        r = dict(r, center=c1, f1=f1, f2=f2, n_edges=len(e))
        zb = r["n"]
        if kind == "top":
            x_ax = r["f1"] if tag == "L" else r["f2"]
            # deterministic sign: x towards the camera's reference direction
            ref = np.array([1.0, 0.0, 0.0])
            if abs(a - b) < 1e-9:
                # square footprint: the in-plane axis closest to the reference
                x_ax = max([r["f1"], r["f2"], -r["f1"], -r["f2"]], key=lambda v: v @ ref)
            elif x_ax @ ref < 0:
                x_ax = -x_ax
            z_ax = zb
            y_ax = np.cross(z_ax, x_ax)
            center = r["center"] - z_ax * depth_off[tag] / 2
        else:
            z_ax = r["f2"] / np.linalg.norm(r["f2"])
            if tag == "L":
                x_ax = r["f1"]
                y_ax = np.cross(z_ax, x_ax)
            else:
                y_ax = r["f1"]
                x_ax = np.cross(y_ax, z_ax)
            center = r["center"] - zb * depth_off[tag] / 2
            # a face with one side measured and the other not: its upper rim, seen from above,
            # must not be clearly wider than the face (a wider carton whose other side is hidden
            # by a neighbour in front)
            one_side = ("s-" in e) != ("s+" in e)
            if one_side:
                rw = _rim_width(view, r["center"], zb, r["f1"], a / 2, up, b)
                if rw is not None and rw > a + max(0.015, 0.04 * a):
                    continue
            # nor clearly narrower, with both its ends bounded (a neighbour's top in front, or a
            # drop: a seam, not a dropout across the rim; nothing higher): a narrower carton's
            # face stretched over the seam to its neighbour
            if "s-" not in e or "s+" not in e:
                if not one_side or (rw is not None and rw < a - max(0.03, 0.08 * a)):
                    rw = _rim_width(view, r["center"], zb, r["f1"], a / 2, up, b, resume=6)
                else:
                    rw = None
                if rw is not None and rw < a - max(0.03, 0.08 * a):
                    continue
            # a side not measured: the face's plane must not run on past it by a strip of up to
            # 30 % of the face's width (and too narrow for another face) before the wall ends: a
            # wider carton. A longer strip may be part of a neighbour whose seam is hidden.
            reach = min(min_face_w - 0.03, 0.3 * a)
            wide = False
            for key, sd in (("s-", -1), ("s+", 1)):
                if key not in e and reach > max(0.02, 0.06 * a):
                    run = _side_run(view, r["center"], zb, r["f1"], a / 2, b, up, sd, reach)
                    wide = wide or (run is not None and run > max(0.02, 0.06 * a))
            if wide:
                continue
            # a side seen (through a gap beside the face) must run back the box's depth
            short = False
            for key, sd in (("s-", -1), ("s+", 1)):
                if key in e and not short:
                    sf = _side_depth_error(view, r["center"], zb, r["f1"], a / 2, up, depth_off[tag], b, sd)
                    short = sf is not None and sf[0] > sf[1]
            if short:
                continue
            fit = _front_depth_error(view, r["center"], zb, r["f1"], a / 2, up, depth_off[tag], b)
            if fit is not None and fit[0] > fit[1]:
                # the top seen behind the face is not a whole number of box depths; when it is
                # clearly one of the other orientation's depth, that face is tried there
                other = "W" if tag == "L" else "L"
                alt = _front_depth_error(view, r["center"], zb, r["f1"], a / 2, up, depth_off[other], b) if both else None
                if alt is not None and alt[0] <= 0.75 * alt[1] and fit[0] > 2 * fit[1]:
                    flip.setdefault(other, []).append((r["center"], r["f1"], 0.5 * max(depth_off.values())))
                depth_refused = True
                continue
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2] = x_ax, y_ax, z_ax
        T[:3, 3] = center
        score = float(np.clip(0.45 * p["vis"] + 0.35 * min(1.0, p["support"]) + 0.2 * r["fit"], 0, 1))
        out.append(BoxDetection(T=T, size=np.zeros(3), score=score, visible_fraction=float(min(1.0, p["vis"])),
                                face=kind, info={"edges": r["n_edges"], "support": p["support"],
                                                 "face_centre": r["center"],
                                                 # the refitted face's offset from the layer plane
                                                 "layer": (float(ly.c), float(n @ r["center"] - ly.c)),
                                                 # a front face seen from its lower to its upper
                                                 # edge: the box height is measured
                                                 "height_measured": kind == "front" and "t-" in e and "t+" in e}))
    if len(flip) == 1:
        # the wall tiled with the other face only. In a row where a face was refused the first
        # tiling was laid out with the refused orientation (its other faces placed against the
        # refused ones): the re-tiling's faces replace that row's (a row the re-tiling finds
        # nothing in keeps its faces)
        tag, spots = flip.popitem()
        forced = [f if f is not None and f[2] == tag else None for f in faces]
        half_h = 0.5 * faces[0][1]

        def in_row(fc):
            return any(abs((fc - c) @ up) < half_h for c, _, _ in spots)

        again = _detect_on_layer(view, ly, forced, depth_off, d_face, up, kind, o, tol_fn, face_areas)
        row_new = [dd for dd in again if in_row(dd.info["face_centre"])]
        if row_new:
            out = [k for k in out if not in_row(k.info["face_centre"])] + row_new
    elif bad_rows and not flip:
        # a row refused by its extent, tiled with mixed faces: the wall is tiled again with
        # each face alone. The faces one kind finds in a refused row (each passing every test
        # again, the row extent too) replace that row's faces when they cover the width the
        # refused faces covered (within a quarter of the narrower face: what unexplained plane
        # area may leave) and the other kind's do not; a row both kinds tile (1.2 m = 3 x 0.4 =
        # 4 x 0.3 m) is decided by its depth profile, one straight line per face
        # (``_row_by_profile``), or stays as it was. A wider carton tiled by mixed faces leaves
        # a single kind short of that width.
        half_h = 0.5 * faces[0][1]
        rows = []                   # [centre, width covered by the refused faces, their centres]
        for c, a in bad_rows:
            for rw in rows:
                if abs((c - rw[0]) @ up) < half_h:
                    rw[1] += a
                    rw[2].append(c)
                    break
            else:
                rows.append([c, a, [c]])
        redo = []
        for fk in faces:
            if fk is not None:
                forced = [f if f is not None and f[2] == fk[2] else None for f in faces]
                redo.append((fk[0], _detect_on_layer(view, ly, forced, depth_off, d_face, up, kind, o, tol_fn, face_areas)))
        for c, width, cs in rows:
            # refused faces reaching into occluded or unseen cells cover more than the row: the
            # width is at most the row's seen extent
            width = min(width, _row_extent(R, cs, faces[0][1]))

            def in_row(fc, c=c):
                return abs((fc - c) @ up) < half_h
            fits = []
            for a, again in redo:
                row_new = [dd for dd in again if in_row(dd.info["face_centre"])]
                if row_new and len(row_new) * a >= width - 0.25 * min_face_w:
                    fits.append((a, row_new))
            if len(fits) == 2:
                fits = _row_by_profile(R, fits, c, faces[0][1])
            if len(fits) == 1:
                out = [k for k in out if not in_row(k.info["face_centre"])] + fits[0][1]
    if decided and (depth_refused or bad) and not out:
        # every face of the decided orientation refused, by the top behind itself or by its
        # row's measured extent: the wall-wide decision was wrong here; both faces are tried
        return _detect_on_layer(view, ly, faces_in, depth_off, d_face, up, kind, dict(o, _no_orient=True), tol_fn, face_areas)
    return out


def _fit_pinhole(uv, P):
    """Pinhole intrinsics (fx, fy, cx, cy) from grid positions and camera-frame points."""
    ok = P[:, 2] > 1e-6
    ax, ay = P[ok, 0] / P[ok, 2], P[ok, 1] / P[ok, 2]
    A = np.stack([ax, np.ones_like(ax)], 1)
    (fx, cx), *_ = np.linalg.lstsq(A, uv[ok, 0], rcond=None)
    A = np.stack([ay, np.ones_like(ay)], 1)
    (fy, cy), *_ = np.linalg.lstsq(A, uv[ok, 1], rcond=None)
    return float(fx), float(fy), float(cx), float(cy)


def _grid_axis(a):
    """(f, c) with a * f + c an integer pixel index (within 0.05) for the values ``a`` (x/z or y/z
    of camera-frame points) when they lie on the column (row) lines of a pinhole camera's pixel
    grid, as a back-projected depth image's do; else None."""
    s = np.sort(a)
    if len(s) < 1000:
        return None
    gaps = np.diff(s)
    span = float(s[-1] - s[0])
    if not span > 0:
        return None
    # clusters: runs of values closer than 2e-5 of the span (a column's points agree to float
    # precision, ~1e-7; columns are a pixel apart, over 5e-5 of the span up to 20000 columns)
    starts = np.r_[0, np.flatnonzero(gaps > 2e-5 * span) + 1]
    if not 20 <= len(starts) <= 20000:
        return None
    centres = np.add.reduceat(s, starts) / np.diff(np.r_[starts, len(s)])
    dc = np.diff(centres)
    pitch = float(np.median(dc))
    k = np.rint(dc / pitch)
    if pitch <= 0 or np.any(k < 1) or np.max(np.abs(dc - k * pitch)) > 0.1 * pitch:
        return None
    n = np.r_[0.0, np.cumsum(k)]
    pitch, a0 = np.polyfit(n, centres, 1)
    if not pitch > 0 or np.max(np.abs(centres - (pitch * n + a0))) > 0.02 * pitch:
        return None
    return 1.0 / pitch, -a0 / pitch


def _pixel_grid_image(Q):
    """A camera-frame cloud (N x 3, z > 0) that is a back-projected depth image, put back on its
    pixel grid: (depth image, Intrinsics) with the points' own fx, fy, cx, cy (the image cropped to
    the pixels seen), or None when the points are not on a pinhole grid (a scan, merged views, an
    undistorted or resampled cloud) or two of them fall into one pixel."""
    ax, ay = Q[:, 0] / Q[:, 2], Q[:, 1] / Q[:, 2]
    sub = slice(None, None, max(1, len(Q) // 50000))
    gx, gy = _grid_axis(ax[sub]), _grid_axis(ay[sub])
    if gx is None or gy is None:
        return None
    (fx, cx), (fy, cy) = gx, gy
    uf, vf = ax * fx + cx, ay * fy + cy
    u, v = np.rint(uf), np.rint(vf)
    if np.mean((np.abs(uf - u) < 0.05) & (np.abs(vf - v) < 0.05)) < 0.999:
        return None
    u0, v0 = int(u.min()), int(v.min())
    u, v = (u - u0).astype(np.int64), (v - v0).astype(np.int64)
    w, h = int(u.max()) + 1, int(v.max()) + 1
    if w * h > 4096 * 4096:
        return None
    lin = v * w + u
    if np.bincount(lin, minlength=w * h).max() > 1:
        return None
    depth = np.zeros((h, w), np.float32)
    depth.reshape(-1)[lin] = Q[:, 2]
    return depth, Intrinsics(w, h, float(fx), float(fy), float(cx - u0), float(cy - v0))


def _central_window(A, n):
    """The points of A (N x 2) in a square window about their median holding about ``n`` of them
    (all of A when it is small): the nearest-neighbour spacing measured there is that of the whole
    cloud at its full density, for a fraction of the KD-tree cost of a million-point cloud."""
    if len(A) <= 2 * n:
        return A
    sub = A[:: max(1, len(A) // 20000)]
    m = np.median(sub, axis=0)
    lo, hi = np.percentile(sub, 2, axis=0), np.percentile(sub, 98, axis=0)
    half = 0.5 * math.sqrt(max(float(np.prod(hi - lo)), 1e-12) * n / len(A))
    for _ in range(6):
        win = A[np.all(np.abs(A - m) <= half, axis=1)]
        if len(win) >= n // 2:
            return win
        half *= 1.6
    return A


def detect_boxes_in_cloud(points, box_size, *, T_base_cloud=None, organized=None, resolution=None,
                          image_out=None, **opts) -> list[BoxDetection]:
    """Detect boxes of ``box_size`` (L, W, H metres) in a point cloud (N x 3, metres).

    ``organized``: optional (height, width, grid_index) of an organized camera-frame cloud (e.g. an
    organized PCD): the depth image and the pinhole intrinsics are then recovered exactly.
    Otherwise the cloud is rendered into a virtual depth camera: at the origin looking along +z
    when the points look like a camera frame (nearly all z > 0) and no ``T_base_cloud`` is given,
    else straight down from above the cloud along the base's -z. ``T_base_cloud`` (4x4) maps the
    cloud's frame to the robot base (z up); poses are then in the base frame, else in the cloud's
    frame. ``resolution``: virtual pixel pitch (m) at the median range, default the point spacing.
    ``image_out``: an optional dict that receives ``depth`` and ``intr`` of the image detected on
    when it is one seen from the cloud's own camera (organized, back-projected or rendered from
    the cloud's origin), so its rays can serve the support check; left empty otherwise.
    """
    L, W, H = check_box_size(box_size)
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    fin = np.all(np.isfinite(P), axis=1)
    if organized is not None:
        h, w, idx = organized
        idx = np.asarray(idx)[fin]
        P = P[fin]
        if len(P) < 100:
            return []
        uv = np.stack([idx % w, idx // w], 1).astype(np.float64)
        fx, fy, cx, cy = _fit_pinhole(uv, P)
        if fx > 0 and fy > 0:
            depth = np.zeros((h, w), np.float32)
            depth.reshape(-1)[idx] = np.where(P[:, 2] > 0, P[:, 2], 0)
            intr = Intrinsics(int(w), int(h), fx, fy, cx, cy)
            if image_out is not None:
                image_out.update(depth=depth, intr=intr)
            return detect_boxes(depth, intr, (L, W, H), T_base_camera=T_base_cloud, **opts)
    P = P[fin]
    if len(P) < 100:
        return []
    # a cloud in a camera frame (nearly all z > 0; with T_base_cloud, a frame whose z axis does not
    # point up into the cell, as the contract's --cloud with --cam-to-base gives) is rendered from
    # that camera, so a front view keeps its front faces; any other cloud (a base-frame scan) is
    # rendered from above
    looks_down = T_base_cloud is None or float(np.asarray(T_base_cloud, float)[2, 2]) < 0.3
    camera_like = looks_down and np.mean(P[:, 2] > 0.05) > 0.95
    if camera_like:
        T_cloud_virt = np.eye(4)
    else:
        T_bc = np.eye(4) if T_base_cloud is None else np.asarray(T_base_cloud, float)
        Pb = P @ T_bc[:3, :3].T + T_bc[:3, 3]
        lo, hi = Pb.min(axis=0), Pb.max(axis=0)
        ctr = 0.5 * (lo + hi)
        # far enough above for a near-orthographic view, but the whole cloud within max_range
        # (a horizontal plane is sampled at the same pitch from any height; only the noise model
        # and the range limit see the height)
        max_range = float(opts.get("max_range", DEFAULTS["max_range"]))
        height = max(1.0, min(1.2 * float(np.max(hi[:2] - lo[:2])),
                              0.9 * max_range - float(hi[2] - lo[2])))
        # virtual camera looking straight down: x along base x, y along base -y, z along -z
        T_base_virt = np.eye(4)
        T_base_virt[:3, :3] = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])
        T_base_virt[:3, 3] = [ctr[0], ctr[1], hi[2] + height]
        floor_z = float(hi[2] + height - lo[2])     # the lowest surface's depth in the virtual view
        T_cloud_virt = np.linalg.inv(T_bc) @ T_base_virt
    if camera_like:
        Q = P                                   # rendered from the cloud's own frame
    else:
        Tv = np.linalg.inv(T_cloud_virt)
        Q = P @ Tv[:3, :3].T + Tv[:3, 3]
    Q = Q[Q[:, 2] > 0.05]
    if len(Q) < 100:
        return []
    if camera_like and resolution is None:
        # a back-projected depth image (an unorganized PLY / PCD exported by a depth camera) gets
        # its exact pixel grid back and is detected as that depth image
        grid = _pixel_grid_image(Q)
        if grid is not None:
            if image_out is not None:
                image_out.update(depth=grid[0], intr=grid[1])
            return detect_boxes(grid[0], grid[1], (L, W, H), T_base_camera=T_base_cloud, **opts)
    # the pitch is set on the points above the floor (the boxes) when there are enough: an
    # oblique scan samples the far floor sparsely, and the tops lie nearer the virtual camera
    above = np.zeros(len(Q), bool) if camera_like else Q[:, 2] < floor_z - 0.05
    Qs = Q[above] if above.sum() >= 1000 else Q
    zmed = float(np.median(Qs[:, 2]))
    user_res = resolution
    if resolution is None:
        from scipy.spatial import cKDTree
        sub = Qs[:: max(1, len(Qs) // 20000)]
        dd, _ = cKDTree(sub).query(sub, k=2)
        # spacing of the full cloud on a surface scales with 1/sqrt(density)
        resolution = 2.0 * float(np.median(dd[:, 1])) * math.sqrt(len(sub) / len(Qs))
    f = zmed / max(resolution, 1e-4)
    ax, ay = Q[:, 0] / Q[:, 2], Q[:, 1] / Q[:, 2]
    if camera_like and user_res is None:
        # a camera-frame cloud is rendered from its own viewpoint: the pitch is its angular
        # spacing (a back-projected depth image gets its own pixel grid back), not twice the
        # metric spacing at the median range (which halves an oblique scan's resolution)
        from scipy.spatial import cKDTree
        A = _central_window(np.stack([ax, ay], 1), 60000)
        dd, _ = cKDTree(A).query(A[:: max(1, len(A) // 20000)], k=2)
        f = 1.0 / max(1.2 * float(np.median(dd[:, 1])), 1e-6)
    if Qs is not Q:
        # the image spans what stands on the floor and 0.5 m of floor around it (metres of
        # floor in a wide scan would only coarsen the pitch under the pixel cap)
        m = 0.5 / zmed
        x0, x1 = float(ax[above].min()) - m, float(ax[above].max()) + m
        y0, y1 = float(ay[above].min()) - m, float(ay[above].max()) + m
        keep = (ax >= x0) & (ax <= x1) & (ay >= y0) & (ay <= y1)
        Q, ax, ay = Q[keep], ax[keep], ay[keep]
    x0, x1 = float(ax.min()), float(ax.max())
    y0, y1 = float(ay.min()), float(ay.max())
    scale = min(1.0, math.sqrt(1280 * 1024 / max(1.0, (x1 - x0) * (y1 - y0) * f * f)))
    f *= scale
    w = int(math.ceil((x1 - x0) * f)) + 3
    h = int(math.ceil((y1 - y0) * f)) + 3
    intr = Intrinsics(w, h, f, f, -x0 * f + 1, -y0 * f + 1)
    u = np.rint(ax * f + intr.cx).astype(np.int64)
    v = np.rint(ay * f + intr.cy).astype(np.int64)
    depth = np.full((h, w), np.inf, np.float32)
    np.minimum.at(depth, (v, u), Q[:, 2].astype(np.float32))
    depth[~np.isfinite(depth)] = 0
    # fill pixels no point fell into from their valid neighbours (at least 5 of 8); repeated, so
    # holes a few pixels wide in a sparse or dropout-ridden cloud close while straight outer
    # edges (3 valid neighbours) do not grow
    for _ in range(6):
        ok = (depth > 0).astype(np.float32)
        num = cv2.boxFilter(depth, -1, (3, 3), normalize=False)
        den = cv2.boxFilter(ok, -1, (3, 3), normalize=False)
        hole = (ok == 0) & (den >= 5)
        if not hole.any():
            break
        depth[hole] = num[hole] / den[hole]
    opts = dict(opts)
    opts.setdefault("max_width", 100000)
    opts.setdefault("_unknown_free", True)     # a rendered cloud has holes where nothing was seen
    if camera_like:
        if image_out is not None:
            image_out.update(depth=depth, intr=intr)
        return detect_boxes(depth, intr, (L, W, H), T_base_camera=T_base_cloud, **opts)
    T_out = T_cloud_virt if T_base_cloud is None else np.asarray(T_base_cloud, float) @ T_cloud_virt
    return detect_boxes(depth, intr, (L, W, H), T_base_camera=T_out, **opts)
