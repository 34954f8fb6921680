"""A stress plan's report: summary.md (per cell: median and worst error over seeds, pass rate; then per axis
value) and heatmap_*.png (median error over two axes, log colour scale, one panel per value of the further
axes). Reads the rows of sim.stress.suite; writes nothing else."""

from __future__ import annotations

import math
import statistics
import textwrap
from pathlib import Path
from typing import Any

from sim.stress.cells import Cell, format_value
from sim.stress.plan import Plan, split_axis
from sim.stress.results import passes


def cell_stats(plan: Plan, cells: list[Cell], rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per cell: runs, runs ok, median and worst err_deg over the seeds with an estimate, pass count."""
    by_cell: dict[str, list[dict]] = {}
    for r in rows:
        by_cell.setdefault(r["cell"], []).append(r)
    stats = []
    for cell in cells:
        rs = by_cell.get(cell.id, [])
        errs = [r["err_deg"] for r in rs if r["status"] == "ok" and r["err_deg"] is not None]
        both = [(r["err_deg"], r["uncertainty_deg"]) for r in rs if r["status"] == "ok" and r["err_deg"] is not None
                and r.get("uncertainty_deg")]
        stats.append({
            "cell": cell, "runs": len(rs), "ok": sum(r["status"] == "ok" for r in rs),
            "estimated": len(errs),
            "median_err_deg": statistics.median(errs) if errs else None,
            "worst_err_deg": max(errs) if errs else None,
            "passed": sum(passes(r, plan.passing.err_deg, plan.passing.converged_within_vehicles) for r in rs),
            "covered": sum(e <= u for e, u in both), "err_over_unc": [e / u for e, u in both],
        })
    return stats


def _deg(x: float | None) -> str:
    return "–" if x is None else f"{x:.3f}"


def _pass_text(s: dict, plan: Plan) -> str:
    return f"{s['passed']}/{s['runs']}" if plan.passing.any else "–"


def summary_markdown(plan: Plan, stats: list[dict[str, Any]]) -> str:
    axes = plan.keys
    crit = []
    if plan.passing.err_deg is not None:
        crit.append(f"err ≤ {plan.passing.err_deg:g}°")
    if plan.passing.converged_within_vehicles is not None:
        crit.append(f"converged within {plan.passing.converged_within_vehicles} vehicles")
    lines = [f"# stress plan `{plan.name}`", ""]
    if plan.description:
        lines += [plan.description, ""]
    bases = "an axis" if plan.base_axis else f"`{next(iter(plan.bases))}`"
    seeds = ", ".join(map(str, plan.seeds)) if plan.seeds else "each base's own"
    lines += [(f"base {bases}, seeds {seeds}, {plan.mode} of {len(stats)} cells; "
               f"pass: {', '.join(crit) if crit else 'no [pass] criteria'}"), ""]
    head = ["cell", *axes, "runs ok", "median err [deg]", "worst err [deg]", "pass"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in stats:
        worst = _deg(s["worst_err_deg"]) + ("" if s["estimated"] == s["runs"] else
                                            f" ({s['runs'] - s['estimated']} without estimate)")
        cols = [s["cell"].id, *(format_value(s["cell"].values[a]) for a in axes), f"{s['ok']}/{s['runs']}",
                _deg(s["median_err_deg"]), worst, _pass_text(s, plan)]
        lines.append("| " + " | ".join(cols) + " |")
    # where it goes wrong: per value of each varied axis, over the cells with that value
    for axis in (a for a in axes if len(plan.values_of(a)) > 1):
        lines += ["", f"## by `{axis}`", "",
                  ("| value | cells | median of cell medians [deg] | worst [deg] | pass | err ≤ uncertainty | "
                   "median err / uncertainty |"), "|---|---|---|---|---|---|---|"]
        for value in dict.fromkeys(format_value(v) for v in plan.values_of(axis)):
            group = [s for s in stats if format_value(s["cell"].values[axis]) == value]
            meds = [s["median_err_deg"] for s in group if s["median_err_deg"] is not None]
            worst = [s["worst_err_deg"] for s in group if s["worst_err_deg"] is not None]
            runs, passed = sum(s["runs"] for s in group), sum(s["passed"] for s in group)
            ratios = [q for s in group for q in s["err_over_unc"]]
            covered = f"{sum(s['covered'] for s in group)}/{len(ratios)}" if ratios else "–"
            lines.append(f"| {value} | {len(group)} | {_deg(statistics.median(meds) if meds else None)} | "
                         f"{_deg(max(worst) if worst else None)} | "
                         f"{f'{passed}/{runs}' if plan.passing.any else '–'} | {covered} | "
                         f"{f'{statistics.median(ratios):.2f}' if ratios else '–'} |")
    return "\n".join(lines) + "\n"


def axis_text(axis: str, values: dict[str, Any]) -> str:
    """A cell's value on `axis` as a tick label ("4.0/-4.0" on an axis of two keys)."""
    return "/".join(format_value(values[k]) for k in split_axis(axis))


def heatmap_axes(plan: Plan) -> tuple[str, str | None, list[str]] | None:
    """(x, y, panel axes): the first two varied axes that are not calibrator.* keys on x and y (calibrators
    side by side as panels), every further varied axis one panel per value; None with nothing varied."""
    varied = [a for a, v in plan.axes.items() if len(set(map(repr, v))) > 1]
    if not varied:
        return None
    order = [a for a in varied if not a.startswith("calibrator.")] + [a for a in varied if a.startswith("calibrator.")]
    x, y = order[0], (order[1] if len(order) > 1 else None)
    return x, y, [a for a in varied if a not in (x, y)]


def panel_title(axes: list[str], values: tuple[str, ...], width: int) -> str:
    """A heatmap panel's title: its axes' short names (a dotted key's last part; `calibrator` for
    `calibrator.name`) and values, wrapped to `width` characters (full keys ran into the next panel's)."""
    def short(key: str) -> str:
        parts = key.split(".")
        return parts[-2] if parts[-1] == "name" and len(parts) > 1 else parts[-1]

    def name(axis: str) -> str:  # an axis of several keys: station_m/offset_m, as its values are written
        return "/".join(short(k) for k in split_axis(axis))

    return textwrap.fill(", ".join(f"{name(a)}={v}" for a, v in zip(axes, values)), width, break_long_words=False)


def write_heatmaps(plan: Plan, stats: list[dict[str, Any]], out_dir: Path) -> list[Path]:
    """heatmap_{x}_vs_{y}.png: median err_deg per cell, log colour scale; grey: no estimate."""
    picked = heatmap_axes(plan)
    if picked is None:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.colors import LogNorm

    x, y, panel_axes = picked

    def ticks(axis: str) -> list[str]:
        return list(dict.fromkeys(axis_text(axis, s["cell"].values) for s in stats))

    xs, ys = ticks(x), (ticks(y) if y else [""])
    panels = list(dict.fromkeys(tuple(axis_text(a, s["cell"].values) for a in panel_axes) for s in stats))
    grids = []
    for combo in panels:
        grid = np.full((len(ys), len(xs)), np.nan)
        for s in stats:
            vals = s["cell"].values
            if s["median_err_deg"] is None or tuple(axis_text(a, vals) for a in panel_axes) != combo:
                continue
            i = ys.index(axis_text(y, vals)) if y else 0
            grid[i, xs.index(axis_text(x, vals))] = s["median_err_deg"]
        grids.append(grid)
    finite = np.concatenate([g[np.isfinite(g)] for g in grids]) if grids else np.array([])
    positive = finite[finite > 0]
    vmin = max(float(positive.min()) if positive.size else 1e-3, 1e-4)
    vmax = max(float(finite.max()) if finite.size else 1.0, vmin * 10)
    # each panel as wide as its cells and its y tick labels (about 0.07 inch a character at 7 pt)
    panel_in = max(0.9 * len(xs), 1.8) + 0.07 * max(map(len, ys))
    # up to three panels a row within ~16 inches; four as a square, not three and one
    ncols = max(1, min(len(panels), 3, int(16.0 // panel_in)))
    ncols = 2 if len(panels) == 4 and ncols >= 2 else ncols
    nrows = math.ceil(len(panels) / ncols)
    fig, axs = plt.subplots(nrows, ncols, figsize=(panel_in * ncols + 1.5, 0.55 * len(ys) * nrows + 1.8),
                            squeeze=False, constrained_layout=True)
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.85")
    image = None
    for k, (combo, grid) in enumerate(zip(panels, grids)):
        ax = axs[k // ncols][k % ncols]
        image = ax.imshow(np.clip(grid, vmin, None), cmap=cmap, norm=LogNorm(vmin=vmin, vmax=vmax),
                          aspect="auto", origin="lower")
        for (i, j), v in np.ndenumerate(grid):
            ax.text(j, i, "–" if math.isnan(v) else f"{v:.3g}", ha="center", va="center", fontsize=7,
                    color="black" if math.isnan(v) or v > math.sqrt(vmin * vmax) else "white")
        ax.set_xticks(range(len(xs)), xs, fontsize=7, rotation=45 if max(map(len, xs)) > 5 else 0)
        ax.set_yticks(range(len(ys)), ys, fontsize=7)
        ax.set_xlabel(x, fontsize=8)
        if y:
            ax.set_ylabel(y, fontsize=8)
        ax.set_title(panel_title(panel_axes, combo, width=max(20, int(10 * len(xs)))) or plan.name, fontsize=8)
    for k in range(len(panels), nrows * ncols):
        axs[k // ncols][k % ncols].set_visible(False)
    fig.colorbar(image, ax=axs, label="median final error [deg]", shrink=0.9)
    fig.suptitle(f"stress plan {plan.name}", fontsize=9)
    name = "_vs_".join(split_axis(a)[0] for a in (x, y) if a)  # an axis of several keys: its first key
    path = out_dir / f"heatmap_{name}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]
