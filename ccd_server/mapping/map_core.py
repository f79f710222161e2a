"""The CCD's map state machine, sans-IO: bytes and announcements in, map and counters out.

``MapCore`` composes the sensor registry (who hosts what, which readings are valid), the fuzzy
map, the log-odds baseline and the robot-echo filter. The asyncio service shells
(``ccd_server.service``) only feed it payloads, through ``backlog.ReadingBacklog``, and publish
what it returns; tests drive it directly with bytes.

Accounting invariant (checked by tests): every reading of every batch that reaches
``on_batches`` ends in exactly one of ``applied``, ``filtered`` (explained by a robot: its
occupied arc is never applied; the sensor's earlier evidence is held when it saw past the robot,
else the reading enters as free space up to the echo, ``_robot_readings``), ``rejected`` (with a reason) or
``dropped`` (a batch the CCD had to shed under overload, counted from its header). Readings missing by sequence gaps were
never received; they are counted apart as ``lost``.
"""

from __future__ import annotations

import io
import logging
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ccd_server.mapping.baselines import LogOddsGrid, binary_occupancy
from wsn_common.config import ScenarioConfig
from wsn_common.errors import ConfigError, MessageError
from wsn_common.cone_footprints import ConeFootprints
from ccd_server.mapping.fuzzy_map import FuzzyMap
from wsn_common.geometry import Grid, scenario_sensors
from wsn_common.protocol import (PROTOCOL_VERSION, READING_DTYPE, READING_SIZE, READINGS_HEADER_SIZE, CcdStatus,
                                 SensorAnnouncement, decode_readings, peek_reading_count)
from wsn_common.regions import DirtyRegion
from wsn_common.robot_motion import as_moving_discs
from ccd_server.mapping.registry import AnnounceResult, SensorRegistry
from ccd_server.mapping.robot_filter import robot_echo_range
from wsn_common.tiling import Tile, bbox_meets

log = logging.getLogger("ccd_server.map")


@dataclass
class Counters:
    received: int = 0
    applied: int = 0
    filtered: int = 0
    rejected: int = 0
    dropped: int = 0
    lost: int = 0
    batches: int = 0
    batches_malformed: int = 0
    rejected_reasons: dict[str, int] = field(default_factory=dict)

    def reject(self, reasons: dict[str, int]) -> None:
        for k, v in reasons.items():
            self.rejected += v
            self.rejected_reasons[k] = self.rejected_reasons.get(k, 0) + v


class MapCore:
    """The whole map, or with ``tile`` one tile of it (a tiled CCD's worker, ``tiling``): then
    the map covers only the tile's rectangle (its regions are tile-local), readings of sensors
    whose cones miss the tile are rejected as ``not_in_tile``, and there is no baseline."""

    def __init__(self, cfg: ScenarioConfig, *, with_baselines: bool = True,
                 tile: Tile | None = None, clock: Callable[[], float] | None = None) -> None:
        """``clock`` (the services pass ``time.time``) enables the stamp checks against the
        CCD's clock (``bad_stamp`` ahead of it, ``stale_stamp`` older than the window);
        offline replays of old stamps leave it None."""
        self.cfg = cfg
        self.grid = Grid.from_config(cfg.area)
        self.sensors = scenario_sensors(cfg)
        self.clock = clock
        self.registry = SensorRegistry(
            self.sensors, cfg.ccd.placement_tolerance_m, seq_window=cfg.ccd.seq_window,
            resync_confirm=cfg.ccd.seq_resync_confirm, resync_silence_s=cfg.ccd.seq_resync_silence_s,
            future_tolerance_s=cfg.ccd.future_stamp_tolerance_s,
            max_age_s=cfg.aggregation.window_s)
        self.tile = tile
        if tile is None:
            self.map = FuzzyMap(self.grid, self.sensors, cfg.sensor_model, cfg.aggregation)
            self.in_tile = None
        else:
            whole = ConeFootprints.of(self.grid, self.sensors, cfg.sensor_model)
            self.map = FuzzyMap(self.grid, self.sensors, cfg.sensor_model, cfg.aggregation,
                                window=tile.region, max_cover=whole.max_cover)
            self.in_tile = bbox_meets(whole.bbox, tile.region)
            with_baselines = False
        self.logodds = (LogOddsGrid(self.grid, self.sensors, cfg.sensor_model, cfg.baselines,
                                    cones=self.map.cones) if with_baselines else None)
        self.counters = Counters()
        self.truth = np.zeros(self.grid.shape, dtype=np.uint8)
        self.robot_discs = np.zeros((0, 6))  # (x, y, radius, vx, vy, pose_stamp)
        # per sensor, its window as it was before an applied reading last dropped it (its newest
        # range, fill and the dropping reading's stamp; fill 0 = none): ``_robot_readings``
        # restores it when that reading turns out to be a robot's own echo (``_note_drops``)
        n = len(self.sensors)
        self._pre_drop_range = np.full(n, np.nan)
        self._pre_drop_fill = np.zeros(n, dtype=np.int64)
        self._pre_drop_t = np.full(n, -np.inf)
        self.started = time.time()

    @property
    def version(self) -> int:
        return self.map.version

    # ---- nodes ---------------------------------------------------------------------------------
    def on_announcement(self, ann: SensorAnnouncement, key_node_id: str | None = None) -> AnnounceResult:
        res = self.registry.announce(ann, key_node_id)
        if res.refused is not None:
            log.warning("node %s: announcement refused (%s)", ann.node_id, res.refused)
            return res
        for sid, why in res.rejected:
            log.warning("node %s: placement of sensor %d rejected: %s", ann.node_id, sid, why)
        if res.accepted:
            log.info("node %s: %d sensors accepted", ann.node_id, len(res.accepted))
        return res

    def on_node_alive(self, node_id: str) -> None:
        res = self.registry.node_alive(node_id)
        if res is not None and res.accepted:
            log.info("node %s: %d sensors accepted (announced before its token)", node_id, len(res.accepted))

    def on_node_dead(self, node_id: str) -> DirtyRegion:
        """Forget a dead node's sensors: their area returns to indeterminate, never stays safe."""
        idx = self.registry.node_dead(node_id)
        log.warning("node %s is gone: forgetting %d sensors", node_id, idx.size)
        self._pre_drop_fill[idx] = 0
        return self.map.forget(idx) if idx.size else DirtyRegion.none()

    # ---- readings --------------------------------------------------------------------------------
    def drop_batch(self, node_id: str, payload: bytes, *, advance_seq: bool = True) -> None:
        """Count a batch shed under overload (its readings are dropped, not silently lost).

        With ``advance_seq`` (the batch is older than everything still queued) its sequence
        numbers advance the registry, so the shed readings are not counted a second time as
        lost in transit."""
        self.counters.batches += 1
        try:
            records = decode_readings(payload)
        except MessageError:
            self.counters.batches_malformed += 1
            n = peek_reading_count(payload)
            if n is not None:
                self.counters.received += n
                self.counters.reject({"malformed_batch": n})
            return
        self.counters.received += int(records.shape[0])
        self.counters.dropped += int(records.shape[0])
        if advance_seq:
            self.registry.skip(node_id, records)

    def drop_batches(self, node_id: str, payloads: list[bytes], *, advance_seq: bool = True) -> None:
        """``drop_batch`` for many batches of one node at once, oldest first: under a flood the
        CCD sheds thousands of batches a second, so the well-formed ones are read as one array
        and the sequence numbers advanced in one call (per batch, decoding and skipping cost
        several times what receiving it did). Without ``advance_seq`` they are only counted:
        the caller advances the sequence numbers with a newer shed batch of the same sensors."""
        good: list[memoryview] = []
        for payload in payloads:
            n = peek_reading_count(payload)
            if (n is None or len(payload) != READINGS_HEADER_SIZE + n * READING_SIZE
                    or payload[4] != PROTOCOL_VERSION):
                self.drop_batch(node_id, payload)  # malformed: counted as drop_batch counts it
            else:
                good.append(memoryview(payload)[READINGS_HEADER_SIZE:])
        if not good:
            return
        n = sum(len(g) for g in good) // READING_SIZE
        self.counters.batches += len(good)
        self.counters.received += n
        self.counters.dropped += n
        if advance_seq:
            self.registry.skip(node_id, np.frombuffer(b"".join(good), dtype=READING_DTYPE))

    def on_batches(self, batches: list[tuple[str, bytes]]) -> DirtyRegion:
        """Decode, validate, filter and apply a burst of ``(node_id, payload)`` batches.

        Validation runs once per node per burst (its batches concatenated in arrival order),
        so a burst of many one-reading samples costs about what one batch costs."""
        parts_i, parts_r, parts_t = [], [], []
        c = self.counters
        per_node: dict[str, list[np.ndarray]] = {}
        for node_id, payload in batches:
            c.batches += 1
            try:
                records = decode_readings(payload)
            except MessageError as err:
                c.batches_malformed += 1
                n = peek_reading_count(payload)
                if n is not None:  # a readable header: its readings are rejected, and counted
                    c.received += n
                    c.reject({"malformed_batch": n})
                log.debug("malformed batch from %s: %s", node_id, err)
                continue
            c.received += int(records.shape[0])
            per_node.setdefault(node_id, []).append(records)
        now = self.clock() if self.clock is not None else None
        for node_id, chunks in per_node.items():
            records = chunks[0] if len(chunks) == 1 else np.concatenate(chunks)
            v = self.registry.validate(node_id, records, now)
            c.reject(v.rejected)
            c.lost += v.lost
            index, range_m, stamp = v.index, v.range_m, v.stamp
            if self.in_tile is not None and index.size:
                mine = self.in_tile[index]
                if not mine.all():  # a node routing with another layout: say so, never apply
                    c.reject({"not_in_tile": int(index.size - mine.sum())})
                    index, range_m, stamp = index[mine], range_m[mine], stamp[mine]
            if index.size:
                parts_i.append(index)
                parts_r.append(range_m)
                parts_t.append(stamp)
        if not parts_i:
            return DirtyRegion.none()
        idx = np.concatenate(parts_i)
        rng = np.concatenate(parts_r)
        stp = np.concatenate(parts_t)
        expected = robot_echo_range(self.sensors, idx, rng, self.robot_discs,
                                    self.cfg.ccd.robot_echo_margin_m, stp, self.cfg.ccd.robot_disc_horizon_s)
        explained = ~np.isnan(expected)
        n_explained = int(explained.sum())
        c.filtered += n_explained
        c.applied += idx.size - n_explained
        dirty = DirtyRegion.none()
        keep = ~explained
        if n_explained:
            held, dirty = self._robot_readings(idx, rng, stp, expected, explained)
            keep = ~held
            rng = np.where(explained, -rng, rng)  # free up to the echo, no occupied arc
        ki, kr, kt = idx[keep], rng[keep], stp[keep]
        fill_before, last_before = self.map.window_fill(ki), self.map.latest(ki)
        dirty = dirty.union(self.map.apply(ki, kr, kt))
        self._note_drops(ki, kt, fill_before, last_before)
        if self.logodds is not None:  # the same readings; the baseline has no window to hold
            self.logodds.apply(ki, kr)
        return dirty

    def _robot_readings(self, idx: np.ndarray, rng: np.ndarray, stp: np.ndarray,
                        expected: np.ndarray, explained: np.ndarray) -> tuple[np.ndarray, DirtyRegion]:
        """Which robot-explained readings hold their sensor's window; forget stale robot echoes.

        A sensor whose newest windowed reading saw past the robot (no echo, or an echo beyond
        the robot's expected range plus the margin) keeps that evidence, re-stamped: the robot
        hides what is behind it, and it leaves no dark hole there. Any other explained reading
        is applied as free space up to its echo with no occupied arc, what the sonar says about
        the space in front of its first echo. Its sensor's older echoes go first: they are the
        robot's own, applied before the CCD knew the robot (a new CCD before the robot's first
        pose, a forgotten robot), or stale ones in front of it; held, they would box a standing
        robot in for good. A window a re-sync emptied is refilled the same way, so the space
        between the sensors and a standing robot becomes safe again. Returns the mask of held
        readings and the region forgotten.
        """
        sub = np.flatnonzero(explained)
        s = idx[sub]
        fill = self.map.window_fill(s)
        last = self.map.latest(s)
        margin = self.cfg.ccd.robot_echo_margin_m
        with np.errstate(invalid="ignore"):
            sees_past = (fill > 0) & (np.isnan(last) | (last > expected[sub] + margin))
            stale = (fill > 0) & ~sees_past & ~np.signbit(last)  # an echo, not free-up-to
        held = np.zeros(idx.shape[0], dtype=bool)
        held[sub[sees_past]] = True
        if held.any():
            self.map.hold(idx[held], stp[held])
        gone = np.unique(s[stale])
        dirty = self.map.forget(gone) if gone.size else DirtyRegion.none()
        if gone.size:
            restored, region = self._restore(sub[stale], s[stale], stp[sub[stale]], expected[sub[stale]])
            held[restored] = True
            dirty = dirty.union(region)
        return held, dirty

    def _note_drops(self, idx: np.ndarray, stp: np.ndarray, fill_before: np.ndarray,
                    last_before: np.ndarray) -> None:
        """Remember the windows the readings just applied dropped (a range jump, ``drop_on_jump_m``).

        The nodes put a robot into their world with its first pose, and the CCD's echo filter
        learns its disc a hop later (a tiled CCD's workers from the coordinator): the readings
        of that gap are applied as obstacles, and each drops the window of a sonar that saw past
        the spot the robot now stands on. Without this record that evidence, which ``hold``
        would have kept, is gone for good, and a robot standing on a cell corner (over four
        sonars) is left in unknown, unsafe points it cannot drive out of."""
        if idx.size == 0:
            return
        dropped = self.map.window_fill(idx) < fill_before
        if dropped.any():
            d = idx[dropped]
            self._pre_drop_range[d] = last_before[dropped]
            self._pre_drop_fill[d] = fill_before[dropped]
            self._pre_drop_t[d] = stp[dropped]

    def _restore(self, pos: np.ndarray, sensors: np.ndarray, stp: np.ndarray,
                 expected: np.ndarray) -> tuple[np.ndarray, DirtyRegion]:
        """Of the stale robot-explained readings (``pos`` into the burst), those whose sensor's
        window a reading dropped at most ``ccd.robot_disc_lag_s`` before (seconds of reading stamps:
        in the live warehouse a busy coordinator relayed the discs more than 1 s late), when that window saw
        past the robot (``_note_drops``): the window is refilled with its newest range, as many
        readings as it held, stamped now; the reading is then held, as it would have been had
        the disc come in time. Returns the positions restored and the region changed."""
        margin = self.cfg.ccd.robot_echo_margin_m
        pre = self._pre_drop_range[sensors]
        with np.errstate(invalid="ignore"):
            ok = ((self._pre_drop_fill[sensors] > 0)
                  & (stp - self._pre_drop_t[sensors] <= self.cfg.ccd.robot_disc_lag_s)
                  & (np.isnan(pre) | (pre > expected + margin)))
        if not ok.any():
            return pos[:0], DirtyRegion.none()
        s_ok, first = np.unique(sensors[ok], return_index=True)
        t_ok = stp[ok][first]
        reps = self._pre_drop_fill[s_ok]
        region = self.map.apply(np.repeat(s_ok, reps), np.repeat(self._pre_drop_range[s_ok], reps),
                                np.repeat(t_ok, reps))
        self._pre_drop_fill[s_ok] = 0
        return pos[ok], region

    def expire(self, now: float) -> DirtyRegion:
        return self.map.expire(now)

    def set_robot_discs(self, discs: np.ndarray) -> None:
        """``(m, 3)`` ``(x, y, radius)`` or ``(m, 6)`` with each robot's motion ``(vx, vy,
        pose_stamp)`` (``wsn_common.robot_motion``)."""
        self.robot_discs = as_moving_discs(discs)

    # ---- views -----------------------------------------------------------------------------------
    def status(self, pending: int = 0, robots: list[str] | None = None, **guard) -> CcdStatus:
        """``guard``: the shell's ``messages_malformed``, ``messages_refused`` and
        ``task_restarts`` (``CcdStatus`` fields)."""
        c = self.counters
        return CcdStatus(
            map_version=self.version,
            nodes_alive=len(self.registry.alive_nodes),
            sensors_alive=self.registry.sensors_alive(),
            sensors_known=len(self.sensors),
            readings_received=c.received,
            readings_applied=c.applied,
            readings_filtered=c.filtered,
            readings_rejected=c.rejected,
            readings_dropped=c.dropped,
            readings_lost=c.lost,
            readings_pending=pending,
            batches_malformed=c.batches_malformed,
            uptime_s=time.time() - self.started,
            robots=robots or [],
            rejected_reasons=dict(c.rejected_reasons),
            **guard,
        )

    def arrays(self) -> dict[str, np.ndarray]:
        """The map file's arrays (``build-map``'s ``.npz`` and the ``ccd/map`` reply)."""
        if self.tile is not None:  # a configuration that has no whole map to give
            raise ConfigError("a tile worker holds one tile; the coordinator serves the map")
        return map_arrays(self.cfg, self.grid, self.map, self.logodds, self.truth)

    def to_npz(self) -> bytes:
        arrays = self.arrays()
        arrays["map_version"] = np.asarray(self.version, dtype=np.int64)
        return npz_bytes(arrays)


def map_arrays(cfg: ScenarioConfig, grid: Grid, fmap: FuzzyMap, logodds: LogOddsGrid | None,
               truth: np.ndarray) -> dict[str, np.ndarray]:
    """Everything a map file holds, all 2-D arrays on the fine raster (row 0 = top) except
    ``occupancy_grid``, which follows ROS (row 0 = bottom, docs/PROTOCOL.md §6)."""
    sets = fmap.sets()
    out = {name: np.asarray(getattr(sets, name), dtype=np.float64) for name in "EOAISU"}
    out["cell_id"] = grid.cell_id_raster()
    if logodds is not None:
        out["logodds"] = np.asarray(logodds.logodds, dtype=np.float64)
        out["occupancy"] = binary_occupancy(grid, logodds.logodds, cfg.baselines.occupied_probability)
    else:
        out["logodds"] = np.zeros(grid.shape)
        out["occupancy"] = np.zeros(grid.shape, dtype=np.uint8)
    out["truth"] = np.asarray(truth, dtype=np.uint8)
    out["x_m"] = grid.x_m
    out["y_m"] = grid.y_m
    out["resolution_m"] = np.asarray(grid.resolution_m)
    out["safe_threshold"] = np.asarray(cfg.planner.safe_threshold)
    out["robot_radius_m"] = np.asarray(cfg.robot.radius_m)
    # ROS nav_msgs/OccupancyGrid layout (REP-103 frame "map", origin = the area's bottom-left
    # corner, yaw 0): row 0 at the origin, 0..100 = round(100 * U), -1 where I says unknown
    occ = np.rint(100.0 * np.clip(out["U"], 0.0, 1.0)).astype(np.int8)
    occ[out["I"] >= cfg.ccd.occupancy_unknown_i] = -1
    out["occupancy_grid"] = np.ascontiguousarray(occ[::-1])
    out["origin_m"] = np.zeros(3)  # x, y, yaw of the grid's first point's outer corner
    out["frame_id"] = np.asarray("map")
    return out


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """The arrays as an NPZ file (what ``np.savez_compressed`` writes, ``np.load`` reads), at
    deflate level 1: the CCD builds it on its event loop, and a 2000 x 2000 map at the default
    level 6 holds the loop about three times as long for a file only a little smaller."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for name, arr in arrays.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(arr), allow_pickle=False)
    return buf.getvalue()
