"""Classifying a pairwise camera motion (seed §6.1, §6.4, Table 1, Table 2, Theorem 1).

Theorem 1: for two views of one camera (theta not a multiple of pi), exactly one holds —

====================  =============================================  ==================
class                 test (Table 2)                                 needs
====================  =============================================  ==================
"no motion"           the homography between the views is I          H
"unifocal"            a homography exists and is not I               H
"pure translation"    F is antisymmetric: ``F^S = 0``                F
"transfocal"          ``F^S != 0`` and ``F^S e = 0``                 F
"turntable"           ``F^S e != 0`` and ``det F^S = 0``              F
"general"             ``det F^S != 0``                               F
====================  =============================================  ==================

with ``F^S = (F + F^T)/2`` and ``e^T F = 0``. The tests are scale-free ratios here:

* ``translation_ratio = ||F^S||_F / ||F||_F``                         (0 for pure translation)
* ``transfocal_ratio = ||F^S e|| / ||F^S||_2`` with ``||e|| = 1``      (0 for transfocal)
* ``turntable_ratio  = min|eig F^S| / max|eig F^S|``                  (0 for turntable)
* ``identity_distance = ||H/h - I||_F / sqrt(3)`` with h the real cube root of det H (0 for no motion)

Symmetry of F is preserved by a common change of image coordinates (``T^-T F T^-1``), so the
classes do not depend on the coordinates, but the ratios' numbers do; pass ``image_size`` to
measure them in normalised coordinates (centre at the origin, half the longer side = 1), as the
thresholds assume. Exact (noiseless) matrices use :data:`EXACT_TOLERANCES` (and the calibrator
its own strict ``CALIBRATION_MOTION_TOLERANCES`` on projective cameras); the looser
:data:`ESTIMATED_TOLERANCES` of an earlier threshold study on noisy matrices are kept for that
study only — fixed thresholds on matrix entries cannot know a pair's noise or its number of
matches, so the pipeline no longer uses them (with them, all 18 neighbouring pairs of the
templeRing views, turntable steps of ~7.7 degrees, were called pure translations).

**Classes of estimated motions are decided on the data, not by thresholds**
(:func:`select_motion_class`). Every class of Theorem 1 is a model of the matches with its own
number k of parameters (HZ 2nd ed. §9.3: pure translation F = [e]_x, 2 dof, §9.3.1; planar /
turntable motion, det F^S = 0, 6 dof, §9.3.2 and the seed's Eq. 12-14; transfocal F e = 0 =
e^T F, both epipoles one point, 5 dof, the seed's Eq. 15-17; general F, 7 dof, §9.2.4;
no motion H = I, 0; a homography, 8). Each constrained F is fitted to the pair's F inliers by
least squares on the Sampson residual (HZ §11.4.3) over a parametrisation that satisfies its
constraint exactly (:func:`fit_constrained_fundamental`), and the class of lowest Torr GRIC
(:func:`gric`, with the pair's noise sigma estimated from the data) wins: a
special class only when the data cannot tell it from the general F at that noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sfmcal.epipolar import normalizing_transform as _isotropic_transform, sampson_distance, \
    lmder, sampson_parts, transfer_distance
from sfmcal.linalg import frobenius_normalize, homogeneous, left_null_vector, normalize, \
    rotation_about_axis, skew, unskew

CLASSES = ("no motion", "pure translation", "unifocal", "turntable", "transfocal", "general")


@dataclass(frozen=True)
class MotionTolerances:
    """Thresholds on the ratios of the module docstring (below the threshold = zero)."""

    identity: float
    translation: float
    transfocal: float
    turntable: float


#: For matrices computed from exact cameras (double precision).
EXACT_TOLERANCES = MotionTolerances(identity=1e-9, translation=1e-9, transfocal=1e-9, turntable=1e-9)
#: Thresholds measured on matrices estimated with about 1 px of noise (docs/MOTION_CLASSES.md,
#: "The threshold study"); superseded for estimated matrices by :func:`select_motion_class`.
ESTIMATED_TOLERANCES = MotionTolerances(identity=5e-3, translation=0.025, transfocal=0.08, turntable=0.03)


def image_normalising_transform(image_size) -> np.ndarray:
    """T (3, 3) taking pixels to coordinates with the image centre at 0 and half the longer side 1.

    image_size: (w, h). Fixed by the image, not by the points (unlike Hartley's
    :func:`sfmcal.epipolar.normalizing_transform`, which whitens a point set)."""
    w, h = (float(v) for v in image_size)
    s = 2.0 / max(w, h)
    return np.array([[s, 0.0, -s * (w - 1) / 2.0], [0.0, s, -s * (h - 1) / 2.0], [0.0, 0.0, 1.0]])


def normalised_cameras(cameras: np.ndarray, image_size) -> tuple[np.ndarray, np.ndarray]:
    """Cameras (n, 3, 4) in the coordinates of :func:`image_normalising_transform` T, each scaled
    to unit Frobenius norm. NaN rows (unregistered views) stay NaN, without dividing their zero
    rows by a zero norm (numpy's RuntimeWarning reached the user's terminal). Returns (cameras, T)."""
    cameras = np.asarray(cameras, float)
    T = image_normalising_transform(image_size)
    reg = np.all(np.isfinite(cameras), axis=(1, 2))
    cams = np.einsum("ij,njk->nik", T, np.where(reg[:, None, None], cameras, 0.0))
    norm = np.linalg.norm(cams, axis=(1, 2), keepdims=True)
    return np.where(reg[:, None, None], cams / np.where(norm > 0, norm, 1.0), np.nan), T


def motion_ratios(F: np.ndarray | None = None, H: np.ndarray | None = None, image_size=None) -> dict:
    """The scale-free test quantities of Table 2 for F (3, 3) or H (3, 3). Returns a dict of floats."""
    T = None if image_size is None else image_normalising_transform(image_size)
    if H is not None:
        H = np.asarray(H, float)
        if T is not None:
            H = T @ H @ np.linalg.inv(T)
        d = np.linalg.det(H)
        if not np.isfinite(d) or abs(d) < 1e-300:
            raise ValueError("H must be an invertible 3x3 homography")
        Hn = H / np.cbrt(d)
        return {"identity_distance": float(np.linalg.norm(Hn - np.eye(3)) / np.sqrt(3.0))}
    F = np.asarray(F, float)
    if T is not None:
        Ti = np.linalg.inv(T)
        F = Ti.T @ F @ Ti
    F = F / np.linalg.norm(F)
    FS = 0.5 * (F + F.T)
    e = left_null_vector(F)
    ev = np.abs(np.linalg.eigvalsh(FS))
    nFS = float(ev.max())
    return {
        "translation_ratio": float(np.linalg.norm(FS)),
        "transfocal_ratio": float(np.linalg.norm(FS @ e) / nFS) if nFS > 0 else 0.0,
        "turntable_ratio": float(ev.min() / nFS) if nFS > 0 else 0.0,
    }


def classify_motion(F: np.ndarray | None = None, H: np.ndarray | None = None, *,
                    image_size=None, tolerances: MotionTolerances | None = None) -> str:
    """The motion class of Theorem 1 from a fundamental matrix F or a homography H (one of them).

    F: (3, 3) with ``x_B^T F x_A = 0``; H: (3, 3) mapping view A to view B (when the views are
    related by a homography, F does not exist: Lemma 1). ``image_size = (w, h)`` measures the
    tests in normalised image coordinates. ``tolerances``: default :data:`EXACT_TOLERANCES`;
    use :data:`ESTIMATED_TOLERANCES` for matrices estimated from noisy matches.
    Returns one of ``"no motion"``, ``"pure translation"``, ``"unifocal"``, ``"turntable"``,
    ``"transfocal"``, ``"general"``.
    """
    from sfmcal.errors import ArgumentTypeError, check_array, check_image_size

    if (F is None) == (H is None):
        raise ValueError("classify_motion takes exactly one of F or H")
    if F is not None:
        F = check_array("F", F, (3, 3))
        if not np.any(F):
            raise ValueError("F must not be the zero matrix")
    else:
        H = check_array("H", H, (3, 3))
    if image_size is not None:
        check_image_size(image_size)
    if tolerances is not None and not isinstance(tolerances, MotionTolerances):
        raise ArgumentTypeError(f"tolerances must be a MotionTolerances or None, got {type(tolerances).__name__}")
    tol = EXACT_TOLERANCES if tolerances is None else tolerances
    r = motion_ratios(F=F, H=H, image_size=image_size)
    if H is not None:  # Theorem 1 (i)-(ii)
        return "no motion" if r["identity_distance"] < tol.identity else "unifocal"
    if r["translation_ratio"] < tol.translation:  # (iii)
        return "pure translation"
    if r["transfocal_ratio"] < tol.transfocal:  # (iv)
        return "transfocal"
    if r["turntable_ratio"] < tol.turntable:  # (v)
        return "turntable"
    return "general"  # (vi)


# ----------------------------------------------------------------------------- model selection

#: GRIC's dimension of the data (two image points) and its robust cap (Torr 1998)
GRIC_R = 4.0
GRIC_LAMBDA3 = 2.0


def gric(sq_errors: np.ndarray, sigma: float, d: int, k: int) -> float:
    """Torr's GRIC of a model of dimension ``d`` with ``k`` parameters (lower is better).

    ``GRIC = sum_i min(e_i^2 / sigma^2, lambda3 (r - d)) + lambda1 d n + lambda2 k`` with r = 4,
    lambda1 = log r, lambda2 = log(r n), lambda3 = 2 (Torr, "An assessment of information
    criteria for motion model selection", CVPR 1997). F: d = 3, k = 7; H: d = 2, k = 8.
    sq_errors: (n,) squared geometric errors (px^2); sigma: noise (px).
    """
    e = np.asarray(sq_errors, float)
    n = len(e)
    rho = np.minimum(np.nan_to_num(e / sigma**2, nan=np.inf), GRIC_LAMBDA3 * (GRIC_R - d))
    return float(rho.sum() + np.log(GRIC_R) * d * n + np.log(GRIC_R * n) * k)


#: Parameters k of each class as a model of two-view matches. The F classes are 3-dimensional
#: varieties of the 4-D correspondence space (d = 3), the H classes 2-dimensional (d = 2):
#: pure translation F = [e]_x (HZ §9.3.1, 2 dof); transfocal F e = e^T F = 0 (seed Eq. 15, 5);
#: turntable det F^S = det F = 0 (HZ §9.3.2, seed Eq. 12, 6); general F (HZ §9.2.4, 7);
#: no motion H = I (0); any other homography (8).
F_CLASS_PARAMETERS = {"pure translation": 2, "transfocal": 5, "turntable": 6, "general": 7}
H_CLASS_PARAMETERS = {"no motion": 0, "unifocal": 8}


@dataclass
class MotionSelection:
    """The class chosen on the data and what it was chosen from.

    motion_class: one of :data:`CLASSES`; gric: ``{class: GRIC}`` of the candidates (lower is
    better); F: ``{class: (3, 3)}`` the fitted F of each F class (pixels, ||F||_F = 1; empty
    for the H classes); sigma: the noise (px) GRIC used.
    """

    motion_class: str
    gric: dict
    F: dict = field(default_factory=dict)
    sigma: float = float("nan")


def _common_transform(x_a: np.ndarray, x_b: np.ndarray) -> np.ndarray:
    """ONE isotropic normalisation T (HZ §4.4.4) of both images' points (2N, 2) -> (3, 3).

    The classes are properties of the symmetric part of F, which survives only a change of
    coordinates common to both images (``T^-T F T^-1``), so the two views share T.
    """
    return _isotropic_transform(np.concatenate([x_a, x_b], axis=0))


def _translation_F(p: np.ndarray) -> np.ndarray:
    """Pure translation: ``F = [e]_x`` with p = e (..., 3) (HZ Eq. 9.7). -> (..., 3, 3)"""
    return skew(p)


def _transfocal_F(p: np.ndarray, U0: np.ndarray) -> np.ndarray:
    """Transfocal: ``F = U [[A, 0], [0, 0]] U^T`` with U = U0 exp([w]_x) orthogonal; the third
    column of U is the common epipole e, so F e = 0 and e^T F = 0. p = (w (3), A (4)), (..., 7)
    -> (..., 3, 3) (one parameter vector or a stack of them, the same values either way)."""
    w = p[..., :3]
    U = U0 @ rotation_about_axis(w, np.sqrt(np.sum(w * w, axis=-1)))
    B = np.zeros(p.shape[:-1] + (3, 3))
    B[..., :2, :2] = p[..., 3:7].reshape(p.shape[:-1] + (2, 2))
    return U @ B @ np.swapaxes(U, -1, -2)


def _turntable_F(p: np.ndarray) -> np.ndarray:
    """Turntable: ``F = (p q^T + q p^T)/2 + [p x b]_x`` with p = (p, q, b), (..., 9). -> (..., 3, 3)

    Any rank-2 indefinite symmetric part is ``sym(p q^T)`` (a real line pair: the seed's Eq. 14,
    ``l13 l12^T + l12 l13^T``; HZ §9.3.2's ``l_s l_h^T + l_h l_s^T``), so det F^S = 0; and
    ``det(S + [a]_x) = det S + a^T S a = (a.p)(a.q)`` for such S, so a = p x b keeps det F = 0.
    """
    u, v, b = p[..., 0:3], p[..., 3:6], p[..., 6:9]
    a = np.stack([u[..., 1] * b[..., 2] - u[..., 2] * b[..., 1], u[..., 2] * b[..., 0] - u[..., 0] * b[..., 2],
                  u[..., 0] * b[..., 1] - u[..., 1] * b[..., 0]], axis=-1)  # u x b
    uv = u[..., :, None] * v[..., None, :]
    return 0.5 * (uv + np.swapaxes(uv, -1, -2)) + skew(a)


def _sampson_jacobian(parts: tuple, ua: np.ndarray, ub: np.ndarray) -> np.ndarray:
    """d r_i / d F of the signed Sampson residuals ``r = x_b^T F x_a / sqrt(den)`` (HZ Eq. 11.9).

    parts: :func:`sfmcal.epipolar.sampson_parts` of F (3, 3) on ua, ub (N, 3) homogeneous
    pixels (the residual at the same F computed them) -> (N, 9), row-major F.
    """
    Fa, Fb, num, den = parts
    # d den / d F_jk = 2 (F x_a)_j x_a,k [j < 2] + 2 (F^T x_b)_k x_b,j [k < 2]
    ga = np.zeros_like(Fa)
    ga[:, :2] = Fa[:, :2]
    gb = np.zeros_like(Fb)
    gb[:, :2] = Fb[:, :2]
    dden = 2.0 * (ga[:, :, None] * ua[:, None, :] + ub[:, :, None] * gb[:, None, :])
    dnum = ub[:, :, None] * ua[:, None, :]
    J = dnum / np.sqrt(den)[:, None, None] - 0.5 * (num / den**1.5)[:, None, None] * dden
    return J.reshape(len(ua), 9)


_FLOAT_MAX = float(np.finfo(float).max)


def _finite(x: np.ndarray, nan: float) -> np.ndarray:
    """``np.nan_to_num(x, nan=nan)`` (infinities to the largest finite floats) in two array
    operations instead of its dozen (it was a fifth of the fits' time). -> a new array"""
    x = np.clip(x, -_FLOAT_MAX, _FLOAT_MAX)
    x[np.isnan(x)] = nan
    return x


def _fit(model, p0: np.ndarray, T: np.ndarray, x_a: np.ndarray, x_b: np.ndarray) -> np.ndarray:
    """Sampson least squares (HZ §11.4.3) of ``F = T^T model(p) T`` in pixels; -> F (3, 3), ||F|| = 1.

    Levenberg-Marquardt (MINPACK lmder, Moré 1978) with the Jacobian ``dr/dF dF/dp``: dr/dF
    analytic (:func:`_sampson_jacobian`), dF/dp by forward differences of the (cheap)
    parametrisation, evaluated on all the shifted parameter vectors at once. lmder is called
    through :func:`sfmcal.epipolar.lmder` (``least_squares(method="lm")``'s default tolerances,
    scaling by the Jacobian's column norms), without least_squares' wrappers and its extra Jacobian at the
    solution; the residual's pieces at a point are kept for the Jacobian there. Together half
    the fits' time (templeRing's 279 fits: 2.5 -> 1.1 s CPU). The minimum is least_squares'
    to its ftol (``tests/test_motion_selection.py``), not bit for bit; neither is bit-reproducible
    between calls on copies of the same data (the GRIC of a fitted class moved by up to 1e-6
    relative between two calls with least_squares, ~1e-7 with this; cause not found).
    Raises ValueError with fewer matches than parameters (as least_squares did).
    """
    if len(x_a) < len(p0):
        raise ValueError(f"{len(x_a)} matches cannot determine {len(p0)} parameters")
    ua, ub = homogeneous(x_a), homogeneous(x_b)
    scale = np.linalg.norm(model(p0))
    unit = np.eye(len(p0))
    last: dict = {}

    def F_of(p):
        return T.T @ (model(p) / scale) @ T

    def at(p):
        """(F, sampson_parts) at p, computed once per point."""
        key = p.tobytes()
        if last.get("key") != key:
            F = F_of(p)
            last.update(key=key, F=F, parts=sampson_parts(F, ua, ub))
        return last["F"], last["parts"]

    def residuals(p):
        _, (_, _, num, den) = at(p)
        with np.errstate(divide="ignore", invalid="ignore"):
            return _finite(num / np.sqrt(den), 1e6)

    def jacobian(p):
        if last.get("J_key") != p.tobytes():  # leastsq's shape check and lmder's first call share one
            (F0, parts), h = at(p), 1e-7 * max(1.0, float(np.linalg.norm(p)))
            dF = ((F_of(p + h * unit) - F0).reshape(len(p), 9) / h).T  # forward differences, all at once
            last["J_key"], last["J"] = p.tobytes(), _finite(_sampson_jacobian(parts, ua, ub) @ dF, 0.0)
        return last["J"].copy()

    x, _ = lmder(residuals, jacobian, p0)
    return frobenius_normalize(F_of(x))


def fit_constrained_fundamental(motion_class: str, x_a: np.ndarray, x_b: np.ndarray,
                                F0: np.ndarray | None = None) -> np.ndarray:
    """The F of ``motion_class`` closest to the matches: least squares on the Sampson residuals.

    motion_class: "pure translation", "transfocal" or "turntable" (a parametrisation that
    satisfies the class's constraint exactly, see :data:`F_CLASS_PARAMETERS`);
    x_a, x_b: (N, 2) pixel matches (inliers), N >= 9, ``x_b^T F x_a = 0``;
    F0: (3, 3) a general F of the pair to start from (needed for "transfocal" and "turntable").
    Returns F (3, 3) in pixels, ||F||_F = 1.
    """
    x_a = np.asarray(x_a, float)
    x_b = np.asarray(x_b, float)
    T = _common_transform(x_a, x_b)
    Ti = np.linalg.inv(T)
    if motion_class == "pure translation":
        # linear start: x_b^T [e]_x x_a = e . (x_a x x_b), the smallest right singular vector
        c = np.cross(homogeneous(x_a) @ T.T, homogeneous(x_b) @ T.T)
        e0 = np.linalg.svd(c, full_matrices=False)[2][-1]
        return _fit(_translation_F, e0, T, x_a, x_b)
    if F0 is None:
        raise ValueError(f"fitting a {motion_class} F needs a general F0 to start from")
    G = frobenius_normalize(Ti.T @ np.asarray(F0, float) @ Ti)  # F0 in the common frame
    if motion_class == "transfocal":
        e_r, e_l = normalize(np.linalg.svd(G)[2][-1]), left_null_vector(G)
        e = normalize(e_r + np.sign(e_r @ e_l or 1.0) * e_l)  # the mean of the two epipoles
        U0 = np.linalg.svd(np.eye(3) - np.outer(e, e))[0]  # columns: e^perp basis, then +-e
        U0 = U0 if np.linalg.det(U0) > 0 else U0 * np.array([1.0, 1.0, -1.0])
        A0 = (U0.T @ G @ U0)[:2, :2]
        return _fit(lambda p: _transfocal_F(p, U0), np.r_[0.0, 0.0, 0.0, A0.ravel()], T, x_a, x_b)
    if motion_class == "turntable":
        return _fit(_turntable_F, _turntable_start(G), T, x_a, x_b)
    raise ValueError(f"no constrained fit for motion class {motion_class!r}")


def _turntable_start(G: np.ndarray) -> np.ndarray:
    """(p, q, b) (9,) of :func:`_turntable_F` near G (3, 3): the rank-2 part of G^S written as
    sym(p q^T) (its two largest-magnitude eigenvalues, given opposite signs if they have the
    same), and b with p x b the part of G^A's vector orthogonal to the one of p, q nearer to it."""
    lam, V = np.linalg.eigh(0.5 * (G + G.T))
    order = np.argsort(-np.abs(lam))
    (l1, l2), (u1, u2) = lam[order[:2]], V[:, order[:2]].T
    if l1 * l2 >= 0:  # definite (or rank < 2): the nearest line pair is not close; start anyway
        l2 = -np.sign(l1) * max(abs(l2), 1e-3 * abs(l1))
    (lp, up), (lm, um) = sorted([(l1, u1), (l2, u2)], key=lambda t: -t[0])
    p = np.sqrt(lp) * up + np.sqrt(-lm) * um
    q = np.sqrt(lp) * up - np.sqrt(-lm) * um
    a = unskew(G)
    if abs(normalize(q) @ a) < abs(normalize(p) @ a):
        p, q = q, p
    a_perp = a - (normalize(p) @ a) * normalize(p)
    b = np.cross(a_perp, p) / (p @ p)
    return np.r_[p, q, b]


def select_motion_class(x_a: np.ndarray, x_b: np.ndarray, sigma: float, *, F: np.ndarray | None = None,
                        H: np.ndarray | None = None, inliers: np.ndarray | None = None) -> MotionSelection:
    """The class of Theorem 1 the matches support, by Torr's GRIC over the classes as models.

    x_a, x_b: (N, 2) the pair's putative matches (pixels); sigma: the noise (px) per image
    coordinate, estimated from the data (e.g. ``1.4826 median |Sampson residual|``);
    F: (3, 3) the pair's general F (Sampson-refined on its inliers) — then the F classes of
    :data:`F_CLASS_PARAMETERS` compete: each constrained F is fitted to the ``inliers`` (N,)
    bool (default all) by :func:`fit_constrained_fundamental`, and its GRIC (d = 3, squared
    Sampson errors of all N matches, each capped at lambda3 (r - d) = 2) is compared; or
    H: (3, 3) the pair's homography — then "no motion" (H = I) against "unifocal" (H; d = 2,
    e^2 = half the squared symmetric transfer distance, HZ Eq. 4.7).
    The lowest GRIC wins (ties to fewer parameters): with k parameters a model pays
    ``log(4 N)`` per parameter, so a constrained class wins only if its extra squared error,
    in units of sigma^2, is below ``log(4 N)`` times the parameters it saves.
    """
    if (F is None) == (H is None):
        raise ValueError("select_motion_class takes exactly one of F or H")
    x_a = np.asarray(x_a, float)
    x_b = np.asarray(x_b, float)
    if H is not None:
        H = np.asarray(H, float)
        g = {"no motion": gric(0.5 * transfer_distance(np.eye(3), x_a, x_b) ** 2, sigma, 2, 0),
             "unifocal": gric(0.5 * transfer_distance(H, x_a, x_b) ** 2, sigma, 2, 8)}
        return MotionSelection(min(g, key=lambda c: (g[c], H_CLASS_PARAMETERS[c])), g, {}, float(sigma))
    inl = np.ones(len(x_a), bool) if inliers is None else np.asarray(inliers, bool)
    Fs = {"general": frobenius_normalize(np.asarray(F, float))}
    for cls in ("pure translation", "transfocal", "turntable"):
        try:
            Fs[cls] = fit_constrained_fundamental(cls, x_a[inl], x_b[inl], F0=Fs["general"])
        except (np.linalg.LinAlgError, ValueError):
            continue  # a fit that cannot be made is a model the data do not support
    g = {c: gric(sampson_distance(Fc, x_a, x_b) ** 2, sigma, 3, F_CLASS_PARAMETERS[c]) for c, Fc in Fs.items()}
    best = min(g, key=lambda c: (g[c], F_CLASS_PARAMETERS[c]))
    return MotionSelection(best, g, Fs, float(sigma))
