"""3-D drawing of a block-stacking scene and a batch of gripper plans (matplotlib).

Example:
    >>> import matplotlib
    >>> matplotlib.use("Agg")
    >>> ax = draw(obs["block_pos"], obs["block_quat"], plans)       # plans (B, T, >= 3)
    >>> ax.figure.savefig("plans.png")
"""

from __future__ import annotations

import numpy as np

from envs.block_stacking.scene import BLOCK_COLORS, CUBE_HALF, WORKSPACE
from envs.tabletop.grasp import quat_to_mat

__all__ = ["cube_faces", "draw"]

# Unit-cube corners and the six faces as corner indices.
_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
_FACES = ((0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5))


def cube_faces(pos: np.ndarray, quat: np.ndarray, half: float = CUBE_HALF) -> np.ndarray:
    """The six faces (6, 4, 3) of a cube at ``pos`` (3,) with orientation ``quat`` (4,)."""
    rot = np.asarray(quat_to_mat(np.asarray(quat, np.float32)))
    corners = np.asarray(pos) + half * _CORNERS @ rot.T
    return corners[np.array(_FACES)]


def draw(block_pos, block_quat, plans=None, *, sketch=None, ax=None, title: str | None = None,
         margin: float = 0.08):
    """Draws the table, the cubes and (optionally) a batch of plans and a sketch.

    Args:
        block_pos: (4, 3) cube centres.
        block_quat: (4, 4) cube orientations ``(w, x, y, z)``.
        plans: optional (B, T, D >= 3) gripper plans; each is drawn as a line whose colour runs
            from blue (first step) to red (last), with its points on it.
        sketch: optional (S, 3) polyline (a user's 3-D sketch), drawn in black.
        ax: a 3-D axes to draw into; a new figure is made when ``None``.
        title: axes title.
        margin: space (m) around the workspace.

    Returns:
        The matplotlib 3-D axes.
    """
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    if ax is None:
        ax = plt.figure(figsize=(6, 5)).add_subplot(projection="3d")
    lim = WORKSPACE + margin
    table = np.array([[[-lim, -lim, 0], [lim, -lim, 0], [lim, lim, 0], [-lim, lim, 0]]])
    ax.add_collection3d(Poly3DCollection(table, facecolor=(0.75, 0.65, 0.5, 0.35),
                                         edgecolor="none"))
    for pos, quat, rgba in zip(np.asarray(block_pos), np.asarray(block_quat), BLOCK_COLORS):
        ax.add_collection3d(Poly3DCollection(cube_faces(pos, quat), facecolor=rgba,
                                             edgecolor="k", linewidths=0.3))
    if plans is not None:
        plans = np.asarray(plans)[..., :3]
        steps = plans.shape[1]
        colours = plt.get_cmap("coolwarm")(np.linspace(0.0, 1.0, max(steps - 1, 1)))
        for p in plans:
            segs = np.stack([p[:-1], p[1:]], axis=1)
            ax.add_collection3d(Line3DCollection(segs, colors=colours, linewidths=1.0))
            ax.scatter(*p.T, c=np.linspace(0, 1, steps), cmap="coolwarm", s=3, depthshade=False)
    if sketch is not None:
        sketch = np.asarray(sketch)
        ax.plot(*sketch[:, :3].T, color="k", linewidth=2.0)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_zlim(0.0, 0.35)
    ax.set_box_aspect((2 * lim, 2 * lim, 0.35))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    if title:
        ax.set_title(title)
    return ax
