"""The rising-turntable forward model (seed §2, §6.2-6.3, Appendix A) and the screw decomposition.

A scenario ``S = (K, R, theta, gamma)`` places two views of one camera in the frame of the screw
that moves the camera: the screw axis is the z axis, the first optical centre is (1, 0, 0), and

    Pi_A = K R [I | -(1,0,0)^T],        Pi_B = Pi_A S(-gamma, -theta)            (seed §2)

with ``S(gamma, theta)`` the 4x4 rotation by ``theta`` about z followed by the translation
``gamma`` along z. The unit of length is the distance from either optical centre to the axis.
With ``H = [h1 h2 h3] = K R`` and ``l_ij = h_i x h_j`` the fundamental matrix is (Eq. 1-3)

    F   = F^A + F^S
    F^A = [sin(theta) h2 + gamma cos(theta) h3]_x
    F^S = (1 - cos theta)/|H| (l13 l12^T + l12 l13^T) + gamma sin(theta)/|H| (l13 l13^T + l23 l23^T)

and ``x_B^T F x_A = 0`` (checked numerically; see ../shared/seed/NOTES.md). Turntable motion is
``gamma = 0`` (Eq. 12-14); transfocal motion (the axis through the optical centre, §6.3) has its
own frame: ``Pi_A = K R [I | 0]``, ``Pi_B = Pi_A S(-1, -theta)``, and Eq. 15-17.

Everything is batched: K, R, theta, gamma broadcast over leading axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sfmcal.linalg import normalize, rotation_z, skew

_E1 = np.array([1.0, 0.0, 0.0])


# ----------------------------------------------------------------------------- the model
def screw_matrix(gamma, theta) -> np.ndarray:
    """The seed's 4x4 ``S(gamma, theta)``: rotation ``theta`` about z, translation ``gamma`` along z.

    gamma, theta: (...) -> (..., 4, 4)
    """
    gamma, theta = np.broadcast_arrays(np.asarray(gamma, float), np.asarray(theta, float))
    S = np.zeros(gamma.shape + (4, 4))
    S[..., :3, :3] = rotation_z(theta)
    S[..., 2, 3] = gamma
    S[..., 3, 3] = 1.0
    return S


def scenario_cameras(K, R, theta, gamma) -> tuple[np.ndarray, np.ndarray]:
    """Camera matrices ``(Pi_A, Pi_B)`` of a general/turntable scenario (seed §2).

    K, R: (..., 3, 3); theta, gamma: (...) -> two (..., 3, 4) arrays.
    """
    K = np.asarray(K, float)
    R = np.asarray(R, float)
    H = K @ R
    Pi_A = np.concatenate([H, -(H @ _E1)[..., None]], axis=-1)
    Pi_B = Pi_A @ screw_matrix(-np.asarray(gamma, float), -np.asarray(theta, float))
    return Pi_A, Pi_B


def transfocal_cameras(K, R, theta) -> tuple[np.ndarray, np.ndarray]:
    """Camera matrices of a transfocal scenario (seed §6.3): centres (0,0,0) and (0,0,1).

    K, R: (..., 3, 3); theta: (...) -> two (..., 3, 4) arrays.
    """
    H = np.asarray(K, float) @ np.asarray(R, float)
    Pi_A = np.concatenate([H, np.zeros(H.shape[:-1] + (1,))], axis=-1)
    theta = np.asarray(theta, float)
    Pi_B = Pi_A @ screw_matrix(-np.ones_like(theta), -theta)
    return Pi_A, Pi_B


def _columns(K, R):
    H = np.asarray(K, float) @ np.asarray(R, float)
    h1, h2, h3 = H[..., :, 0], H[..., :, 1], H[..., :, 2]
    det = np.linalg.det(H)
    return h1, h2, h3, det


def _outer(a, b):
    return a[..., :, None] * b[..., None, :]


def fundamental_parts(K, R, theta, gamma) -> tuple[np.ndarray, np.ndarray]:
    """``(F^A, F^S)`` of Eq. 2 and Eq. 3 (general motion; gamma = 0 gives Eq. 13-14).

    K, R: (..., 3, 3); theta, gamma: (...) -> two (..., 3, 3) arrays.
    """
    h1, h2, h3, det = _columns(K, R)
    theta = np.asarray(theta, float)[..., None]
    gamma = np.asarray(gamma, float)[..., None]
    FA = skew(np.sin(theta) * h2 + gamma * np.cos(theta) * h3)  # Eq. 2
    l12, l13, l23 = np.cross(h1, h2), np.cross(h1, h3), np.cross(h2, h3)
    c1 = ((1.0 - np.cos(theta)) / det[..., None])[..., None]
    c2 = ((gamma * np.sin(theta)) / det[..., None])[..., None]
    FS = c1 * (_outer(l13, l12) + _outer(l12, l13)) + c2 * (_outer(l13, l13) + _outer(l23, l23))  # Eq. 3
    return FA, FS


def fundamental_from_screw(K, R, theta, gamma) -> np.ndarray:
    """Eq. 1: ``F = F^A + F^S`` of the scenario ``(K, R, theta, gamma)``, so that ``x_B^T F x_A = 0``.

    For ``Pi_A = K R [I | -(1,0,0)^T]`` and ``Pi_B = Pi_A S(-gamma, -theta)``. Not normalised: the
    scale is the one the seed's algorithms (A-1 etc.) invert exactly.

    K, R: (..., 3, 3); theta, gamma: (...) -> (..., 3, 3)
    """
    FA, FS = fundamental_parts(K, R, theta, gamma)
    return FA + FS


def fundamental_turntable(K, R, theta) -> np.ndarray:
    """Eq. 12-14: the turntable case ``gamma = 0``. K, R: (..., 3, 3); theta: (...) -> (..., 3, 3)"""
    return fundamental_from_screw(K, R, theta, np.zeros_like(np.asarray(theta, float)))


def transfocal_parts(K, R, theta) -> tuple[np.ndarray, np.ndarray]:
    """``(F^A, F^S)`` of Eq. 16 and Eq. 17 (transfocal motion).

    K, R: (..., 3, 3); theta: (...) -> two (..., 3, 3) arrays.
    """
    h1, h2, h3, det = _columns(K, R)
    theta = np.asarray(theta, float)[..., None]
    FA = skew(h3 / np.tan(theta))  # Eq. 16
    l13, l23 = np.cross(h1, h3), np.cross(h2, h3)
    FS = (_outer(l13, l13) + _outer(l23, l23)) / det[..., None, None]  # Eq. 17
    return FA, FS


def fundamental_transfocal(K, R, theta) -> np.ndarray:
    """Eq. 15: ``F = F^A + F^S`` of a transfocal scenario. (..., 3, 3)"""
    FA, FS = transfocal_parts(K, R, theta)
    return FA + FS


def hin(K, R, theta) -> np.ndarray:
    """``hin(S)``: the infinite homography ``H^inf`` from view A to view B, det = 1.

    ``H^inf = G H^-1`` with ``H = K R`` and ``G = H Rz(-theta)`` the left 3x3 block of ``Pi_B``
    (Appendix A.2), i.e. ``K R Rz(-theta) R^T K^-1``. The same for all motion classes.
    K, R: (..., 3, 3); theta: (...) -> (..., 3, 3)
    """
    H = np.asarray(K, float) @ np.asarray(R, float)
    return H @ rotation_z(-np.asarray(theta, float)) @ np.linalg.inv(H)


def epipoles(K, R, theta, gamma) -> tuple[np.ndarray, np.ndarray]:
    """``(e_A, e_B)`` of Eq. 38 and Eq. 39 (not normalised).

    ``e_A`` is the image of B's centre in view A (``F e_A = 0``); ``e_B`` the image of A's centre in
    view B (``e_B^T F = 0``, the seed's "left epipole").
    K, R: (..., 3, 3); theta, gamma: (...) -> two (..., 3) arrays.
    """
    h1, h2, h3, _ = _columns(K, R)
    theta = np.asarray(theta, float)[..., None]
    gamma = np.asarray(gamma, float)[..., None]
    e_A = (np.cos(theta) - 1.0) * h1 + np.sin(theta) * h2 + gamma * h3  # Eq. 38
    e_B = (np.cos(theta) - 1.0) * h1 - np.sin(theta) * h2 - gamma * h3  # Eq. 39
    return e_A, e_B


# ---------------------------------------------------------------- Chasles' screw decomposition
@dataclass(frozen=True)
class ScrewDecomposition:
    """The screw (Chasles) form of the motion between two metric views of one camera.

    Attributes
    ----------
    K: (3, 3) the shared calibration, ``K[2, 2] = 1``.
    R: (3, 3) the "tilt" of the scenario: camera A is ``K R [I | -(1,0,0)^T]`` in the screw frame
       (``K R [I | 0]`` for transfocal motion).
    theta: rotation about the screw axis, in [0, pi] (transfocal: in (-pi, pi), its frame is fixed
       by B's centre being (0, 0, 1)).
    gamma: translation along the axis in units of the centre-to-axis distance (transfocal: 1).
    axis_direction: (3,) unit direction of the axis in the original world frame.
    axis_point: (3,) the point of the axis nearest to camera A's centre (original frame).
    distance: distance from camera A's centre to the axis (original units; 0 when transfocal).
    frame: (4, 4) ``T`` with ``P_original @ T ~ P_screw_frame``: maps screw-frame points to the
       original world frame (``X_orig = T X_screw``).
    motion_class: "no motion", "pure translation", "unifocal", "turntable", "transfocal" or "general".
    """

    K: np.ndarray
    R: np.ndarray
    theta: float
    gamma: float
    axis_direction: np.ndarray
    axis_point: np.ndarray
    distance: float
    frame: np.ndarray
    motion_class: str


def relative_motion(R_a, t_a, R_b, t_b) -> np.ndarray:
    """The 4x4 rigid motion ``D`` with ``K[R_b | t_b] = K[R_a | t_a] D``.

    ``D = [[R_a^T R_b, R_a^T (t_b - t_a)], [0, 1]]``. (3,3),(3,),(3,3),(3,) -> (4, 4)
    """
    D = np.eye(4)
    D[:3, :3] = R_a.T @ R_b
    D[:3, 3] = R_a.T @ (np.asarray(t_b, float) - np.asarray(t_a, float))
    return D


def _rotation_angle(Rd: np.ndarray) -> tuple[float, np.ndarray, float]:
    """Angle alpha in [0, pi] of the rotation Rd (3, 3), with its unnormalised axis 2 sin(alpha) w
    (3,) and sin(alpha)."""
    w_unnorm = np.array([Rd[2, 1] - Rd[1, 2], Rd[0, 2] - Rd[2, 0], Rd[1, 0] - Rd[0, 1]])
    cos_a = np.clip((np.trace(Rd) - 1.0) / 2.0, -1.0, 1.0)
    sin_a = 0.5 * np.linalg.norm(w_unnorm)
    return np.arctan2(sin_a, cos_a), w_unnorm, sin_a


def _rotation_axis(Rd: np.ndarray, alpha: float, w_unnorm: np.ndarray, sin_a: float) -> np.ndarray:
    """Unit axis w (3,) of the rotation Rd by alpha > 0 (at alpha = pi: the eigenvector of eigenvalue 1)."""
    if np.pi - alpha < 1e-6:
        # theta = pi: the axis is the eigenvector of eigenvalue 1.
        vals, vecs = np.linalg.eig(Rd)
        w = np.real(vecs[:, np.argmin(np.abs(vals - 1.0))])
        return normalize(w)
    return w_unnorm / (2.0 * sin_a)


def _axis_foot(Rd: np.ndarray, td: np.ndarray, w: np.ndarray, C_a: np.ndarray):
    """The screw axis of the motion (Rd, td) about w: tau, the translation along w; foot (3,), the
    point of the axis nearest to C_a; radial = C_a - foot (3,); d = |radial|."""
    tau = float(td @ w)  # translation along w
    # A point p on the axis: (I - Rd) p = td - tau w, solved in the plane perpendicular to w.
    p = np.linalg.lstsq(np.eye(3) - Rd, td - tau * w, rcond=None)[0]
    p = p - (p @ w) * w
    foot = p + ((C_a - p) @ w) * w  # the point of the axis nearest to C_a
    radial = C_a - foot
    return tau, foot, radial, float(np.linalg.norm(radial))


def _transfocal_frame(K, R_a, R_b, t_b, C_a, alpha: float, w: np.ndarray) -> ScrewDecomposition:
    """§6.3: the transfocal frame, origin at C_a, z axis along the motion so that B's centre is
    (0, 0, 1)."""
    C_b = -R_b.T @ t_b
    zt = normalize(C_b - C_a)
    x = normalize(np.cross(zt, np.array([1.0, 0.0, 0.0])))
    if np.linalg.norm(np.cross(zt, np.array([1.0, 0.0, 0.0]))) < 1e-3:
        x = normalize(np.cross(zt, np.array([0.0, 1.0, 0.0])))
    y = np.cross(zt, x)
    B = np.stack([x, y, zt], axis=1)
    s = float(np.linalg.norm(C_b - C_a))
    T = np.eye(4)
    T[:3, :3] = s * B
    T[:3, 3] = C_a
    # rotation about +zt: Rd rotates by alpha about w; zt = +-w
    theta = float(alpha) if (zt @ w) < 0 else -float(alpha)
    R = R_a @ B
    return ScrewDecomposition(K, R, theta, 1.0, zt, C_a, 0.0, T, "transfocal")


def _screw_frame(K, R_a, alpha: float, z: np.ndarray, foot: np.ndarray, radial: np.ndarray, d: float, tau: float,
                 tol: float) -> ScrewDecomposition:
    """§2, App. A: the screw frame, z along the axis, origin at its foot, x towards C_a, the
    centre-to-axis distance d as the unit; gamma = tau / d (0: turntable)."""
    u = radial / d
    v = np.cross(z, u)
    B = np.stack([u, v, z], axis=1)  # screw frame axes in world coordinates (right-handed)
    T = np.eye(4)
    T[:3, :3] = d * B
    T[:3, 3] = foot
    gamma = float(tau / d)
    cls = "general" if abs(gamma) > tol else "turntable"
    R = R_a @ B
    return ScrewDecomposition(K, R, float(alpha), gamma, z, foot, d, T, cls)


def screw_decomposition(K, R_a, t_a, R_b, t_b, tol: float = 1e-9) -> ScrewDecomposition:
    """Chasles' decomposition of two metric cameras ``K[R_a|t_a]``, ``K[R_b|t_b]`` into a scenario.

    Returns the scenario and the change of world frame ``T`` such that, in the screw frame,
    ``K[R_a|t_a] T ~ K R [I | -(1,0,0)^T]`` and ``K[R_b|t_b] T ~ Pi_A S(-gamma, -theta)`` (general
    and turntable motion; up to the overall scale of the frame, which makes the centre-to-axis
    distance 1), or the transfocal frame of §6.3. So any camera pair can be turned into a
    scenario whose ``fundamental_from_screw`` is the pair's F.

    K: (3,3); R_a, R_b: (3,3) world-to-camera rotations; t_a, t_b: (3,).
    ``tol`` (relative) decides whether theta, gamma or the centre-to-axis distance is zero.
    The steps: the relative motion's rotation angle and axis (:func:`_rotation_angle`,
    :func:`_rotation_axis`), the axis' foot (:func:`_axis_foot`), then the frame
    (:func:`_transfocal_frame` or :func:`_screw_frame`).
    """
    K = np.asarray(K, float) / K[2, 2]
    R_a, R_b = np.asarray(R_a, float), np.asarray(R_b, float)
    t_a, t_b = np.asarray(t_a, float), np.asarray(t_b, float)
    D = relative_motion(R_a, t_a, R_b, t_b)
    Rd, td = D[:3, :3], D[:3, 3]
    C_a = -R_a.T @ t_a
    scale = max(1.0, np.linalg.norm(C_a), np.linalg.norm(td))
    alpha, w_unnorm, sin_a = _rotation_angle(Rd)  # rotation by alpha about w
    if alpha < tol:
        # No rotation: pure translation or no motion. The screw axis is parallel to td.
        if np.linalg.norm(td) < tol * scale:
            cls = "no motion"
        else:
            cls = "pure translation"
        w = normalize(td) if np.linalg.norm(td) > 0 else np.array([0.0, 0.0, 1.0])
        return ScrewDecomposition(K, R_a, 0.0, float(np.linalg.norm(td)), w, C_a, np.inf, np.eye(4), cls)
    w = _rotation_axis(Rd, alpha, w_unnorm, sin_a)
    # D rotates by +alpha about w; the seed's Pi_B = Pi_A S(-gamma, -theta) means the scene moves
    # by S(-gamma, -theta): rotation -theta about +z. Take +z = -w so that theta = alpha in [0, pi].
    z = -w
    tau, foot, radial, d = _axis_foot(Rd, td, w, C_a)
    # S(-gamma, -theta) translates the scene by -gamma along +z; D translates it by tau along
    # w = -z, i.e. by -tau along +z. Hence gamma = tau, in units of the centre-to-axis distance d.
    if d < tol * scale:
        # Transfocal (§6.3) or unifocal: the axis passes through the optical centre.
        if abs(tau) < tol * scale:
            cls = "unifocal"
            return ScrewDecomposition(K, R_a, float(alpha), 0.0, z, foot, 0.0, np.eye(4), cls)
        return _transfocal_frame(K, R_a, R_b, t_b, C_a, alpha, w)
    return _screw_frame(K, R_a, alpha, z, foot, radial, d, tau, tol)
