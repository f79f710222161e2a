"""Discs on the raster: the one rule for which raster offsets a disc of a given radius covers.

A robot's footprint, a clearance margin and a lethal overlay are all discs of ``radius_pts``
raster points (metres / resolution). The disc holds the offsets ``(di, dj)`` with
``di^2 + dj^2 <= radius_pts^2`` (with a tiny tolerance, so a radius that is an exact multiple of
the resolution keeps its boundary points). Every consumer (the CCD's cost field, its navigator,
the local-only robot) takes its discs from here.
"""

from __future__ import annotations

import numpy as np

FAR_POINTS = 1 << 30  # "no unsafe point in this row": larger than any raster width
DISC_TOLERANCE = 1e-9  # tolerance on the disc boundary (radius an exact multiple of the resolution)


def disc_half_widths(radius_pts: float) -> np.ndarray:
    """Half-widths of a raster disc, row by row.

    Parameters
    ----------
    radius_pts : float
        Disc radius in raster points (metres / resolution), >= 0.

    Returns
    -------
    np.ndarray
        Shape (2R + 1,), int64, with ``R = floor(radius_pts)``: entry ``R + di`` is the largest
        ``dj`` with ``di^2 + dj^2 <= radius_pts^2``.
    """
    r = int(np.floor(radius_pts + DISC_TOLERANCE))
    di = np.arange(-r, r + 1, dtype=float)
    return np.floor(np.sqrt(np.maximum(radius_pts**2 - di**2, 0.0)) + DISC_TOLERANCE).astype(np.int64)



def disc_offsets(radius_pts: float) -> np.ndarray:
    """Every raster offset a disc covers, row by row (from :func:`disc_half_widths`).

    Parameters
    ----------
    radius_pts : float
        Disc radius in raster points (metres / resolution), >= 0.

    Returns
    -------
    np.ndarray
        Shape (k, 2), int64 ``(di, dj)`` with ``di^2 + dj^2 <= radius_pts^2``, sorted by di, then dj.
    """
    half = disc_half_widths(radius_pts)
    r = (len(half) - 1) // 2
    di = np.repeat(np.arange(-r, r + 1, dtype=np.int64), 2 * half + 1)
    dj = np.concatenate([np.arange(-h, h + 1, dtype=np.int64) for h in half])
    return np.stack([di, dj], axis=1)

def dilate_disc(bad: np.ndarray, radius_pts: float, outside: bool = False) -> np.ndarray:
    """Points within ``radius_pts`` of a True point of ``bad`` (disc dilation), same shape.

    Parameters
    ----------
    bad : np.ndarray
        Shape (h, w), bool.
    radius_pts : float
        Disc radius in raster points (metres / resolution).
    outside : bool
        What lies beyond the array's edges: False (nothing) or True (every point there is bad,
        so a band of width R along the edges comes out True).

    Returns
    -------
    np.ndarray
        Shape (h, w), bool.
    """
    r = int(np.floor(radius_pts + DISC_TOLERANCE))
    padded = np.pad(np.asarray(bad, dtype=bool), r, constant_values=outside)
    return dilate_padded(padded, radius_pts)


def dilate_padded(bad: np.ndarray, radius_pts: float) -> np.ndarray:
    """Disc dilation of an already padded mask: the result drops the R-point margin.

    ``bad`` has shape (h, w) including a margin of R = floor(radius_pts) points on every side;
    the result, shape (h - 2R, w - 2R), covers the inner part only.
    """
    half = disc_half_widths(radius_pts)
    r = (len(half) - 1) // 2
    h, w = bad.shape
    oh, ow = h - 2 * r, w - 2 * r
    if oh <= 0 or ow <= 0:
        return np.zeros((max(oh, 0), max(ow, 0)), dtype=bool)
    idx = np.arange(w, dtype=np.int32)
    last = np.maximum.accumulate(np.where(bad, idx, np.int32(-FAR_POINTS)), axis=1)
    nxt = np.minimum.accumulate(np.where(bad, idx, np.int32(FAR_POINTS))[:, ::-1], axis=1)[:, ::-1]
    hd = np.minimum(idx - last, nxt - idx)  # horizontal distance to the nearest bad point
    out = np.zeros((oh, ow), dtype=bool)
    for k in range(2 * r + 1):  # k = di + R
        out |= hd[k:k + oh, r:r + ow] <= half[k]
    return out
