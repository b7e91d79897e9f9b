"""A campaign's results as files: flights.parquet and flights.csv (one row per flight), summary.csv
(per controller and condition: mean, median, p95, worst and failure rate, with 95 % confidence
intervals) and index.html with box plots and error-against-condition plots.

Intervals: the mean's is Student's t; the median's a percentile bootstrap (fixed seed, so a report
is reproducible); the failure rate's Wilson's score interval, sound for 0 of n too.
"""

from __future__ import annotations

import csv
import html
import math
from pathlib import Path

import numpy as np

METRICS = {"rmse_m": "tracking RMSE (m)", "max_error_m": "max tracking error (m)", "energy_j": "energy (J)",
           "solve_ms_mean": "mean solve time (ms)"}
Z95 = 1.959964
BOOTSTRAP = 2000


def flat(row: dict) -> dict:
    """A result row with vectors as columns (wind -> wind_e, wind_n, wind_u, wind_speed) and lists joined."""
    out = {}
    for key, value in row.items():
        if key == "wind" and isinstance(value, list):
            out |= dict(zip(("wind_e", "wind_n", "wind_u"), map(float, value)))
            out["wind_speed"] = float(np.linalg.norm(value))
        elif isinstance(value, list):
            out[key] = ";".join(map(str, value))
        else:
            out[key] = value
    return out


def write(results: list[dict], out_dir: Path, title: str, conditions: tuple[str, ...] = (),
          sampled: tuple[str, ...] = ()) -> list[dict]:
    """Write every file; return the summary rows. `conditions` are the grid's fields besides the
    controller (a summary row per combination), `sampled` the Monte Carlo fields (plotted against)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = [flat(r) for r in results]
    columns = list(dict.fromkeys(k for r in rows for k in r))
    table = pa.Table.from_pylist([{c: r.get(c) for c in columns} for r in rows])
    pq.write_table(table, out_dir / "flights.parquet")
    write_csv(out_dir / "flights.csv", rows, columns)
    summary = aggregate(rows, conditions)
    write_csv(out_dir / "summary.csv", summary)
    plots = _plots(rows, out_dir, conditions, [_sampled_column(rows, s) for s in sampled])
    (out_dir / "index.html").write_text(_html(title, rows, summary, plots))
    return summary


def aggregate(rows: list[dict], conditions: tuple[str, ...]) -> list[dict]:
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(_group_key(r, conditions), []).append(r)
    out = []
    for key, members in groups.items():
        n = len(members)
        fails = sum(r["outcome"] != "ok" for r in members)
        lo, hi = wilson(fails, n)
        entry = dict(zip(("controller", *conditions), key)) | {
            "flights": n, "failed": fails, "failure_rate": fails / n, "failure_rate_lo": lo, "failure_rate_hi": hi}
        for metric in METRICS:
            values = np.array([r[metric] for r in members if r["outcome"] == "ok" and r.get(metric) is not None],
                              dtype=float)
            entry |= {f"{metric}_{k}": v for k, v in describe(values).items()}
        out.append(entry)
    return out


def describe(values: np.ndarray) -> dict:
    if not len(values):
        return dict.fromkeys(("mean", "mean_lo", "mean_hi", "median", "median_lo", "median_hi", "p95", "worst"))
    mean = float(values.mean())
    half = t95(len(values) - 1) * values.std(ddof=1) / math.sqrt(len(values)) if len(values) > 1 else math.nan
    boot = np.median(np.random.default_rng(0).choice(values, (BOOTSTRAP, len(values))), axis=1)
    return {"mean": mean, "mean_lo": mean - half, "mean_hi": mean + half, "median": float(np.median(values)),
            "median_lo": float(np.percentile(boot, 2.5)), "median_hi": float(np.percentile(boot, 97.5)),
            "p95": float(np.percentile(values, 95)), "worst": float(values.max())}


def t95(dof: int) -> float:
    from scipy.stats import t

    return float(t.ppf(0.975, dof))


def wilson(k: int, n: int) -> tuple[float, float]:
    p = k / n
    centre = (p + Z95 ** 2 / (2 * n)) / (1 + Z95 ** 2 / n)
    half = Z95 * math.sqrt(p * (1 - p) / n + Z95 ** 2 / (4 * n * n)) / (1 + Z95 ** 2 / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def format_summary(summary: list[dict], conditions: tuple[str, ...]) -> str:
    """The summary as the text table `quadpilot campaign` prints."""
    head = f"{'controller':10} " + "".join(f"{c[:14]:>15}" for c in conditions)
    lines = [head + f" {'n':>4} {'fail %':>7} {'RMSE m mean [95% CI]':>26} {'median':>7} {'p95':>7} {'worst':>7}"
                    f" {'energy J':>9}"]
    for s in summary:
        cells = "".join(f"{_short(s[c]):>15}" for c in conditions)
        rmse = ("-" if s["rmse_m_mean"] is None else
                f"{s['rmse_m_mean']:.4f} [{_num(s['rmse_m_mean_lo'])}, {_num(s['rmse_m_mean_hi'])}]")
        lines.append(f"{s['controller']:10} {cells} {s['flights']:4d} {100 * s['failure_rate']:7.1f} {rmse:>26} "
                     f"{_num(s['rmse_m_median']):>7} {_num(s['rmse_m_p95']):>7} {_num(s['rmse_m_worst']):>7} "
                     f"{_num(s['energy_j_mean'], '.0f'):>9}")
    return "\n".join(lines)


def _group_key(row: dict, conditions) -> tuple:
    return (row["controller"], *(row.get(c) for c in conditions))


def _sampled_column(rows: list[dict], name: str) -> str:
    return "wind_speed" if name == "wind" and rows and "wind_speed" in rows[0] else name


def _num(v, fmt=".4f") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def _short(v) -> str:
    return Path(v).stem if isinstance(v, str) and "/" in v else str(v)


def write_csv(path: Path, rows: list[dict], columns: list[str] | None = None) -> None:
    """rows as CSV, one column per key (default: the first row's keys); a missing value is empty."""
    columns = list(rows[0]) if columns is None and rows else columns or []
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows({c: r.get(c) for c in columns} for r in rows)


def _plots(rows, out_dir: Path, conditions, sampled) -> list[tuple[str, str]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if r["outcome"] == "ok"]
    plots = []
    groups = sorted({_group_key(r, conditions) for r in ok}, key=str)
    labels = [" / ".join(_short(v) for v in g) for g in groups]
    for metric, name in METRICS.items():
        data = [[r[metric] for r in ok if _group_key(r, conditions) == g and r.get(metric) is not None]
                for g in groups]
        if not any(data):
            continue
        fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(groups) + 2), 4))
        ax.boxplot(data, showmeans=True)
        ax.set_xticks(range(1, len(labels) + 1), labels, rotation=20, ha="right", fontsize=8)
        ax.set_ylabel(name)
        ax.set_title(f"{name}, {sum(map(len, data))} flights")
        fig.tight_layout()
        file = f"box_{metric}.png"
        fig.savefig(out_dir / file, dpi=100)
        plt.close(fig)
        plots.append((file, f"Box plot: {name}"))
    for column in sampled:
        if not any(isinstance(r.get(column), (int, float)) for r in ok):
            continue
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for g, label in zip(groups, labels):
            members = [r for r in ok if _group_key(r, conditions) == g and r.get("rmse_m") is not None]
            x = [r[column] for r in members]
            axes[0].scatter(x, [r["rmse_m"] for r in members], s=12, label=label)
            axes[1].scatter(x, [r["max_error_m"] for r in members], s=12, label=label)
        for ax, name in zip(axes, ("tracking RMSE (m)", "max tracking error (m)")):
            ax.set_xlabel(column)
            ax.set_ylabel(name)
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.suptitle(f"error against {column}")
        fig.tight_layout()
        file = f"error_vs_{column}.png"
        fig.savefig(out_dir / file, dpi=100)
        plt.close(fig)
        plots.append((file, f"Error against {column}"))
    return plots


def _html(title: str, rows, summary, plots) -> str:
    esc = html.escape
    cols = list(summary[0]) if summary else []
    table = "<table><tr>" + "".join(f"<th>{esc(c)}</th>" for c in cols) + "</tr>" + "".join(
        "<tr>" + "".join(f"<td>{esc(_cell(s[c]))}</td>" for c in cols) + "</tr>" for s in summary) + "</table>"
    failed = [r for r in rows if r["outcome"] != "ok"]
    failures = ("<p>No flight failed.</p>" if not failed else "<ul>" + "".join(
        f"<li>{esc(r['id'])} ({esc(r['controller'])}, {esc(_short(r['mission']))}, seed {r['seed']}): "
        f"{esc(str(r['reason']))}</li>" for r in failed) + "</ul>")
    figures = "".join(f'<figure><img src="{esc(f)}" alt="{esc(c)}"><figcaption>{esc(c)}</figcaption></figure>'
                      for f, c in plots)
    wall = [r["wall_s"] for r in rows if r.get("wall_s")]
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>{esc(title)}</title>
<style>body{{font-family:sans-serif;margin:2em}} table{{border-collapse:collapse;font-size:12px}}
td,th{{border:1px solid #ccc;padding:2px 6px;text-align:right}} img{{max-width:100%}}</style></head>
<body><h1>{esc(title)}</h1>
<p>{len(rows)} flights, {len(failed)} failed; median wall time per flight {_num(float(np.median(wall)) if wall else None, '.1f')} s.
Rows: <a href="flights.csv">flights.csv</a>, <a href="flights.parquet">flights.parquet</a>;
this table: <a href="summary.csv">summary.csv</a>. Intervals are 95 %: mean (Student's t), median (bootstrap),
failure rate (Wilson).</p>
<h2>Per controller and condition</h2>{table}
<h2>Plots</h2>{figures}
<h2>Failed flights</h2>{failures}
</body></html>
"""


def _cell(v) -> str:
    if isinstance(v, float):
        return _num(v, ".4g")
    return _short(v) if v is not None else "-"
