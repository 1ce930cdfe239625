"""calibration.py — hand-eye calibration of the wrist cameras (camera -> flange) from a ChArUco board, with OpenCV.

Owns: the board (`make_board`), its detection and pose in one image (`detect_board`, `board_pose`), the eye-in-hand
solve over N arm poses (`solve_hand_eye`: cv2.calibrateHandEye, with the residuals: how far the board's base-frame
pose scatters over the poses), the conversion to the fusion extrinsics file that hardware.load_calibration reads
(`fusion_from_hand_eye`) and its atomic write (`save_hand_eye`), and the procedure `hand_eye_calibrate` that
`python real_robot.py calibrate --hand-eye` runs (closed form, then refined on the reprojection error:
`refine_hand_eye`). The standard lab procedure: a ChArUco board fixed on the table,
the arm moved to N poses (rotations about different axes, 20-40 deg apart), both cameras seeing the board at each.
It also holds the camera-to-camera ICP fine-calibration (`icp_calibrate`, the reference's CalibrationTread) and the
`calibrate` command (`run_calibrate`). It does not own the cameras or the arm (hardware.py, real_robot.py);
imports: cv2 (opencv-python-headless), hardware, backend, files.
"""
from __future__ import annotations

import json
import time
from typing import Callable, Sequence

import cv2
import numpy as np
from scipy.spatial.transform import Rotation as R

from backend import deproject
from files import atomic_write_text
from hardware import (
    RTDE_PORT,
    HardwareConfig,
    RealSenseCameras,
    _require,
    default_rtde_factory,
    nominal_extrinsics,
    pose_to_matrix,
    probe_tcp,
    save_calibration,
    transform_points,
)

BOARD_SQUARES = (7, 5)       # ChArUco squares (x, y): our choice, printable on A4 with 30 mm squares
BOARD_SQUARE_M = 0.030       # m, measure the print
BOARD_MARKER_M = 0.022       # m
BOARD_DICT = cv2.aruco.DICT_5X5_100
MIN_CORNERS = 8              # ChArUco corners a view needs for a pose (fewer: the view is skipped)


def make_board(squares=BOARD_SQUARES, square_m=BOARD_SQUARE_M, marker_m=BOARD_MARKER_M, dictionary=BOARD_DICT):
    """A cv2.aruco.CharucoBoard; print it with `board.generateImage((w, h))` at a known scale."""
    return cv2.aruco.CharucoBoard(tuple(squares), float(square_m), float(marker_m),
                                  cv2.aruco.getPredefinedDictionary(dictionary))


def _to_matrix(rvec, tvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))[0]
    T[:3, 3] = np.asarray(tvec, float).ravel()
    return T


def board_pose(obj_pts: np.ndarray, img_pts: np.ndarray, K: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, float]:
    """Board -> camera (4, 4) from matched board points (N, 3) m and image points (N, 2) px (cv2.solvePnP,
    iterative), and the RMS reprojection error in px."""
    obj = np.asarray(obj_pts, np.float64).reshape(-1, 3)
    img = np.asarray(img_pts, np.float64).reshape(-1, 2)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise RuntimeError("solvePnP found no board pose")
    proj = cv2.projectPoints(obj, rvec, tvec, K, dist)[0].reshape(-1, 2)
    return _to_matrix(rvec, tvec), float(np.sqrt(np.mean(np.sum((proj - img) ** 2, axis=1))))


def detect_board(image: np.ndarray, board, K: np.ndarray, dist: np.ndarray):
    """(T board -> camera (4, 4), corners found, RMS px, board points (N, 3), image points (N, 2)) from one grey or
    BGR image, or None when fewer than MIN_CORNERS ChArUco corners are found (cv2.aruco.CharucoDetector, OpenCV >=
    4.7)."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(grey)
    if ids is None or len(ids) < MIN_CORNERS:
        return None
    obj, img = board.matchImagePoints(corners, ids)
    T, rms = board_pose(obj, img, K, dist)
    return T, len(ids), rms, obj.reshape(-1, 3), img.reshape(-1, 2)


def solve_hand_eye(base_flange: Sequence[np.ndarray], cam_board: Sequence[np.ndarray],
                   method: int = cv2.CALIB_HAND_EYE_PARK) -> tuple[np.ndarray, dict]:
    """Eye-in-hand: the camera -> flange transform X (4, 4) from N >= 3 poses (flange -> base (4, 4) each, as
    getActualTCPPose gives with the TCP offset taken off, and board -> camera from detect_board). The residuals: the
    board's base-frame pose base_flange_i X cam_board_i should be one fixed pose; its scatter about the mean
    (position mm and angle deg, max and RMS) says how good X and the data are."""
    if len(base_flange) < 3 or len(base_flange) != len(cam_board):
        raise ValueError(f"hand-eye needs >= 3 poses with the board seen, got {len(cam_board)} of {len(base_flange)}")
    Rg = [T[:3, :3] for T in base_flange]
    tg = [T[:3, 3].reshape(3, 1) for T in base_flange]
    Rt = [T[:3, :3] for T in cam_board]
    tt = [T[:3, 3].reshape(3, 1) for T in cam_board]
    Rx, tx = cv2.calibrateHandEye(Rg, tg, Rt, tt, method=method)
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = Rx, np.asarray(tx).ravel()
    boards = [Tf @ X @ Tc for Tf, Tc in zip(base_flange, cam_board)]
    p = np.array([B[:3, 3] for B in boards])
    rots = R.from_matrix(np.stack([B[:3, :3] for B in boards]))
    dp = np.linalg.norm(p - p.mean(axis=0), axis=1) * 1e3
    da = np.degrees((rots.mean().inv() * rots).magnitude())
    return X, {"poses": len(boards), "board_position_mm_max": float(dp.max()),
               "board_position_mm_rms": float(np.sqrt(np.mean(dp ** 2))), "board_angle_deg_max": float(da.max()),
               "board_angle_deg_rms": float(np.sqrt(np.mean(da ** 2)))}


def _pose6(T: np.ndarray) -> np.ndarray:
    return np.r_[R.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]]


def _matrix6(p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R.from_rotvec(p[:3]).as_matrix(), p[3:6]
    return T


def refine_hand_eye(X0: np.ndarray, base_flange: Sequence[np.ndarray], views: Sequence[tuple]) -> tuple:
    """X and the board's base-frame pose B, refined together by least squares on the reprojection error of every
    detected corner in every view (scipy least_squares from X0 and the mean board pose), which the closed-form
    AX = XB solve does not minimise: a nearly head-on view's tilt ambiguity no longer enters X. views: per pose
    (board points (N, 3), image points (N, 2), K, dist). -> (X (4, 4), B (4, 4), RMS px)."""
    from scipy.optimize import least_squares
    boards = [Tf @ X0 @ board_pose(o, i, K, d)[0] for Tf, (o, i, K, d) in zip(base_flange, views)]
    B0 = np.eye(4)
    B0[:3, :3] = R.from_matrix(np.stack([b[:3, :3] for b in boards])).mean().as_matrix()
    B0[:3, 3] = np.mean([b[:3, 3] for b in boards], axis=0)

    def residuals(p):
        X, B = _matrix6(p[:6]), _matrix6(p[6:])
        out = []
        for Tf, (obj, img, K, dist) in zip(base_flange, views):
            T_cb = np.linalg.inv(Tf @ X) @ B
            rvec = R.from_matrix(T_cb[:3, :3]).as_rotvec()
            out.append((cv2.projectPoints(obj, rvec, T_cb[:3, 3], K, dist)[0].reshape(-1, 2) - img).ravel())
        return np.concatenate(out)
    sol = least_squares(residuals, np.r_[_pose6(X0), _pose6(B0)], x_scale=np.tile(np.r_[[0.01] * 3, [0.001] * 3], 2),
                        loss="soft_l1", f_scale=0.5)         # px: a few mislocated corners do not pull X
    return _matrix6(sol.x[:6]), _matrix6(sol.x[6:]), float(np.sqrt(np.mean(sol.fun ** 2)))


def fusion_from_hand_eye(cam_flange: np.ndarray, tcp_offset: Sequence[float], cup_lip_z_in_fused_m: float):
    """(2, 4, 4) camera -> flange -> the (2, 4, 4) camera -> fused transforms hardware.RealSenseCameras uses (it
    maps fused -> tool by a fixed -cup_lip_z_in_fused_m along z): camera -> tool = TCP^-1 X, then tool -> fused."""
    T_tcp = np.eye(4)
    T_tcp[:3, :3] = R.from_rotvec(np.asarray(tcp_offset[3:6], float)).as_matrix()
    T_tcp[:3, 3] = tcp_offset[:3]
    tool_to_fused = np.eye(4)
    tool_to_fused[2, 3] = cup_lip_z_in_fused_m
    return np.stack([tool_to_fused @ np.linalg.inv(T_tcp) @ X for X in cam_flange])


def save_hand_eye(path: str, cam_flange: np.ndarray, residuals: list, tcp_offset, cup_lip_z_in_fused_m: float) -> None:
    """The fusion extrinsics file (JSON, hardware.load_calibration reads its camera_to_fused) with the hand-eye
    result and its residuals beside it, written atomically."""
    if not path.endswith(".json"):
        raise ValueError(f"{path}: the hand-eye result is written as .json (it carries its residuals)")
    fused = fusion_from_hand_eye(cam_flange, tcp_offset, cup_lip_z_in_fused_m)
    atomic_write_text(path, json.dumps({"format": "suction-serl-fusion-v1", "method": "hand-eye (cv2.calibrateHandEye"
                                        ", Park)", "camera_to_fused": fused.tolist(),
                                        "camera_to_flange": np.asarray(cam_flange).tolist(),
                                        "tcp_offset": list(map(float, tcp_offset)), "residuals": residuals}, indent=1))


def hand_eye_calibrate(capture: Callable[[], list], flange_pose: Callable[[], np.ndarray], n_poses: int, out: str,
                       tcp_offset, cup_lip_z_in_fused_m: float, board=None,
                       between: Callable[[int], None] | None = None, log=print) -> tuple[np.ndarray, list]:
    """The procedure: at each of n_poses arm poses (`between(i)` moves or asks the operator to move the arm),
    `capture()` -> [(image, K (3, 3), dist (5,)) per camera] and `flange_pose()` -> flange -> base (4, 4); the board
    is detected in each camera, then X is solved per camera and written with its residuals (save_hand_eye)."""
    board = board or make_board()
    seen: list[list] = [[], []]
    for i in range(n_poses):
        if between is not None:
            between(i)
        views, T_bf = capture(), np.asarray(flange_pose(), float)
        for c, (img, K, dist) in enumerate(views[:2]):
            det = detect_board(img, board, K, dist)
            log(f"pose {i + 1}/{n_poses}, camera {c + 1}: " + (f"{det[1]} corners, {det[2]:.2f} px RMS" if det
                                                                 else "board not found (skipped)"))
            if det:
                seen[c].append((T_bf, det[0], (det[3], det[4], K, dist)))
    Xs, res = [], []
    for c in range(2):
        if len(seen[c]) < 3:
            raise RuntimeError(f"hand-eye: camera {c + 1} saw the board at {len(seen[c])} of {n_poses} poses (needs "
                               f">= 3; more is better): check the lighting, the board's size and that both cameras "
                               f"see it whole")
        X0, r = solve_hand_eye([v[0] for v in seen[c]], [v[1] for v in seen[c]])
        X, _, r["reprojection_px_rms"] = refine_hand_eye(X0, [v[0] for v in seen[c]], [v[2] for v in seen[c]])
        d = np.linalg.inv(X0) @ X
        r["refinement_mm"] = float(np.linalg.norm(d[:3, 3]) * 1e3)
        r["refinement_deg"] = float(np.degrees(R.from_matrix(d[:3, :3]).magnitude()))
        log(f"camera {c + 1}: {r['poses']} poses, closed form: board scatter {r['board_position_mm_max']:.2f} mm / "
            f"{r['board_angle_deg_max']:.2f} deg (max); refined on the reprojection error: "
            f"{r['reprojection_px_rms']:.2f} px RMS, moved {r['refinement_mm']:.2f} mm / {r['refinement_deg']:.2f} deg")
        Xs.append(X)
        res.append(r)
    save_hand_eye(out, np.stack(Xs), res, tcp_offset, cup_lip_z_in_fused_m)
    log(f"hand-eye calibration -> {out}")
    return np.stack(Xs), res


# ---------------------------------------------------------------------------------------------------------------------
# Camera-to-camera fine-calibration (ICP, the reference's CalibrationTread)
# ---------------------------------------------------------------------------------------------------------------------
def _half_transform(T: np.ndarray) -> np.ndarray:
    """H with H @ H == T (rigid): rotation by half the angle, translation (R_h + I)^-1 t."""
    rh = R.from_matrix(T[:3, :3]) ** 0.5
    H = np.eye(4)
    H[:3, :3] = rh.as_matrix()
    H[:3, 3] = np.linalg.solve(H[:3, :3] + np.eye(3), T[:3, 3])
    return H


def icp_calibrate(sample_source: Callable[[], list], out: str, samples: int = 20, initial: np.ndarray | None = None,
              max_correspondence_m: float = 1e-3, voxel_normal_radius_m: float = 0.005,
              between: Callable[[int], None] | None = None, log=print) -> np.ndarray:
    """Fine-tune the two camera -> fused extrinsics with point-to-plane ICP (voxel-serl.md §5 CalibrationTread).

    `sample_source()` returns [(N1, 3), (N2, 3)] raw camera-frame points; `between(i)` runs between samples (move the
    robot or the scene so the samples differ). Each sample: both clouds into the fused frame with `initial`, normals,
    pairwise point-to-plane ICP of cloud 1 onto cloud 2 from identity. The corrections are averaged (scipy
    Rotation.mean, translation mean), split in half between the cameras, saved atomically to `out` (.npy/.json)."""
    o3d = _require("open3d", "open3d")
    T0 = nominal_extrinsics() if initial is None else np.asarray(initial, float)
    rots, trans = [], []
    for i in range(samples):
        if between is not None and i:
            between(i)
        c1, c2 = sample_source()[:2]
        pcs = []
        for T, c in ((T0[0], c1), (T0[1], c2)):
            fused = transform_points(T, np.asarray(c)).astype(np.float64)                        # (N, 3)
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(fused))
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=voxel_normal_radius_m, max_nn=30))
            pcs.append(pc)
        reg = o3d.pipelines.registration.registration_icp(
            pcs[0], pcs[1], max_correspondence_m, np.eye(4),
            o3d.pipelines.registration.TransformationEstimationPointToPlane())
        log(f"calibration sample {i + 1}/{samples}: fitness {reg.fitness:.3f}, rmse {reg.inlier_rmse * 1e3:.3f} mm")
        if reg.fitness <= 0:
            continue
        rots.append(np.asarray(reg.transformation)[:3, :3])
        trans.append(np.asarray(reg.transformation)[:3, 3])
    if not rots:
        raise RuntimeError("calibration: ICP found no overlap in any sample; point both cameras at a textured, "
                           "non-planar object in the voxel box and retry")
    T = np.eye(4)
    T[:3, :3] = R.from_matrix(np.stack(rots)).mean().as_matrix()
    T[:3, 3] = np.mean(trans, axis=0)
    H = _half_transform(T)                  # H T0[0] c1 ~ H^-1 T0[1] c2  (since H H = T)
    result = np.stack([H @ T0[0], np.linalg.inv(H) @ T0[1]])
    save_calibration(out, result)
    log(f"calibration: {len(rots)} samples, correction {np.degrees(R.from_matrix(T[:3, :3]).magnitude()):.3f} deg, "
        f"{np.linalg.norm(T[:3, 3]) * 1e3:.3f} mm -> {out}")
    return result


def run_calibrate(cfg: HardwareConfig, out: str, samples: int, hand_eye: bool) -> int:
    """`python real_robot.py calibrate`: ICP between the two cameras starting from the config's own mount values
    (fusion_angle_deg, fusion_x_distance, fusion_y_distance), or (hand_eye) camera -> flange from a ChArUco board
    at `samples` arm poses the operator moves the arm to (the arm's pose read over RTDE receive only)."""
    cams = RealSenseCameras(cfg.camera_serials, cfg, need_rgb=hand_eye, need_points=not hand_eye, open_now=False)
    try:
        if not hand_eye:
            cams.open(False, True)
            initial = nominal_extrinsics(cfg.fusion_angle_deg, cfg.fusion_x_distance, cfg.fusion_y_distance)

            def sample():
                return [deproject(f["filtered"], *f["intrinsics"]) for f in cams.raw()]
            icp_calibrate(sample, out, samples=samples, initial=initial,
                      between=lambda i: (print(f"move the object / arm a little ({i})"), time.sleep(1.0)))
            return 0
        if not cfg.tcp_offset:
            raise ValueError("calibrate --hand-eye needs tcp_offset in the config (the flange pose is the TCP pose "
                             "minus it)")
        cams.all_color = True
        cams.open(True, False)
        if not cfg.robot_ip:
            raise ValueError("calibrate --hand-eye reads the arm's pose: give --robot-ip")
        probe_tcp(cfg.robot_ip, RTDE_PORT, cfg.connect_timeout_s, "robot (RTDE)")
        recv = default_rtde_factory("receive", cfg.robot_ip)
        T_tcp_inv = np.linalg.inv(pose_to_matrix(cfg.tcp_offset))

        def capture():                              # frames captured after the Enter (the arm at rest), each camera
            t0, deadline = time.monotonic(), time.monotonic() + cfg.camera_timeout_s
            frames = cams.raw()
            while any(f["t"] < t0 for f in frames):
                if time.monotonic() > deadline:
                    raise RuntimeError(f"calibrate: no new camera frame within {cfg.camera_timeout_s:g} s")
                time.sleep(0.01)
                frames = cams.raw()
            return [(f["color"], np.array([[fi[0], 0, fi[2]], [0, fi[1], fi[3]], [0, 0, 1.0]]), np.array(fi[4]))
                    for f in frames for fi in [f["color_intrinsics"]]]
        try:
            hand_eye_calibrate(
                capture, lambda: pose_to_matrix(recv.getActualTCPPose()) @ T_tcp_inv, samples, out,
                cfg.tcp_offset, cfg.cup_lip_z_in_fused_m,
                between=lambda i: input(f"pose {i + 1}/{samples}: move the arm (freedrive) so both cameras see "
                                        f"the board, then press Enter "))
        finally:
            recv.disconnect()
        return 0
    finally:
        cams.close()
