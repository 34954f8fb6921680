"""Static background of a fixed roadside sensor, and the moving (foreground) points against it.

The background is a range image (ring × column) holding the farthest return seen per pixel over the
first `frames` frames: vehicles only ever occlude the static scene, so the maximum is the static surface
once every pixel has been free at least once. A point is foreground when it is nearer than every one of
its pixel's ±1-column neighbours by more than `margin_m` (the neighbour minimum absorbs azimuth jitter
and depth edges). A point farther than the background by the margin shows the background was wrong
there (a parked car left): the pixel heals; when many do at once the scene moved (a mount change) and
the model is relearned.

The per-point passes are numba kernels (one pass each over the frame's points instead of numpy's
several); they compute exactly what the numpy expressions beside them in the comments do, in the same
float32 arithmetic, so the masks are bit-identical.
"""

from __future__ import annotations

import numpy as np
from numba import njit


class RangeBackground:
    def __init__(self, n_rings: int, columns: int, frames: int, margin_m: float, change_fraction: float):
        self.shape = (int(n_rings), int(columns))
        self.frames = int(frames)
        self.margin_m = float(margin_m)
        self.change_fraction = float(change_fraction)
        self.relearn()

    @property
    def ranges(self) -> np.ndarray:
        """(rings, columns) float32 the farthest return learned per pixel, metres (-inf: never hit)."""
        return self._bg

    def relearn(self) -> None:
        """Forget the static scene and learn it again over the next `frames` frames."""
        self._bg = np.full(self.shape, -np.inf, np.float32)  # farthest return per pixel
        self._thr = np.full(self.shape, np.inf, np.float32)
        self.seen = 0
        self._change_streak = 0

    @property
    def ready(self) -> bool:
        return self.seen >= self.frames

    def _refresh_threshold(self) -> None:
        bg = np.where(np.isfinite(self._bg), self._bg, np.inf).astype(np.float32)  # never hit: all is near
        nb = np.minimum(np.minimum(bg, np.roll(bg, 1, axis=1)), np.roll(bg, -1, axis=1))
        self._thr = nb - self.margin_m

    def classify(self, pixel: np.ndarray, range_m: np.ndarray) -> tuple[np.ndarray | None, bool]:
        """One frame: learn, or split into foreground/background.

        pixel   : (n,) int flat pixel index (ring * columns + column); < 0: the point has no pixel (it is
                  neither learned nor foreground, and not counted)
        range_m : (n,) float32 range, metres
        Returns (foreground mask (n,) bool, or None while learning; changed: the scene moved this frame).
        """
        flat_bg = self._bg.reshape(-1)
        margin = np.float32(self.margin_m)
        if not self.ready:
            _max_into(flat_bg, pixel, range_m)
            self.seen += 1
            if self.ready:
                self._refresh_threshold()
            return None, False
        fg, farther, n_valid = _compare(pixel, range_m, self._thr.reshape(-1), flat_bg, margin)
        changed = False
        if farther.size > self.change_fraction * max(n_valid, 1):
            self._change_streak += 1
            changed = self._change_streak >= 2  # one odd frame is not a moved scene
        else:
            self._change_streak = 0
            if farther.size:  # heal: the static surface is farther here
                _heal(self._bg, self._thr, pixel, range_m, farther, margin)
        return fg, changed


@njit(cache=True, nogil=True)
def _max_into(flat, index, value):
    """flat[index] = max(flat[index], value) over repeated indices, skipping index < 0 (in place)."""
    for i in range(index.size):
        k = index[i]
        if k >= 0 and value[i] > flat[k]:
            flat[k] = value[i]


@njit(cache=True, nogil=True)
def _compare(pixel, range_m, thr_flat, bg_flat, margin):
    """fg = range_m < thr[pixel]; farther = range_m > bg[pixel] + margin (float32 sum), over the points
    with a pixel. Returns (fg (n,) bool, indices of the farther points (k,) int64, points with a pixel)."""
    n = pixel.size
    fg = np.zeros(n, np.bool_)
    farther = np.empty(n, np.int64)
    n_far = 0
    n_valid = 0
    for i in range(n):
        k = pixel[i]
        if k < 0:
            continue
        n_valid += 1
        r = range_m[i]
        fg[i] = r < thr_flat[k]
        if r > bg_flat[k] + margin:
            farther[n_far] = i
            n_far += 1
    return fg, farther[:n_far], n_valid


@njit(cache=True, nogil=True)
def _heal(bg, thr, pixel, range_m, farther, margin):
    """bg[pixel[farther]] = range_m[farther] (the last point of a pixel wins, as numpy's assignment), then
    the threshold of every column next to a healed pixel, as _refresh_threshold computes it."""
    columns = bg.shape[1]
    bg_flat = bg.reshape(-1)
    for j in farther:
        bg_flat[pixel[j]] = range_m[j]
    for j in farther:
        r, c = divmod(pixel[j], columns)
        for dc in (-1, 0, 1):
            cc = (c + dc) % columns
            nb = min(min(_seen(bg[r, cc]), _seen(bg[r, (cc - 1) % columns])), _seen(bg[r, (cc + 1) % columns]))
            thr[r, cc] = nb - margin


@njit(cache=True, nogil=True)
def _seen(range_m):
    """A pixel never hit while learning (-inf) counts as infinitely far: nothing is nearer than it."""
    return range_m if np.isfinite(range_m) else np.float32(np.inf)
