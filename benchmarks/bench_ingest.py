"""Ingest: readings/s the live CCD applies to its map, against a raw Zenoh subscriber.

One run: ``ccd-server run --no-nav --no-baselines`` listens on a free loopback port; this
process opens a plain zenoh-python session (its own free port, connected to the CCD) whose
subscriber on ``wsn/readings/*`` is a bare callback adding up the count in each batch header;
then ``sensor-nodes run --nodes 2 --rate 0 --duration D`` publishes as fast as it can, connected
to both. Both receivers see the same samples in the same run.

- **CCD rate** = readings applied to the map (applied + filtered) / (time the last one was
  applied - time the first sample arrived): the sustained throughput, backlog included.
- **raw rate** = readings counted / (last sample - first sample) at the raw subscriber.

Modes: normal batching (one round of a node's 800 sensors per sample) and ``--batch-size 1``
(one reading per sample). Accounting: after the nodes stop (their last log line gives
``readings sent``), wait until the CCD has drained (``readings_pending == 0``), then its status
must satisfy applied + filtered + rejected + dropped == sent. Every run is bounded in time;
processes are stopped with SIGTERM (then killed).
"""

from __future__ import annotations

import json
import re
import struct
import sys
import tempfile
import time
from pathlib import Path

from common import Processes, ROOT, free_endpoint, median, say, spread, table, target, wait_until

NAME = "bench_ingest"
CONFIG = ROOT / "configs" / "paper_static.toml"
N_NODES = 2
STATUS_KEY = "wsn/ccd/status"
READINGS_KEY = "wsn/readings/*"
_SENT_RE = re.compile(r"(node\d+): stopped after (\d+) rounds, (\d+) readings sent")
LINGER_S = 120.0       # nodes keep their sessions open after the last put, so samples still queued
                       # toward a busy receiver are delivered, not discarded at close; they are
                       # stopped as soon as the CCD has drained
DRAIN_TIMEOUT_S = 120.0
POLL_S = 0.05          # status poll period (the CCD answers between bursts)
STALL_S = 1.5          # no change in the CCD's counters for this long: nothing more is coming
_COUNT = struct.Struct("<I")  # the count field of the readings batch header, at offset 8


class RawCounter:
    """A plain zenoh-python session with a bare counting subscriber (and status queries)."""

    def __init__(self, listen: str, connect: str) -> None:
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", json.dumps([listen]))
        conf.insert_json5("connect/endpoints", json.dumps([connect]))
        self.session = zenoh.open(conf)
        self.readings = 0
        self.samples = 0
        self.first = None
        self.last = None

        def on_sample(sample) -> None:
            now = time.time()
            self.readings += _COUNT.unpack_from(sample.payload.to_bytes(), 8)[0]
            self.samples += 1
            if self.first is None:
                self.first = now
            self.last = now

        self.sub = self.session.declare_subscriber(READINGS_KEY, on_sample)

    def status(self, timeout_s: float = 2.0) -> dict | None:
        try:
            for reply in self.session.get(STATUS_KEY, timeout=timeout_s):
                if reply.ok is not None:
                    return json.loads(reply.ok.payload.to_bytes())
        except Exception:
            return None
        return None

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def one_run(batch_size: int | None, duration_s: float, workdir: Path, tag: str,
            profile_to: Path | None = None) -> dict:
    """One measured run (see the module docstring); ``profile_to``: run the CCD under cProfile."""
    ep_ccd, ep_raw = free_endpoint(), free_endpoint()
    with Processes() as procs:
        ccd_log = workdir / f"{tag}_ccd.log"
        ccd = ["benchmarks.profile_ccd", str(profile_to)] if profile_to else ["ccd_server.cli"]
        # capacity: a newer round must not supersede (shed) an older one queued behind the flood
        procs.start([*ccd, "run", "--config", str(CONFIG), "--listen", ep_ccd, "--no-nav",
                     "--no-baselines", "--report-s", "3600", "--log-level", "WARNING",
                     "--set", "ccd.backlog_latest_first=false"], ccd_log)
        raw = RawCounter(ep_raw, ep_ccd)
        try:
            if wait_until(lambda: raw.status(0.5), timeout_s=30, interval_s=0.2) is None:
                raise RuntimeError(f"the CCD did not answer within 30 s; see {ccd_log}")
            nodes_log = workdir / f"{tag}_nodes.log"
            args = ["sensor_nodes.cli", "run", "--config", str(CONFIG), "--nodes", str(N_NODES), "--rate", "0",
                    "--duration", str(duration_s), "--linger", str(LINGER_S), "--connect", ep_ccd, "--connect", ep_raw, "--log-level", "INFO"]
            if batch_size is not None:
                args += ["--batch-size", str(batch_size)]
            t_start = time.time()
            nodes = procs.start(args, nodes_log)
            # poll the CCD all along: the last change of its counters dates the end of the work
            deadline = t_start + duration_s + DRAIN_TIMEOUT_S
            st, last_seen, changed_at, n_sent, sent, nodes_done = None, None, time.time(), None, {}, 0.0
            drained_at = None
            last_say = 0.0
            while time.time() < deadline:
                s_now = raw.status(5.0)  # None while the CCD's loop is busy with a long burst
                now = time.time()
                if s_now is not None:
                    st = s_now
                    seen = (st["readings_received"], st["readings_applied"], st["readings_filtered"],
                            st["readings_rejected"], st["readings_dropped"])
                    if seen != last_seen:
                        changed_at, last_seen = now, seen
                if n_sent is None:  # the nodes log their count, then linger with sessions open
                    sent = {m.group(1): int(m.group(3)) for m in _SENT_RE.finditer(nodes_log.read_text(errors="replace"))}
                    if len(sent) == N_NODES:
                        n_sent, nodes_done = sum(sent.values()), now
                    elif nodes.poll() is not None:
                        raise RuntimeError(f"the nodes exited with {len(sent)} of {N_NODES} 'readings sent' lines; "
                                           f"see {nodes_log}")
                # finished: a fresh answer with nothing pending, and every sent reading received
                # or nothing changed for STALL_S since the nodes stopped
                if (s_now is not None and n_sent is not None and st["readings_pending"] == 0
                        and (st["readings_received"] >= n_sent
                             or (now - changed_at >= STALL_S and now - nodes_done >= STALL_S))):
                    drained_at = changed_at
                    break
                if now - last_say >= 2.0 and st is not None:
                    phase = "publishing" if n_sent is None else "draining"
                    say(NAME, f"{tag}: {phase}... raw {raw.readings:,}, CCD applied {st['readings_applied']:,}"
                              f"{'' if s_now is not None else ' (CCD busy, last answer)'}")
                    last_say = now
                time.sleep(POLL_S)
            if drained_at is None:
                raise RuntimeError(f"the run did not finish within {deadline - t_start:.0f} s (last status {st})")
            # nodes the CCD declared gone while they were healthy (before the stop, which makes it
            # log every node as gone): a dropped link also loses the samples queued on it, and
            # the gap is not counted as lost (the node's sequence numbers are forgotten with it)
            nodes_gone = ccd_log.read_text(errors="replace").count(" is gone")
            procs.stop()  # the lingering nodes, then the CCD
            time.sleep(0.5)  # let the raw subscriber's last callbacks finish
            accounted = (st["readings_applied"] + st["readings_filtered"] + st["readings_rejected"]
                         + st["readings_dropped"])
            t_first = raw.first if raw.first is not None else t_start
            into_map = st["readings_applied"] + st["readings_filtered"]
            return {
                "batch_size": batch_size, "duration_s": duration_s, "sent": n_sent, "sent_by_node": sent,
                "raw_readings": raw.readings, "raw_samples": raw.samples,
                "raw_rate": raw.readings / max(raw.last - raw.first, 1e-9) if raw.first else 0.0,
                "ccd_rate": into_map / max(drained_at - t_first, 1e-9),
                "publish_s": (raw.last - raw.first) if raw.first else None,
                "drain_s": drained_at - (raw.last or drained_at),
                "status": st, "accounted": accounted, "accounted_ok": accounted == n_sent,
                "nodes_gone": nodes_gone,
            }
        finally:
            raw.close()


def profile_table(label: str, batch_size: int | None, duration_s: float, workdir: Path) -> dict:
    """One more run with the CCD under cProfile: where its event loop spends the time."""
    from profile_ccd import top

    prof = workdir / f"profile_bs{batch_size}.prof"
    say(NAME, f"profiling the CCD's event loop: {label}")
    r = one_run(batch_size, duration_s, workdir, f"profile_bs{batch_size}", profile_to=prof)
    if not wait_until(prof.exists, timeout_s=10):
        return table(f"Profile ({label}): no profile written", ["-"], [])
    rows = top(str(prof), 14)
    return table(f"Where the CCD's event loop spends its time, {label} (cProfile, main thread; "
                 f"CCD {r['ccd_rate']:,.0f} readings/s under the profiler)",
                 ["function", "own s", "cumulative s", "calls"],
                 [[f, t, ct, n] for f, t, ct, n in rows],
                 [f"{r['status']['readings_applied']:,} readings applied, {r['status']['batches_malformed']} "
                  "malformed batches; own time = in the function itself; Zenoh's callback threads are "
                  "not profiled"])


def _reasons(results: dict[str, list[dict]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for rs in results.values():
        for r in rs:
            for k, v in r["status"]["rejected_reasons"].items():
                out[k] = out.get(k, 0) + v
    return out


def run(quick: bool, profile: bool = False) -> dict:
    repeats = 1 if quick else 3
    # the nodes outrun the CCD several times over with whole rounds per sample: a short burst
    # keeps its backlog (and drain) bounded; one reading per sample is slow to publish
    durations = {None: 1.0 if quick else 2.0, 1: 2.0 if quick else 4.0}  # seconds of publishing
    modes = [("one round per sample (800 readings)", None), ("one reading per sample", 1)]
    results: dict[str, list[dict]] = {label: [] for label, _ in modes}
    with tempfile.TemporaryDirectory(prefix="wsn-bench-ingest-") as tmp:
        for rep in range(repeats):
            for label, bs in modes:  # interleaved, so slow phases of the machine hit both modes
                tag = f"bs{bs or 'round'}_r{rep}"
                say(NAME, f"run {rep + 1}/{repeats}: {label}, {durations[bs]:g} s of publishing")
                r = one_run(bs, durations[bs], Path(tmp), tag)
                st = r["status"]
                say(NAME, f"{tag}: CCD {r['ccd_rate']:,.0f} readings/s, raw {r['raw_rate']:,.0f}; sent "
                          f"{r['sent']:,}, applied {st['readings_applied']:,} dropped {st['readings_dropped']:,} "
                          f"rejected {st['readings_rejected']:,} lost {st['readings_lost']:,}; nodes gone {r['nodes_gone']}; "
                          f"accounting {'ok' if r['accounted_ok'] else 'BROKEN (unaccounted ' + format(r['sent'] - r['accounted'], ',') + ')'}")
                results[label].append(r)
    rows, targets = [], []
    for label, _ in modes:
        rs = results[label]
        ccd = [r["ccd_rate"] for r in rs]
        raw = [r["raw_rate"] for r in rs]
        ratio = [r["ccd_rate"] / r["raw_rate"] if r["raw_rate"] else 0.0 for r in rs]
        rows.append([label, len(rs), median(ccd), spread(ccd), median(raw), spread(raw), median(ratio),
                     median([r["sent"] for r in rs]), sum(r["status"]["readings_dropped"] for r in rs),
                     sum(r["status"]["readings_rejected"] for r in rs), sum(r["status"]["readings_lost"] for r in rs),
                     sum(r["nodes_gone"] for r in rs), f"{sum(r['accounted_ok'] for r in rs)}/{len(rs)}"])
    rb, r1 = results[modes[0][0]], results[modes[1][0]]
    targets.append(target("CCD readings/s applied, normal batching", median([r["ccd_rate"] for r in rb]),
                          ">=", 100_000, "readings/s"))
    targets.append(target("CCD / raw subscriber, one reading per sample",
                          median([r["ccd_rate"] / r["raw_rate"] if r["raw_rate"] else 0.0 for r in r1]), ">=", 0.5, "x"))
    targets.append(target("runs where applied+filtered+rejected+dropped == sent",
                          sum(r["accounted_ok"] for rs in results.values() for r in rs), "==",
                          sum(len(rs) for rs in results.values())))
    notes = [f"{N_NODES} node processes (`sensor-nodes run --rate 0`), {CONFIG.name} (1600 sensors, 5 m x 5 m "
             f"at 2.5 cm), " + ", ".join(f"{durations[bs]:g} s" for _l, bs in modes) + " of publishing per run, "
             f"{repeats} runs per mode, interleaved",
             "'lost' counts sequence gaps (readings that never arrived); the CCD sheds its oldest backlog under "
             "overload, counted as dropped, and their sequence numbers still count, so nothing is counted twice",
             "CCD rate: readings into the map / (last applied - first sample received), so a backlog the CCD "
             "drains after the nodes stopped counts against it; raw rate: header counts / (last - first sample)",
             "rejected readings by reason (all runs): " + (", ".join(
                 f"{k} {v:,}" for k, v in _reasons(results).items()) or "none")
             + " (readings that arrive before the CCD has processed a node's announcement and liveliness "
             "token are rejected and counted)",
             "all processes share the machine's cores: the nodes, the CCD and the raw subscriber compete for CPU, "
             "and Zenoh's blocking congestion control lets a slow receiver slow the publishers",
             "drain after the nodes stopped (median s): " + ", ".join(
                 f"{label.split(' (')[0]} {median([r['drain_s'] for r in results[label]]):.2f}" for label, _ in modes)]
    tables = [table("Sustained ingest into the live CCD vs a raw zenoh-python subscriber (same run)",
                    ["mode", "runs", "CCD readings/s (median)", "CCD min..max", "raw readings/s (median)",
                     "raw min..max", "CCD / raw", "sent per run", "dropped", "rejected", "lost", "nodes gone", "accounting ok"],
                    rows, notes)]
    missed = [label for (label, bs), goal in zip(modes, targets[:2]) if not goal["met"]]
    if profile or (missed and not quick):
        with tempfile.TemporaryDirectory(prefix="wsn-bench-ingest-prof-") as tmp:
            for label, bs in modes:
                if profile or label in missed:
                    tables.append(profile_table(label, bs, durations[bs], Path(tmp)))
    return {"name": NAME, "title": "Ingest (live CCD over Zenoh)", "tables": tables, "targets": targets,
            "data": {label: rs for label, rs in results.items()}}


if __name__ == "__main__":
    from common import main

    sys.exit(main(run, __doc__, flags={"profile": "also run the CCD under cProfile and show where it spends time"}))
