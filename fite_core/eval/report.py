"""The evaluation report: tables shaped like the paper's, bar charts and training curves."""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fite_core.data.splits import SPLIT_KINDS
from fite_core.errors import FiteError
from fite_core.fileio import write_text_atomic
from fite_core.runs import RunFolder

ROW_KEYS: tuple[str, ...] = ("variant", "outfit", "split", "d_cham", "s_cos", "uniformity_cv",
                             "frames")



# ----------------------------------------------------------------------------- report


def _order(values: Iterable[str], preferred: Sequence[str]) -> list[str]:
    seen = list(dict.fromkeys(values))
    return [v for v in preferred if v in seen] + [v for v in seen if v not in preferred]



def _fmt(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{digits}f}"



def _cell(r: dict[str, Any] | None, key: str) -> str:
    """A table cell: the value, with ``± std`` when it is a mean over several seeds."""
    if r is None or key not in r:
        return "-"
    if len(r.get("seeds", ())) > 1 and f"{key}_std" in r:
        return f"{_fmt(r[key])} ± {_fmt(r[f'{key}_std'])}"
    return _fmt(r[key])


def results_tables(rows: Sequence[dict[str, Any]], order: Sequence[str] = ()) -> str:
    """Markdown tables shaped like Tables S1/S3/S5: per split kind one table, one row per
    variant, one column pair (``d_cham`` x 1e5, ``S_cos``) per outfit (``mean ± std`` over
    seeds when there are several); the same for the paper's protocol when measured; then the
    point-uniformity CV."""
    variants = _order((r["variant"] for r in rows), order)
    outfits = _order((r["outfit"] for r in rows), ())
    kinds = _order((r["split"] for r in rows), SPLIT_KINDS)
    cell = {(r["variant"], r["outfit"], r["split"]): r for r in rows}
    protocols = [("d_cham", "s_cos", "")]
    if any("d_cham_paper" in r for r in rows):
        protocols.append(("d_cham_paper", "s_cos_paper", ", paper protocol"))
    lines: list[str] = []
    for d_key, s_key, label in protocols:
        for kind in kinds:
            lines += [f"### {kind.capitalize()}{label} (d_cham x 1e5, lower is better; S_cos, "
                      "higher is better)", ""]
            head = "| Method | " + " | ".join(f"{o} d_cham ↓ | {o} S_cos ↑" for o in outfits)
            lines += [head + " |", "|---|" + "---:|" * (2 * len(outfits))]
            for v in variants:
                vals = []
                for o in outfits:
                    r = cell.get((v, o, kind))
                    vals += [_cell(r, d_key), _cell(r, s_key)]
                lines.append(f"| {v} | " + " | ".join(vals) + " |")
            lines.append("")
    lines += ["### Point uniformity (CV of nearest-neighbour spacing, lower is more even)", ""]
    cols = [(o, k) for o in outfits for k in kinds]
    lines += ["| Method | " + " | ".join(f"{o} {k[:6]}." for o, k in cols) + " |",
              "|---|" + "---:|" * len(cols)]
    for v in variants:
        vals = [_fmt(cell[(v, o, k)]["uniformity_cv"]) if (v, o, k) in cell else "-"
                for o, k in cols]
        lines.append(f"| {v} | " + " | ".join(vals) + " |")
    lines.append("")
    return "\n".join(lines)



def read_log(path: Path) -> list[dict[str, Any]]:
    """The step records with a finite ``loss`` of a run's ``log.jsonl`` (``path``)."""
    return [r for r in RunFolder(Path(path).parent).step_records()
            if isinstance(r.get("loss"), int | float) and math.isfinite(float(r["loss"]))]



def plot_bars(rows: Sequence[dict[str, Any]], metric: str, path: Path,
              order: Sequence[str] = ()) -> Path:
    """A grouped bar chart of ``metric`` (one panel per split kind, groups = outfits, bars =
    variants), written as PNG (Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = _order((r["variant"] for r in rows), order)
    outfits = _order((r["outfit"] for r in rows), ())
    kinds = _order((r["split"] for r in rows), SPLIT_KINDS)
    cell = {(r["variant"], r["outfit"], r["split"]): r[metric] for r in rows}
    fig, axes = plt.subplots(1, len(kinds), figsize=(max(4.0, 1.6 * len(outfits) + 2.5)
                                                        * len(kinds), 3.6), squeeze=False)
    width = 0.8 / max(1, len(variants))
    x = np.arange(len(outfits))
    for ax, kind in zip(axes[0], kinds, strict=True):
        for i, v in enumerate(variants):
            vals = [cell.get((v, o, kind), np.nan) for o in outfits]
            ax.bar(x + (i - (len(variants) - 1) / 2) * width, vals, width, label=v)
        ax.set_xticks(x, outfits)
        ax.set_title(kind)
        label = {"d_cham": "d_cham x 1e5 (lower is better)",
                 "s_cos": "S_cos (higher is better)",
                 "uniformity_cv": "uniformity CV (lower is better)"}.get(metric, metric)
        ax.set_ylabel(label)
        if metric == "s_cos":
            finite = [c for c in cell.values() if np.isfinite(c)]
            if finite:
                ax.set_ylim(max(0.0, min(finite) - 0.05), 1.0)
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path



def plot_curves(curves: dict[str, Path], path: Path, title: str) -> Path | None:
    """Training loss against step of each ``{label: log.jsonl}`` (log scale when positive);
    None when no log has records."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = {k: read_log(p) for k, p in curves.items()}
    data = {k: v for k, v in data.items() if v}
    if not data:
        return None
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    positive = True
    for label, recs in data.items():
        steps = [r["step"] for r in recs]
        loss = [float(r["loss"]) for r in recs]
        positive &= min(loss) > 0
        ax.plot(steps, loss, label=label, lw=1.2)
    if positive:
        ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path



def write_report(out_dir: str | Path, rows: Sequence[dict[str, Any]], command: str,
                 curves: dict[str, dict[str, Path]] | None = None,
                 extra: dict[str, Any] | None = None, order: Sequence[str] = ()
                 ) -> dict[str, Path]:
    """Write ``results.md``, ``results.json`` and ``plots/`` into ``out_dir``.

    Args:
        rows: ``{variant, outfit, split, d_cham (x 1e5), s_cos, uniformity_cv[, frames]}``.
        command: the reproducing command (printed at the top of ``results.md``).
        curves: ``{stage title: {label: log.jsonl path}}`` training curves to plot.
        extra: more top-level keys for ``results.json`` (split sources, timings, per-frame).
        order: the preferred order of the variants (rows and bars); others follow as met.

    Returns: ``{"md", "json", <plot name>: path, ...}``.
    """
    out = Path(out_dir)
    missing = [k for k in ROW_KEYS[:6] for r in rows if k not in r]
    if missing:
        raise FiteError("result row lacks a key", field=missing[0],
                        expected=str(list(ROW_KEYS[:6])), found="missing")
    paths: dict[str, Path] = {}
    plots: list[str] = []
    if rows:
        for metric in ("d_cham", "s_cos", "uniformity_cv"):
            p = plot_bars(rows, metric, out / "plots" / f"{metric}.png", order)
            paths[metric] = p
            plots.append(f"![{metric}](plots/{p.name})")
    for title, logs in (curves or {}).items():
        slug = re.sub(r"[^a-z0-9]+", "_", title.lower()).strip("_")
        p = plot_curves(logs, out / "plots" / f"curves_{slug}.png", title)
        if p is not None:
            paths[f"curves_{slug}"] = p
            plots.append(f"![{title}](plots/{p.name})")
    md = ["# FITE evaluation", "", "Reproduce with:", "", "```", command, "```", "",
          "d_cham: mean of the two mean squared nearest-neighbour distances, divided by the "
          "scan's bounding-box diagonal squared, x 1e5; S_cos: mean of the two |mean cosine| "
          "of matched normals (paper A.4; docs/design.md §10). Model points against the "
          "scan's outer-surface points.", ""]
    if extra and extra.get("notes"):
        md += [f"- {n}" for n in extra["notes"]] + [""]
    md += [results_tables(rows, order) if rows else "No results.", ""]
    if plots:
        md += ["## Plots", ""] + [f"{p}\n" for p in plots]
    write_text_atomic(out / "results.md", "\n".join(md) + "\n")
    doc = {"command": command, "rows": [dict(r) for r in rows], **(extra or {})}
    write_text_atomic(out / "results.json", json.dumps(doc, indent=1, default=_json) + "\n")
    paths["md"] = out / "results.md"
    paths["json"] = out / "results.json"
    return paths



def _json(o: Any) -> Any:
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(type(o).__name__)
