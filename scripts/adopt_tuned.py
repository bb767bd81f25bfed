"""Adopt tuned baseline values as defaults only where they also win on the validation maps.

Tuning (``scripts/tune_baselines.py``) searches on training maps; whether its winner generalises is a
choice, so it is made on the validation maps: this reads a ``fleet eval --generalization --split
validation`` result with ``NAME@tuned`` and ``NAME@untuned`` rows and records, in each tuned entry,
both rows' mean D98 and ``"adopted": tuned D98 <= untuned D98``. ``make_policy(NAME)`` then runs the
tuned values only where adopted (``NAME@tuned`` always runs them).

    fleet eval --generalization --split validation --seeds 3 --robots 2 4 \\
        --methods cost_function@tuned cost_function@untuned mmpf@tuned mmpf@untuned ... --out runs/val-tuning
    python scripts/adopt_tuned.py runs/val-tuning/generalization.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from agents.policies import tuned
from world import splits


def decide(result: dict, entries: dict) -> dict:
    """The tuned entries with their validation figures and verdict, for every method with both rows."""
    summary = result["summary"]
    out = {}
    for name, entry in entries.items():
        rows = summary.get(f"{name}@tuned"), summary.get(f"{name}@untuned")
        if None in rows:
            continue
        t, u = (r["d98"]["value"] for r in rows)
        out[name] = {**entry, "adopted": t <= u,
                     "validation_d98": {"tuned": t, "untuned": u, "runs": rows[0]["runs"],
                                        "maps": sorted({r["map"] for r in result["runs"]})}}
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("result", type=Path, help="generalization.json of a --split validation run")
    p.add_argument("--tuned-file", type=Path, default=tuned.TUNED_FILE)
    a = p.parse_args(argv)
    result = json.loads(a.result.read_text())
    held = {r.name for r in splits.refs("validation")}
    if not result["runs"] or not {r["map"] for r in result["runs"]} <= held:
        raise SystemExit(f"{a.result}: not a run on the validation maps ({', '.join(sorted(held))})")
    out = decide(result, tuned.load(a.tuned_file))
    if not out:
        raise SystemExit(f"{a.result}: no method has both NAME@tuned and NAME@untuned rows")
    for name, e in out.items():
        v = e["validation_d98"]
        print(f"{name}: tuned {v['tuned']:.1f} vs untuned {v['untuned']:.1f} -> "
              f"{'adopted' if e['adopted'] else 'not adopted'}")
    tuned.write(out, a.tuned_file)
    return out


if __name__ == "__main__":
    main()
