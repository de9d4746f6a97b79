"""The report of the experiment that decides (the ablation's ``physics`` table).

Per condition trained on: every row's test abs_rel on its own condition and on the transfer
splits (night, fog, night-fog), d_R's own abs_rel, Cov, and each row minus base on the same seed
with a 95 % t-interval (sample std, ddof = 1); beside them the constant-depth map and the
training-free dark-channel prior. Plus the learning curves (val abs_rel every N steps) as a
figure.
"""
from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

from physdepth.errors import UserError
from physdepth.experiments.seeds import mean_ci

# Two-sided 95 % Student-t quantiles by degrees of freedom (n − 1).
def load_records(folder: str | Path) -> list[dict]:
    """The run records (``*.json``) of ``folder``, sorted by name. A record without a ``code``
    field is refused (one-line UserError naming the file): with no recorded code version two such
    records would compare equal (None == None) and be paired as like for like."""
    records = []
    for path in sorted(Path(folder).glob("*.json")):
        record = json.loads(path.read_text())
        if not isinstance(record, dict) or not record.get("code"):
            raise UserError(f"{path}: run record has no 'code' field (the code version that scored "
                            "it); re-score it with `physdepth ablate --record`")
        records.append(record)
    return records


def _fmt(values: list[float], signed: bool = False) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "–"
    mean, half = mean_ci(values)
    text = f"{mean:+.3f}" if signed else f"{mean:.3f}"
    return text if half is None else f"{text} ± {half:.3f}"


def _test(result: dict, split: str) -> float | None:
    if split == result["condition"]:
        return result["test"]["abs_rel"]
    return result.get("transfer", {}).get(split, {}).get("abs_rel")


def _d_r(result: dict) -> float | None:
    return result.get("d_r", {}).get("test", {}).get("abs_rel")


def _reference(label: str) -> str:
    """The row a row is paired with: scratch rows with the scratch base, the others with base."""
    return "base (scratch)" if "(scratch)" in label else "base"


def _bases(by_label: dict[str, list[dict]]) -> dict[str, dict[int, dict]]:
    """The two reference rows' records by seed: {"base": {seed: record}, "base (scratch)": ...}."""
    return {name: {r["seed"]: r for r in by_label.get(name, [])} for name in ("base", "base (scratch)")}


def _commit(result: dict) -> str | None:
    """The commit that scored a record (None for records older than the field, or no git)."""
    return (result.get("code") or {}).get("commit")


def _same_code(a: dict, b: dict) -> bool:
    """Whether two records were scored by one known code version: an unknown one (no ``code``,
    or no commit) matches nothing, not even another unknown one."""
    return _commit(a) is not None and _commit(a) == _commit(b)


def _per_seed(rows: list[dict], reference: dict[int, float]) -> str:
    """The paired differences seed by seed, e.g. `per seed: s0 −0.111, s1 −0.074`."""
    pairs = sorted((r["seed"], r["test"]["abs_rel"] - reference[r["seed"]])
                   for r in rows if r["seed"] in reference)
    return "per seed: " + ", ".join(f"s{seed} {d:+.3f}" for seed, d in pairs)


def verdict(deltas: list[float], against: str = "base") -> str:
    """One sentence from paired differences (row − `against`, lower abs_rel is better)."""
    if len(deltas) < 2:
        return f"one seed ({deltas[0]:+.3f}): no verdict" if deltas else "no paired seed"
    mean, half = mean_ci(deltas)
    if mean + half < 0:
        return f"better than {against}: {mean:+.3f} ± {half:.3f} (interval below 0)"
    if mean - half > 0:
        return f"worse than {against}: {mean:+.3f} ± {half:.3f} (interval above 0)"
    return f"not distinguishable from {against}: {mean:+.3f} ± {half:.3f} (interval spans 0)"


def format_physics_report(results: list[dict], splits: tuple[str, ...],
                          constants: dict[str, dict], dcp: dict[str, dict] | None = None,
                          start: dict[str, dict] | None = None, table: str = "physics") -> str:
    """Markdown tables of the physics rows (or another transfer-scored ``table``, e.g. decide2),
    one per training condition; beside them the references: a constant map, the dark-channel
    prior and (``start``) the pretrained start before any self-supervised step, each as
    {split: metrics}."""
    rows: dict[str, dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for r in results:
        if r["table"] == table:
            rows[r["condition"]][r["label"]].append(r)
    lines = ["Values are the mean over seeds ± the half-width of the 95 % t-interval (sample std, "
             "ddof = 1); one value: one seed. Test abs_rel with median scaling, 48 test images a split. "
             "A seed marked * resumed from a checkpoint after a break; training continues exactly "
             "(tests/test_determinism.py), but in the runs made so far the curve logged before the break was lost. "
             "A Δ marked † pairs runs scored by different code versions (or one with no recorded version): "
             "not a like-for-like pair.", ""]
    for cond, by_label in rows.items():
        head = " | ".join(f"test {s}" for s in splits)
        lines += [f"#### Trained on {cond}", "",
                  f"| row | seeds | {head} | d_R test ({cond}) | Cov | Δ vs base ({cond}, same seed) |",
                  "|---|---|" + "---|" * len(splits) + "---|---|---|"]
        bases = _bases(by_label)
        base = {seed: r["test"]["abs_rel"] for seed, r in bases["base"].items()}
        verdicts = []
        for label, rs in by_label.items():
            ref_rows = bases[_reference(label)]
            ref = {seed: r["test"]["abs_rel"] for seed, r in ref_rows.items()}
            deltas = [r["test"]["abs_rel"] - ref[r["seed"]] for r in rs if r["seed"] in ref]
            is_ref = label in bases
            delta = "reference" if is_ref else (_fmt(deltas, signed=True) if deltas else "–")
            if any(r["seed"] in ref and not _same_code(r, ref_rows[r["seed"]]) for r in rs) and not is_ref:
                delta += " †"                 # a pair trained by two code versions: not like for like
            cells = " | ".join(_fmt([_test(r, s) for r in rs]) for s in splits)
            lines.append(f"| {label} | {','.join(str(r['seed']) + ('*' if r.get('resumed') else '') for r in sorted(rs, key=lambda r: r['seed']))} | "
                         f"{cells} | {_fmt([_d_r(r) for r in rs])} | "
                         f"{_fmt([r['study']['score'] for r in rs if r['study'].get('n_scored', 1)])} | {delta} |")
            if not is_ref and deltas:
                against = _reference(label)
                verdicts.append(f"- {label} (vs {against}): {verdict(deltas, against)}" + (f"; {_per_seed(rs, ref)}" if len(deltas) > 1 else ""))
            if label == "base (scratch)" and any(r["seed"] in base for r in rs):
                # what the day-pretrained start changes: the scratch base against base, seed by seed
                start_deltas = [r["test"]["abs_rel"] - base[r["seed"]] for r in rs if r["seed"] in base]
                verdicts.append(f"- base (scratch) vs base from the pretrained start: "
                                f"{verdict(start_deltas, 'the started base')}"
                                + (f"; {_per_seed(rs, base)}" if len(start_deltas) > 1 else ""))
        refs = ([("constant depth", constants)] + ([("dark-channel prior (no training)", dcp)] if dcp else [])
                + ([("day-pretrained start, before self-supervision", start)] if start else []))
        for name, table in refs:
            cells = " | ".join(f"{table[s]['abs_rel']:.3f}" if s in table else "–" for s in splits)
            lines.append(f"| *{name}* | – | {cells} | – | – | – |")
        lines += ["", *verdicts, ""]
        lines += _transfer_table(cond, by_label, splits)
    return "\n".join(lines + _pooled(rows))


def pooled_deltas(rows: dict[str, dict[str, list[dict]]], label: str) -> list[float]:
    """A row's paired differences (row − its reference, same condition and seed) pooled over
    every training condition."""
    out = []
    for by_label in rows.values():
        ref = _bases(by_label)[_reference(label)]
        out += [r["test"]["abs_rel"] - ref[r["seed"]]["test"]["abs_rel"]
                for r in by_label.get(label, []) if r["seed"] in ref]
    return out


def _pooled(rows: dict[str, dict[str, list[dict]]]) -> list[str]:
    """One verdict per row trained on more than one condition, its pairs pooled. Computed here
    from the unrounded differences, so no figure in the text is a rounded mean of rounded means
    (the night and fog means −0.071 and −0.072 pool to −0.0717, i.e. −0.072, not −0.071)."""
    labels = [label for label in dict.fromkeys(l for by in rows.values() for l in by)
              if label not in ("base", "base (scratch)")
              and sum(label in by for by in rows.values()) > 1]
    lines = [f"- {label}, pooled over {', '.join(c for c, by in rows.items() if label in by)} "
             f"({len(d)} pairs; not a planned test): {verdict(d, _reference(label))}"
             for label in labels if len(d := pooled_deltas(rows, label)) > 1]
    return ["Pooled over the training conditions:", "", *lines, ""] if lines else []


def _transfer_table(cond: str, by_label: dict[str, list[dict]], splits: tuple[str, ...]) -> list[str]:
    """Each row minus its base on the same seed, on every split: the own condition and the
    transfer splits (a night-trained model scored in fog). Scratch rows pair with base (scratch)."""
    bases = _bases(by_label)
    out = [f"Trained on {cond}, each row minus base on the same seed, every split (95 % t-interval "
           "of each comparison on its own, not corrected for the many comparisons):", "",
           "| row | pairs | " + " | ".join(f"Δ {s}" for s in splits) + " |",
           "|---|---|" + "---|" * len(splits)]
    for label, rs in by_label.items():
        ref = bases[_reference(label)]
        paired = [r for r in rs if r["seed"] in ref]
        if label in bases or not paired:
            continue
        cells = []
        for split in splits:
            deltas = [_test(r, split) - _test(ref[r["seed"]], split) for r in paired
                      if _test(r, split) is not None and _test(ref[r["seed"]], split) is not None]
            cell = _fmt(deltas, signed=True)
            if len(deltas) > 1 and verdict(deltas).startswith(("better", "worse")):
                cell = f"**{cell}**"                      # the interval excludes 0
            cells.append(cell)
        out.append(f"| {label} | {len(paired)} | " + " | ".join(cells) + " |")
    return out + [""] if len(out) > 4 else []


def plot_curves(results: list[dict], path: str | Path,
                start_val: dict[str, float] | None = None, table: str = "physics") -> Path:
    """Val abs_rel against step for every run of ``table`` (one panel per training condition);
    ``start_val`` ({condition: val abs_rel}) draws the pretrained start at step 0."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    runs = [r for r in results if r["table"] == table and r.get("curve")]
    conds = sorted({r["condition"] for r in runs}) or ["night"]
    fig, axes = plt.subplots(1, len(conds), figsize=(6 * len(conds), 4), squeeze=False)
    # one colour a row across both panels, so a row is found by its colour in either
    tab20 = plt.get_cmap("tab20").colors
    palette = tab20[0::2] + tab20[1::2]           # ten distinct hues first, then their light tints
    colours = {label: palette[i % len(palette)]
               for i, label in enumerate(sorted({r["label"] for r in runs}))}
    for ax, cond in zip(axes[0], conds):
        for r in runs:
            if r["condition"] != cond:
                continue
            steps = [p["step"] for p in r["curve"]]
            ax.plot(steps, [p["val_abs_rel"] for p in r["curve"]], marker="o", ms=3,
                    color=colours[r["label"]], alpha=0.85,
                    label=r["label"] if r["seed"] == min(x["seed"] for x in runs
                                                         if x["label"] == r["label"] and x["condition"] == cond) else None)
        if start_val and cond in start_val:
            ax.axhline(start_val[cond], color="grey", ls="--", lw=1,
                       label="day-pretrained start (step 0)")
        ax.set_title(f"trained on {cond}: val abs_rel during training")
        ax.set_xlabel("step")
        ax.set_ylabel("val abs_rel (median scaled)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
