"""The interactive `index.html` of `quadpilot review`: one self-contained, offline page (Bokeh, its
JavaScript inlined) with summary cards, then plots whose time axes are linked (zoom or pan one,
all follow), hover read-outs and a shared crosshair, and an events timeline whose modes, failsafes
and fallbacks are also drawn as vertical lines on every time plot. Several flights overlay, one
colour each; click a legend entry to hide it.

Every series is decimated to at most MAX_POINTS samples (by stride, so spikes of a 100 Hz topic
survive at the default flight lengths); the page stays a few megabytes for a minute of flight.
Glyph renderers are named "<plot>:<flight index>" and plots "<plot>", so a browser test can find them.
"""

from __future__ import annotations

import html
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from bokeh.embed import components
from bokeh.layouts import column, row
from bokeh.models import ColumnDataSource, CrosshairTool, FactorRange, HoverTool, Range1d, Span
from bokeh.palettes import Category10_10
from bokeh.plotting import figure
from bokeh.resources import Resources

from autopilot.logging.reader import Log
from sitl.tools import summary
from sitl.tools.flight_events import KINDS, MARKED, FlightEvent
from sitl.tools.review_plots import airframe, euler_deg

MAX_POINTS = 4000
WIDTH = 1150
EVENT_COLORS = {"mode": "#1f77b4", "failsafe": "#d62728", "fallback": "#ff7f0e", "rejected": "#9467bd",
                "message": "#7f7f7f"}
DASHES = ("solid", "dashed", "dotted", "dotdash")
# BokehJS alone: the page uses no widgets, tables, WebGL or MathJax (2.9 MB of the 4.1 MB INLINE bundle).
RESOURCES = Resources(mode="inline", components=["bokeh"])


@dataclass
class ReportFlight:
    label: str
    log: Log
    figures: dict
    events: list[FlightEvent]


def _has(log: Log, *topics: str) -> bool:
    return all(log.topics.get(t) for t in topics)


def _thin(*arrays: np.ndarray) -> list[np.ndarray]:
    """Every k-th sample so that at most MAX_POINTS remain; float32 halves the page."""
    step = max(1, -(-len(arrays[0]) // MAX_POINTS))
    return [np.asarray(a[::step], dtype=np.float32) if a.dtype.kind == "f" else a[::step] for a in arrays]


class _Page:
    """The plots of one report: a shared time range, crosshair and event lines."""

    def __init__(self, flights: list[ReportFlight]):
        self.flights = flights
        starts = [f.log.array("/vehicle/truth", "t")[[0, -1]] for f in flights if _has(f.log, "/vehicle/truth")]
        t0 = min(s[0] for s in starts) if starts else 0.0
        t1 = max(s[1] for s in starts) if starts else 1.0
        self.x_range = Range1d(t0, t1, bounds=(t0 - 1.0, t1 + 1.0))
        self.crosshair = Span(dimension="height", line_dash="dotted", line_width=1)
        self.plots: list = []

    def time_plot(self, name: str, title: str, y_label: str | None, height: int = 260, **kw):
        p = figure(name=name, title=title, width=WIDTH, height=height, x_range=self.x_range,
                   x_axis_label="t [s]", y_axis_label=y_label, tools="xpan,xwheel_zoom,box_zoom,reset,save",
                   active_scroll="xwheel_zoom", **kw)
        p.add_tools(CrosshairTool(overlay=self.crosshair))
        for f in self.flights:
            for e in f.events:
                if e.kind in MARKED:
                    p.add_layout(Span(location=e.t, dimension="height", line_color=EVENT_COLORS[e.kind],
                                      line_alpha=0.5, line_dash="dashed"))
        self.plots.append(p)
        return p

    def lines(self, p, name: str, i: int, t, series: list[tuple[str, np.ndarray, str]], unit: str,
              dash: str | None = None, width: float = 1.5) -> None:
        """One line per (label, y, colour) of flight i, sharing one data source with its time."""
        t, *ys = _thin(np.asarray(t, float), *(np.asarray(y, float) for _, y, _ in series))
        src = ColumnDataSource({"t": t, **{f"y{k}": y for k, y in enumerate(ys)}})
        for k, (label, _, color) in enumerate(series):
            r = p.line("t", f"y{k}", source=src, name=f"{name}:{i}", color=color, line_width=width,
                       line_dash=dash or DASHES[i % len(DASHES)], legend_label=label)
            p.add_tools(HoverTool(renderers=[r], mode="vline", tooltips=[
                (label, f"@y{k}{{0.0000}} {unit}"), ("t", "@t{0.000} s")]))

    def finish(self, p):
        if p.legend:  # beside the plot, where it hides no data; a click hides its line
            p.legend.click_policy = "hide"
            p.legend.label_text_font_size = "8pt"
            p.legend.spacing = 0
            p.add_layout(p.legend[0], "right")
        p.toolbar.logo = None
        return p


def _colors(n_flights: int, n_series: int) -> list[list[str]]:
    """A colour per series of each flight: flight 0 takes the palette's first n_series, and so on."""
    return [[Category10_10[(i * n_series + k) % 10] for k in range(n_series)] for i in range(n_flights)]


def _label(page: _Page, f: ReportFlight, text: str) -> str:
    return f"{f.label} {text}" if len(page.flights) > 1 else text


def path_plots(page: _Page):
    xy = figure(name="path_xy", title="XY path (east, north) against the reference", width=520, height=440,
                match_aspect=True, x_axis_label="east x [m]", y_axis_label="north y [m]",
                tools="pan,wheel_zoom,box_zoom,reset,save", active_scroll="wheel_zoom")
    alt = page.time_plot("altitude", "altitude against the reference", "up z [m]", height=440)
    alt.width = WIDTH - 530
    colors = _colors(len(page.flights), 2)
    for i, f in enumerate(page.flights):
        if not _has(f.log, "/vehicle/truth", "/reference"):
            continue
        t, p = f.log.array("/vehicle/truth", "t"), f.log.array("/vehicle/truth", "position")
        rt, r = f.log.array("/reference", "t"), f.log.array("/reference", "position")
        ref_x, ref_y = _thin(r[:, 0], r[:, 1])
        xy.line(ref_x, ref_y, color="gray", line_dash="dotted", legend_label=_label(page, f, "reference"),
                name=f"path_xy_ref:{i}")
        px, py, pt = _thin(p[:, 0], p[:, 1], t)
        src = ColumnDataSource({"x": px, "y": py, "t": pt})
        rxy = xy.line("x", "y", source=src, color=colors[i][0], line_dash=DASHES[i % 4], line_width=1.5,
                      legend_label=_label(page, f, "truth"), name=f"path_xy:{i}")
        xy.add_tools(HoverTool(renderers=[rxy], tooltips=[("t", "@t{0.00} s"), ("x", "@x{0.000} m"),
                                                          ("y", "@y{0.000} m")]))
        page.lines(alt, "altitude_ref", i, rt, [(_label(page, f, "reference"), r[:, 2], "gray")], "m", dash="dotted")
        page.lines(alt, "altitude", i, t, [(_label(page, f, "truth"), p[:, 2], colors[i][0])], "m")
    page.finish(xy)
    page.finish(alt)
    return row(xy, alt)


def error_plot(page: _Page):
    p = page.time_plot("tracking_error", "tracking error: truth − reference", "error [m]")
    colors = _colors(len(page.flights), 4)
    for i, f in enumerate(page.flights):
        if not _has(f.log, "/vehicle/truth", "/reference"):
            continue
        t, err = summary.tracking_error(f.log)
        page.lines(p, "tracking_error", i, t, [(_label(page, f, axis), err[:, k], colors[i][k])
                                               for k, axis in enumerate("xyz")], "m", width=1)
        page.lines(p, "tracking_error_norm", i, t, [(_label(page, f, "|e|"), np.linalg.norm(err, axis=1),
                                                     colors[i][3])], "m", width=2)
    return page.finish(p)


def attitude_plots(page: _Page):
    att = page.time_plot("attitude", "attitude (ZYX Euler, ENU/FLU; estimate dotted)", "angle [deg]")
    rates = page.time_plot("rates", "body rates", "rate [rad/s]")
    colors = _colors(len(page.flights), 3)
    for i, f in enumerate(page.flights):
        if not _has(f.log, "/vehicle/truth"):
            continue
        t = f.log.array("/vehicle/truth", "t")
        e = euler_deg(f.log.array("/vehicle/truth", "quaternion"))
        w = f.log.array("/vehicle/truth", "angular_velocity")
        page.lines(att, "attitude", i, t, [(_label(page, f, name), e[:, k], colors[i][k])
                                           for k, name in enumerate(("roll", "pitch", "yaw"))], "deg")
        if _has(f.log, "/estimator/state") and f.log.metadata.get("quadpilot", {}).get("estimator") != "truth":
            te = f.log.array("/estimator/state", "t")
            ee = euler_deg(f.log.array("/estimator/state", "quaternion"))
            page.lines(att, "attitude_est", i, te, [(_label(page, f, f"{name} estimate"), ee[:, k], colors[i][k])
                                                    for k, name in enumerate(("roll", "pitch", "yaw"))],
                       "deg", dash="dotted", width=1)
        page.lines(rates, "rates", i, t, [(_label(page, f, name), w[:, k], colors[i][k])
                                          for k, name in enumerate(("p (x)", "q (y)", "r (z)"))], "rad/s")
    return column(page.finish(att), page.finish(rates))


def thrust_plot(page: _Page):
    p = page.time_plot("thrusts", "rotor thrusts (setpoint dotted; saturated ×, limit red)", "thrust [N]")
    colors = _colors(len(page.flights), 4)
    for i, f in enumerate(page.flights):
        if not _has(f.log, "/control/input"):
            continue
        t = f.log.array("/control/input", "t")
        thrust = f.log.array("/control/input", "rotor_thrust_n")
        setpoint = f.log.array("/control/input", "rotor_thrust_setpoint_n")
        sat = f.log.array("/control/input", "saturated")
        page.lines(p, "thrusts", i, t, [(_label(page, f, f"rotor {k + 1}"), thrust[:, k], colors[i][k])
                                        for k in range(4)], "N", width=1)
        page.lines(p, "thrust_setpoints", i, t, [(_label(page, f, f"rotor {k + 1} setpoint"), setpoint[:, k],
                                                  colors[i][k]) for k in range(4)], "N", dash="dotted", width=1)
        rows, cols = np.nonzero(sat.astype(bool)) if sat.ndim == 2 else ((), ())
        if len(rows):
            p.scatter(t[rows], thrust[rows, cols], marker="x", color="red", size=6,
                      legend_label=_label(page, f, "saturated"), name=f"saturated:{i}")
        kt, hi = airframe(f.log).get("k_thrust"), airframe(f.log).get("rotor_speed_max_rad_s")
        if i == 0 and kt and hi:
            p.add_layout(Span(location=kt * hi ** 2, dimension="width", line_color="red", line_dash="dotted"))
    return page.finish(p)


def power_plots(page: _Page):
    pw = page.time_plot("power", "shaft power", "power [W]")
    en = page.time_plot("energy", "cumulative shaft energy", "energy [J]")
    colors = _colors(len(page.flights), 1)
    for i, f in enumerate(page.flights):
        if not _has(f.log, "/power"):
            continue
        t = f.log.array("/power", "t")
        page.lines(pw, "power", i, t, [(_label(page, f, "shaft power"), f.log.array("/power", "shaft_power_w"),
                                        colors[i][0])], "W")
        page.lines(en, "energy", i, t, [(_label(page, f, "shaft energy"), f.log.array("/power", "energy_j"),
                                         colors[i][0])], "J")
    return column(page.finish(pw), page.finish(en))


def solver_plot(page: _Page):
    p = page.time_plot("solver", "NMPC solve time against the control period (red); failed solves ×",
                       "solve time [ms]")
    colors = _colors(len(page.flights), 1)
    for i, f in enumerate(page.flights):
        if not _has(f.log, "/nmpc/status"):
            continue
        t, s = f.log.array("/nmpc/status", "t"), f.log.array("/nmpc/status", "solve_time_ms")
        page.lines(p, "solver", i, t, [(_label(page, f, "solve time"), s, colors[i][0])], "ms", width=1)
        bad = np.array([m["status"] != "ok" for m in f.log.topics["/nmpc/status"]])
        if bad.any():
            p.scatter(t[bad], np.nan_to_num(s[bad]), marker="x", color="red", size=7,
                      legend_label=_label(page, f, "failed"), name=f"solver_failed:{i}")
        if i == 0:
            p.add_layout(Span(location=summary.control_period_s(f.log) * 1e3, dimension="width",
                              line_color="red", line_dash="dashed"))
    return page.finish(p)


def estimator_plots(page: _Page):
    ratio = page.time_plot("innovations", "estimator innovation test ratios (> 1 rejects: red line)",
                           "test ratio", height=240)
    err = page.time_plot("estimator_error", "estimator − truth", "position error [m]", height=240)
    ratio.add_layout(Span(location=1.0, dimension="width", line_color="red", line_dash="dashed"))
    for i, f in enumerate(page.flights):
        sensors = sorted(t for t in f.log.topics if t.startswith("/estimator/innovation/") and f.log.topics[t])
        colors = _colors(len(page.flights), max(1, len(sensors)))
        for k, topic in enumerate(sensors):
            page.lines(ratio, "innovations", i, f.log.array(topic, "t"),
                       [(_label(page, f, topic.rsplit("/", 1)[1]), f.log.array(topic, "test_ratio"), colors[i][k])],
                       "", width=1)
        if _has(f.log, "/estimator/state", "/vehicle/truth"):
            et, tt = f.log.array("/estimator/state", "t"), f.log.array("/vehicle/truth", "t")
            p, q = f.log.array("/estimator/state", "position"), f.log.array("/vehicle/truth", "position")
            d = np.linalg.norm(p - np.column_stack([np.interp(et, tt, q[:, k]) for k in range(3)]), axis=1)
            page.lines(err, "estimator_error", i, et, [(_label(page, f, "|position error|"), d, colors[i][0])], "m")
    ratio.y_range.start = 0
    return column(page.finish(ratio), page.finish(err))


def events_plot(page: _Page):
    p = page.time_plot("events", "events (hover for the text)", None, height=80 + 28 * len(KINDS),
                       y_range=FactorRange(factors=list(reversed(KINDS))))
    for i, f in enumerate(page.flights):
        if not f.events:
            continue
        src = ColumnDataSource({"t": [e.t for e in f.events], "kind": [e.kind for e in f.events],
                                "text": [e.text for e in f.events], "level": [e.level for e in f.events],
                                "color": [EVENT_COLORS[e.kind] for e in f.events],
                                "flight": [f.label] * len(f.events)})
        r = p.scatter("t", "kind", source=src, color="color", size=10, marker=("circle", "triangle", "square")[i % 3],
                      name=f"events:{i}", legend_label=f.label)
        p.add_tools(HoverTool(renderers=[r], tooltips=[("", "@flight"), ("t", "@t{0.000} s"), ("", "@level: @text")]))
    return page.finish(p)


SECTIONS = [path_plots, error_plot, attitude_plots, thrust_plot, power_plots, solver_plot, estimator_plots]


# --- the page ----------------------------------------------------------------------------------------


def _verdict(f: ReportFlight) -> tuple[str, bool]:
    """The mission's outcome in a few words, and whether it is good."""
    s = f.figures
    if "error" in s:
        return s["error"], False
    progress = f.log.topics.get("/mission/current")
    total = progress[-1]["total"] if progress else None
    reached = len(s.get("items_reached", []))
    landed = s.get("final_state") == "landed"
    if s.get("truncated"):
        return f"log cut short: {reached}/{total or '?'} items reached", False
    done = landed and (total is None or reached >= total)
    return (f"completed: {reached}/{total} items, landed" if done
            else f"incomplete: {reached}/{total or '?'} items, final state {s.get('final_state')}"), done


CARDS = [  # (title, key, format, unit)
    ("tracking RMSE", "rmse_m", ".3f", "m"),
    ("max error", "max_error_m", ".3f", "m"),
    ("energy", "energy_j", ".0f", "J"),
    ("solve time p99", "solve_ms_p99", ".2f", "ms"),
    ("estimator error", "estimator_mission_position_rmse_m", ".3f", "m"),
]


def cards_html(flights: list[ReportFlight]) -> str:
    e = html.escape
    out = ["<div class='cards'>"]

    def card(title: str, values: list[tuple[str, str, bool]]):
        lines = "".join(f"<div class='v{'' if ok else ' bad'}'>{e(v)}"
                        + (f"<span class='who'>{e(who)}</span>" if len(flights) > 1 else "") + "</div>"
                        for who, v, ok in values)
        out.append(f"<div class='card'><div class='t'>{e(title)}</div>{lines}</div>")

    verdicts = [(f.label, *_verdict(f)) for f in flights]
    card("mission", verdicts)
    for title, key, fmt, unit in CARDS:
        card(title, [(f.label, f"{summary.num(f.figures.get(key), fmt)} {unit}", True) for f in flights])
    card("failsafes", [(f.label, str(sum(ev.kind == "failsafe" for ev in f.events)),
                        not any(ev.kind == "failsafe" for ev in f.events)) for f in flights])
    card("fallbacks", [(f.label, str(f.figures.get("fallback_events", "n/a")),
                        not f.figures.get("fallback_events")) for f in flights])
    out.append("</div>")
    return "".join(out)


def events_table_html(flights: list[ReportFlight]) -> str:
    e = html.escape
    rows = sorted(((ev, f.label) for f in flights for ev in f.events), key=lambda x: x[0].t)
    body = "".join(f"<tr class='{e(ev.level)}'><td>{ev.t:.3f}</td>" + (f"<td>{e(lab)}</td>" if len(flights) > 1 else "")
                   + f"<td>{e(ev.kind)}</td><td>{e(ev.text)}</td></tr>" for ev, lab in rows)
    head = "<th>t [s]</th>" + ("<th>flight</th>" if len(flights) > 1 else "") + "<th>kind</th><th>event</th>"
    return f"<details><summary>{len(rows)} events</summary><table class='events'><tr>{head}</tr>{body}</table></details>"


STYLE = """
body{font-family:system-ui,sans-serif;margin:1.5em auto;max-width:1200px;color:#222}
h1{font-size:1.5em}h2{font-size:1.2em;margin-top:1.5em}
.cards{display:flex;flex-wrap:wrap;gap:10px;margin:1em 0}
.card{border:1px solid #ccd;border-radius:6px;padding:8px 12px;min-width:120px;background:#f8f9fc}
.card .t{font-size:.8em;color:#556;text-transform:uppercase}.card .v{font-size:1.25em;font-weight:600}
.card .bad{color:#c00}.card .who{font-size:.6em;font-weight:400;color:#667;margin-left:.5em}
table{border-collapse:collapse;font-size:.9em}td,th{padding:2px 10px;border-bottom:1px solid #ddd;text-align:left;
vertical-align:top}th.section{background:#eef;padding-top:8px}tr.warning td{background:#fff6e0}
tr.error td{background:#fee}.warn{background:#fee;padding:8px;border:1px solid #c00}code{background:#f4f4f4}
"""


def build(flights: list[ReportFlight]):
    """The Bokeh layout of every plot (the events timeline first)."""
    page = _Page(flights)
    parts = [events_plot(page)] + [section(page) for section in SECTIONS]
    return column(*parts)


def page_html(flights: list[ReportFlight], title: str, notes: list[str], table_html: str, run_html: str) -> str:
    """The whole page: header, notes (e.g. a truncated log), cards, plots, events, the figure table
    (`table_html`) and the run's metadata (`run_html`)."""
    script, div = components(build(flights))
    e = html.escape
    return "\n".join([
        "<!doctype html><html><head><meta charset='utf-8'>", f"<title>quadpilot review: {e(title)}</title>",
        f"<style>{STYLE}</style>", RESOURCES.render(), script, "</head><body>",
        f"<h1>Flight review: {e(', '.join(f.label for f in flights))}</h1>",
        *(f"<p class='warn'>{e(n)}</p>" for n in notes),
        cards_html(flights),
        "<p>Time axes are linked: drag or wheel-zoom on one plot and all follow; box-zoom to a detail; "
        "double-click reset. Dashed vertical lines mark mode changes, failsafes and fallbacks.</p>",
        div, "<h2>Events</h2>", events_table_html(flights),
        "<h2>All figures</h2>", table_html, run_html, "</body></html>"])


def write(flights: list[ReportFlight], out: Path, title: str, notes: list[str], table_html: str,
          run_html: str) -> Path:
    path = out / "index.html"
    path.write_text(page_html(flights, title, notes, table_html, run_html), encoding="utf-8")
    return path
