"""``rgb_array`` rendering: speed and set-point, voltage, and gains over the episode so far."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def render_history(
    t_s: Sequence[float] | np.ndarray,
    omega_rpm: Sequence[float] | np.ndarray,
    setpoint_rpm: Sequence[float] | np.ndarray,
    voltage_v: Sequence[float] | np.ndarray,
    gains: Sequence[Sequence[float]] | np.ndarray,
    size_px: tuple[int, int] = (640, 480),
) -> np.ndarray:
    """An (H, W, 3) uint8 image of the traces (matplotlib's Agg backend, imported lazily)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    w, h = size_px
    fig = Figure(figsize=(w / 100, h / 100), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax1, ax2, ax3 = fig.subplots(3, 1, sharex=True)
    g = np.asarray(gains, dtype=float).reshape(-1, 3)
    ax1.plot(t_s, omega_rpm, label="speed")
    ax1.step(t_s, setpoint_rpm, where="post", ls="--", label="set-point")
    ax1.set_ylabel("rpm")
    ax1.legend(loc="lower right", fontsize=7)
    ax2.plot(t_s, voltage_v, color="tab:red")
    ax2.set_ylabel("V")
    for k, name in enumerate(("Kp", "Ki", "Kd")):
        ax3.step(t_s, g[:, k], where="post", label=name)
    ax3.set_ylabel("gain")
    ax3.set_xlabel("time (s)")
    ax3.legend(loc="upper right", fontsize=7, ncol=3)
    fig.tight_layout()
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    return img
