"""Typed configuration: one pydantic model tree for a whole scenario, loaded from TOML.

Every tunable number of the system lives here with a named default; code takes these models,
never bare literals. Units are in the field names (``_m`` metres, ``_s`` seconds, ``_deg``
degrees, ``_hz`` hertz). A scenario file in ``configs/`` fills the tree; the CLI may override
single fields with ``--set section.field=value``.

``load_config`` turns every problem (missing file, TOML syntax, a wrong field) into one
``ConfigError`` whose message names the field, so the CLI can print one line instead of a
traceback.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from wsn_common.errors import ConfigError


class _Model(BaseModel):
    """Strict base: unknown keys are errors (a typo must not be silently ignored), and so are
    NaN and infinite numbers."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


# --------------------------------------------------------------------------------------------
# Area and sensors
# --------------------------------------------------------------------------------------------


class AreaConfig(_Model):
    """The mapped floor: a rectangle split into square cells, each split into fine points."""

    width_m: float = Field(5.0, gt=0)
    height_m: float = Field(5.0, gt=0)
    cell_m: float = Field(0.25, gt=0, description="cell side (the paper's grid), metres")
    resolution_m: float = Field(0.025, gt=0, description="fine raster spacing, metres")

    @model_validator(mode="after")
    def _divisible(self) -> "AreaConfig":
        for name, total in (("width_m", self.width_m), ("height_m", self.height_m)):
            n = total / self.cell_m
            if abs(n - round(n)) > 1e-6:
                raise ValueError(f"{name}={total} is not a whole number of cells of {self.cell_m} m")
        k = self.cell_m / self.resolution_m
        if abs(k - round(k)) > 1e-6:
            raise ValueError(
                f"resolution_m={self.resolution_m} does not divide cell_m={self.cell_m}"
            )
        return self


class SensorPlacement(_Model):
    """One sensor given explicitly: position in the world frame and heading (0 = +x, CCW)."""

    id: int = Field(ge=0)
    x_m: float
    y_m: float
    heading_rad: float
    aperture_deg: float | None = Field(None, gt=0, le=360)
    max_range_m: float | None = Field(None, gt=0)


class SensorLayoutConfig(_Model):
    """Where the sensors are.

    ``cell_corners``: the paper's Fig. 7 layout, 4 sensors per cell, one on each corner heading
    diagonally into the cell. ``vertex_stride`` > 1 keeps only every n-th vertex in x and y
    (a sparser deployment). ``explicit``: the ``sensors`` list, for real deployments.
    """

    kind: Literal["cell_corners", "explicit"] = "cell_corners"
    vertex_stride: int = Field(1, ge=1)
    sensors: list[SensorPlacement] = Field(default_factory=list)

    @model_validator(mode="after")
    def _explicit_has_sensors(self) -> "SensorLayoutConfig":
        if self.kind == "explicit" and not self.sensors:
            raise ValueError("kind='explicit' needs a non-empty 'sensors' list")
        ids = [s.id for s in self.sensors]
        if len(ids) != len(set(ids)):
            raise ValueError("sensor ids in 'sensors' must be unique")
        return self


class SensorModelConfig(_Model):
    """Oriolo's fuzzy sonar model (docs/MODEL.md) plus what the simulator needs to fake a sonar."""

    k_e: float = Field(0.15, gt=0, lt=1, description="max empty membership of one reading")
    k_o: float = Field(0.25, gt=0, lt=1, description="max occupied membership of one reading")
    delta_r_m: float = Field(0.05, gt=0, description="half-width of the echo band, metres")
    d_v_m: float = Field(1.2, description="radial modulation knee, metres")
    aperture_deg: float = Field(90.0, gt=0, le=360, description="full cone angle")
    max_range_m: float = Field(0.3, gt=0, description="no echo beyond this, metres")
    angular_modulation: bool = Field(False, description="Oriolo's m(theta)=1-(theta/half)^2")
    noise_std_m: float = Field(0.01, ge=0, description="Gaussian range noise (simulation)")
    dropout_prob: float = Field(0.0, ge=0, le=1, description="chance a reading is not sent")
    multipath_prob: float = Field(0.0, ge=0, le=1, description="chance of a too-long reading")
    multipath_extra_m: float = Field(0.15, ge=0, description="max extra length of a multipath echo")


# --------------------------------------------------------------------------------------------
# Aggregation
# --------------------------------------------------------------------------------------------


class AggregationConfig(_Model):
    """How readings are fused (docs/MODEL.md, "Many readings").

    A sensor contributes at most its last ``window_readings`` readings, none older than
    ``window_s``. ``drop_on_jump_m``: when a sensor's new range differs from its previous one by
    more than this, or an echo appears or vanishes, its older window is dropped at once (a new
    obstacle shows immediately); an echo within ``delta_r_m`` of the maximum range flickering
    with "no echo" is noise, not a jump. ``None`` disables that.
    """

    union: Literal["dombi", "max", "algebraic_sum"] = "dombi"
    dombi_lambda: float = Field(1.0, gt=0)
    window_readings: int = Field(20, ge=1, le=1024)
    window_s: float = Field(1.5, gt=0)
    drop_on_jump_m: float | None = Field(0.1, gt=0)
    drop_on_closer_m: float | None = Field(
        0.02, gt=0, description="with drop_on_jump_m set: an echo nearer than every range in the sensor's "
                                "window (no echo = the maximum range) by more than this drops the window at "
                                "once, a farther jump only when the next reading confirms it (docs/MODEL.md, "
                                "'Drop on jump'); ~2 x the range noise. None: every jump drops at once")


class BaselineConfig(_Model):
    """The occupancy baselines the paper argues against (docs/MODEL.md, "Standard occupancy").

    Elfes' log-odds grid: each reading adds ``log(p/(1-p)) - l0`` (l0 = 0 for a 0.5 prior) with
    ``p = p_occupied`` in the echo band ``|rho - r| < delta_r`` and ``p = p_free`` in front of it;
    log-odds are clamped to ``+-logodds_clamp``. The paper's binary grid marks a whole cell
    occupied where any of its points has occupancy probability above ``occupied_probability``.
    """

    p_occupied: float = Field(0.7, gt=0.5, lt=1)
    p_free: float = Field(0.35, gt=0, lt=0.5)
    logodds_clamp: float = Field(10.0, gt=0)
    occupied_probability: float = Field(0.5, gt=0, lt=1)


# --------------------------------------------------------------------------------------------
# World (simulation)
# --------------------------------------------------------------------------------------------


class RectShape(_Model):
    type: Literal["rect"] = "rect"
    min: tuple[float, float]
    max: tuple[float, float]

    @model_validator(mode="after")
    def _ordered(self) -> "RectShape":
        if not (self.min[0] < self.max[0] and self.min[1] < self.max[1]):
            raise ValueError("rect needs min < max in both x and y")
        return self


class CircleShape(_Model):
    type: Literal["circle"] = "circle"
    center: tuple[float, float]
    radius: float = Field(gt=0)


class PolygonShape(_Model):
    type: Literal["polygon"] = "polygon"
    points: list[tuple[float, float]] = Field(min_length=3)


Shape = Annotated[Union[RectShape, CircleShape, PolygonShape], Field(discriminator="type")]


class ObstacleConfig(_Model):
    """One obstacle of the simulated world.

    Present from ``appear_s`` (scenario seconds, default: from the start) until
    ``disappear_s`` (default: forever). ``appear_when_robot_in_cell``: instead of a time, the
    obstacle appears when any robot's reported pose first lies in that cell (the paper's second
    experiment: obstacles appear when the robot reaches cell 41).
    """

    id: str = Field(min_length=1)
    shape: Shape
    appear_s: float | None = Field(None, ge=0)
    disappear_s: float | None = Field(None, ge=0)
    appear_when_robot_in_cell: int | None = Field(None, ge=1)

    @model_validator(mode="after")
    def _times(self) -> "ObstacleConfig":
        if self.appear_s is not None and self.appear_when_robot_in_cell is not None:
            raise ValueError("give appear_s or appear_when_robot_in_cell, not both")
        if (
            self.appear_s is not None
            and self.disappear_s is not None
            and self.disappear_s <= self.appear_s
        ):
            raise ValueError("disappear_s must be after appear_s")
        return self


class WorldConfig(_Model):
    obstacles: list[ObstacleConfig] = Field(default_factory=list)
    seed: int = Field(0, description="seed of the sonar simulation's randomness")

    @field_validator("obstacles")
    @classmethod
    def _unique_ids(cls, v: list[ObstacleConfig]) -> list[ObstacleConfig]:
        ids = [o.id for o in v]
        if len(ids) != len(set(ids)):
            raise ValueError("obstacle ids must be unique")
        return v


# --------------------------------------------------------------------------------------------
# Planning and robots
# --------------------------------------------------------------------------------------------


class PlanningMapConfig(_Model):
    """Which map the CCD's navigator plans on (``ccd_server.planning.baseline_costs``).

    ``fuzzy`` (the system): the fuzzy map's S and U. ``binary``: the paper's binary occupancy
    grid (Fig. 8; a cell is blocked when any point has occupancy probability above
    ``baselines.occupied_probability``; unknown counts as free). ``logodds``: the Elfes
    log-odds grid per raster point: a point is blocked when its occupancy probability exceeds
    ``logodds_occupied_probability``, and where nothing was seen (probability exactly 0.5)
    unless ``logodds_unknown_free``; its weights use the probability as U. Both baselines need
    the log-odds grid (not with ``--no-baselines``, nor a tiled CCD).
    """

    kind: Literal["fuzzy", "binary", "logodds"] = "fuzzy"
    logodds_occupied_probability: float = Field(
        0.5, gt=0, lt=1, description="logodds: probability above this blocks a point")
    logodds_unknown_free: bool = Field(True, description="logodds: never-seen points are free (optimistic)")


class PlannerConfig(_Model):
    """Costs on the fine raster (docs/MODEL.md, "Planning on the fuzzy map")."""

    safe_threshold: float = Field(0.5, gt=0, lt=1, description="S below this is not traversable")
    risk_weight: float = Field(2.0, ge=0, description="w in step cost = length * (1 + w*U)")
    cost_step: float = Field(0.05, gt=0, le=1, description="U is quantised to this step")
    replan_min_interval_s: float = Field(
        0.05, ge=0, description="a robot whose costs changed off its plan replans at most this often (an "
                                "obstacle on the plan is replanned around at once)")
    max_bounded_replans_per_pass: int = Field(
        4, ge=1, description="robots replanned at the rate bound in one navigation pass, longest waiting "
                             "first; the others wait for the next pass (obstacles on a plan wait only as "
                             "max_reroutes_per_pass says; new goals wait only behind a reroute): 20 robots due in "
                             "the same pass held it for 60 ms")
    max_reroutes_per_pass: int = Field(
        0, ge=0, description="robots rerouted around an obstacle on their plan in one navigation pass, the "
                             "nearest obstacle first; the others are rerouted in the passes right after "
                             "(0: all in the pass that saw them): a warehouse pass that searched nine robots "
                             "sent each of them its way only after all nine searches")
    corridor_m: float = Field(0.1, ge=0, description="map changes this close to the path replan")
    own_body_margin_m: float = Field(
        0.05, ge=0, description="map points within robot radius + this of the robot are its own body"
    )
    cheaper_fraction: float = Field(
        0.05, ge=0, lt=1, description="a repaired path must be this much cheaper to replace the current one")
    cheaper_min_interval_s: float = Field(
        1.0, ge=0, description="a cheaper path found away from the current one replaces it at most this often")
    block_hysteresis: float = Field(
        0.1, ge=0, lt=1, description="S margin below the safe threshold that makes a current plan blocked")
    waypoint_cost_tolerance: float = Field(
        0.05, ge=0, description="a waypoint shortcut may cost this fraction more than the raster path")
    map: PlanningMapConfig = Field(default_factory=PlanningMapConfig)


class RobotConfig(_Model):
    """The demo robot (a disc) and its client's behaviour."""

    radius_m: float = Field(0.08, gt=0)
    max_speed_mps: float = Field(0.5, gt=0)
    max_accel_mps2: float = Field(1.0, gt=0)
    pose_rate_hz: float = Field(20.0, gt=0)
    waypoint_tolerance_m: float = Field(0.03, gt=0)
    stale_plan_s: float = Field(1.0, gt=0, description="stop when no valid plan for this long")
    local_sensing_range_m: float = Field(0.5, gt=0, description="--local-only sensing range")
    local_inflation_m: float = Field(
        0.1, ge=0, description="--local-only: clearance kept from seen obstacles beyond the radius"
    )
    goal_resend_s: float = Field(0.5, gt=0, description="re-send the goal this often until a plan comes")
    start_cell: int | None = Field(None, ge=1)
    goal_cell: int | None = Field(None, ge=1)


class FleetConfig(_Model):
    """Coordination of all robots by the CCD (docs/FLEET.md): prioritised planning with
    space-time reservations along each robot's path, yielding, deadlock resolution, and the hard
    separation guard on every plan sent."""

    enabled: bool = Field(True, description="off: every robot is planned alone (other robots only as discs)")
    step_s: float = Field(0.1, gt=0, description="time step of the space-time reservations")
    round_interval_s: float | None = Field(
        None, gt=0, description="a coordination round at most this often, and whenever a robot's own plan "
                                "changed (None: every step_s); between rounds reroutes are vetted against the "
                                "last round's schedules (FleetCoordinator.vet, up to two intervals old)")
    horizon_s: float = Field(8.0, gt=0, description="how far ahead robots reserve space-time")
    separation_margin_m: float = Field(
        0.06, ge=0, description="reservations keep two robots this much farther apart than their radii")
    guard_margin_m: float = Field(
        0.02, ge=0, description="no plan sent brings a robot within the sum of radii + this of another")
    guard_lookahead_m: float = Field(
        0.3, gt=0, description="how much of each plan's start the separation guard checks")
    retreat_clearance_m: float = Field(
        0.05, ge=0, description="a yielding robot stands this much clear of the other's reserved path")
    retreat_reached_m: float = Field(
        0.04, gt=0, description="a yielding robot this close to its retreat point is there (above the "
                                "robots' waypoint tolerance)")
    deadlock_after_s: float = Field(
        3.0, gt=0, description="a robot waiting this long on robots that do not progress: re-prioritise")
    hold_advance_m: float = Field(
        0.25, ge=0, description="a hold point moved forward by less than this is not sent as a new plan")
    max_reorders: int = Field(8, ge=0, description="priority changes tried per coordination round")
    seed: int = Field(0, description="seed of the random re-prioritisation after a deadlock")
    publish_interval_s: float = Field(
        0.2, gt=0, description="ccd/fleet (every robot's accepted footprint and phase) is published this often")


# --------------------------------------------------------------------------------------------
# Network and processes
# --------------------------------------------------------------------------------------------


class NetworkConfig(_Model):
    """Zenoh session settings shared by every process of a scenario."""

    prefix: str = Field("wsn", pattern=r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")
    listen: list[str] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:0"],
        description="every process listens (loopback, any free port) so gossip can link peers",
    )
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = Field(False, description="off: peers meet only via endpoints")
    gossip_scouting: bool = Field(
        True, description="peers learn each other's endpoints over their links (not multicast)"
    )
    lease_s: float = Field(1.0, gt=0, description="a hung peer is declared dead after this")
    connect_retry_max_s: float = Field(0.5, gt=0, description="retry period toward a missing peer")
    query_timeout_s: float = Field(2.0, gt=0, description="how long a query waits for its replies")
    secure_connect_timeout_s: float = Field(
        10.0, gt=0, description="--secure: a Zenoh client waits this long for the CCD (router) at "
                                "start, then exits with one error line")
    keep_alive: int = Field(
        4, ge=1, le=64, description="keep-alives sent per lease (transport/link/tx/keep_alive)")
    block_wait_before_close_s: float = Field(
        60.0, gt=0, description="a BLOCK publication waits this long for a slow receiver before Zenoh "
                                "closes the link (its default, 5 s, drops a loaded CCD's nodes and "
                                "the samples queued toward it)")


class NodesConfig(_Model):
    """Sensor-node processes."""

    rate_hz: float = Field(20.0, gt=0, le=1000)
    count: int = Field(1, ge=1)
    restarts: int = Field(
        5, ge=0, description="sensor-nodes run --nodes K restarts a dead node process at most this "
                             "often within restart_window_s (0: never)")
    restart_window_s: float = Field(
        60.0, gt=0, description="the window of the node processes' restart budget")
    robot_motion_horizon_s: float = Field(
        0.25, ge=0, le=5, description="a simulated robot drives on from its newest pose at the velocity of its "
                                      "last two poses (at most this far apart), for at most this: a real robot "
                                      "does not stand still between its poses (0: it stands at its pose)")


class WirelessConfig(_Model):
    """The network's wireless side (docs/WIRELESS.md): sonar crosstalk between sensors whose
    cones overlap and that ping in the same slot, a firing schedule that avoids it, and a lossy,
    late radio link from each node to the CCD. All off by default."""

    crosstalk: bool = Field(False, description="co-firing overlapping sensors may hear each other")
    crosstalk_prob: float = Field(
        0.25, ge=0, le=1, description="chance a sensor hears one co-firing overlapping neighbour in a round")
    crosstalk_direct: bool = Field(True, description="facing sensors also hear each other's pulse directly")
    schedule: Literal["none", "colouring"] = Field(
        "none", description="none: every sensor pings every tick; colouring: one slot of a colouring "
                            "of the overlap graph per tick (per-sensor rate nodes.rate_hz / slots)")
    link_loss: float = Field(0.0, ge=0, le=1, description="chance a published batch never arrives")
    link_delay_s: float = Field(0.0, ge=0, le=10, description="fixed delay of every delivered batch")
    link_jitter_s: float = Field(0.0, ge=0, le=10, description="plus U(0, this) seconds per batch")
    seed: int = Field(0, description="seed of the crosstalk and link draws (with the node index)")


class CcdConfig(_Model):
    """The CCD service."""

    update_publish_interval_s: float = Field(0.1, gt=0, description="map/updates rate bound")
    expire_interval_s: float = Field(0.1, gt=0, description="how often stale evidence is swept")
    max_pending_readings: int = Field(2_000_000, ge=1, description="beyond this, drop and count")
    placement_tolerance_m: float = Field(1e-3, ge=0)
    robot_echo_margin_m: float = Field(0.03, ge=0, description="echo this close to a robot is its own")
    placement_retry_s: tuple[float, float] = Field(
        (0.5, 5.0), description="a CCD (or tile worker) asks a live node whose placements it has not "
                                "taken again after the first of these, doubling up to the second (s)")
    robot_disc_lag_s: float = Field(
        10.0, ge=0, description="a robot's echoes may reach the map this long before its disc does (a busy "
                                "coordinator relays discs late): a sonar window they dropped that long before "
                                "is restored when the disc explains them")
    robot_disc_horizon_s: float = Field(
        0.5, ge=0, le=5, description="the echo filter carries a moving robot's disc from its newest pose to each "
                                     "reading's time at the velocity of its last two poses (two poses at most "
                                     "this far apart), by at most this (wsn_common/robot_motion.py; 0: discs "
                                     "stand at their poses)")
    tiles: str | None = Field(
        None, pattern=r"^[1-9][0-9]*x[1-9][0-9]*$",
        description="COLSxROWS: shard the map over this many worker processes (run --tiles); "
                    "None = one process")
    worker_restarts: int = Field(3, ge=0, description="a tiled CCD restarts a dead worker this often")
    tile_publish_interval_s: float = Field(
        0.02, gt=0, description="a tile worker sends its changed sums to the coordinator this often")
    tile_publish_burst: int = Field(
        1, ge=1, description="a tile worker may send this many updates at once, the interval bounding "
                             "their long-run rate (a token bucket): two nodes' rounds that fall within one "
                             "interval then both go out at once (1: a plain interval)")
    tiling_repeat_s: float = Field(1.0, gt=0, description="the routing announcement (ccd/tiling) is repeated this often")
    query_reply_timeout_s: float = Field(
        5.0, gt=0, description="a queryable waits this long for the event loop to compute its reply")
    max_pending_batches: int = Field(
        200_000, ge=1, description="a hard bound on queued reading samples (readings: max_pending_readings)")
    max_readings_per_step: int = Field(50_000, ge=1, description="readings applied per event-loop step")
    nav_tick_s: float = Field(0.01, gt=0, description="the navigation loop's period")
    slow_pass_log_s: float = Field(
        0.05, gt=0, description="a navigation pass longer than this is logged with where its time went "
                                "(map sync and cost fields, searches by kind, fleet dispatch)")
    worker_watch_interval_s: float = Field(
        0.5, gt=0, description="how often the tiled CCD checks its workers (and a worker its parent)")
    worker_stop_grace_s: float = Field(5.0, gt=0, description="a worker that has not exited this long after SIGTERM is killed")
    seq_window: int = Field(
        100_000, ge=1, description="a sensor's seq jumping further than this (either way) is a "
                                   "stream reset, not a gap: the jump is not applied until confirmed")
    seq_resync_confirm: int = Field(
        3, ge=1, description="consecutive readings a jumped stream needs, with none of the current "
                             "stream in between, before it replaces the current one")
    future_stamp_tolerance_s: float = Field(
        0.5, ge=0, description="readings and poses stamped further ahead of the CCD clock: bad_stamp")
    max_robot_radius_m: float = Field(
        0.5, gt=0, description="a goal declaring a larger radius_m is refused (no_path, with the reason)")
    robot_timeout_s: float = Field(
        3.0, gt=0, description="a robot heard nothing from (pose or goal) this long leaves the plans")
    task_restart_delay_s: float = Field(
        0.2, ge=0, description="a supervised CCD task that died is restarted after this delay")
    seq_resync_silence_s: float = Field(
        0.5, ge=0, description="a jumped stream replaces a sensor's current one only once the "
                               "current one has been silent this long (a flood cannot take it over)")
    update_block_points: int = Field(
        32, ge=1, le=4096, description="ccd/map/updates sends the changed blocks of this many raster points a side")
    update_compress: bool = Field(True, description="ccd/map/updates levels are zlib-compressed")
    occupancy_unknown_i: float = Field(
        0.5, ge=0, le=1, description="OccupancyGrid export: -1 (unknown) where I is at least this")
    status_refresh_s: float = Field(
        0.02, gt=0, description="ccd/status is answered from a snapshot the loop refreshes this often "
                                "(a query never waits behind a burst of readings)")
    max_step_s: float = Field(
        0.02, gt=0, description="the loop applies readings in steps of about this long (sized from the "
                                "measured rate, at most max_readings_per_step), then yields")
    max_backlog_age_s: float = Field(
        0.1, gt=0, description="readings queued longer than this are shed (counted as dropped): under a "
                               "flood fresh readings, liveliness, status and plans come first")
    backlog_latest_first: bool = Field(
        True, description="a step that cannot apply every queued reading first sheds (counts as "
                          "dropped) the batches a newer queued batch of the same node and sensors "
                          "supersedes: under a flood the map gets the newest readings, not ones "
                          "max_backlog_age_s old")
    map_notify_interval_s: float = Field(
        0.05, ge=0, description="map changes reach the navigation at most this often (accumulated in "
                                "between): a flood of small steps costs it no more than the nodes' "
                                "normal rate does")
    map_join_s: float = Field(
        0.0, ge=0, description="a tiled CCD tells the navigation of a change that follows a quiet "
                               "interval this much later, so the tiles' updates of one node round reach "
                               "it in one pass (0: at once; the second tile's then waited for "
                               "map_notify_interval_s)")
    status_fresh_wait_s: float = Field(
        0.01, gt=0, description="a ccd/status query waits this long for a fresh reply from the loop, "
                                "then gets the latest snapshot (at most status_refresh_s old while "
                                "the loop runs)")
    nav_stall_credit_after_s: float = Field(
        0.25, gt=0, description="a navigation-loop gap beyond this (the CCD paused or starved) is "
                                "not counted as the robots' silence (ccd.robot_timeout_s)")


class ViewerConfig(_Model):
    """``ccd-server view``: the viewer beside the CCD (Foxglove bridge, MCAP recorder, web page)."""

    foxglove: str = Field("127.0.0.1:8765", description="HOST:PORT of the Foxglove WebSocket server")
    status_interval_s: float = Field(0.5, gt=0, description="how often ccd/status is queried")
    snapshot_interval_s: float = Field(
        2.0, gt=0, description="how often ccd/map is fetched for the layers the updates do not carry")
    snapshot_retry_s: float = Field(0.5, gt=0, description="at most this often when an update was missed")
    snapshot_max_duty: float = Field(
        0.02, gt=0, le=1, description="ccd/map is asked at most this share of the time its reply takes "
                                      "(the CCD builds it on its loop: a 2000 x 2000 map takes seconds)")
    query_timeout_s: float = Field(
        10.0, gt=0, description="the viewer's queries wait this long (a busy CCD builds a big map slowly)")
    map_publish_interval_s: float = Field(0.2, gt=0, description="/map is sent at most this often")
    map_max_duty: float = Field(
        0.1, gt=0, le=1, description="building /map may take at most this share of the viewer's time "
                                     "(a 2000 x 2000 map's grid is megabytes: it is then sent less often)")
    record_map_interval_s: float = Field(1.0, gt=0, description="/map is recorded at most this often")
    grid_max_points: int = Field(
        250_000, ge=1, description="a bigger raster is shown decimated (every k-th point) in /map")
    update_buffer: int = Field(64, ge=1, description="map updates kept to join a late snapshot")
    robot_stale_s: float = Field(5.0, gt=0, description="a robot not heard of this long is no longer shown")
    scene_repeat_s: float = Field(
        1.0, gt=0, description="the scene topics are sent again this often, for late subscribers and seeks")
    web_max_px: int = Field(
        800, ge=16, le=8192, description="the web page's raster: the longer side block-averaged to at most this many pixels")
    web_band_rows: int = Field(16, ge=1, description="the web page gets one changed rectangle per band of this many display rows")
    web_heartbeat_s: float = Field(1.0, gt=0, description="a web page stream with nothing new gets a ping this often")
    web_max_clients: int = Field(8, ge=1, description="web pages served at once (one event stream each)")
    web_box_m: float = Field(0.4, gt=0, description="side of the box a click adds in the web page's obstacle mode")
    web_max_box_m: float = Field(10.0, gt=0, description="the largest box side a web request may ask for")
    web_max_body_bytes: int = Field(4096, ge=64, description="a web request body over this is refused")


class ScenarioConfig(_Model):
    """The root of the tree: everything one scenario file says."""

    name: str = "scenario"
    area: AreaConfig = Field(default_factory=AreaConfig)
    sensors: SensorLayoutConfig = Field(default_factory=SensorLayoutConfig)
    sensor_model: SensorModelConfig = Field(default_factory=SensorModelConfig)
    aggregation: AggregationConfig = Field(default_factory=AggregationConfig)
    baselines: BaselineConfig = Field(default_factory=BaselineConfig)
    world: WorldConfig = Field(default_factory=WorldConfig)
    planner: PlannerConfig = Field(default_factory=PlannerConfig)
    robot: RobotConfig = Field(default_factory=RobotConfig)
    fleet: FleetConfig = Field(default_factory=FleetConfig)
    network: NetworkConfig = Field(default_factory=NetworkConfig)
    nodes: NodesConfig = Field(default_factory=NodesConfig)
    wireless: WirelessConfig = Field(default_factory=WirelessConfig)
    ccd: CcdConfig = Field(default_factory=CcdConfig)
    viewer: ViewerConfig = Field(default_factory=ViewerConfig)

    @model_validator(mode="after")
    def _cells_in_area(self) -> "ScenarioConfig":
        n_cells = round(self.area.width_m / self.area.cell_m) * round(
            self.area.height_m / self.area.cell_m
        )
        for label, cell in (("robot.start_cell", self.robot.start_cell),
                            ("robot.goal_cell", self.robot.goal_cell)):
            if cell is not None and cell > n_cells:
                raise ValueError(f"{label}={cell} is beyond the area's {n_cells} cells")
        for ob in self.world.obstacles:
            c = ob.appear_when_robot_in_cell
            if c is not None and c > n_cells:
                raise ValueError(f"obstacle {ob.id!r}: cell {c} is beyond the area's {n_cells} cells")
        return self


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------


def _blame(loc: str, msg: str, source: str, overrides: list[str]) -> str:
    """Where an invalid value came from: the ``--set`` override that set ``loc`` (or, for a
    check across fields, the one its message names), else the file."""
    for text in reversed(overrides):  # the last override of a field wins
        path = ".".join(_parse_override(text)[0])
        if loc != "(root)" and (loc == path or loc.startswith(path + ".") or path.startswith(loc + ".")):
            return f"--set {text}"
        if loc == "(root)" and f"{path}=" in msg:
            return f"--set {text}"
    return source


def _format_validation_error(err: ValidationError, source: str, overrides: list[str] | None = None) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(root)"
        msg = e["msg"].removeprefix("Value error, ")
        origin = _blame(loc, msg, source, overrides or [])
        lines.append(f"{origin}: {msg}" if loc == "(root)" else f"{origin}: {loc}: {msg}")
    return "\n".join(lines)


def _parse_override(text: str) -> tuple[list[str], Any]:
    if "=" not in text:
        raise ConfigError(f"--set {text}: not of the form section.field=value")
    path, raw = text.split("=", 1)
    keys = [k for k in path.strip().split(".") if k]
    if not keys:
        raise ConfigError(f"--set {text}: names no field")
    raw = raw.strip()
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw  # a bare string such as union=max
    return keys, value


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Return a copy of ``data`` with each ``a.b.c=value`` override set (value parsed as JSON)."""
    out = json.loads(json.dumps(data))
    for text in overrides:
        keys, value = _parse_override(text)
        node = out
        for k in keys[:-1]:
            nxt = node.setdefault(k, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {text}: {k!r} is not a section")
            node = nxt
        node[keys[-1]] = value
    return out


def config_from_dict(data: dict[str, Any], source: str = "<config>",
                     overrides: list[str] | None = None) -> ScenarioConfig:
    """Validate ``data``; errors name ``source`` or the ``--set`` override that caused them."""
    try:
        return ScenarioConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_validation_error(err, source, overrides)) from None


def load_config(path: str | Path | None, overrides: list[str] | None = None) -> ScenarioConfig:
    """Load a scenario TOML file (or the defaults when ``path`` is None) and apply overrides."""
    data: dict[str, Any] = {}
    source = "<defaults>"
    if path is not None:
        p = Path(path)
        source = str(p)
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(f"{source}: no such file") from None
        except OSError as err:
            raise ConfigError(f"{source}: cannot read: {err.strerror}") from None
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"{source}: invalid TOML: {err}") from None
        except UnicodeDecodeError:
            raise ConfigError(f"{source}: not UTF-8 text") from None
    if overrides:
        data = apply_overrides(data, overrides)
    return config_from_dict(data, source, overrides)


def dump_config(cfg: ScenarioConfig) -> str:
    """The config as JSON (for passing a fully resolved scenario to child processes)."""
    return cfg.model_dump_json()


def config_from_json(text: str) -> ScenarioConfig:
    return config_from_dict(json.loads(text), "<json>")


__all__ = [
    "AreaConfig", "SensorPlacement", "SensorLayoutConfig", "SensorModelConfig",
    "AggregationConfig", "BaselineConfig", "RectShape", "CircleShape", "PolygonShape", "Shape", "ObstacleConfig",
    "WorldConfig", "PlanningMapConfig", "PlannerConfig", "RobotConfig", "NetworkConfig", "NodesConfig", "WirelessConfig", "CcdConfig",
    "ScenarioConfig", "load_config", "config_from_dict", "apply_overrides", "dump_config",
    "config_from_json",
]
