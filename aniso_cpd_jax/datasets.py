"""Shapes the package generates itself (no data files, no downloads) and synthetic test problems.

All generators are plain NumPy with an explicit ``seed`` and return float64 arrays.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = [
    "fibonacci_sphere",
    "blob",
    "torus",
    "fish2d",
    "make_shape",
    "random_rotation",
    "rotation_from_euler",
    "rotation_about_axis",
    "smooth_deformation",
    "anisotropic_noise",
    "SyntheticCase",
    "synthetic_case",
    "HeteroscedasticCase",
    "heteroscedastic_case",
    "random_ellipsoids",
    "depth_sensor_covariances",
    "ShapeFamily",
    "shape_family",
    "HandCase",
    "hand2d",
    "articulated_case",
]


def fibonacci_sphere(n: int) -> np.ndarray:
    """n nearly uniform points on the unit sphere."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1.0 - 2.0 * i / n)
    theta = np.pi * (1.0 + 5.0**0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)


def blob(n: int, seed: int = 0, bumps: int = 6, amplitude: float = 0.25) -> np.ndarray:
    """A smooth bumpy closed surface ("potato"): a sphere with radial bumps, then stretched.

    Deterministic for a given seed; a 3-D shape with no symmetry, good for registration tests.
    """
    rng = np.random.default_rng(seed)
    S = fibonacci_sphere(n)
    centers = fibonacci_sphere(bumps) @ random_rotation(3, rng).T
    r = 1.0 + amplitude * np.sum(
        rng.uniform(0.5, 1.0, bumps)[None, :]
        * np.exp(-np.sum((S[:, None, :] - centers[None]) ** 2, -1) / 0.3),
        axis=1)
    P = S * r[:, None]
    return P * np.array([1.4, 1.0, 0.7])


def torus(n: int, R: float = 1.0, r: float = 0.35) -> np.ndarray:
    """n points on a torus (golden-angle sampling in both angles)."""
    i = np.arange(n) + 0.5
    u = 2 * np.pi * i / n
    v = 2 * np.pi * ((i * (5.0**0.5 - 1) / 2) % 1.0)
    return np.stack([(R + r * np.cos(v)) * np.cos(u), (R + r * np.cos(v)) * np.sin(u), r * np.sin(v)], 1)


def fish2d(n: int = 100) -> np.ndarray:
    """A closed 2-D fish-like outline (body plus tail), n points."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    x = np.cos(t) - 0.3 * np.cos(2 * t)
    y = 0.5 * np.sin(t) * (1 + 0.4 * np.cos(t)) + 0.15 * np.sin(3 * t)
    return np.stack([x, y], axis=1)


def make_shape(kind: str = "blob", n: int = 500, seed: int = 0) -> np.ndarray:
    """Named generated shape: "blob" (3-D), "sphere" (3-D), "torus" (3-D) or "fish" (2-D)."""
    if kind == "blob":
        return blob(n, seed)
    if kind == "sphere":
        return fibonacci_sphere(n)
    if kind == "torus":
        return torus(n)
    if kind == "fish":
        return fish2d(n)
    raise ValueError(f"kind: unknown shape {kind!r}")


def random_rotation(d: int, rng) -> np.ndarray:
    """A uniformly random rotation (det +1) in d dimensions."""
    rng = np.random.default_rng(rng)
    A = rng.standard_normal((d, d))
    Q, R = np.linalg.qr(A)
    Q = Q * np.sign(np.diag(R))[None, :]
    if np.linalg.det(Q) < 0:
        Q[:, 0] = -Q[:, 0]
    return Q


def rotation_about_axis(axis, degrees: float) -> np.ndarray:
    """The 3-D rotation by ``degrees`` about ``axis`` (Rodrigues' formula; axis need not be
    unit length)."""
    axis = np.asarray(axis, float)
    axis = axis / np.linalg.norm(axis)
    th = np.deg2rad(degrees)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)


def rotation_from_euler(ax: float, ay: float, az: float) -> np.ndarray:
    """R = Rz(az) Ry(ay) Rx(ax), angles in radians."""
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def smooth_deformation(Y: np.ndarray, amplitude: float = 0.15, width: float = 0.8, n_centers: int = 8,
                       seed: int = 0) -> np.ndarray:
    """Y displaced by a smooth random field: a sum of Gaussian bumps with random vector weights."""
    rng = np.random.default_rng(seed)
    d = Y.shape[1]
    scale = np.sqrt(np.mean(np.sum((Y - Y.mean(0)) ** 2, 1)))
    C = Y[rng.choice(len(Y), size=min(n_centers, len(Y)), replace=False)]
    V = rng.standard_normal((len(C), d)) * amplitude * scale
    K = np.exp(-np.sum((Y[:, None, :] - C[None]) ** 2, -1) / (2 * (width * scale) ** 2))
    return Y + K @ V


def anisotropic_noise(n: int, stds, rotation=None, seed: int = 0) -> np.ndarray:
    """n samples of N(0, R diag(stds^2) R^T)."""
    rng = np.random.default_rng(seed)
    stds = np.asarray(stds, float)
    E = rng.standard_normal((n, len(stds))) * stds[None, :]
    return E if rotation is None else E @ np.asarray(rotation).T


class SyntheticCase(NamedTuple):
    X: np.ndarray  # noisy observation (N, d)
    Y: np.ndarray  # model (M, d)
    X_clean: np.ndarray  # noise-free deformed model = ground-truth position of each model point
    cov: np.ndarray  # true noise covariance
    rotation: np.ndarray  # noise axes (columns)


def synthetic_case(n: int = 500, stds=(0.01, 0.01, 0.05), seed: int = 0, shape: str = "blob",
                   amplitude: float = 0.06, noise_rotation=None) -> SyntheticCase:
    """A model Y, its smooth deformation (the truth) and an observation with rotated anisotropic noise.

    X[i] = deform(Y)[i] + e_i with e_i ~ N(0, R diag(stds^2) R^T) (one-to-one correspondence;
    stds are in units of the shape's RMS radius).  The rows of X are then shuffled.
    """
    rng = np.random.default_rng(seed)
    Y = make_shape(shape, n, seed=seed)
    Y = Y - Y.mean(0)
    Y = Y / np.sqrt(np.mean(np.sum(Y**2, 1)))
    d = Y.shape[1]
    Xc = smooth_deformation(Y, amplitude=amplitude, seed=seed + 1)
    R = random_rotation(d, rng) if noise_rotation is None else np.asarray(noise_rotation)
    stds = np.asarray(stds, float)[:d]
    X = Xc + anisotropic_noise(len(Y), stds, R, seed=seed + 2)
    perm = rng.permutation(len(X))
    return SyntheticCase(X=X[perm], Y=Y, X_clean=Xc, cov=R @ np.diag(stds**2) @ R.T, rotation=R)


class HeteroscedasticCase(NamedTuple):
    X: np.ndarray  # (n, d) observation, rows shuffled
    Y: np.ndarray  # (n, d) model
    truth: np.ndarray  # (n, d) noise-free position of every model point (Y's order)
    x_cov: np.ndarray  # (n, d, d) each observed point's error covariance (X's order)


def random_ellipsoids(n: int, d: int, std_range=(0.005, 0.08), ratio: float = 4.0,
                      seed: int = 0) -> np.ndarray:
    """n error covariances varying in size and direction: for each, a random orientation, a
    size s drawn log-uniformly in ``std_range`` and axis standard deviations s, s / ratio, ...
    (one long axis, the others ``ratio`` times shorter)."""
    rng = np.random.default_rng(seed)
    s = np.exp(rng.uniform(np.log(std_range[0]), np.log(std_range[1]), n))
    stds = np.ones((n, d)) / ratio
    stds[:, 0] = 1.0
    stds = stds * s[:, None]
    R = np.stack([random_rotation(d, rng) for _ in range(n)])
    return np.einsum("nij,nj,nkj->nik", R, stds**2, R)


def depth_sensor_covariances(P: np.ndarray, camera, sigma_ray: float = 0.002,
                             sigma_lateral: float = 0.001, d0: float = 1.0) -> np.ndarray:
    """Error covariances of points P (n, 3) seen by a depth sensor at ``camera``: along the
    viewing ray the standard deviation grows with the square of the range r (stereo and
    time-of-flight depth error, sigma_ray (r / d0)^2), across it linearly (the pixel's footprint,
    sigma_lateral (r / d0))."""
    v = P - np.asarray(camera, float)[None, :]
    r = np.linalg.norm(v, axis=1)
    u = v / r[:, None]
    s_ray = sigma_ray * (r / d0) ** 2
    s_lat = sigma_lateral * (r / d0)
    eye = np.eye(P.shape[1])[None]
    uu = u[:, :, None] * u[:, None, :]
    return s_ray[:, None, None] ** 2 * uu + s_lat[:, None, None] ** 2 * (eye - uu)


def heteroscedastic_case(n: int = 400, seed: int = 0, shape: str = "blob",
                         amplitude: float = 0.06, std_range=(0.005, 0.08),
                         ratio: float = 4.0, x_cov=None) -> HeteroscedasticCase:
    """A model Y, its smooth deformation (the truth) and an observation whose every point has
    its own error ellipsoid (:func:`random_ellipsoids`, sizes in units of the shape's RMS
    radius; or the given (n, d, d) ``x_cov``, in Y's order), drawn from exactly that
    covariance.  The rows of X (and of the returned x_cov) are then shuffled."""
    rng = np.random.default_rng(5000 + seed)
    Y = make_shape(shape, n, seed=seed)
    Y = Y - Y.mean(0)
    Y = Y / np.sqrt(np.mean(np.sum(Y**2, 1)))
    d = Y.shape[1]
    truth = smooth_deformation(Y, amplitude=amplitude, seed=seed + 1)
    C = random_ellipsoids(n, d, std_range, ratio, seed=seed + 3) if x_cov is None \
        else np.asarray(x_cov, float)
    Lc = np.linalg.cholesky(C + 1e-300 * np.eye(d)[None])
    X = truth + np.einsum("nij,nj->ni", Lc, rng.standard_normal((n, d)))
    perm = rng.permutation(n)
    return HeteroscedasticCase(X=X[perm], Y=Y, truth=truth, x_cov=C[perm])


class RotatedCase(NamedTuple):
    X: np.ndarray  # (n, 3) observation: rotated, deformed, noisy; rows in Y's order
    Y: np.ndarray  # (n, 3) model
    truth: np.ndarray  # (n, 3) noise-free position of every model point in X
    rotation: np.ndarray  # (3, 3) the rotation applied


def rotated_case(seed: int = 0, angle: float = 90.0, n: int = 300, amplitude: float = 0.15,
                 stds=(0.01, 0.01, 0.03), scale: float = 1.0, shift=(0.0, 0.0, 0.0)) -> RotatedCase:
    """A 3-D case for large rotations: a bumpy blob stretched to axes 1 : 0.7 : 0.45 (so that no
    rotation maps it onto itself), a smooth deformation (``amplitude`` of its RMS radius), a
    rotation by ``angle`` degrees about a random axis, then ``scale`` and ``shift``, plus
    anisotropic noise.  X's rows stay in Y's order, so landmark pairs are (i, i)."""
    rng = np.random.default_rng(1000 + seed)
    Y = blob(n, seed) * np.array([1.0, 0.7, 0.45])
    Y = Y - Y.mean(0)
    Y = Y / np.sqrt(np.mean(np.sum(Y**2, 1)))
    truth = smooth_deformation(Y, amplitude=amplitude, seed=seed + 1)
    R = rotation_about_axis(rng.standard_normal(3), angle)
    truth = scale * truth @ R.T + np.asarray(shift, float)
    X = truth + anisotropic_noise(n, stds, seed=seed + 9)
    return RotatedCase(X=X, Y=Y, truth=truth, rotation=R)


class ShapeFamily(NamedTuple):
    template: np.ndarray  # (M, d) the mean shape the family varies around
    shapes: list  # S point sets (n_i, d): deformed, noisy, rigidly moved, shuffled, resampled
    truth: np.ndarray  # (S, M, d) noise-free deformed template points (before motion/shuffling)
    coefficients: np.ndarray  # (S, K) the standardised mode coefficients c_ik ~ N(0, 1)
    modes: np.ndarray  # (K, M, d) the known displacement modes (orthonormal as (M d) vectors)
    stds: np.ndarray  # (K,) RMS per-point displacement of each mode at c = 1 (RMS radius units)


def shape_family(n_shapes: int = 20, n: int = 120, n_modes: int = 3, stds=(0.25, 0.15, 0.08),
                 noise: float = 0.005, keep: float = 1.0, rotate: float = 0.0, seed: int = 0,
                 shape: str = "blob") -> ShapeFamily:
    """A family of shapes with known smooth modes of variation (for shape-model tests).

    Shape i = template + sum_k stds[k] * c_ik * mode_k (c_ik ~ N(0, 1)), each mode a smooth
    displacement field (a Gaussian-bump field with its similarity-transform part removed,
    orthonormalised), plus isotropic noise of std
    ``noise``; then a random rotation of up to ``rotate`` radians (3-D: about a random axis) and
    a random shift, a random subset of ``keep`` * n points, and a shuffle.  Units: the template is
    centred with unit RMS radius.
    """
    rng = np.random.default_rng(seed)
    Y = make_shape(shape, n, seed=seed)
    Y = Y - Y.mean(0)
    Y = Y / np.sqrt(np.mean(np.sum(Y**2, 1)))
    M, d = Y.shape
    stds = np.asarray(stds, float)[:n_modes]
    fields = [smooth_deformation(Y, amplitude=1.0, width=0.9, n_centers=6, seed=seed + 100 + k) - Y
              for k in range(n_modes)]
    Fm = np.stack([f.ravel() for f in fields], 1)  # (M d, K)
    # remove the similarity part (translation, infinitesimal rotation, scale) from the fields, so
    # that Procrustes alignment leaves the modes intact and they are pure shape changes
    sim = [np.tile(np.eye(d)[e], (M, 1)) for e in range(d)] + [Y]
    if d == 2:
        sim.append(np.stack([-Y[:, 1], Y[:, 0]], 1))
    elif d == 3:
        sim += [np.cross(Y, np.eye(3)[e]) for e in range(3)]
    Sb, _ = np.linalg.qr(np.stack([v.ravel() for v in sim], 1))
    Q, _ = np.linalg.qr(Fm - Sb @ (Sb.T @ Fm))
    modes = Q.T.reshape(n_modes, M, d) * np.sqrt(M)  # unit RMS displacement per mode
    C = rng.standard_normal((n_shapes, n_modes))
    truth = Y[None] + np.einsum("sk,k,kmd->smd", C, stds, modes)
    shapes = []
    for i in range(n_shapes):
        P = truth[i] + noise * rng.standard_normal((M, d))
        if rotate > 0:
            if d == 3:
                ax = rng.standard_normal(3)
                ax /= np.linalg.norm(ax)
                ang = rng.uniform(-rotate, rotate)
                Kx = np.array([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]])
                R = np.eye(3) + np.sin(ang) * Kx + (1 - np.cos(ang)) * Kx @ Kx
            else:
                ang = rng.uniform(-rotate, rotate)
                R = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
            P = P @ R.T + 0.1 * rng.standard_normal(d)
        idx = rng.permutation(M)[: max(1, int(round(keep * M)))]
        shapes.append(P[idx])
    # returned modes: orthonormal as flattened (M d) vectors; stds: RMS displacement per point
    return ShapeFamily(template=Y, shapes=shapes, truth=truth, coefficients=C,
                       modes=modes / np.sqrt(M), stds=stds)


class HandCase(NamedTuple):
    """An articulated registration problem (:func:`articulated_case`)."""

    Y: np.ndarray  # (M, 2) the model: a hand-like shape (palm and fingers that nearly touch)
    X: np.ndarray  # (N, 2) the observation: one finger bent, noise, shuffled
    truth: np.ndarray  # (M, 2) the model's points after the bend (known correspondence)
    part: np.ndarray  # (M,) int: 0 palm, k the k-th finger
    bent: int  # the finger that was bent
    faces: np.ndarray | None = None  # (F, 3) the model's triangles (articulated_case(mesh=True))


def hand2d(spacing: float = 0.035, fingers: int = 4, gap: float = 0.08, width: float = 0.16,
           length: float = 1.1, seed: int = 0, mesh: bool = False):
    """Points filling a 2-D hand-like shape: a palm (the unit square) and ``fingers`` parallel
    strips of ``width`` and ``length`` on its top edge, ``gap`` apart -- parts close in space
    but far apart along the shape.  Jittered grid samples at ``spacing``.  Returns
    (points (M, 2), part (M,) with 0 the palm and k = 1..fingers the fingers), and with
    ``mesh`` also faces (F, 3): two triangles for every grid cell whose four corners are in the
    hand (so no triangle bridges a gap wider than ``spacing``); a point in no cell stays, with
    no triangle."""
    rng = np.random.default_rng(seed)
    span = fingers * width + (fingers - 1) * gap
    x0 = 0.5 - span / 2
    g = np.arange(-0.5, 1.5 + length, spacing)
    P = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    P = P + rng.uniform(-0.25, 0.25, P.shape) * spacing
    part = np.full(len(P), -1)
    palm = (P[:, 0] >= 0) & (P[:, 0] <= 1) & (P[:, 1] >= 0) & (P[:, 1] <= 1)
    part[palm] = 0
    for k in range(fingers):
        a = x0 + k * (width + gap)
        f = (P[:, 0] >= a) & (P[:, 0] <= a + width) & (P[:, 1] > 1) & (P[:, 1] <= 1 + length)
        part[f] = k + 1
    keep = part >= 0
    if not mesh:
        return P[keep], part[keep]
    n = len(g)
    ins = keep.reshape(n, n)
    i, j = np.nonzero(ins[:-1, :-1] & ins[1:, :-1] & ins[1:, 1:] & ins[:-1, 1:])
    a, b, c, e = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, e], 1)])
    new_index = np.cumsum(keep) - 1
    return P[keep], part[keep], new_index[F].astype(np.int64)


def articulated_case(seed: int = 0, angle: float = 35.0, noise: float = 0.01,
                     spacing: float = 0.035, gap: float = 0.08, mesh: bool = False) -> HandCase:
    """The hand of :func:`hand2d` with its first finger rotated outwards by ``angle`` degrees
    (+-25 % at random) about the base of its outer edge, isotropic noise of std ``noise``, a
    small random rotation and shift of the whole, and the points shuffled.  ``spacing``,
    ``gap`` and ``mesh`` (the model's triangles in ``faces``) as :func:`hand2d`'s."""
    rng = np.random.default_rng(seed)
    if mesh:
        Y, part, faces = hand2d(spacing=spacing, gap=gap, seed=seed, mesh=True)
    else:
        (Y, part), faces = hand2d(spacing=spacing, gap=gap, seed=seed), None
    bent = 1
    f = part == bent
    pivot = np.array([Y[f, 0].min(), 1.0])
    a = np.deg2rad(angle * rng.uniform(0.75, 1.25))
    R = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])  # clockwise: outwards
    R = R.T  # counter-clockwise about the left edge moves the first finger away from the rest
    truth = Y.copy()
    truth[f] = (Y[f] - pivot) @ R.T + pivot
    b = np.deg2rad(rng.uniform(-5, 5))
    Rg = np.array([[np.cos(b), -np.sin(b)], [np.sin(b), np.cos(b)]])
    truth = truth @ Rg.T + rng.uniform(-0.05, 0.05, 2)
    X = truth + noise * rng.standard_normal(truth.shape)
    return HandCase(Y=Y, X=X[rng.permutation(len(X))], truth=truth, part=part, bent=bent,
                    faces=faces)
