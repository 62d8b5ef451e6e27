"""Two runs of ``benchmarks.perf`` on the same device, before and after a change: every timing of
the second against the first, and which of them got slower.

    python -m benchmarks.compare_perf BEFORE.json AFTER.json [--tolerance 0.03] [--json F]

Run from the repository root. Timings are matched by name: each AO pass and its gather floor
(by case), the raster, blur, composite and fused blur + composite of each resolution, each whole
frame, and the rows of the half-resolution and deinterleaved sections. A timing in only one file
is listed as such. The AO passes, the blurs and the whole frames are held to ``--tolerance``
(default 0.03: after / before at most 1.03); the floors and the other stages are listed, not held.
Exit status 1 where a held timing is slower than that, 2 on bad input (a file that is missing or
not a perf.py result, or results of two different devices).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from benchmarks.common import BenchmarkParser, fail, print_table, write_json

HELD = ("ao", "blur", "frame")  # what a change may not slow down
STAGES = {"raster": "stage", "blur": "blur", "blur_fast": "blur", "composite": "stage", "blur_composite_fast": "blur"}


def timings(result: dict) -> dict[str, tuple[str, float]]:
    """``{name: (kind, ms)}`` of one perf.py result; kind is "ao", "floor", "blur", "frame" or "stage"."""
    found = {}

    def add(name, kind, ms):
        if isinstance(ms, (int, float)) and math.isfinite(ms) and ms > 0.0:
            found[name] = (kind, float(ms))

    for res_name, res in result.get("resolutions", {}).items():
        for stage, kind in STAGES.items():
            add(f"{res_name} {stage}", kind, (res.get(stage) or {}).get("ms"))
        for row in res.get("rows", []):
            add(row["case"], "ao", row.get("ao_ms"))
            add(f"{row['case']} floor", "floor", row.get("floor_ms"))
        for frame in res.get("frames", []):
            add(f"{frame['case']} frame", "frame", frame.get("frame_ms"))
    half = result.get("half") or {}
    for row in half.get("rows", []):
        add(f"half section {half.get('width')}x{half.get('height')} {row['resolution']} {row['variant']}", "ao",
            row.get("ao_ms"))
    de = result.get("deinterleaved") or {}
    for row in de.get("rows", []):
        name = f"deinterleaved section {de.get('width')}x{de.get('height')} {row['config']} {row['variant']}"
        add(name, "ao", row.get("ao_ms"))
        add(f"{name} floor", "floor", row.get("floor_ms"))
    return found


def compare(before: dict, after: dict, tolerance: float) -> list[dict]:
    """One row per timing name in either result: the two times, their ratio, and the verdict."""
    old, new = timings(before), timings(after)
    rows = []
    for name in list(old) + [n for n in new if n not in old]:
        kind = (old.get(name) or new.get(name))[0]
        row = {"timing": name, "kind": kind, "held": kind in HELD}
        if name not in new or name not in old:
            row.update(before_ms=old.get(name, (None, None))[1], after_ms=new.get(name, (None, None))[1],
                       verdict="only before" if name in old else "only after")
        else:
            ratio = new[name][1] / old[name][1]
            slower = ratio > 1.0 + tolerance
            row.update(before_ms=old[name][1], after_ms=new[name][1], ratio=ratio,
                       verdict=("SLOWER" if row["held"] else "slower") if slower else "ok")
        rows.append(row)
    return rows


def read_result(path: Path) -> dict:
    try:
        result = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        fail(f"{path}: not a readable JSON file ({exc})")
    if not isinstance(result, dict) or "device" not in result or "resolutions" not in result:
        fail(f"{path}: not a result of benchmarks.perf (no device or resolutions)")
    return result


def main() -> int:
    p = BenchmarkParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("before", type=Path, help="perf.py JSON of the code before the change")
    p.add_argument("after", type=Path, help="perf.py JSON of the code after it, on the same device")
    p.add_argument("--tolerance", type=float, default=0.03, help="largest slow-down held timings may show (default 0.03)")
    p.add_argument("--json", type=Path, default=None, help="also write the comparison here as JSON")
    args = p.parse_args()
    if not (math.isfinite(args.tolerance) and args.tolerance >= 0.0):
        p.error(f"--tolerance must be a finite number >= 0, got {args.tolerance}")
    before, after = read_result(args.before), read_result(args.after)
    if before["device"] != after["device"]:
        fail(f"the two runs measured different devices ({before['device']!r} and {after['device']!r}): "
             "their timings do not compare")
    rows = compare(before, after, args.tolerance)
    held = [r for r in rows if r["held"] and "ratio" in r]
    slower = [r for r in held if r["verdict"] == "SLOWER"]
    print(f"device: {after['device']}")
    print(f"before: commit {before.get('commit')}, Warp {before.get('warp')}; after: commit {after.get('commit')}, "
          f"Warp {after.get('warp')}")
    print_table("every timing, after against before (ratio = after / before; held: AO passes, blurs, whole frames)",
                rows, ["timing", "kind", "before_ms", "after_ms", "ratio", "verdict"])
    if slower:
        print_table(f"held timings more than {args.tolerance:.0%} slower", slower,
                    ["timing", "before_ms", "after_ms", "ratio"])
    print(f"\n{len(held) - len(slower)} of {len(held)} held timings within {args.tolerance:.0%} of before")
    write_json(args.json, {"device": after["device"], "before": {k: before.get(k) for k in ("commit", "warp")},
                           "after": {k: after.get(k) for k in ("commit", "warp")}, "tolerance": args.tolerance,
                           "rows": rows, "slower": [r["timing"] for r in slower]})
    return 1 if slower else 0


if __name__ == "__main__":
    raise SystemExit(main())
