"""First pose from the ordered centroids (rectified pixels, ``K_rect``, no distortion).

IPPE (``cv2.SOLVEPNP_IPPE``) gives both poses of the planar propeller layout;
the two-fold ambiguity is settled explicitly: the plausible ones (|roll|,
|pitch| <= ``max_tilt_deg``, altitude within ``[min_altitude_m, max_altitude_m]``,
in front of the camera) are kept, and the lower reprojection error wins unless
the two are within noise of each other, when the more level one wins.

For symmetric frames or other rotor counts, :func:`position_from_spacing` gives
the position alone: the centroid of the rotors for the direction, the spread of
the rotors for the range.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ..geometry import euler_zyx_from_rot, make_T, rot_from_rotvec


def _T(rvec, tvec) -> np.ndarray:
    return make_T(rot_from_rotvec(np.asarray(rvec, dtype=float).ravel()), np.asarray(tvec, dtype=float).ravel())


def ippe_candidates(img_pts: np.ndarray, obj_pts: np.ndarray, K: np.ndarray) -> list[tuple[np.ndarray, float]]:
    """Both IPPE solutions as ``(T_cam_body, rms reprojection error px)``."""
    img = np.ascontiguousarray(img_pts, dtype=np.float64).reshape(-1, 1, 2)
    obj = np.ascontiguousarray(obj_pts, dtype=np.float64).reshape(-1, 1, 3)
    if img.shape[0] < 4 or not np.all(np.isfinite(img)):
        return []
    try:
        n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, K, None, flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:
        return []
    out = []
    for i in range(int(n)):
        e = float(np.ravel(errs)[i]) if errs is not None and np.size(errs) > i else math.nan
        T = _T(rvecs[i], tvecs[i])
        if np.all(np.isfinite(T)):
            out.append((T, e))
    return out


def plausible(T: np.ndarray, max_tilt_deg: float, min_alt_m: float, max_alt_m: float) -> bool:
    roll, pitch, _ = euler_zyx_from_rot(T[:3, :3])
    lim = math.radians(max_tilt_deg)
    z = T[2, 3]
    return bool(abs(roll) <= lim and abs(pitch) <= lim and min_alt_m <= z <= max_alt_m and z > 0)


MAX_REPROJ_PX = 2.0
MAX_REPROJ_FRAC = 0.04
"""A first pose must reproject its points within max(MAX_REPROJ_PX, MAX_REPROJ_FRAC x their median spacing)
rms: four blobs that are not the frame (a disc half outside the image, a split disc) fit it far worse."""
SWAP_4 = np.array([2, 3, 0, 1])
"""Front and rear exchanged (FL<->RR, FR<->RL): the ordering a 180 degree yaw error makes."""
SWAP_MARGIN_PX = 0.5
"""The front/rear-exchanged ordering replaces the given one only when its reprojection error is this much
(and a third) lower ..."""
SWAP_GOOD_FRAC = 0.01
"""... and within max(MAX_REPROJ_PX, this x the points' median spacing): close by, with discs cut by the
image's edge, both orderings fit badly (5-13 px at 0.28 m) and the lower error is no evidence."""


def first_pose(img_pts: np.ndarray, obj_pts: np.ndarray, K: np.ndarray, max_tilt_deg: float = 20.0,
               min_alt_m: float = 0.0, max_alt_m: float = 5.0, tie_px: float = 0.5, check_swap: bool = True
               ) -> tuple[np.ndarray | None, str]:
    """The first pose (T_cam_body) or None, with a one-line reason.

    ``check_swap`` (4 rotors): the ordering with front and rear exchanged is solved too; when its best
    plausible pose reprojects clearly better (:data:`SWAP_MARGIN_PX`), that pose is returned (it is the
    given ordering's pose turned by 180 degrees of yaw, so the hand-over never starts reversed).
    """
    T, why = _first_pose_checked(img_pts, obj_pts, K, max_tilt_deg, min_alt_m, max_alt_m, tie_px, check_swap)
    if T is None:
        return T, why
    img = np.asarray(img_pts, dtype=np.float64)
    if np.all(np.isfinite(img)) and img.shape[0] >= 3:
        err = reprojection_rms(T, img, obj_pts, K) if "exchanged" not in why else \
            reprojection_rms(T, img[SWAP_4], obj_pts, K)
        d = np.linalg.norm(img[:, None] - img[None], axis=2)[np.triu_indices(img.shape[0], 1)]
        lim = max(MAX_REPROJ_PX, MAX_REPROJ_FRAC * float(np.median(d)))
        if err > lim:
            return None, f"PnP pose rejected (reprojection {err:.1f} px > {lim:.1f} px: the blobs are not the frame)"
    return T, why


def _first_pose_checked(img_pts, obj_pts, K, max_tilt_deg, min_alt_m, max_alt_m, tie_px, check_swap):
    T, why, err = _first_pose(img_pts, obj_pts, K, max_tilt_deg, min_alt_m, max_alt_m, tie_px)
    img = np.asarray(img_pts, dtype=np.float64)
    if not check_swap or img.shape[0] != 4 or not np.all(np.isfinite(img)):
        return T, why
    Ts, why_s, err_s = _first_pose(img[SWAP_4], obj_pts, K, max_tilt_deg, min_alt_m, max_alt_m, tie_px)
    if T is None or Ts is None:
        # (when only the exchanged ordering is plausible, the evidence is too weak to turn the frame:
        # far away noise alone makes either ordering implausible now and then)
        return T, why
    d = np.linalg.norm(img[:, None] - img[None], axis=2)[np.triu_indices(4, 1)]
    good = max(MAX_REPROJ_PX, SWAP_GOOD_FRAC * float(np.median(d)))
    if err_s < err - max(SWAP_MARGIN_PX, err / 3.0) and err_s <= good:
        # the pose of the body with image point SWAP_4[i] as propeller i: the EKF predicts (and the
        # association then assigns) the propellers that way round from the next window on
        return Ts, f"{why_s}; front/rear exchanged (reprojection {err_s:.2f} px vs {err:.2f} px)"
    return T, why


def _first_pose(img_pts, obj_pts, K, max_tilt_deg, min_alt_m, max_alt_m, tie_px):
    """(T or None, reason, rms reprojection error px of T or inf)."""
    T, why = _first_pose_one(img_pts, obj_pts, K, max_tilt_deg, min_alt_m, max_alt_m, tie_px)
    if T is None:
        return None, why, math.inf
    return T, why, reprojection_rms(T, img_pts, obj_pts, K)


def reprojection_rms(T: np.ndarray, img_pts: np.ndarray, obj_pts: np.ndarray, K: np.ndarray) -> float:
    """RMS pixel distance between ``img_pts`` and the body points ``obj_pts`` projected with ``T`` (pinhole K)."""
    P = np.asarray(obj_pts, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    if np.any(P[:, 2] <= 1e-9):
        return math.inf
    uv = np.stack([K[0, 0] * P[:, 0] / P[:, 2] + K[0, 2], K[1, 1] * P[:, 1] / P[:, 2] + K[1, 2]], axis=1)
    return float(np.sqrt(np.mean(np.sum((uv - np.asarray(img_pts, dtype=np.float64)) ** 2, axis=1))))


def _first_pose_one(img_pts, obj_pts, K, max_tilt_deg, min_alt_m, max_alt_m, tie_px):
    cands = ippe_candidates(img_pts, obj_pts, K)
    if not cands:
        return None, "PnP failed"
    ok = [(T, e) for T, e in cands if plausible(T, max_tilt_deg, min_alt_m, max_alt_m)]
    if not ok:
        T, _ = cands[0]
        r, p, _ = np.degrees(euler_zyx_from_rot(T[:3, :3]))
        return None, f"PnP pose rejected (roll {r:.0f} deg, pitch {p:.0f} deg, z {T[2, 3]:.2f} m)"
    ok.sort(key=lambda c: c[1])
    if len(ok) == 1:
        return ok[0][0], "PnP (IPPE, one plausible solution)"
    (T1, e1), (T2, e2) = ok[0], ok[1]
    if e2 - e1 > tie_px + e1:
        return T1, "PnP (IPPE, lower reprojection error)"

    def tilt(T):
        return float(np.arccos(np.clip(T[2, 2], -1.0, 1.0)))

    return (T1 if tilt(T1) <= tilt(T2) else T2), "PnP (IPPE, tie settled by the more level solution)"


RIM_RATIO_RANGE = (0.75, 1.4)
"""First pose: each fitted rim radius over that propeller's disc radius projected with that pose must lie
here. A right pose gives ratios near 1; a disc cut by the image's edge, measured inward, gives a squeezed,
tilted pose whose far discs come out well below their rims."""


IN_VIEW_MARGIN = 0.5
"""First pose: every hub must project at least this many disc radii inside the image."""


def rims_match_pose(T: np.ndarray, rim_radii_px: np.ndarray, obj_pts: np.ndarray, K: np.ndarray,
                    prop_radius_m: float, ratio_range: tuple[float, float] = RIM_RATIO_RANGE,
                    image_size: tuple[int, int] | None = None) -> tuple[bool, str]:
    """Do the fitted rim radii fit the propeller discs of pose ``T``? ``(ok, one-line reason)``.

    Four blobs that are not four propellers (one disc split by k-means at the image's edge, a person,
    a lamp) give a pose whose discs would be far smaller or larger than the rims seen. Needs at least
    three fitted rims (else no verdict on the size). With ``image_size`` = (width, height), every
    hub of the pose must also lie :data:`IN_VIEW_MARGIN` disc radii inside the image: the centre of a
    disc mostly outside the image is not measured, and a first pose from it can be 180 deg off.
    """
    r = np.asarray(rim_radii_px, dtype=np.float64)
    P = np.asarray(obj_pts, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    if image_size is not None and prop_radius_m > 0 and np.all(P[:, 2] > 1e-3):
        w, h = image_size
        u = K[0, 0] * P[:, 0] / P[:, 2] + K[0, 2]
        v = K[1, 1] * P[:, 1] / P[:, 2] + K[1, 2]
        m = IN_VIEW_MARGIN * K[0, 0] * prop_radius_m / P[:, 2]
        if np.any((u < m) | (v < m) | (u > w - 1 - m) | (v > h - 1 - m)):
            return False, "a propeller of that pose is (mostly) outside the image: first pose postponed"
    ok = np.isfinite(r) & (P[:, 2] > 1e-3)
    if ok.sum() < 3 or not prop_radius_m > 0:
        return True, "rims not checked"
    expected = 0.5 * (K[0, 0] + K[1, 1]) * prop_radius_m / P[ok, 2]
    ratios = r[ok] / expected
    ratio = float(np.median(ratios))
    if not (ratio_range[0] <= ratio <= ratio_range[1]):
        return False, f"rims are {ratio:.1f}x the propeller discs at {float(np.median(P[:, 2])):.2f} m: not a quadrotor"
    worst = float(ratios[np.argmax(np.abs(np.log(ratios)))])
    if not (ratio_range[0] <= worst <= ratio_range[1]):
        return False, f"a rim is {worst:.2f}x its propeller's disc in that pose: first pose postponed"
    return True, f"rims {ratio:.2f}x the discs of that pose"


def iterative_pose(img_pts: np.ndarray, obj_pts: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """cv2.SOLVEPNP_ITERATIVE (the straightforward baseline)."""
    ok, rvec, tvec = cv2.solvePnP(np.asarray(obj_pts, dtype=np.float64), np.asarray(img_pts, dtype=np.float64),
                                  K, None, flags=cv2.SOLVEPNP_ITERATIVE)
    return _T(rvec, tvec) if ok else None


def position_from_spacing(img_pts: np.ndarray, rotor_body: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """Position of the rotor centre from >= 2 rotor centroids assumed level (range from their spread)."""
    ok = np.all(np.isfinite(img_pts), axis=1)
    if ok.sum() < 2:
        return None
    u = img_pts[ok]
    b = rotor_body[ok, :2]
    spread_px = float(np.mean(np.linalg.norm(u - u.mean(axis=0), axis=1)))
    spread_m = float(np.mean(np.linalg.norm(b - b.mean(axis=0), axis=1)))
    if spread_px <= 1e-6 or spread_m <= 0:
        return None
    f = 0.5 * (K[0, 0] + K[1, 1])
    z = f * spread_m / spread_px
    c = u.mean(axis=0)
    return np.array([(c[0] - K[0, 2]) * z / K[0, 0], (c[1] - K[1, 2]) * z / K[1, 1], z])


__all__ = ["ippe_candidates", "plausible", "first_pose", "reprojection_rms", "rims_match_pose", "SWAP_4", "iterative_pose", "position_from_spacing"]
