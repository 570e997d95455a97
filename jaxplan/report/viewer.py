"""A live Tk viewer (the paper's Tkinter window): an agent walking its greedy path on its map.

``jaxplan view`` opens a window showing ``jaxplan.report.render.frame_rgb`` frames (the same frames
as the GIF) one step every ``--delay-ms`` milliseconds, looping over the episode, with a
status line. Keys: space pauses, q / Escape closes. ``--frames N`` closes the window after
N frames and ``--once`` after one episode, so it runs headless (e.g. under Xvfb) in tests.

tkinter is imported only inside ``view``, so importing this module needs no display.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from jaxplan.report import render


def ppm_bytes(frame: np.ndarray) -> bytes:
    """A binary PPM (P6) of an RGB ``uint8`` frame, which ``tkinter.PhotoImage(data=...)`` reads."""
    frame = np.ascontiguousarray(frame, dtype=np.uint8)
    h, w, _ = frame.shape
    return f"P6 {w} {h} 255\n".encode("ascii") + frame.tobytes()


def view(
    layout,
    positions,
    delay_ms: int = 300,
    frames: int | None = None,
    once: bool = False,
    cell_px: int = 48,
    title: str = "jaxplan",
    status: str = "",
    length: int | None = None,
    on_show: Callable[[int, Any], None] | None = None,
) -> int:
    """Open a Tk window and animate an agent along ``positions`` on ``layout``.

    The episode loops (with a pause on the last frame) until the window is closed, ``frames``
    frames have been shown, or, with ``once``, the episode has been shown once. Returns the
    number of frames shown. ``on_show(t, photo)`` is called after step ``t``'s frame (a
    ``tkinter.PhotoImage``) is put on the canvas (tests read pixels back with it). Raises
    ``RuntimeError`` (one line) when no display can be opened.
    """
    import tkinter as tk

    if delay_ms < 1:
        raise ValueError(f"delay_ms: {delay_ms}; rule: at least 1 ms between frames")
    if frames is not None and frames < 1:
        raise ValueError(f"frames: {frames}; rule: at least 1 frame, or None to run until closed")
    pos = render.episode_positions(positions, length)
    images_rgb = render.episode_frames(layout, pos, cell_px)
    n = len(images_rgb)
    hold = 3  # ticks the last frame stays before the episode restarts

    try:
        root = tk.Tk()
    except tk.TclError as e:
        raise RuntimeError(f"cannot open a Tk window ({e}); fix: set DISPLAY or run under Xvfb (xvfb-run)") from None
    root.title(title)
    photos = [tk.PhotoImage(data=ppm_bytes(f), format="PPM") for f in images_rgb]
    height, width = images_rgb[0].shape[:2]
    canvas = tk.Canvas(root, width=width, height=height, highlightthickness=0, background="white")
    canvas.pack()
    item = canvas.create_image(0, 0, anchor="nw", image=photos[0])
    label = tk.Label(root, text="", anchor="w", font=("TkFixedFont", 10))
    label.pack(fill="x")
    state = {"next": 0, "shown": 0, "paused": False, "hold_left": 0, "error": None}

    def fail(exc: BaseException) -> None:
        # Tk only prints an exception raised in a callback and the ``after`` chain stops, which
        # would leave the window up forever: end the loop and re-raise after it instead.
        if state["error"] is None:
            state["error"] = exc
        root.destroy()

    root.report_callback_exception = lambda _type, exc, _tb: fail(exc)

    def show(t: int) -> None:
        canvas.itemconfigure(item, image=photos[t])
        r, c = (int(v) for v in pos[t])
        tail = f"  {status}" if status and t == n - 1 else ""
        label.configure(text=f"step {t}/{n - 1}  cell ({r}, {c}){tail}")
        state["shown"] += 1
        if on_show is not None:
            on_show(t, photos[t])

    def tick() -> None:
        try:
            step()
        except BaseException as exc:  # re-raised after the main loop
            fail(exc)

    def step() -> None:
        if state["paused"] or state["hold_left"] > 0:
            state["hold_left"] = max(0, state["hold_left"] - (not state["paused"]))
            root.after(delay_ms, tick)
            return
        t = state["next"]
        show(t)
        if (frames is not None and state["shown"] >= frames) or (once and t == n - 1):
            root.after(delay_ms, root.destroy)  # leave the last frame up for one delay
            return
        if t == n - 1:  # the episode is over: hold its last frame, then start again
            state["next"], state["hold_left"] = 0, hold
        else:
            state["next"] = t + 1
        root.after(delay_ms, tick)

    def toggle_pause(_event=None) -> None:
        state["paused"] = not state["paused"]

    root.bind("<space>", toggle_pause)
    root.bind("<Escape>", lambda _e: root.destroy())
    root.bind("q", lambda _e: root.destroy())
    root.after(0, tick)
    root.mainloop()
    if state["error"] is not None:
        raise state["error"]
    return state["shown"]
