"""Simulated ultrasonic rangefinders: exact geometry plus a realistic error model.

Theory of operation
-------------------
The true range of every sensor is the exact first hit inside its cone
(:func:`wsn_common.cone_geometry.first_hit_distance`); with crosstalk (docs/WIRELESS.md) a
neighbour's pulse may come first (``read(first_echo=...)``). One reading then goes through, in
order (``SensorModelConfig`` fields):

1. **dropout** (``dropout_prob``): the reading is not sent at all (``sent`` False);
2. **multiple reflection** (``multipath_prob``, only when there is a true echo): the pulse
   bounced off something else first and comes back too long by ``U(0, multipath_extra_m)``
   (the paper's Fig. 3);
3. **range noise**: ``+ N(0, noise_std_m)``; the result is clipped at 0 and a range beyond
   ``max_range_m`` is reported as no echo (NaN), so a long multipath echo is simply lost.

Randomness comes from one seeded ``numpy.random.Generator``. Each call draws a fixed number
of variates per sensor read (four), whatever the scene, so a simulator's output depends only on
its seed and on the sequence of calls (the scene and the subsets read). Processes that share
the sensors out should each seed their own simulator, e.g. with ``[world.seed, node_index]``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from wsn_common.config import SensorModelConfig
from wsn_common.geometry import SensorArray

from wsn_common.cone_geometry import WorldGeometry, first_hit_distance


@dataclass(frozen=True)
class SonarReadings:
    """One round of readings of n sensors.

    Attributes
    ----------
    ids : (n,) int64
        Sensor ids (wire ids), in the order read.
    ranges : (n,) float64
        Measured range, metres; NaN = no echo within max range (and NaN where not sent).
    sent : (n,) bool
        False = dropout: this reading is not transmitted at all.
    true_m : (n,) float64
        The exact first-hit distance, metres (+inf = nothing in range), for diagnostics.
    t : float or None
        Scenario time of the round, seconds, as given to :meth:`SonarSimulator.read`.
    """

    ids: np.ndarray
    ranges: np.ndarray
    sent: np.ndarray
    true_m: np.ndarray
    t: float | None = None

    def __len__(self) -> int:
        return int(self.ids.shape[0])


class SonarSimulator:
    """Reads sensors against a :class:`WorldGeometry` with noise, dropouts and multipath.

    Parameters
    ----------
    sensors : SensorArray
        All sensors this simulator may read.
    model : SensorModelConfig
        The error model (``noise_std_m``, ``dropout_prob``, ``multipath_prob``,
        ``multipath_extra_m``); ranges and apertures come from ``sensors``.
    seed : int or sequence of int
        Seed of the ``numpy.random.Generator``.
    """

    def __init__(self, sensors: SensorArray, model: SensorModelConfig, seed) -> None:
        self.sensors = sensors
        self.model = model
        self._rng = np.random.default_rng(seed)

    def read(self, geometry: WorldGeometry, t: float | None = None, index=None,
             first_echo: Callable[[np.ndarray], np.ndarray] | None = None) -> SonarReadings:
        """Read all sensors (or ``index``: positions into ``self.sensors``) once.

        Parameters
        ----------
        geometry : WorldGeometry
            The world as the sonars see it now.
        t : float, optional
            Scenario time, seconds, copied into the result.
        index : array_like of int, optional
            Positions (not ids) of the sensors to read; default all, in order.
        first_echo : callable, optional
            Maps the exact first hits of the sensors read to the range of the first echo each
            hears (``sensor_nodes.crosstalk.Crosstalk.first_echo_m``: another sensor's pulse may
            come first); the error model then applies to that. ``true_m`` stays the exact hit.

        Returns
        -------
        SonarReadings
        """
        sensors = self.sensors
        if index is not None:
            sensors = sensors.subset(np.asarray(index, dtype=np.int64))
        true_m = first_hit_distance(sensors, geometry)
        heard_m = true_m if first_echo is None else first_echo(true_m)
        ranges, sent = self.corrupt(heard_m, sensors.max_range_m)
        return SonarReadings(ids=np.asarray(sensors.ids, dtype=np.int64), ranges=ranges, sent=sent,
                             true_m=true_m, t=t)

    def corrupt(self, true_m: np.ndarray, max_range_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Apply the error model to true ranges (inf = nothing in range).

        Parameters
        ----------
        true_m, max_range_m : (n,) float64, metres

        Returns
        -------
        ranges : (n,) float64
            Metres, NaN = no echo or not sent.
        sent : (n,) bool
        """
        m = self.model
        true_m = np.asarray(true_m, dtype=np.float64)
        n = true_m.shape[0]
        u = self._rng.random((3, n))
        noise = self._rng.standard_normal(n)
        sent = u[0] >= m.dropout_prob
        echo = np.isfinite(true_m)
        r = np.where(echo, true_m, np.nan)
        multipath = echo & (u[1] < m.multipath_prob)
        r = r + np.where(multipath, u[2] * m.multipath_extra_m, 0.0)
        r = np.maximum(r + m.noise_std_m * noise, 0.0)
        r[(r > max_range_m) | ~sent] = np.nan
        return r, sent


__all__ = ["SonarReadings", "SonarSimulator"]
