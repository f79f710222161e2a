"""Which node hosts which sensor, and which readings the CCD accepts (pure, sans-IO).

The CCD knows every sensor's placement from its scenario configuration; nodes announce the
sensors they host. An announcement is accepted per sensor only if the placement matches the
configuration (within ``placement_tolerance_m`` and a small angle tolerance) and no other live
node hosts that sensor; everything else is rejected with a reason the service logs. Readings
are accepted only from the node that hosts the sensor, with a finite stamp, a range inside
``[0, max_range]`` (NaN = no echo) and a sequence number newer than the last one seen.

Sequence gaps are counted as readings lost in transit (a sensor's seq increases by one per
reading its node sends), but only plausible ones: a jump further than ``seq_window`` (either
way) is not a gap but another stream on that sensor (a node restarted within its lease, or a
forgery). Such a reading is rejected (``seq_jump``) and remembered as a candidate; the candidate
replaces the current stream only after ``resync_confirm`` consecutive readings of it with none
of the current stream in between, and (when ``validate`` is given the CCD's clock) only once
the current stream has been silent for ``resync_silence_s``. So one forged batch with seq 4e9
neither applies nor locks the real stream out, a forged stream flooding faster than the node
cannot take over a node that keeps speaking, and the counters stay truthful (no 3e12 readings
"lost").

Nothing here can tell a forged reading that continues a real stream from the real one; that
needs authenticated transport (``--secure``, docs/PROTOCOL.md "Security").

Announcements are trusted only from a node whose liveliness token the CCD sees (the service
reports tokens with ``node_alive`` / ``node_dead``): the token's session is the node, and its
end releases the node's sensors at once. Zenoh does not order a token against data, and a node
publishes its announcement before its token, so the last announcement refused for want of a
token is kept (for at most ``MAX_PENDING_ANNOUNCEMENTS`` nodes) and applied when that node's
token appears; the CCD's query at that moment brings the node's own answer right after. An announcement with no sensors is refused (it would
release every sensor of the node, which only its token's end may do).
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
REASON_SEQ_JUMP = "seq_jump"
REASON_STALE_STAMP = "stale_stamp"

# why a whole announcement is refused (``AnnounceResult.refused``)
REFUSED_NO_TOKEN = "no_token"
REFUSED_EMPTY = "empty"
REFUSED_KEY_MISMATCH = "key_mismatch"


def _angle_diff(a: float, b: float) -> float:
    return abs((a - b + np.pi) % (2 * np.pi) - np.pi)


@dataclass
class AnnounceResult:
    node_id: str
    accepted: list[int] = field(default_factory=list)  # sensor ids
    rejected: list[tuple[int, str]] = field(default_factory=list)  # (sensor id, reason)
    refused: str | None = None  # the whole announcement was refused: REFUSED_*; nothing changed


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


MAX_PENDING_ANNOUNCEMENTS = 256


class SensorRegistry:
    """Hosting and reading validation. ``seq_window`` / ``resync_confirm``: see the module
    docstring. With a ``now`` given to ``validate``, stamps more than ``future_tolerance_s``
    ahead of it are ``bad_stamp`` and stamps older than ``max_age_s`` (the aggregation window:
    they would expire at once) are ``stale_stamp``; without one (offline replays) only
    non-finite stamps are refused."""

    def __init__(self, sensors: SensorArray, placement_tolerance_m: float = 1e-3, *,
                 seq_window: int = 100_000, resync_confirm: int = 3, resync_silence_s: float = 0.5,
                 future_tolerance_s: float = 0.5, max_age_s: float = float("inf")) -> None:
        self.sensors = sensors
        self.tolerance_m = placement_tolerance_m
        self.seq_window = int(seq_window)
        self.resync_confirm = int(resync_confirm)
        self.resync_silence_s = float(resync_silence_s)
        self.future_tolerance_s = float(future_tolerance_s)
        self.max_age_s = float(max_age_s)
        n = len(sensors)
        self._owner = np.full(n, -1, dtype=np.int64)  # node code hosting each sensor
        self._last_seq = np.full(n, -1, dtype=np.int64)
        self._cand_seq = np.full(n, -1, dtype=np.int64)  # a jumped stream's last seq, -1: none
        self._cand_n = np.zeros(n, dtype=np.int64)       # its consecutive readings so far
        self._last_t = np.full(n, -np.inf)  # CCD time the current stream last advanced
        self._codes: dict[str, int] = {}
        self._names: list[str] = []
        self._alive: set[str] = set()
        self._pending: dict[str, SensorAnnouncement] = {}  # refused for want of a token

    # ---- nodes --------------------------------------------------------------------------------
    def _code(self, node_id: str) -> int:
        if node_id not in self._codes:
            self._codes[node_id] = len(self._names)
            self._names.append(node_id)
        return self._codes[node_id]

    def node_alive(self, node_id: str) -> AnnounceResult | None:
        """A node's token appeared; applies its announcement kept aside, if any (its result)."""
        self._alive.add(node_id)
        self._code(node_id)
        ann = self._pending.pop(node_id, None)
        return self.announce(ann) if ann is not None else None

    def node_dead(self, node_id: str) -> np.ndarray:
        """Mark a node dead; return the sensor positions it hosted (their evidence must go)."""
        self._alive.discard(node_id)
        self._pending.pop(node_id, None)
        if node_id not in self._codes:
            return np.zeros(0, dtype=np.int64)
        code = self._codes[node_id]
        idx = np.flatnonzero(self._owner == code)
        self._owner[idx] = -1
        self._forget_seq(idx)
        return idx

    def _forget_seq(self, idx) -> None:
        self._last_seq[idx] = -1
        self._last_t[idx] = -np.inf
        self._cand_seq[idx] = -1
        self._cand_n[idx] = 0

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

    def announce(self, ann: SensorAnnouncement, key_node_id: str | None = None) -> AnnounceResult:
        """Register a node's sensors; a node re-announcing replaces its previous set.

        Refused whole (``AnnounceResult.refused``, nothing changes) when the node holds no
        liveliness token, when ``key_node_id`` (the key's segment) is not the payload's
        ``node_id``, or when it lists no sensors."""
        result = AnnounceResult(ann.node_id)
        if key_node_id is not None and key_node_id != ann.node_id:
            result.refused = REFUSED_KEY_MISMATCH
            return result
        if ann.node_id not in self._alive:
            result.refused = REFUSED_NO_TOKEN
            self._pending.pop(ann.node_id, None)
            self._pending[ann.node_id] = ann
            while len(self._pending) > MAX_PENDING_ANNOUNCEMENTS:
                self._pending.pop(next(iter(self._pending)))
            return result
        if not ann.sensors:
            result.refused = REFUSED_EMPTY
            return result
        code = self._code(ann.node_id)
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
                self._forget_seq(i)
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
        seq = records["seq"].astype(np.int64)
        # only a plausible continuation advances a stream (a shed forged seq must not move it)
        cur = np.where(mine, self._last_seq[np.where(mine, idx, 0)], -1)
        good = mine & (cur >= 0) & (seq > cur) & (seq - cur <= self.seq_window)
        np.maximum.at(self._last_seq, idx[good], seq[good])

    def validate(self, node_id: str, records: np.ndarray, now: float | None = None) -> ValidatedBatch:
        """Split a decoded batch (``protocol.READING_DTYPE``) into accepted readings and counts;
        ``now`` (CCD clock, seconds) enables the stamp checks of the class docstring."""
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
        if now is not None:
            with np.errstate(invalid="ignore"):
                reject(stamp > now + self.future_tolerance_s, REASON_BAD_STAMP)
                reject(stamp < now - self.max_age_s, REASON_STALE_STAMP)
        echo = ~np.isnan(rng)
        bad_range = echo & (~np.isfinite(rng) | (rng < 0)
                            | (rng > self.sensors.max_range_m[safe_idx] + RANGE_TOLERANCE_M))
        reject(bad_range, REASON_OUT_OF_RANGE)

        lost = self._sequence(idx, seq, ok, reject, now)
        keep = np.flatnonzero(ok)
        return ValidatedBatch(idx[keep], rng[keep], stamp[keep], rejected, lost)

    # ---- sequence numbers ---------------------------------------------------------------------
    def _sequence(self, idx: np.ndarray, seq: np.ndarray, ok: np.ndarray, reject, now: float | None) -> int:
        """Check the sequence numbers of the readings still ``ok``; returns the readings lost.

        Per sensor, in batch order. Sensors whose readings all lie within ``seq_window`` of
        their predecessor (the honest case) take the vectorised path; a sensor with a jump, or
        with a jumped candidate stream pending, takes the per-reading rules of the module
        docstring."""
        cand = np.flatnonzero(ok)
        if cand.size == 0:
            return 0
        order = cand[np.argsort(idx[cand], kind="stable")]
        s_idx = idx[order]
        s_seq = seq[order]
        first = np.ones(order.size, dtype=bool)
        first[1:] = s_idx[1:] != s_idx[:-1]
        group = np.cumsum(first) - 1
        prev = np.empty(order.size, dtype=np.int64)
        prev[first] = self._last_seq[s_idx[first]]
        prev[~first] = s_seq[np.flatnonzero(~first) - 1]
        jump = (prev >= 0) & (np.abs(s_seq - prev) > self.seq_window)
        slow_group = np.zeros(int(group[-1]) + 1, dtype=bool)
        slow_group[group[jump]] = True
        slow_group[group[first][self._cand_seq[s_idx[first]] >= 0]] = True
        slow = slow_group[group]
        stale_mask = np.zeros(idx.shape[0], dtype=bool)
        jump_mask = np.zeros(idx.shape[0], dtype=bool)
        lost = self._sequence_fast(order[~slow], s_idx[~slow], s_seq[~slow], first[~slow],
                                   group[~slow], stale_mask, now)
        for k in np.flatnonzero(slow).tolist():
            lost += self._sequence_one(int(s_idx[k]), int(s_seq[k]), int(order[k]), stale_mask, jump_mask, now)
        reject(stale_mask, REASON_STALE_SEQ)
        reject(jump_mask, REASON_SEQ_JUMP)
        return lost

    def _sequence_fast(self, order, s_idx, s_seq, first, group, stale_mask, now: float | None) -> int:
        """A reading is new only if its seq is above every seq accepted before it (stored or
        earlier in this batch); gaps between consecutive accepted seqs are readings lost."""
        if order.size == 0:
            return 0
        # running max of (stored last seq, earlier seqs of the group), via an offset per
        # group so one maximum.accumulate serves all groups (seqs are below 2**32)
        base = self._last_seq[s_idx[first]]  # -1 where none
        _, group = np.unique(group, return_inverse=True)
        offset = group.astype(np.int64) << 34
        with_prev = np.empty(order.size, dtype=np.int64)
        with_prev[first] = base
        with_prev[~first] = s_seq[np.flatnonzero(~first) - 1]
        running = np.maximum.accumulate(np.maximum(with_prev, base[group]) + 1 + offset) - offset - 1
        stale = s_seq <= running
        gaps = np.where(~stale & (running >= 0), s_seq - running - 1, 0)
        stale_mask[order[stale]] = True
        newest = np.where(stale, -1, s_seq)
        np.maximum.at(self._last_seq, s_idx, newest)
        if now is not None:
            self._last_t[s_idx[~stale]] = now
        return int(gaps.sum())

    def _sequence_one(self, i: int, s: int, pos: int, stale_mask, jump_mask, now: float | None) -> int:
        """One reading of a sensor with a jump or a pending candidate stream; readings lost."""
        last, w = int(self._last_seq[i]), self.seq_window
        if last < 0:  # a fresh stream (new node, or after its node's token went)
            self._last_seq[i] = s
            self._last_t[i] = -np.inf if now is None else now
            return 0
        if 0 < s - last <= w:  # the current stream spoke: a pending candidate is dropped
            self._last_seq[i] = s
            self._last_t[i] = -np.inf if now is None else now
            self._cand_seq[i], self._cand_n[i] = -1, 0
            return s - last - 1
        if last - w <= s <= last:
            stale_mask[pos] = True
            return 0
        c = int(self._cand_seq[i])
        self._cand_n[i] = self._cand_n[i] + 1 if (c >= 0 and 0 < s - c <= w) else 1
        self._cand_seq[i] = s
        silent = now is None or now - self._last_t[i] >= self.resync_silence_s
        if self._cand_n[i] >= self.resync_confirm and silent:  # the other stream is the node's now
            self._last_seq[i] = s
            self._last_t[i] = -np.inf if now is None else now
            self._cand_seq[i], self._cand_n[i] = -1, 0
            return 0
        jump_mask[pos] = True
        return 0
