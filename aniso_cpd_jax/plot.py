"""Matplotlib figures (optional dependency: ``pip install "aniso_cpd_jax[plot]"``)."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_registration"]


def plot_registration(X, Y, results: dict, path=None, truth=None, title=None):
    """Scatter X (fixed), Y (moving) and each result's ``moved`` in 3-D (or 2-D) panels.

    Args:
      X, Y: point sets. results: {label: RegistrationResult}. truth: optional noise-free target
      for each model point (colours the moved points by their error). path: where to save.
    Returns the matplotlib Figure.
    """
    import matplotlib

    if path is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    X = np.asarray(X)
    Y = np.asarray(Y)
    d = X.shape[1]
    n = 1 + len(results)
    kw = {"projection": "3d"} if d == 3 else {}
    fig = plt.figure(figsize=(4.2 * n, 4.2))
    ax = fig.add_subplot(1, n, 1, **kw)
    ax.scatter(*X.T, s=3, c="tab:blue", label="X (fixed)")
    ax.scatter(*Y.T, s=3, c="tab:red", label="Y (moving)")
    ax.set_title("before")
    ax.legend(loc="upper left", fontsize=8)
    vmax = None
    if truth is not None:  # one colour scale for every panel, so the panels compare honestly
        vmax = max(float(np.max(np.linalg.norm(np.asarray(r.moved) - np.asarray(truth), axis=1)))
                   for r in results.values())
    for i, (label, res) in enumerate(results.items(), start=2):
        ax = fig.add_subplot(1, n, i, **kw)
        mv = np.asarray(res.moved)
        ax.scatter(*X.T, s=2, c="tab:blue", alpha=0.35)
        if truth is not None:
            err = np.linalg.norm(mv - np.asarray(truth), axis=1)
            sc = ax.scatter(*mv.T, s=4, c=err, cmap="magma_r", vmin=0.0, vmax=vmax)
            fig.colorbar(sc, ax=ax, shrink=0.6, label="error")
        else:
            ax.scatter(*mv.T, s=3, c="tab:red")
        ax.set_title(label)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig
