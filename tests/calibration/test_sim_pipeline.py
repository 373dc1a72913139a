"""Plan -> render (as the simulated camera does) -> solve, for the simulated cell's fixed camera."""
from __future__ import annotations

import numpy as np

from cellctl.calibration.dataset import load_dataset, write_board, write_intrinsics, write_sample
from cellctl.calibration.handeye import calibrate_handeye
from cellctl.calibration.plan import PlanLimits, plan_poses
from cellctl.calibration.synthetic import transform_error
from cellctl.calibration.targets import BoardSpec
from cellctl.config import load_config
from cellctl.drivers.sim.board import board_pose_in_base, render_board_intensity
from cellctl.frame import Intrinsics
from cellctl.geometry import make_T


def test_planned_poses_calibrate_the_sim_camera(tmp_path):
    cfg = load_config(None)                                   # the embedded simulated cell
    sc = cfg.sim.camera
    intr = Intrinsics(sc.width, sc.height, sc.fx, sc.fy, sc.cx, sc.cy)
    T_base_camera = np.asarray(sc.T_base_camera)
    board = BoardSpec("charuco", 7, 5, 0.05, 0.037, "DICT_5X5_100")
    T_tool_target = make_T(t=[-0.175, -0.125, 0.03])          # board under the flange, printed side down
    spec = {**board.to_dict(), "T_tool_board": T_tool_target.tolist()}
    poses = plan_poses(12, "eye-to-hand", T_base_camera=T_base_camera, T_tool_target=T_tool_target,
                       board_center=board.center(), limits=PlanLimits.from_workspace(cfg.workspace),
                       distance=(0.6, 0.9), max_tilt_deg=30)
    write_board(tmp_path, board)
    write_intrinsics(tmp_path, intr)
    for k, T in enumerate(poses):
        img, mask = render_board_intensity(spec, board_pose_in_base(spec, T), T_base_camera, intr)
        assert mask.any(), f"pose {k}: board not in view"
        write_sample(tmp_path, f"p{k:02d}", img, T)
    he = calibrate_handeye(load_dataset(tmp_path), "eye-to-hand")
    rot, tr = transform_error(he.X, T_base_camera)
    assert he.samples_used >= 10
    assert rot < 0.1 and tr < 1.0, (rot, tr)
    assert transform_error(he.Y, T_tool_target)[1] < 1.0
