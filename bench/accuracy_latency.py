"""Accuracy against latency (issue 16): every preset and lean candidate as a point (test abs_rel
on synthetic night at the ablation budget, mean ± sample std over seeds, against its batch-1
192x640 CPU latency), the Monodepth2 ResNet-18 host as the latency reference.

    python bench/accuracy_latency.py [--records bench/results/speed] [--latency bench/results/candidates.json]

Latency comes from bench/bench_candidates.py (one interleaved run); accuracy from the
`physdepth ablate --rows speed --record bench/results/speed` records (one JSON per run, label =
candidate name). A candidate without accuracy records is listed with its latency only. Prints the
markdown table, writes bench/results/accuracy_latency.json and docs/accuracy_latency.png.
"""
from __future__ import annotations

import argparse
import json
import statistics
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent
HOST = "ResNet-18 (Monodepth2)"


def accuracy(records: Path) -> dict[str, list[float]]:
    """{label: [test abs_rel per seed]} of the speed-table records."""
    out: dict[str, list[float]] = defaultdict(list)
    for path in sorted(records.glob("*.json")):
        r = json.loads(path.read_text())
        out[r["label"]].append(r["test"]["abs_rel"])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--records", default=str(ROOT / "results" / "speed"))
    ap.add_argument("--latency", default=str(ROOT / "results" / "candidates.json"))
    ap.add_argument("--plot", default=str(ROOT.parent / "docs" / "accuracy_latency.png"))
    args = ap.parse_args()
    lat = json.loads(Path(args.latency).read_text())
    acc = accuracy(Path(args.records))
    ms = {r["model"]: r["ms"] for r in lat["rows"]}
    host = ms.get(HOST)
    rows = []
    for name, value in ms.items():
        scores = acc.get(name, [])
        rows.append({"model": name, "ms": value, "vs_host": value / host if host else None,
                     "seeds": len(scores),
                     "abs_rel": statistics.fmean(scores) if scores else None,
                     "abs_rel_std": statistics.stdev(scores) if len(scores) > 1 else None})
    print(f"| model | ms (B=1, {lat['size'][0]}×{lat['size'][1]}) | vs host | seeds | test abs_rel (night) |")
    print("|---|---|---|---|---|")
    for r in rows:
        a = ("–" if r["abs_rel"] is None else f"{r['abs_rel']:.3f}"
             + (f" ± {r['abs_rel_std']:.3f}" if r["abs_rel_std"] is not None else ""))
        print(f"| {r['model']} | {r['ms']:.0f} | {r['vs_host']:.2f} | {r['seeds']} | {a} |")
    from physdepth.io import write_json_atomic
    write_json_atomic(ROOT / "results" / "accuracy_latency.json",
                      {"latency_source": Path(args.latency).name, "rows": rows})
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for r in rows:
        if r["abs_rel"] is None:
            continue
        ax.errorbar(r["ms"], r["abs_rel"], yerr=r["abs_rel_std"] or 0, fmt="o", capsize=3)
        ax.annotate(r["model"], (r["ms"], r["abs_rel"]), fontsize=7, xytext=(4, 4),
                    textcoords="offset points")
    if host:
        ax.axvline(host, color="grey", ls="--", lw=1, label=f"{HOST}: {host:.0f} ms")
        ax.axvline(0.5 * host, color="grey", ls=":", lw=1, label="0.5× host (target)")
    ax.set_xlabel(f"CPU latency, batch 1, {lat['size'][0]}×{lat['size'][1]}, "
                  f"{lat['threads']} thread (ms)")
    ax.set_ylabel("test abs_rel, synthetic night (mean ± std over seeds)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.plot, dpi=110)
    print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
