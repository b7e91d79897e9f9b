"""`quadpilot review LOG [--out DIR] [--compare LOG2]` and `quadpilot log recover IN OUT`.

review prints a summary table and writes into DIR (default: LOG without .mcap, plus "-review"):
summary.json (every figure of `sitl.tools.summary.figures`; with --compare also the second flight's),
one PNG per figure of `sitl.tools.review_plots`, and index.html, which embeds the table, the run's
metadata and the plots so it can be mailed or archived alone. A log cut short by a crash is
reviewed for what it holds, and says so; `log recover` rewrites it as a complete MCAP.

The CLI registers these through `add_review_parser(subparsers)` and `add_log_parser(subparsers)`;
each sets `func`, called with the parsed arguments, returning the exit status.
"""

from __future__ import annotations

import argparse
import base64
import html
import sys
from pathlib import Path

from autopilot.logging.reader import Log, LogError, read_log
from autopilot.logging.recover import recover
from sitl.tools import summary
from sitl.tools.summary import num

# Derived Foxglove topics are not needed to review: skipping them saves a fifth of the reading.
_DERIVED = ("/tf", "/tf_static", "/pose/", "/mission/path", "/nmpc/horizon", "/location", "/gnss", "/log")

# (label, unit, key, format) rows of the summary table; a None key starts a section
ROWS = [
    ("Flight", None, None, None),
    ("log duration", "s", "duration_s", ".1f"),
    ("flight time", "s", "flight_time_s", ".1f"),
    ("path length", "m", "path_length_m", ".2f"),
    ("final state", "", "final_state", ""),
    ("Tracking (mission phase)", None, None, None),
    ("RMSE x", "m", "rmse_x_m", ".4f"),
    ("RMSE y", "m", "rmse_y_m", ".4f"),
    ("RMSE z", "m", "rmse_z_m", ".4f"),
    ("RMSE 3D", "m", "rmse_m", ".4f"),
    ("max error", "m", "max_error_m", ".4f"),
    ("RMSE 3D whole flight", "m", "rmse_flight_m", ".4f"),
    ("max error whole flight", "m", "max_error_flight_m", ".4f"),
    ("Power and energy", None, None, None),
    ("mean power eq. 8", "N·rad/s", "power_eq8_mean", ".1f"),
    ("max power eq. 8", "N·rad/s", "power_eq8_max", ".1f"),
    ("mean shaft power", "W", "shaft_power_w_mean", ".1f"),
    ("max shaft power", "W", "shaft_power_w_max", ".1f"),
    ("energy eq. 8", "N·rad", "energy_eq8", ".0f"),
    ("shaft energy", "J", "energy_j", ".0f"),
    ("NMPC", None, None, None),
    ("solve time mean", "ms", "solve_ms_mean", ".2f"),
    ("solve time p95", "ms", "solve_ms_p95", ".2f"),
    ("solve time p99", "ms", "solve_ms_p99", ".2f"),
    ("solve time max", "ms", "solve_ms_max", ".2f"),
    ("control period", "ms", "deadline_ms", ".1f"),
    ("deadline misses", "ticks", "deadline_misses", "d"),
    ("failed solves", "ticks", "solver_failures", "d"),
    ("fallback events", "", "fallback_events", "d"),
    ("Estimator − truth", None, None, None),
    ("position RMSE", "m", "estimator_position_rmse_m", ".4f"),
    ("position max", "m", "estimator_position_max_m", ".4f"),
    ("velocity RMSE", "m/s", "estimator_velocity_rmse_m_s", ".4f"),
    ("attitude max", "deg", "estimator_attitude_max_deg", ".3f"),
]


def _cell(s: dict, key: str, fmt: str) -> str:
    v = s.get(key)
    if isinstance(v, str) or fmt == "":
        return "n/a" if v is None else str(v)
    return num(v, fmt)


def _mavlink_rows(s: dict, detail: bool) -> list[tuple[str, str]]:
    rows = []
    for link, st in s.get("mavlink", {}).items():
        rows.append((f"{link} rx / tx", f"{st['rx_total']} / {st['tx_total']} msgs"))
        rows.append((f"{link} rx lost / bad datagrams", f"{st['rx_lost']} / {st['bad_datagrams']}"))
        for d in ("rx", "tx"):
            if st[d] and detail:
                rows.append((f"{link} {d} by type", ", ".join(f"{k} {v}" for k, v in st[d].items())))
    return rows


def table_rows(flights: list[dict], detail: bool = True) -> list[tuple[str, list[str] | None]]:
    """(label, [value per flight]) rows; value None for a section heading. `detail` adds the
    MAVLink counts by message type (long lines: the HTML and `format_table`'s footer)."""
    out: list[tuple[str, list[str] | None]] = []
    for label, unit, key, fmt in ROWS:
        if key is None:
            out.append((label, None))
        else:
            out.append((f"{label}" + (f" [{unit}]" if unit else ""), [_cell(s, key, fmt) for s in flights]))
    out.append(("MAVLink", None))
    per_flight = [dict(_mavlink_rows(s, detail)) for s in flights]
    for label in dict.fromkeys(k for rows in per_flight for k in rows):
        out.append((label, [rows.get(label, "n/a") for rows in per_flight]))
    return out


def format_table(flights: list[dict], labels: list[str]) -> str:
    rows = table_rows(flights, detail=False)
    width = max(len(label) for label, _ in rows) + 2
    col = max(14, *(len(v) for _, vs in rows if vs for v in vs), *(len(lab) for lab in labels)) + 2
    lines = [" " * width + "".join(f"{lab:<{col}}" for lab in labels)]
    for label, values in rows:
        if values is None:
            lines.append(f"-- {label}")
        else:
            lines.append(f"{label:<{width}}" + "".join(f"{v:<{col}}" for v in values).rstrip())
    for lab, s in zip(labels, flights):  # by message type, one line per link and direction
        for link, st in s.get("mavlink", {}).items():
            for d in ("rx", "tx"):
                if st[d]:
                    lines.append(f"{lab} {link} {d}: " + ", ".join(f"{k} {v}" for k, v in st[d].items()))
    return "\n".join(lines)


def _truncation_note(log: Log) -> str:
    return (f"{log.path}: the log was cut short ({log.error}); reviewing what it holds. "
            f"`quadpilot log recover {log.path} OUT` rewrites it as a complete MCAP.")


def _html(flights: list[dict], logs: list[Log], labels: list[str], images: list[tuple[str, str]],
          out: Path) -> str:
    e = html.escape
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>quadpilot review: "
             f"{e(Path(logs[0].path).name)}</title><style>"
             "body{font-family:sans-serif;margin:2em;max-width:1200px}table{border-collapse:collapse}"
             "td,th{padding:2px 10px;border-bottom:1px solid #ddd;text-align:left;vertical-align:top}"
             "th.section{background:#eef;padding-top:8px}.warn{background:#fee;padding:8px;border:1px solid #c00}"
             "img{max-width:100%;border:1px solid #ccc;margin:6px 0}code{background:#f4f4f4}"
             "</style></head><body>", f"<h1>Flight review: {e(labels[0])}</h1>"]
    for log in logs:
        if log.truncated:
            parts.append(f"<p class='warn'>{e(_truncation_note(log))}</p>")
    parts.append("<h2>Summary</h2><table><tr><th></th>" + "".join(f"<th>{e(lab)}</th>" for lab in labels) + "</tr>")
    for label, values in table_rows(flights):
        if values is None:
            parts.append(f"<tr><th class='section' colspan='{len(labels) + 1}'>{e(label)}</th></tr>")
        else:
            parts.append(f"<tr><td>{e(label)}</td>" + "".join(f"<td>{e(v)}</td>" for v in values) + "</tr>")
    parts.append("</table><h2>Plots</h2>")
    for title, name in images:
        data = base64.b64encode((out / name).read_bytes()).decode()
        parts.append(f"<h3>{e(title)}</h3><img alt='{e(title)}' src='data:image/png;base64,{data}'>")
    for label, log in zip(labels, logs):
        parts.append(f"<h2>Run: {e(label)}</h2><table>")
        for name, record in log.metadata.items():
            for k, v in record.items():
                parts.append(f"<tr><td>{e(name)}.{e(k)}</td><td><code>{e(v)}</code></td></tr>")
        for a in log.attachments:
            parts.append(f"<tr><td>attachment</td><td>{e(a.name)} ({e(a.media_type)}, {len(a.data)} bytes)</td></tr>")
        parts.append("</table>")
    parts.append("</body></html>")
    return "\n".join(parts)


def _read(path: str) -> Log:
    return read_log(path, topics=lambda topic: not topic.startswith(_DERIVED))


def default_out_dir(log_path: str) -> Path:
    p = Path(log_path)
    return p.with_name((p.stem if p.suffix == ".mcap" else p.name) + "-review")


def review(log_path: str, out_dir: str | None = None, compare: str | None = None, echo=print) -> int:
    """Review one flight (and overlay `compare`); returns the exit status (0 ok, 1 nothing flown,
    2 unreadable log)."""
    paths = [log_path] + ([compare] if compare else [])
    try:
        logs = [_read(p) for p in paths]
    except (LogError, OSError) as exc:
        print(f"quadpilot review: {exc}", file=sys.stderr)
        return 2
    for log in logs:
        if log.truncated:
            echo(_truncation_note(log))
    figures = [summary.figures(log) for log in logs]
    labels = [Path(p).stem for p in paths]
    if len(set(labels)) < len(labels):
        labels = [f"{lab} ({i + 1})" for i, lab in enumerate(labels)]
    out = Path(out_dir) if out_dir else default_out_dir(log_path)
    out.mkdir(parents=True, exist_ok=True)
    doc = dict(figures[0])
    if compare:
        doc["compare"] = figures[1]
    (out / "summary.json").write_text(summary.to_json(doc) + "\n")
    if "error" in figures[0]:
        echo(f"{log_path}: {figures[0]['error']}")
        return 1
    echo(format_table(figures, labels))
    from sitl.tools import review_plots  # matplotlib: imported by the command that draws, not by every `quadpilot`

    flights = [review_plots.Flight(lab, log) for lab, log in zip(labels, logs)]
    images = []
    for title, draw in review_plots.FIGURES:
        name = draw(flights, out)
        if name is not None:
            images.append((title, name))
    (out / "index.html").write_text(_html(figures, logs, labels, images, out), encoding="utf-8")
    echo(f"review: {out / 'index.html'} ({len(images)} plots, summary.json)")
    return 0


def recover_command(src: str, dst: str, echo=print) -> int:
    try:
        r = recover(src, dst)
    except (LogError, OSError) as exc:
        print(f"quadpilot log recover: {exc}", file=sys.stderr)
        return 2
    state = f"cut short ({r.error})" if r.truncated else "complete already"
    last = "n/a" if r.last_log_time_ns is None else f"{r.last_log_time_ns / 1e9:.3f} s"
    echo(f"{src}: {state}; wrote {dst}: {r.messages} messages on {r.channels} channels up to {last}, "
         f"{r.metadata} metadata records, {r.attachments} attachments")
    return 0


def add_review_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("review", help="summarise and plot a flight log (summary.json, PNGs, index.html)")
    p.add_argument("log", help="MCAP flight log (a log cut short by a crash is read as far as it goes)")
    p.add_argument("--out", help="output directory (default: LOG without .mcap, plus -review)")
    p.add_argument("--compare", metavar="LOG2", help="a second flight to overlay and tabulate beside the first")
    p.set_defaults(func=lambda a: review(a.log, a.out, a.compare))
    return p


def add_log_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("log", help="flight log tools")
    sub = p.add_subparsers(dest="log_command", required=True)
    rec = sub.add_parser("recover", help="rewrite a log cut short (SIGKILL, full disk) as a complete MCAP")
    rec.add_argument("input")
    rec.add_argument("output")
    rec.set_defaults(func=lambda a: recover_command(a.input, a.output))
    return p


def main(argv=None) -> int:
    """Stand-alone entry (`python -m sitl.tools.review ...`) until the quadpilot CLI registers these."""
    parser = argparse.ArgumentParser(prog="quadpilot")
    sub = parser.add_subparsers(dest="command", required=True)
    add_review_parser(sub)
    add_log_parser(sub)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
