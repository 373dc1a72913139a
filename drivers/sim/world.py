"""The simulated cell's world: floor, pallet, boxes, a suction tool; rendered by the fake camera,
acted on by the fake robot. Everything in the robot base frame, metres.

The fake UR controller process owns a World and serves it over a small JSON-lines TCP protocol
(WorldServer); the fake camera and the demo read it with WorldClient.
"""
from __future__ import annotations

import json
import socket
import socketserver
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from cellctl.geometry import inv_T, make_T


@dataclass
class SimBox:
    id: int
    size: tuple[float, float, float]          # L, W, H (x, y, z of the box frame)
    T: np.ndarray                              # T_base_box, origin at the geometric centre
    state: str = "pallet"                      # pallet | carried | placed

    def top_center(self) -> np.ndarray:
        return (self.T @ np.array([0, 0, self.size[2] / 2, 1.0]))[:3]

    def to_json(self) -> dict:
        return {"id": self.id, "size": list(self.size), "T": self.T.tolist(), "state": self.state}


@dataclass
class GraspEvent:
    box_id: int | None
    ok: bool
    error_mm: float | None
    angle_deg: float | None
    stamp: float
    reason: str = ""

    def to_json(self) -> dict:
        return self.__dict__.copy()


@dataclass
class World:
    floor_z: float = -0.5
    pallet_center: tuple[float, float] = (0.75, 0.0)
    pallet_size: tuple[float, float, float] = (0.8, 1.2, 0.144)
    pallet_yaw: float = 0.0
    boxes: list[SimBox] = field(default_factory=list)
    grasp_tol_m: float = 0.02
    grasp_tol_rad: float = np.deg2rad(8.0)
    events: list[GraspEvent] = field(default_factory=list)
    extra: dict = field(default_factory=dict)   # other sim objects (e.g. a calibration board)

    def __post_init__(self):
        self._lock = threading.RLock()
        self._vacuum = False
        self._carried: tuple[SimBox, np.ndarray] | None = None   # box, T_tool_box
        self._T_base_tool = np.eye(4)
        self.version = 0

    # ------------------------------------------------------------ construction
    @classmethod
    def from_config(cls, wc) -> "World":
        """Build from a SimWorldConfig: a pallet with layers of boxes in a grid."""
        w = cls(floor_z=wc.floor_z, pallet_center=tuple(wc.pallet_center), pallet_size=tuple(wc.pallet_size),
                pallet_yaw=np.deg2rad(wc.pallet_yaw_deg), grasp_tol_m=wc.grasp_tolerance_mm / 1000.0,
                grasp_tol_rad=np.deg2rad(wc.grasp_tolerance_deg))
        board = getattr(wc, "board", None)
        if board is not None:
            w.extra["board"] = {k: v for k, v in board.model_dump().items() if v is not None}
        L, W, H = wc.boxes.size
        nx, ny = wc.boxes.grid
        g = wc.boxes.gap
        z0 = wc.floor_z + wc.pallet_size[2]
        Rz = lambda a: np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
        R_pal = Rz(w.pallet_yaw)
        bid = 0
        for layer in range(wc.boxes.layers):
            rot = wc.boxes.interlock and layer % 2 == 1
            # footprint extents along the pallet x / y axes
            ex, ey = (W, L) if rot else (L, W)
            cnx, cny = (ny, nx) if rot else (nx, ny)
            for i in range(cnx):
                for j in range(cny):
                    x = (i - (cnx - 1) / 2) * (ex + g)
                    y = (j - (cny - 1) / 2) * (ey + g)
                    z = z0 + H * layer + H / 2
                    R = R_pal @ (Rz(np.pi / 2) if rot else np.eye(3))
                    c = np.array([*w.pallet_center, 0.0]) + R_pal @ np.array([x, y, 0.0])
                    c[2] = z
                    w.boxes.append(SimBox(bid, (L, W, H), make_T(R, c)))
                    bid += 1
        return w

    # ------------------------------------------------------------ robot interaction
    def update_tool(self, T_base_tool: np.ndarray, vacuum: bool) -> None:
        """Called by the fake robot every cycle with the suction-cup pose and the vacuum output."""
        with self._lock:
            T_base_tool = np.asarray(T_base_tool, dtype=float)
            self._T_base_tool = T_base_tool.copy()
            if vacuum and not self._vacuum:
                self._try_grasp(T_base_tool)
            elif not vacuum and self._vacuum:
                self._release()
            self._vacuum = vacuum
            if self._carried is not None:
                box, T_tool_box = self._carried
                box.T = T_base_tool @ T_tool_box
                self.version += 1

    def _try_grasp(self, T_base_tool):
        tool_p = T_base_tool[:3, 3]
        tool_z = T_base_tool[:3, 2]
        best, best_err = None, None
        for b in self.boxes:
            if b.state != "pallet":
                continue
            d = np.linalg.norm(b.top_center() - tool_p)
            if best_err is None or d < best_err:
                best, best_err = b, d
        if best is None:
            self.events.append(GraspEvent(None, False, None, None, time.time(), "no box"))
            return
        # the cup faces down onto the top face: tool z anti-parallel to box z
        ang = float(np.arccos(np.clip(-tool_z @ best.T[:3, 2], -1, 1)))
        if best_err > self.grasp_tol_m or ang > self.grasp_tol_rad:
            self.events.append(GraspEvent(best.id, False, float(best_err * 1000), float(np.rad2deg(ang)),
                                          time.time(), "outside grasp tolerance"))
            return
        if any(o.state == "pallet" and o is not best and self._on_top_of(o, best) for o in self.boxes):
            self.events.append(GraspEvent(best.id, False, float(best_err * 1000), float(np.rad2deg(ang)),
                                          time.time(), "box is covered"))
            return
        best.state = "carried"
        self._carried = (best, inv_T(T_base_tool) @ best.T)
        self.events.append(GraspEvent(best.id, True, float(best_err * 1000), float(np.rad2deg(ang)), time.time()))
        self.version += 1

    @staticmethod
    def _on_top_of(upper: SimBox, lower: SimBox) -> bool:
        dz = upper.T[2, 3] - lower.T[2, 3]
        return dz > 0.5 * lower.size[2] and np.linalg.norm(upper.T[:2, 3] - lower.T[:2, 3]) < 0.5 * max(lower.size[:2])

    def _release(self):
        if self._carried is None:
            return
        box, _ = self._carried
        self._carried = None
        # drop straight down onto the floor (or whatever lies below: simplified to the floor)
        T = box.T.copy()
        # keep yaw only, box upright
        yaw = np.arctan2(T[1, 0], T[0, 0])
        T[:3, :3] = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        T[2, 3] = self.floor_z + box.size[2] / 2
        box.T = T
        box.state = "placed"
        self.version += 1

    @property
    def holding(self) -> bool:
        with self._lock:
            return self._carried is not None

    # ------------------------------------------------------------ views
    def snapshot(self) -> dict:
        with self._lock:
            return {"floor_z": self.floor_z, "pallet_center": list(self.pallet_center),
                    "pallet_size": list(self.pallet_size), "pallet_yaw": self.pallet_yaw,
                    "boxes": [b.to_json() for b in self.boxes], "vacuum": self._vacuum,
                    "holding": self._carried is not None, "T_base_tool": self._T_base_tool.tolist(),
                    "version": self.version, "extra": self.extra}

    @classmethod
    def from_snapshot(cls, s: dict) -> "World":
        w = cls(floor_z=s["floor_z"], pallet_center=tuple(s["pallet_center"]), pallet_size=tuple(s["pallet_size"]),
                pallet_yaw=s.get("pallet_yaw", 0.0), extra=s.get("extra", {}))
        w.boxes = [SimBox(b["id"], tuple(b["size"]), np.asarray(b["T"]), b["state"]) for b in s["boxes"]]
        w.version = s.get("version", 0)
        return w

    def meshes(self):
        """Open3D legacy triangle meshes of everything solid (floor patch, pallet, boxes)."""
        import open3d as o3d

        def box_mesh(size, T):
            m = o3d.geometry.TriangleMesh.create_box(*size)
            m.translate(-np.asarray(size) / 2)
            m.transform(T)
            return m

        out = [box_mesh((8.0, 8.0, 0.02), make_T(t=[0, 0, self.floor_z - 0.01]))]
        c, a = self.pallet_center, self.pallet_yaw
        Rp = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
        out.append(box_mesh(self.pallet_size, make_T(Rp, [c[0], c[1], self.floor_z + self.pallet_size[2] / 2])))
        for b in self.boxes:
            out.append(box_mesh(b.size, b.T))
        return out

    def render_depth(self, T_base_camera: np.ndarray, intr, *, extra_meshes=()) -> tuple[np.ndarray, np.ndarray]:
        """Exact ray cast. Returns (depth H x W float32 metres along the optical axis, 0 = no hit,
        cos of the incidence angle H x W float32)."""
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        for m in [*self.meshes(), *extra_meshes]:
            scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
        h, w = intr.height, intr.width
        v, u = np.indices((h, w), dtype=np.float32)
        d_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], axis=-1)
        R = np.asarray(T_base_camera)[:3, :3].astype(np.float32)
        d_base = d_cam @ R.T
        o = np.broadcast_to(np.asarray(T_base_camera)[:3, 3].astype(np.float32), d_base.shape)
        rays = o3d.core.Tensor(np.concatenate([o, d_base], axis=-1).reshape(-1, 6))
        ans = scene.cast_rays(rays)
        t = ans["t_hit"].numpy().reshape(h, w)       # ray parameter == z depth (direction has z_cam = 1)
        n = ans["primitive_normals"].numpy().reshape(h, w, 3)
        depth = np.where(np.isfinite(t), t, 0.0).astype(np.float32)
        dn = d_base / np.linalg.norm(d_base, axis=-1, keepdims=True)
        cos_inc = np.abs(np.sum(n * dn, axis=-1)).astype(np.float32)
        cos_inc[depth == 0] = 0
        return depth, cos_inc


# ---------------------------------------------------------------- JSON-lines world server
class WorldServer:
    """Serves a World on TCP (one JSON object per line). Ops: snapshot, events, ping."""

    def __init__(self, world: World, host: str = "127.0.0.1", port: int = 0):
        self.world = world
        outer = self

        class Handler(socketserver.StreamRequestHandler):
            def handle(self):
                for line in self.rfile:
                    try:
                        req = json.loads(line)
                        op = req.get("op")
                        if op == "snapshot":
                            resp = {"ok": True, "world": outer.world.snapshot()}
                        elif op == "events":
                            with outer.world._lock:
                                resp = {"ok": True, "events": [e.to_json() for e in outer.world.events]}
                        elif op == "ping":
                            resp = {"ok": True}
                        else:
                            resp = {"ok": False, "error": f"unknown op {op!r}"}
                    except Exception as e:  # a bad request must not kill the server
                        resp = {"ok": False, "error": str(e)}
                    self.wfile.write((json.dumps(resp) + "\n").encode())

        class Server(socketserver.ThreadingTCPServer):
            daemon_threads = True
            allow_reuse_address = True

        self._srv = Server((host, port), Handler)
        self.address = self._srv.server_address
        self._thread = threading.Thread(target=self._srv.serve_forever, name="world-server", daemon=True)

    def start(self) -> "WorldServer":
        self._thread.start()
        return self

    def close(self):
        self._srv.shutdown()
        self._srv.server_close()


class WorldClient:
    def __init__(self, host: str, port: int, timeout: float = 5.0):
        self._sock = socket.create_connection((host, port), timeout=timeout)
        self._f = self._sock.makefile("rwb")

    def _call(self, op: str) -> dict:
        self._f.write((json.dumps({"op": op}) + "\n").encode())
        self._f.flush()
        resp = json.loads(self._f.readline())
        if not resp.get("ok"):
            raise RuntimeError(resp.get("error"))
        return resp

    def snapshot(self) -> dict:
        return self._call("snapshot")["world"]

    def world(self) -> World:
        return World.from_snapshot(self.snapshot())

    def events(self) -> list[dict]:
        return self._call("events")["events"]

    def close(self):
        try:
            self._sock.close()
        except OSError:
            pass
