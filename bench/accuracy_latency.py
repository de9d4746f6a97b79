"""Accuracy against latency: every preset and lean candidate as a point (test abs_rel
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
import sys
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's physdepth, not an installed copy

ROOT = Path(__file__).resolve().parent
HOST = "ResNet-18 (Monodepth2)"


REFERENCE = "tiny"   # the preset a faster default must match in accuracy


def accuracy(records: Path) -> dict[str, dict[int, float]]:
    """{label: {seed: test abs_rel}} of the speed-table records."""
    out: dict[str, dict[int, float]] = defaultdict(dict)
    for path in sorted(records.glob("*.json")):
        r = json.loads(path.read_text())
        out[r["label"]][int(r["seed"])] = r["test"]["abs_rel"]
    return out


def against_reference(scores: dict[int, float], ref: dict[int, float]) -> dict[str, object]:
    """Paired differences to the reference preset over the seeds both have (mean and 95 %
    t-interval, ddof = 1) and the verdict of the accuracy condition on a faster default: "within spread" when
    the candidate's mean lies within the reference's seed spread (its mean + one sample std) and
    the paired interval does not lie wholly above 0; "worse" when either fails (same-seed runs
    share their scenes, so a paired interval above 0 is a consistent loss even inside the
    spread); "better" when the paired interval lies wholly below 0."""
    from physdepth.experiments.seeds import mean_ci
    seeds = sorted(set(scores) & set(ref))
    if len(seeds) < 2 or len(ref) < 2:
        return {"paired_seeds": seeds, "delta": None, "delta_ci95": None, "verdict": "too few seeds"}
    delta, half = mean_ci([scores[s] - ref[s] for s in seeds])
    ref_mean, ref_sd = statistics.fmean(ref.values()), statistics.stdev(ref.values())
    mean = statistics.fmean(scores[s] for s in seeds)
    if delta + half < 0:
        verdict = "better"
    elif delta - half > 0 or mean > ref_mean + ref_sd:
        verdict = "worse"
    else:
        verdict = "within spread"
    return {"paired_seeds": seeds, "delta": delta, "delta_ci95": half, "verdict": verdict}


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
    ref = acc.get(REFERENCE, {})
    for name, value in ms.items():
        per_seed = acc.get(name, {})
        scores = list(per_seed.values())
        row = {"model": name, "ms": value, "vs_host": value / host if host else None,
               "seeds": sorted(per_seed), "per_seed": per_seed,
               "abs_rel": statistics.fmean(scores) if scores else None,
               "abs_rel_std": statistics.stdev(scores) if len(scores) > 1 else None}
        if scores and name != REFERENCE:
            row.update(against_reference(per_seed, ref))
        rows.append(row)
    print(f"| model | ms (B=1, {lat['size'][0]}×{lat['size'][1]}) | vs host | seeds | "
          f"test abs_rel (night), mean ± std | vs {REFERENCE}: paired Δ ± 95 % | verdict |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        a = ("–" if r["abs_rel"] is None else f"{r['abs_rel']:.3f}"
             + (f" ± {r['abs_rel_std']:.3f}" if r["abs_rel_std"] is not None else ""))
        d = ("–" if r.get("delta") is None else f"{r['delta']:+.3f}"
             + (f" ± {r['delta_ci95']:.3f}" if r.get("delta_ci95") is not None else ""))
        v = r.get("verdict", "reference" if r["model"] == REFERENCE and r["abs_rel"] is not None else "–")
        print(f"| {r['model']} | {r['ms']:.0f} | {r['vs_host']:.2f} | {len(r['seeds'])} | {a} | {d} | {v} |")
    from physdepth.files.atomic import write_json_atomic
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
