"""Scripted acquisition through `rishw daemon`: every plan at every turntable speed, N times each;
the summaries gathered into one table (CSV) and one plot.

    rishw daemon --emulated --socket rishw.sock &
    python scripts/examples/sweep.py --socket rishw.sock --plans direct row-by-row flip-budget \\
        --speeds 5 10 --repeat 2 --out sweep
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from rishw.client import Client

COLUMNS = ("plan", "speed_deg_s", "repeat", "ended", "collapse_events", "worst_level_db", "median_abs_error_db",
           "latch_error_p99_us", "angle_error_p99_mdeg", "run")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--socket", default="rishw.sock")
    ap.add_argument("--plans", nargs="+", default=["direct", "row-by-row", "flip-budget"])
    ap.add_argument("--speeds", nargs="+", type=float, default=[10.0])
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--out", default="sweep")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    with Client(socket=args.socket) as c:
        items = []
        for plan in args.plans:
            for speed in args.speeds:
                for k in range(args.repeat):
                    session = {"name": f"sweep-{plan}-{speed:g}-{k}", "plan": plan, "speed_deg_s": speed}
                    items.append((plan, speed, k, c.submit(session=session)["id"]))
        c.start()
        for plan, speed, k, item_id in items:
            done = c.wait(item_id)
            s = c.run(Path(done["run"]).name)["summary"] if done["run"] else {}
            rows.append({"plan": plan, "speed_deg_s": speed, "repeat": k, "ended": done["ended"],
                         "collapse_events": s.get("collapse_events"), "worst_level_db": s.get("worst_level_db"),
                         "median_abs_error_db": s.get("median_abs_error_db"),
                         "latch_error_p99_us": (s.get("latch_error_us") or {}).get("p99"),
                         "angle_error_p99_mdeg": 1e3 * ((s.get("angle_error_deg") or {}).get("p99") or 0),
                         "run": done["run"]})
            print(f"{plan:12s} {speed:5g} deg/s #{k}: {done['ended']}, worst {s.get('worst_level_db')} dB")
    with open(out / "summary.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4))
    for plan in args.plans:
        pts = [(r["speed_deg_s"], r["worst_level_db"]) for r in rows if r["plan"] == plan and r["worst_level_db"] is not None]
        if pts:
            ax.plot(*zip(*pts), "o", label=plan)
    ax.set_xlabel("turntable speed (deg/s)")
    ax.set_ylabel("worst level during the move (dB re broadside peak)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.savefig(out / "summary.png", dpi=120, bbox_inches="tight")
    print(f"wrote {out / 'summary.csv'} and {out / 'summary.png'}")


if __name__ == "__main__":
    main()
