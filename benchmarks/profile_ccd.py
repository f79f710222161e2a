"""Run ``ccd-server`` under cProfile: ``python -m benchmarks.profile_ccd OUT.prof run --config ...``.

Only the main thread (the asyncio loop, where every map update happens) is profiled; Zenoh's
callback threads are not. The statistics are written to OUT.prof when the server stops (SIGTERM
is handled by the server itself, so the profile survives a normal shutdown). Used by
``bench_ingest.py --profile`` to explain a missed target.
"""

from __future__ import annotations

import cProfile
import sys


def main() -> int:
    out, argv = sys.argv[1], sys.argv[2:]
    from ccd_server.cli import main as ccd_main

    prof = cProfile.Profile()
    prof.enable()
    try:
        return ccd_main(argv)
    finally:
        prof.disable()
        prof.dump_stats(out)


def top(path: str, n: int = 15) -> list[tuple[str, float, float, int]]:
    """(function, own seconds, cumulative seconds, calls) of the ``n`` largest own times."""
    import pstats

    st = pstats.Stats(path)
    rows = []
    for (file, line, fn), (cc, nc, tt, ct, _callers) in st.stats.items():
        short = file.rsplit("/", 2)
        rows.append((f"{'/'.join(short[-2:])}:{line}({fn})", tt, ct, nc))
    rows.sort(key=lambda r: r[1], reverse=True)
    return rows[:n]


if __name__ == "__main__":
    sys.exit(main())
