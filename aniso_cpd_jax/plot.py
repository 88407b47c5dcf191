"""Matplotlib figures (optional dependency: ``pip install "aniso_cpd_jax[plot]"``)."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_registration", "principal_frame"]


def principal_frame(X):
    """(centre, axes) of X's principal axes: columns of ``axes`` sorted by decreasing spread,
    right-handed in 3-D.  Points shown as ``(P - centre) @ axes`` are seen along the shape's own
    axes, whatever the frame the data came in (a y-up scan is shown upright)."""
    X = np.asarray(X, dtype=float)
    c = X.mean(0)
    _, vecs = np.linalg.eigh(np.cov((X - c).T) if X.shape[1] > 1 else np.eye(1))
    A = vecs[:, ::-1]
    if A.shape[1] == 3 and np.linalg.det(A) < 0:
        A[:, 2] = -A[:, 2]
    return c, A


def _ellipsoid(cov, centre, A, k=60):
    """Points of the 1-standard-deviation ellipse(oid) of ``cov``, in the principal frame."""
    lam, U = np.linalg.eigh(np.asarray(cov, dtype=float))
    L = U * np.sqrt(np.maximum(lam, 0.0))
    d = L.shape[0]
    if d == 2:
        t = np.linspace(0, 2 * np.pi, k)
        S = np.stack([np.cos(t), np.sin(t)], 1)
        return (S @ L.T) @ A
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, k // 2), np.linspace(0, np.pi, k // 4))
    S = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)], -1)
    return (S @ L.T) @ A  # (k/4, k/2, 3)


def plot_registration(X, Y, results: dict, path=None, truth=None, title=None, true_cov=None,
                      units: str = "X's units"):
    """A figure of a registration: before, after (one panel per result) and the noise.

    Every panel shows the points along the fixed set's principal axes (``principal_frame``), so
    the shape is seen upright whatever its file's axes.  The moved points are coloured by their
    error to ``truth`` when it is given (generated data), else by their residual: the distance
    from each moved point to the posterior-mean position of its match in X
    (``res.correspondences()``); one colour scale and one colour bar serve every panel.  The
    last panel draws each result's fitted noise ellipsoid (one standard deviation, ``res.cov``)
    and, if given, ``true_cov``'s, about a common centre.

    Args:
      X, Y: the fixed and the moving point sets (2-D or 3-D).
      results: {label: RegistrationResult}.
      path: where to save the figure (None: only return it).
      truth: optional (M, d) true positions of the model points.
      title: the figure's title (default: what the panels show).
      true_cov: optional (d, d) true noise covariance.
      units: the name of the points' units, for the axis and colour-bar labels.
    Returns the matplotlib Figure.
    """
    import matplotlib

    if path is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    X = np.asarray(X, dtype=float)
    Y = np.asarray(Y, dtype=float)
    d = X.shape[1]
    if d not in (2, 3):
        raise ValueError(f"X: plot_registration draws 2-D or 3-D points, got d = {d}")
    c, A = principal_frame(X)
    order = [0, 2, 1] if d == 3 else [0, 1]  # 3-D: PC2 drawn upright, PC3 as the depth
    A = A[:, order]
    to = lambda P: (np.asarray(P, dtype=float) - c) @ A  # noqa: E731
    Xp, Yp = to(X), to(Y)
    moved = {k: np.asarray(r.moved, dtype=float) for k, r in results.items()}
    if truth is not None:
        err = {k: np.linalg.norm(m - np.asarray(truth, dtype=float), axis=1)
               for k, m in moved.items()}
        what = f"error to the true position ({units})"
    else:
        err = {k: np.linalg.norm(m - np.asarray(r.correspondences(), dtype=float), axis=1)
               for (k, m), r in zip(moved.items(), results.values())}
        what = f"residual: distance to the matched point of X ({units})"
    vmax = max(float(np.nanpercentile(e, 99)) for e in err.values()) or 1.0
    n = 2 + len(results)
    kw = {"projection": "3d"} if d == 3 else {}
    fig = plt.figure(figsize=(3.9 * n + 0.8, 4.4))
    # before | one panel per result | the colour bar of those | the noise ellipsoids
    grid = fig.add_gridspec(1, n + 1, width_ratios=[1] * (n - 1) + [0.05, 1], wspace=0.3)
    lim = np.max(np.abs(np.concatenate([Xp, Yp] + [to(m) for m in moved.values()])), axis=0)
    axis_names = [f"PC{j + 1}" for j in order]
    dot = float(np.clip(3000.0 / max(len(X), len(Y)), 0.3, 3.0))  # dense sets: finer dots

    def frame(ax, label):
        ax.set_title(label, fontsize=10)
        for j, setl in enumerate([ax.set_xlim, ax.set_ylim] + ([ax.set_zlim] if d == 3 else [])):
            setl(-lim[j] * 1.05, lim[j] * 1.05)
        if d == 3:
            ax.set_box_aspect(tuple(lim))
            ax.view_init(elev=25, azim=-60)
            ax.set_xlabel(axis_names[0], fontsize=8, labelpad=-8)
            ax.set_ylabel(axis_names[1], fontsize=8, labelpad=-8)
            ax.set_zlabel(axis_names[2], fontsize=8, labelpad=-8)
            ax.tick_params(labelsize=6, pad=-2)
            for a in (ax.xaxis, ax.yaxis, ax.zaxis):
                a.set_major_locator(matplotlib.ticker.MaxNLocator(3))
        else:
            ax.set_aspect("equal")
            ax.set_xlabel(axis_names[0], fontsize=8)
            ax.set_ylabel(axis_names[1], fontsize=8)
            ax.tick_params(labelsize=7)
            ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(4))

    ax = fig.add_subplot(grid[0, 0], **kw)
    ax.scatter(*Xp.T, s=dot, c="tab:blue", label="X (fixed)")
    ax.scatter(*Yp.T, s=dot, c="tab:red", label="Y (moving)")
    ax.legend(loc="upper left", fontsize=7, markerscale=3, frameon=False)
    frame(ax, "before")
    sc = None
    for i, (label, m) in enumerate(moved.items(), start=1):
        ax = fig.add_subplot(grid[0, i], **kw)
        ax.scatter(*Xp.T, s=dot / 2, c="tab:blue", alpha=0.15)
        sc = ax.scatter(*to(m).T, s=dot, c=err[label], cmap="magma_r", vmin=0.0, vmax=vmax)
        frame(ax, label)
    cb = fig.colorbar(sc, cax=fig.add_subplot(grid[0, n - 1]))
    cb.set_label(what, fontsize=8)
    cb.ax.tick_params(labelsize=7)

    ax = fig.add_subplot(grid[0, n], **kw)
    colours = plt.get_cmap("tab10")
    handles = []
    covs = [(k, np.asarray(r.cov, dtype=float)) for k, r in results.items()]
    if true_cov is not None:
        covs = [("true", np.asarray(true_cov, dtype=float))] + covs
    r = 0.0
    for j, (label, C) in enumerate(covs):
        E = _ellipsoid(C, c, A)
        true = label == "true"
        col = "black" if true else colours(j)
        style = dict(color=col, linewidth=1.4 if true else 0.7, linestyle="--" if true else "-",
                     alpha=0.6 if true else 0.9)
        if d == 3:
            h = ax.plot_wireframe(E[..., 0], E[..., 1], E[..., 2], rstride=2, cstride=2, **style)
        else:
            (h,) = ax.plot(E[:, 0], E[:, 1], **style)
        handles.append((h, label))
        r = max(r, float(np.abs(E).max()))
    for setl in [ax.set_xlim, ax.set_ylim] + ([ax.set_zlim] if d == 3 else []):
        setl(-1.05 * r, 1.05 * r)
    if d == 3:
        ax.set_box_aspect((1, 1, 1))
        ax.tick_params(labelsize=6, pad=-2)
        for a in (ax.xaxis, ax.yaxis, ax.zaxis):
            a.set_major_locator(matplotlib.ticker.MaxNLocator(3))
        ax.view_init(elev=25, azim=-60)
    else:
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    ax.legend([h for h, _ in handles], [lb for _, lb in handles], loc="upper center",
              bbox_to_anchor=(0.5, 0.0), fontsize=7, frameon=False)
    ax.set_title(f"noise: 1-std ellipsoids ({units})", fontsize=10)
    fig.suptitle(title or (f"along X's principal axes (PC1 widest{', PC2 upright' if d == 3 else ''}"
                           f"); colour: " + what), fontsize=10)
    if path is not None:
        fig.savefig(path, dpi=110, bbox_inches="tight")
    return fig
