"""A campaign spec (TOML) and its expansion into flights: one row per flight, each a `quadpilot fly`.

    [campaign]   name, seed (the master seed), retries, timeout_s, keep_logs
    [fixed]      fields every flight shares
    [grid]       fields with a list of values: every combination is flown
    [montecarlo] samples = N, and fields drawn from distributions: {uniform = [lo, hi]},
                 {normal = [mean, sd]}, {choice = [a, b, ...]}; a vector field (wind) takes one per
                 component, e.g. wind = [{normal = [0, 2]}, {normal = [0, 2]}, 0]

Fields are `mission` (a bundled name such as "helical", or a path relative to the spec), `controller`
and the `fly` options of FLY_OPTIONS. Each of the N samples is drawn once and flown with every grid
combination, so controllers meet the same conditions; a flight's seed (sensor noise) is derived from
the master seed, the sample and the conditions, not the controller (common random numbers).

Every row is checked by `fly`'s own argument parser before anything flies, so a value `fly` would
refuse is refused here, with the spec line it came from.
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sitl.ground.mission_file import MissionFileError, bundled, load_mission

# Spec field -> `quadpilot fly` option. A new fly option is one line here.
FLY_OPTIONS = {
    "world": "--world",
    "turbulence": "--turbulence",
    "param": "--param",  # a list of "NAME=VALUE"
    "estimator": "--estimator",
    "sensors": "--sensors",
    "fault": "--fault",
    "wind": "--wind",
    "mass_scale": "--mass-scale",
    "push": "--push",
    "energy_weight": "--energy-weight",
    "no_disturbance_estimate": "--no-disturbance-estimate",
    "model": "--model",  # an identified model's JSON (quadpilot identify): a path every worker can read
}
FIELDS = ("mission", "controller", *FLY_OPTIONS)
CAMPAIGN_KEYS = {"name": str, "seed": int, "retries": int, "timeout_s": (int, float), "keep_logs": bool}
TABLES = ("campaign", "fixed", "grid", "montecarlo")
DISTRIBUTIONS = ("uniform", "normal", "choice")
SAMPLE_DECIMALS = 4  # drawn values are rounded so that rows and CSVs read cleanly


class SpecError(ValueError):
    """A spec that cannot be flown: `where` is 'FILE:LINE' (or the file), `what` says why."""

    def __init__(self, where: str, what: str):
        super().__init__(f"{where}: {what}")


@dataclass(frozen=True)
class Campaign:
    name: str
    seed: int
    rows: list[dict]
    retries: int = 2
    timeout_s: float = 600.0
    keep_logs: bool = True
    conditions: tuple[str, ...] = ()  # the grid's fields besides the controller: a summary row per combination
    sampled: tuple[str, ...] = ()  # the Monte Carlo fields: plotted against


def flight(mission_file: str | Path, controller: str, seed: int, mission: str | None = None, sample: int = 0,
           **options) -> dict:
    """One row: what `bench paper` and `bench agile` build in code and campaigns expand from specs.
    `mission` is the name the report shows (default the file's stem)."""
    unknown = set(options) - set(FLY_OPTIONS)
    if unknown:
        raise ValueError(f"unknown flight fields {sorted(unknown)}; fields are {', '.join(FIELDS)}")
    row = {"mission": mission or Path(mission_file).stem, "controller": controller, "seed": int(seed),
           "sample": sample} | options | {"mission_file": str(mission_file)}
    row["id"] = flight_id(row)
    return row


def fly_argv(row: dict, mission_file: str | None = None) -> list[str]:
    """The row as `quadpilot fly` arguments (without --log and --timeout, which the runner adds),
    flying `mission_file` (a copy on the worker) or the row's own."""
    argv = [mission_file or row["mission_file"], "--controller", row["controller"], "--seed", str(row["seed"])]
    for name, option in FLY_OPTIONS.items():
        value = row.get(name)
        if value is None or value is False:
            continue
        # --option=value: a value may begin with "-" (a wind of -1.2,0,0)
        if value is True:
            argv.append(option)
        elif name == "wind":
            argv.append(f"{option}={','.join(str(float(v)) for v in value)}")
        elif isinstance(value, list):  # repeatable options: fault, push
            argv += [f"{option}={v}" for v in value]
        else:
            argv.append(f"{option}={value}")
    return argv


def flight_id(row: dict) -> str:
    """Content hash of what the flight depends on: its fields, its seed, the mission file's bytes
    (not its path) and the code's version, so that --resume reflies what changed."""
    inputs = {k: v for k, v in row.items() if k not in ("id", "mission_file")}
    return _hash(json.dumps([inputs, _mission_digest(row["mission_file"]), code_version()], sort_keys=True))[:16]


def code_version() -> str:
    import autopilot
    from autopilot.logging.run_info import git_revision

    rev = git_revision()
    return f"{autopilot.__version__}+{rev[0]}{'-dirty' if rev[1] else ''}" if rev else autopilot.__version__


def load(path: str | Path) -> Campaign:
    """Read and expand a spec; SpecError names the line of the first problem."""
    path = Path(path)
    try:
        text = path.read_text()
        spec = tomllib.loads(text)
    except OSError as exc:
        raise SpecError(str(path), f"cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(str(path), f"not TOML: {exc}") from None
    return expand(spec, path, text)


def expand(spec: dict, path: Path, text: str = "") -> Campaign:
    def fail(table: str | None, key: str | None, what: str):
        raise SpecError(f"{path}:{_line_of(text, table, key)}" if key or table else str(path), what)

    for table in spec:
        if table not in TABLES:
            fail(None, table, f"unknown table or key {table!r}; a spec has {', '.join(f'[{t}]' for t in TABLES)}")
        if not isinstance(spec[table], dict):
            fail(None, table, f"{table!r} must be a table, [{table}]")
    head = spec.get("campaign", {})
    for key, value in head.items():
        kind = CAMPAIGN_KEYS.get(key)
        if kind is None:
            fail("campaign", key, f"unknown key {key!r} in [campaign]; keys are {', '.join(CAMPAIGN_KEYS)}")
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            fail("campaign", key, f"[campaign] {key} must be {_kind_name(kind)}, not {value!r}")
    fixed, grid, mc = spec.get("fixed", {}), spec.get("grid", {}), dict(spec.get("montecarlo", {}))
    samples = mc.pop("samples", 1)
    if not isinstance(samples, int) or isinstance(samples, bool) or samples < 1:
        fail("montecarlo", "samples", f"samples must be a positive whole number, not {samples!r}")
    seen: dict[str, str] = {}
    for table, fields in (("fixed", fixed), ("grid", grid), ("montecarlo", mc)):
        for key, value in fields.items():
            if key == "seed":
                fail(table, key, "a flight's seed is derived from [campaign] seed; set that instead")
            if key not in FIELDS:
                fail(table, key, f"unknown field {key!r}; fields are {', '.join(FIELDS)}")
            if key in seen:
                fail(table, key, f"{key!r} is given in both [{seen[key]}] and [{table}]")
            seen[key] = table
            if table == "grid" and (not isinstance(value, list) or not value):
                fail(table, key, f"[grid] {key} must be a non-empty list of values, not {value!r}")
            if table == "montecarlo":
                try:
                    _draw(value, np.random.default_rng(0))
                except ValueError as exc:
                    fail(table, key, f"[montecarlo] {key}: {exc}")
    if "mission" not in seen:
        fail(None, None, "no mission: give mission in [fixed] or [grid]")
    if not grid and not mc and samples == 1 and not fixed:
        fail(None, None, "nothing to fly: the spec has no [fixed], [grid] or [montecarlo] fields")
    missions = grid.get("mission", [fixed.get("mission")] if "mission" in fixed else [])
    resolved = {}
    for name in missions:
        try:
            resolved[name] = str(_mission_path(name, path.parent))
        except MissionFileError as exc:
            fail(seen["mission"], "mission", f"mission {name!r}: {exc}")

    master = head.get("seed", 0)
    fly = _fly_parser()
    rows = []
    for sample in range(samples):
        rng = np.random.default_rng([master, sample])
        drawn = {key: _draw(value, rng) for key, value in mc.items()}
        for combo in itertools.product(*grid.values()):
            row = fixed | dict(zip(grid, combo)) | drawn
            row.setdefault("controller", fly.get_default("controller"))
            conditions = {k: v for k, v in row.items() if k != "controller"}
            seed = int(_hash(json.dumps([master, sample, conditions], sort_keys=True))[:8], 16) & 0x7FFFFFFF
            try:
                name = row.pop("mission")
                row = flight(resolved[name], mission=name, sample=sample, seed=seed, **row)
                fly.parse_args(fly_argv(row))
            except (ValueError, _ArgumentError) as exc:
                key = next((k for k, opt in FLY_OPTIONS.items() if opt in str(exc)), "controller")
                fail(seen.get(key), key, f"fly refuses this flight: {exc}")
            rows.append(row)
    ids = [r["id"] for r in rows]
    if len(set(ids)) != len(ids):
        fail(None, None, "two flights are the same (same fields, sample and seed): the grid repeats a value")
    return Campaign(name=head.get("name", path.stem), seed=master, rows=rows, retries=head.get("retries", 2),
                    timeout_s=float(head.get("timeout_s", 600.0)), keep_logs=head.get("keep_logs", True),
                    conditions=tuple(k for k in grid if k != "controller"), sampled=tuple(mc))


def _draw(value, rng: np.random.Generator):
    """A value, or a distribution drawn from; lists draw element by element (vector components)."""
    if isinstance(value, list):
        return [_draw(v, rng) for v in value]
    if not isinstance(value, dict):
        return value
    if len(value) != 1 or next(iter(value)) not in DISTRIBUTIONS:
        raise ValueError(f"a distribution is one of {{{' | '.join(f'{d} = [...]' for d in DISTRIBUTIONS)}}}, "
                         f"not {value!r}")
    (kind, args), = value.items()
    if not isinstance(args, list) or not args:
        raise ValueError(f"{kind} takes a list, not {args!r}")
    if kind == "choice":
        return args[int(rng.integers(len(args)))]
    if len(args) != 2 or not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in args):
        raise ValueError(f"{kind} takes two numbers, not {args!r}")
    lo, hi = args
    if kind == "uniform" and not lo <= hi or kind == "normal" and hi < 0:
        raise ValueError(f"{kind} = {args}: " + ("low above high" if kind == "uniform" else "negative sd"))
    x = rng.uniform(lo, hi) if kind == "uniform" else rng.normal(lo, hi)
    return round(float(x), SAMPLE_DECIMALS)


class _ArgumentError(Exception):
    """What fly's parser would have exited with."""


def _fly_parser() -> argparse.ArgumentParser:
    """`quadpilot fly`'s parser, raising instead of exiting, so a spec is checked by what fly accepts."""
    from sitl.cli import parser

    sub = next(a for a in parser("fly")._actions if isinstance(a, argparse._SubParsersAction))
    fly = sub.choices["fly"]

    def error(message):
        raise _ArgumentError(message)

    fly.error = error
    return fly


def _mission_path(name: str, spec_dir: Path) -> Path:
    for candidate in (spec_dir / name, Path(name)):
        if candidate.is_file():
            load_mission(candidate)  # raises MissionFileError for a file fly would refuse
            return candidate.resolve()
    bundled_name = name if Path(name).suffix else f"{name}.plan"
    path = bundled(bundled_name)
    load_mission(path)
    return path.resolve()


def _mission_digest(mission: str) -> str:
    try:
        return _hash(Path(mission).read_bytes())
    except OSError:
        return "missing"


def _hash(data: str | bytes) -> str:
    return hashlib.sha256(data.encode() if isinstance(data, str) else data).hexdigest()


def _line_of(text: str, table: str | None, key: str | None) -> int:
    """The line of `key` in [table] (or of the table header), for error messages; 1 if not found."""
    current = None
    header_line = 1
    for number, line in enumerate(text.splitlines(), 1):
        stripped = line.strip()
        if stripped.startswith("[") and not stripped.startswith("[["):
            current = stripped.strip("[] ").split("]")[0].strip()
            if key is None and current == table or table is None and current == key:
                return number
            if current == table:
                header_line = number
            continue
        if current == table and key and stripped.split("=")[0].strip() == key:
            return number
    return header_line


def _kind_name(kind) -> str:
    return {str: "a string", int: "a whole number", bool: "true or false"}.get(kind, "a number")
