"""The 3-D animation of a flight (``quadjax simulate --animate``, :func:`quadjax.animate`):
the body frame, the rotors, the reference and the trail, written as a GIF."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from quadjax._base import files
from quadjax._base.validation import ValidationError, check_count, check_range, fail


def _rotation(phi, theta, psi):
    """Body-to-world rotation (Z-Y-X Euler angles) per sample: (T, 3, 3)."""
    c, s = np.cos, np.sin
    r = np.empty((len(phi), 3, 3))
    r[:, 0] = np.stack([c(psi) * c(theta), c(psi) * s(theta) * s(phi) - s(psi) * c(phi),
                        c(psi) * s(theta) * c(phi) + s(psi) * s(phi)], axis=1)  # fmt: skip
    r[:, 1] = np.stack([s(psi) * c(theta), s(psi) * s(theta) * s(phi) + c(psi) * c(phi),
                        s(psi) * s(theta) * c(phi) - c(psi) * s(phi)], axis=1)  # fmt: skip
    r[:, 2] = np.stack([-s(theta), c(theta) * s(phi), c(theta) * c(phi)], axis=1)
    return r


def frame_interval(fps: int, suffix: str = ".gif") -> float:
    """The time between frames [s], of the flight and of the playback alike. A GIF stores
    its delays in hundredths of a second, so there it is ``1 / fps`` rounded to whole
    hundredths (15 fps: 70 ms, 14.3 fps), and both the frames' spacing in flight time and
    the playback use that, so the animation plays in real time. An MP4 keeps ``1 / fps``."""
    if suffix != ".gif":
        return 1.0 / fps
    return max(2, round(100 / fps)) / 100


def animate(flight, path, *, fps: int = 15, seconds: float | None = None, dpi: int = 70,
            arm: float | None = None) -> Path:  # fmt: skip
    """A 3-D animation of ``flight`` written to ``path`` (``.gif``, or ``.mp4`` where ffmpeg
    exists): the body frame, the reference path and the trail, with the time and tilt. One
    frame every :func:`frame_interval` (``1 / fps`` s, in a GIF rounded to its hundredths)
    of flight (of the first ``seconds`` if given), played at the same pace: real time."""
    import matplotlib.pyplot as plt
    from matplotlib import animation

    if getattr(flight, "samples", None) is None or not hasattr(flight.samples, "pos"):
        fail("flight", type(flight).__name__, "a recorded quadjax.simulate(...) Flight")
    if np.asarray(flight.samples.t).ndim != 1 or len(flight.samples.t) < 2:
        fail("flight", "no recorded samples", "a flight recorded with record_every > 0")
    check_count("fps", fps, 60)
    check_range("dpi", dpi, 20, 600, hi_open=False)
    if seconds is not None:
        check_range("seconds", seconds, 0.0, float(flight.samples.t[-1]), lo_open=True,
                    hi_open=False)  # fmt: skip
    if arm is not None:
        check_range("arm", arm, 0.0, 100.0, lo_open=True)
    path = Path(str(path)) if isinstance(path, (str, Path)) else fail("path", path, "a file path")
    if path.suffix not in (".gif", ".mp4"):
        fail("path", str(path), "a .gif or .mp4 file")
    if path.suffix == ".mp4" and not animation.writers.is_available("ffmpeg"):
        raise ValidationError(f"path = {str(path)!r}: MP4 needs ffmpeg, which is not "
                              "installed; write a .gif", "path")  # fmt: skip
    s = flight.samples
    t = np.asarray(s.t)
    end = t[-1] if seconds is None else min(t[-1], seconds)
    frame_s = frame_interval(fps, path.suffix)
    frames = np.searchsorted(t, np.arange(0.0, end + 1e-9, frame_s))
    frames = frames[frames < len(t)]
    pos, ref = np.asarray(s.pos), np.asarray(s.pos_ref)
    att = np.asarray(s.att)
    rot = _rotation(att[:, 0], att[:, 1], att[:, 2])
    span = np.ptp(np.concatenate([pos, ref]), axis=0).max()
    arm = arm or max(0.15, 0.08 * span)
    body = arm * np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], float)
    tilt = np.degrees(np.arccos(np.clip(rot[:, 2, 2], -1, 1)))

    with plt.ioff():
        fig = plt.figure(figsize=(5, 4.5), dpi=dpi)
    ax = fig.add_subplot(projection="3d")
    ax.plot(*ref.T, "r--", lw=0.8, label="reference")
    both = np.concatenate([pos, ref])
    centre, half = (both.min(0) + both.max(0)) / 2, np.ptp(both, axis=0).max() / 2 + arm
    lo, hi = centre - half, centre + half  # a cube: the body frame keeps its proportions
    ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), zlim=(lo[2], hi[2]), xlabel="x [m]",
           ylabel="y [m]", zlabel="z [m]")  # fmt: skip
    (trail,) = ax.plot([], [], [], "b", lw=1.0, label="trail")
    (arm1,) = ax.plot([], [], [], "k", lw=2.5)
    (arm2,) = ax.plot([], [], [], "tab:orange", lw=2.5)
    (up,) = ax.plot([], [], [], "g", lw=1.5)
    text = ax.text2D(0.02, 0.95, "", transform=ax.transAxes, fontsize=9)
    ax.legend(fontsize=7, loc="upper right")

    def draw(i):
        p, r = pos[i], rot[i]
        ends = p + body @ r.T
        trail.set_data_3d(*pos[: i + 1].T)  # pyright: ignore[reportAttributeAccessIssue]
        arm1.set_data_3d(*ends[:2].T)  # pyright: ignore[reportAttributeAccessIssue]
        arm2.set_data_3d(*ends[2:].T)  # pyright: ignore[reportAttributeAccessIssue]
        up.set_data_3d(*np.stack([p, p + arm * r[:, 2]]).T)  # pyright: ignore[reportAttributeAccessIssue]
        text.set_text(f"t = {t[i]:5.2f} s   tilt {tilt[i]:4.1f} deg")
        return trail, arm1, arm2, up, text

    anim = animation.FuncAnimation(fig, draw, frames=frames, blit=False)
    if path.suffix == ".gif":  # a float rate, for delays in whole hundredths
        writer = animation.PillowWriter(fps=1.0 / frame_s)  # pyright: ignore[reportArgumentType]
    else:
        writer = animation.FFMpegWriter(fps=fps)
    with files.atomic_path(path, keep_suffix=True) as tmp:
        anim.save(str(tmp), writer=writer)
    plt.close(fig)
    return path
