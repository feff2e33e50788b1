"""Top-down pictures of a scene and animated GIFs of a traversal (matplotlib, Agg).

So a person can look rather than read: walls, supports and loose blocks from the
scene's privileged geometry, the centreline and exit, and the snake's body drawn from
link poses (front-joint x, y and heading of every link).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import Scene

__all__ = ["draw_scene", "save_scene_png", "save_traversal_gif", "body_polyline"]


def body_polyline(link_pose: np.ndarray, link_length_m: float) -> np.ndarray:
    """(n_links + 1, 2) points: every link's front joint, then the tail tip."""
    x, y, th = link_pose[:, 0], link_pose[:, 1], link_pose[:, 2]
    tail = np.array([[x[-1] - link_length_m * math.cos(th[-1]), y[-1] - link_length_m * math.sin(th[-1])]])
    return np.vstack([np.column_stack([x, y]), tail])


def _box_corners(cx: float, cy: float, h: float, hl: float, ht: float) -> np.ndarray:
    c, s = math.cos(h), math.sin(h)
    loc = np.array([[hl, ht], [-hl, ht], [-hl, -ht], [hl, -ht]])
    return loc @ np.array([[c, s], [-s, c]]) + [cx, cy]


def draw_scene(ax, scene: Scene, link_pose: np.ndarray | None = None, *, block_xy: np.ndarray | None = None,
               title: str | None = None):
    """Draw the fixture (and the body, if ``link_pose`` is given) on a matplotlib axis."""
    from matplotlib.patches import Polygon

    walls = scene.walls
    for i, (cx, cy, h, hl, ht) in enumerate(walls):
        loose = bool(scene.loose[i]) if i < len(scene.loose) else False
        if loose and block_xy is not None:
            j = int(np.sum(scene.loose[:i]))
            if j < len(block_xy):
                cx, cy, h = block_xy[j]
        ax.add_patch(Polygon(_box_corners(cx, cy, h, hl, ht), closed=True,
                             fc="#b08a5a" if loose else "#7f9fb5", ec="k", lw=0.3))
    c = scene.centreline
    ax.plot(c.points[:, 0], c.points[:, 1], ls="--", lw=0.6, color="0.5")
    (ex, ey), eh = c.point_at(c.s_exit)
    nx, ny = -math.sin(eh), math.cos(eh)
    w = _width_at_exit(scene)
    ax.plot([ex - nx * w, ex + nx * w], [ey - ny * w, ey + ny * w], color="green", lw=1.5)
    if link_pose is not None:
        pts = body_polyline(link_pose, scene.snake.link_length_m)
        lw_pts = _diameter_in_points(ax, scene.snake.diameter_m)
        ax.plot(pts[:, 0], pts[:, 1], "-", color="#d2691e", lw=lw_pts, solid_capstyle="round", alpha=0.9)
        ax.plot(pts[:, 0], pts[:, 1], "o", color="k", ms=1.5)
        ax.plot(pts[0, 0], pts[0, 1], "o", color="red", ms=3)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    p = scene.params
    ax.set_title(title or f"{p.fixture}  {_kappa_label(scene)} (w={scene.width_m * 1000:.0f} mm)  μ={p.friction:.2f}",
                 fontsize=9)
    return ax


def _kappa_label(scene: Scene) -> str:
    """κ, or its range where the width changes along the passage."""
    ks = [k for _, k in scene.passage.profile] if scene.passage is not None else [scene.params.clearance]
    lo, hi = min(ks), max(ks)
    return f"κ={lo:.2f}" if lo == hi else f"κ={ks[0]:.2f}→{ks[-1]:.2f}" if len(ks) == 2 else f"κ={lo:.2f}–{hi:.2f}"


def _width_at_exit(scene: Scene) -> float:
    c = scene.centreline
    return float(scene.width_at(c.s_exit - c.s_start_head)) if scene.passage is not None else scene.width_m


def _widest_m(scene: Scene) -> float:
    if scene.passage is None:
        return scene.width_m
    return max(k for _, k in scene.passage.profile) * scene.snake.diameter_m


def _diameter_in_points(ax, d_m: float) -> float:
    fig = ax.figure
    fig.canvas.draw_idle()
    x0, x1 = ax.get_xlim()
    width_in = fig.get_size_inches()[0] * ax.get_position().width
    return max(1.0, d_m / max(x1 - x0, 1e-9) * width_in * 72.0)


def _limits(scene: Scene, margin: float = 0.1) -> tuple[tuple[float, float], tuple[float, float]]:
    pts = scene.centreline.points
    w = _widest_m(scene) + 0.1
    return ((pts[:, 0].min() - margin, pts[:, 0].max() + margin),
            (pts[:, 1].min() - w - margin, pts[:, 1].max() + w + margin))


def save_scene_png(scene: Scene, path: str | Path, link_pose: np.ndarray | None = None, *, dpi: int = 130) -> Path:
    """Write a top-down PNG of the scene with the body at ``link_pose`` (default: start pose)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if link_pose is None:
        link_pose = Rig(scene, sensor_noise=False).link_poses()
    (x0, x1), (y0, y1) = _limits(scene)
    aspect = (y1 - y0) / (x1 - x0)
    fig, ax = plt.subplots(figsize=(9, max(2.2, 9 * aspect + 0.8)))
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    draw_scene(ax, scene, link_pose)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def save_traversal_gif(scene: Scene, link_pose: np.ndarray, path: str | Path, *, t: np.ndarray | None = None,
                       fps: int = 10, control_hz: float = 80.0, max_frames: int = 200) -> Path:
    """Animated top-down GIF of a traversal from the logged link poses (T, n_links, 3)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    T = link_pose.shape[0]
    stride = max(1, int(round(control_hz / fps)), int(math.ceil(T / max_frames)))
    (x0, x1), (y0, y1) = _limits(scene)
    aspect = (y1 - y0) / (x1 - x0)
    frames = []
    fig, ax = plt.subplots(figsize=(7, max(2.0, 7 * aspect + 0.8)))
    for k in range(0, T, stride):
        ax.clear()
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        tt = t[k] if t is not None else k / control_hz
        draw_scene(ax, scene, link_pose[k], title=f"{scene.params.fixture} {_kappa_label(scene)}  t={tt:5.1f} s")
        fig.tight_layout()
        fig.canvas.draw()
        rgba = np.asarray(fig.canvas.buffer_rgba())
        frames.append(Image.fromarray(rgba[..., :3].copy()).quantize(colors=64))
    plt.close(fig)
    path = Path(path)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
    return path
