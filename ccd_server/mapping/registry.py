"""Which node hosts which sensor, and which readings the CCD accepts (pure, sans-IO).

The CCD knows every sensor's placement from its scenario configuration; nodes announce the
sensors they host. An announcement is accepted per sensor only if the placement matches the
configuration (within ``placement_tolerance_m`` and a small angle tolerance) and no other live
node hosts that sensor; everything else is rejected with a reason the service logs. Readings
are accepted only from the node that hosts the sensor, with a finite stamp, a range inside
``[0, max_range]`` (NaN = no echo) and a sequence number newer than the last one seen.

Sequence gaps are counted as readings lost in transit (a sensor's seq increases by one per
reading its node sends).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from wsn_common.geometry import SensorArray
from wsn_common.protocol import SensorAnnouncement, SensorInfo

ANGLE_TOLERANCE_RAD = 1e-3
RANGE_TOLERANCE_M = 1e-6

REASON_UNKNOWN_SENSOR = "unknown_sensor"
REASON_NOT_HOSTED = "sensor_not_hosted_by_node"
REASON_OUT_OF_RANGE = "range_out_of_bounds"
REASON_BAD_STAMP = "bad_stamp"
REASON_STALE_SEQ = "stale_or_duplicate_seq"
REASON_NODE_DEAD = "node_not_alive"


def _angle_diff(a: float, b: float) -> float:
    return abs((a - b + np.pi) % (2 * np.pi) - np.pi)


@dataclass
class AnnounceResult:
    node_id: str
    accepted: list[int] = field(default_factory=list)  # sensor ids
    rejected: list[tuple[int, str]] = field(default_factory=list)  # (sensor id, reason)


@dataclass
class ValidatedBatch:
    """A batch's acceptable readings (positions into the SensorArray) and its rejections."""

    index: np.ndarray  # (k,) int64
    range_m: np.ndarray  # (k,) float64, NaN = no echo
    stamp: np.ndarray  # (k,) float64
    rejected: dict[str, int]
    lost: int  # readings missing by sequence gaps

    @property
    def n_rejected(self) -> int:
        return sum(self.rejected.values())


class SensorRegistry:
    def __init__(self, sensors: SensorArray, placement_tolerance_m: float = 1e-3) -> None:
        self.sensors = sensors
        self.tolerance_m = placement_tolerance_m
        n = len(sensors)
        self._owner = np.full(n, -1, dtype=np.int64)  # node code hosting each sensor
        self._last_seq = np.full(n, -1, dtype=np.int64)
        self._codes: dict[str, int] = {}
        self._names: list[str] = []
        self._alive: set[str] = set()

    # ---- nodes --------------------------------------------------------------------------------
    def _code(self, node_id: str) -> int:
        if node_id not in self._codes:
            self._codes[node_id] = len(self._names)
            self._names.append(node_id)
        return self._codes[node_id]

    def node_alive(self, node_id: str) -> None:
        self._alive.add(node_id)
        self._code(node_id)

    def node_dead(self, node_id: str) -> np.ndarray:
        """Mark a node dead; return the sensor positions it hosted (their evidence must go)."""
        self._alive.discard(node_id)
        if node_id not in self._codes:
            return np.zeros(0, dtype=np.int64)
        code = self._codes[node_id]
        idx = np.flatnonzero(self._owner == code)
        self._owner[idx] = -1
        self._last_seq[idx] = -1
        return idx

    @property
    def alive_nodes(self) -> set[str]:
        return set(self._alive)

    def sensors_alive(self) -> int:
        alive_codes = [self._codes[n] for n in self._alive if n in self._codes]
        if not alive_codes:
            return 0
        return int(np.isin(self._owner, alive_codes).sum())

    def sensors_known(self) -> int:
        return int((self._owner >= 0).sum())

    def hosted_by(self, node_id: str) -> np.ndarray:
        if node_id not in self._codes:
            return np.zeros(0, dtype=np.int64)
        return np.flatnonzero(self._owner == self._codes[node_id])

    # ---- announcements ------------------------------------------------------------------------
    def _mismatch(self, i: int, info: SensorInfo) -> str | None:
        s = self.sensors
        d = float(np.hypot(s.x_m[i] - info.x_m, s.y_m[i] - info.y_m))
        if d > self.tolerance_m:
            return (f"position ({info.x_m:.4f}, {info.y_m:.4f}) is {d:.4f} m from the configured "
                    f"({s.x_m[i]:.4f}, {s.y_m[i]:.4f})")
        if _angle_diff(float(s.heading_rad[i]), info.heading_rad) > ANGLE_TOLERANCE_RAD:
            return f"heading {info.heading_rad:.4f} rad differs from the configured {s.heading_rad[i]:.4f}"
        if abs(np.deg2rad(info.aperture_deg) - s.aperture_rad[i]) > ANGLE_TOLERANCE_RAD:
            return f"aperture {info.aperture_deg} deg differs from the configured {np.rad2deg(s.aperture_rad[i]):.3f}"
        if abs(info.max_range_m - s.max_range_m[i]) > self.tolerance_m:
            return f"max range {info.max_range_m} m differs from the configured {s.max_range_m[i]}"
        return None

    def announce(self, ann: SensorAnnouncement) -> AnnounceResult:
        """Register a node's sensors; a node re-announcing replaces its previous set."""
        result = AnnounceResult(ann.node_id)
        code = self._code(ann.node_id)
        self._alive.add(ann.node_id)
        ids = np.array([s.id for s in ann.sensors], dtype=np.int64)
        pos = self.sensors.index_of(ids) if len(ids) else np.zeros(0, dtype=np.int64)
        keep_new = set()
        for info, i in zip(ann.sensors, pos.tolist()):
            if i < 0:
                result.rejected.append((info.id, "unknown sensor id"))
                continue
            owner = int(self._owner[i])
            if owner >= 0 and owner != code and self._names[owner] in self._alive:
                result.rejected.append((info.id, f"already hosted by node {self._names[owner]!r}"))
                continue
            why = self._mismatch(i, info)
            if why is not None:
                result.rejected.append((info.id, why))
                continue
            if owner != code:
                self._last_seq[i] = -1
            self._owner[i] = code
            keep_new.add(i)
            result.accepted.append(info.id)
        # sensors this node hosted before but no longer announces are released
        for i in np.flatnonzero(self._owner == code).tolist():
            if i not in keep_new:
                self._owner[i] = -1
        return result

    # ---- readings -----------------------------------------------------------------------------
    def skip(self, node_id: str, records: np.ndarray) -> None:
        """Advance the sequence numbers of a batch the CCD shed without applying it."""
        if node_id not in self._alive or records.shape[0] == 0:
            return
        idx = self.sensors.index_of(records["sensor_id"].astype(np.int64))
        mine = (idx >= 0)
        mine[mine] = self._owner[idx[mine]] == self._codes[node_id]
        np.maximum.at(self._last_seq, idx[mine], records["seq"].astype(np.int64)[mine])

    def validate(self, node_id: str, records: np.ndarray) -> ValidatedBatch:
        """Split a decoded batch (``protocol.READING_DTYPE``) into accepted readings and counts."""
        n = int(records.shape[0])
        rejected: dict[str, int] = {}
        if n == 0:
            e = np.zeros(0)
            return ValidatedBatch(np.zeros(0, np.int64), e, e, rejected, 0)
        if node_id not in self._alive:
            rejected[REASON_NODE_DEAD] = n
            e = np.zeros(0)
            return ValidatedBatch(np.zeros(0, np.int64), e, e, rejected, 0)
        code = self._codes[node_id]
        idx = self.sensors.index_of(records["sensor_id"].astype(np.int64))
        rng = records["range_m"].astype(np.float64)
        stamp = records["stamp"].astype(np.float64)
        seq = records["seq"].astype(np.int64)
        ok = np.ones(n, dtype=bool)

        def reject(mask: np.ndarray, reason: str) -> None:
            bad = mask & ok
            c = int(bad.sum())
            if c:
                rejected[reason] = rejected.get(reason, 0) + c
                ok[bad] = False

        reject(idx < 0, REASON_UNKNOWN_SENSOR)
        safe_idx = np.where(idx < 0, 0, idx)
        reject(self._owner[safe_idx] != code, REASON_NOT_HOSTED)
        reject(~np.isfinite(stamp), REASON_BAD_STAMP)
        echo = ~np.isnan(rng)
        bad_range = echo & (~np.isfinite(rng) | (rng < 0)
                            | (rng > self.sensors.max_range_m[safe_idx] + RANGE_TOLERANCE_M))
        reject(bad_range, REASON_OUT_OF_RANGE)

        # sequence numbers, per sensor, in batch order: a reading is new only if its seq is
        # above every seq accepted before it (stored or earlier in this batch); gaps between
        # consecutive accepted seqs are readings lost in transit
        lost = 0
        cand = np.flatnonzero(ok)
        if cand.size:
            order = cand[np.argsort(idx[cand], kind="stable")]
            s_idx = idx[order]
            s_seq = seq[order]
            first = np.ones(order.size, dtype=bool)
            first[1:] = s_idx[1:] != s_idx[:-1]
            group = np.cumsum(first) - 1
            # running max of (stored last seq, earlier seqs of the group), via an offset per
            # group so one maximum.accumulate serves all groups (seqs are below 2**32)
            base = self._last_seq[s_idx[first]]  # -1 where none
            offset = group.astype(np.int64) << 34
            with_prev = np.empty(order.size, dtype=np.int64)
            with_prev[first] = base
            with_prev[~first] = s_seq[np.flatnonzero(~first) - 1]
            running = np.maximum.accumulate(np.maximum(with_prev, base[group]) + 1 + offset) - offset - 1
            stale = s_seq <= running
            gaps = np.where(~stale & (running >= 0), s_seq - running - 1, 0)
            lost = int(gaps.sum())
            reject_mask = np.zeros(n, dtype=bool)
            reject_mask[order[stale]] = True
            reject(reject_mask, REASON_STALE_SEQ)
            newest = np.where(stale, -1, s_seq)
            np.maximum.at(self._last_seq, s_idx, newest)
        keep = np.flatnonzero(ok)
        return ValidatedBatch(idx[keep], rng[keep], stamp[keep], rejected, lost)
