"""A whole control problem from one TOML file: model, terminal design, grid, bounds, RTI options, states.

``Problem.load(path)`` reads the file (format: docs/problem-files.md) and returns a :class:`Problem`
holding the discretised OCP (:func:`rti_qih.ocp.make_ocp`), the controller's options
(:class:`rti_qih.options.RTIOptions`), the named initial states, the simulation duration and the
names and units the reports and plots show.  Every CLI verb runs on one (``--problem FILE``); the
robot's configurations are shipped files (:func:`shipped`).

Keys mirror the Python API: ``[ocp]`` takes ``make_ocp``'s keyword names, ``[rti]`` exactly the
fields of ``RTIOptions`` (both read from the signatures, so a new option needs no edit here).  A bad
file raises :class:`ProblemFileError`, one line naming the file, the key and what was expected.
"""
from __future__ import annotations

import dataclasses
import importlib
import inspect
import math
import sys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from rti_qih.model import Model
from rti_qih.ocp import OCP, make_ocp
from rti_qih.options import RTIOptions
from rti_qih.terminal import design_A, design_B

#: The folder of the shipped problem files.
SHIPPED = Path(__file__).resolve().parent / "problems"
#: Top-level keys of a problem file (tables, and the one string ``config``).
SECTIONS = ("config", "model", "design", "ocp", "rti", "states", "simulation", "display")
#: Default simulated time [s] when the file has no ``[simulation] duration``.
DEFAULT_DURATION = 10.0
#: Relative tolerance of "delta divides the horizon" (and of the horizons other callers ask for).
MULTIPLE_RTOL = 1e-9


class ProblemFileError(ValueError):
    """A problem file that cannot be used: the message (one line) names the file, the key and what
    was expected."""


def shipped(name: str) -> Path:
    """The path of a shipped problem file by name, e.g. ``shipped("robot_A_realtime")``."""
    path = SHIPPED / f"{name}.toml"
    if not path.is_file():
        names = sorted(p.stem for p in SHIPPED.glob("*.toml"))
        raise ValueError(f"problem: expected a shipped problem file, one of {names}, got {name!r}")
    return path


@dataclass(frozen=True)
class Display:
    """How reports and plots show states and inputs: names and units, and an affine view of the
    states, shown = scale * x + offset (e.g. the robot's angle in degrees, its physical radius)."""

    state_names: tuple
    state_units: tuple
    input_names: tuple
    input_units: tuple
    scale: np.ndarray
    offset: np.ndarray

    def states(self, x) -> np.ndarray:
        """States (..., nx) in model coordinates -> shown coordinates (..., nx)."""
        return np.asarray(x, dtype=float) * self.scale + self.offset

    def state_labels(self) -> list[str]:
        return [_label(n, u) for n, u in zip(self.state_names, self.state_units)]

    def input_labels(self) -> list[str]:
        return [_label(n, u) for n, u in zip(self.input_names, self.input_units)]


def _label(name: str, unit: str) -> str:
    return name if unit in ("", "1") else f"{name} [{unit}]"


@dataclass(frozen=True)
class Problem:
    """A loaded problem file.

    path: the file; config: its name in reports (``config``, default the file's stem); controller:
    the terminal design, "A" or "B"; ocp: the discretised OCP; options: the RTI controller's
    options; states: {name: initial state (nx,) in the model's coordinates}, in file order;
    duration: simulated time [s]; display: names, units and the shown view of states and inputs.
    """

    path: Path
    config: str
    controller: str
    ocp: OCP
    options: RTIOptions
    states: dict
    duration: float
    display: Display

    @classmethod
    def load(cls, path) -> "Problem":
        """Read and validate a problem file (docs/problem-files.md); ProblemFileError when it is bad."""
        return _Reader(path).problem()

    @property
    def model(self) -> Model:
        return self.ocp.model

    @property
    def state_names(self) -> tuple:
        return self.display.state_names

    @property
    def input_names(self) -> tuple:
        return self.display.input_names

    def with_horizon(self, horizon_s: float) -> OCP:
        """The same OCP with horizon T_p = horizon_s [s] (a positive multiple of delta)."""
        ocp = self.ocp
        N = _horizon_steps(horizon_s, ocp.delta)
        if N is None:
            raise ValueError(f"horizon: expected a positive multiple of delta = {ocp.delta:g} s, got {horizon_s!r}")
        return make_ocp(ocp.model, ocp.terminal, ocp.delta, ocp.h, N, **{k: getattr(ocp, k) for k in _ocp_keywords()})

    def state(self, text: str) -> np.ndarray:
        """An initial state from a name of the file's ``[states]`` or nx comma-separated numbers in the
        model's coordinates; ValueError naming ``x0`` otherwise."""
        text = str(text).strip()
        if text in self.states:
            return self.states[text].copy()
        nx = self.model.nx
        parts = [p.strip() for p in text.split(",")]
        try:
            x = np.array([float(p) for p in parts])
        except ValueError:
            names = list(self.states)
            raise ValueError(f"x0: expected a state name of {self.path.name} ({', '.join(names) or 'it has none'}) "
                             f"or {nx} comma-separated numbers, got {text!r}") from None
        if x.size != nx or not np.all(np.isfinite(x)):
            raise ValueError(f"x0: expected {nx} comma-separated finite numbers (the model's states "
                             f"{', '.join(self.model.state_names)}), got {text!r}")
        return x


def _ocp_keywords() -> list[str]:
    """The keyword-only parameters of make_ocp (bounds, path_on_grid, the soft rows' weights): the
    keys of ``[ocp]`` besides delta, h and horizon, and fields of the OCP by the same names."""
    return [p.name for p in inspect.signature(make_ocp).parameters.values() if p.kind == p.KEYWORD_ONLY]


def _horizon_steps(horizon_s, delta: float) -> int | None:
    """N with N delta = horizon_s (to MULTIPLE_RTOL), or None when there is none >= 1."""
    if isinstance(horizon_s, bool) or not isinstance(horizon_s, (int, float)) or not math.isfinite(horizon_s):
        return None
    N = round(horizon_s / delta)
    if N < 1 or abs(N * delta - horizon_s) > MULTIPLE_RTOL * max(1.0, horizon_s):
        return None
    return int(N)


@lru_cache(maxsize=16)
def _cached(path: str, mtime_ns: int) -> Problem:
    return Problem.load(path)


def load_cached(path) -> Problem:
    """``Problem.load(path)``, kept per process while the file is unchanged (a region map's workers
    build the OCP of every horizon from it)."""
    p = Path(path).resolve()
    return _cached(str(p), p.stat().st_mtime_ns)


@dataclass(frozen=True)
class ProblemHorizon:
    """Horizon [s] -> OCP of a problem file (picklable: a region map's factory):
    ``ProblemHorizon(path)(1.0)`` is ``Problem.load(path).with_horizon(1.0)``."""

    path: str

    def __call__(self, horizon_s: float) -> OCP:
        return load_cached(self.path).with_horizon(horizon_s)


# -- reading ----------------------------------------------------------------------------------
_TYPE_NAMES = {bool: "true or false", str: "a string", dict: "a table", list: "a list"}


class _Reader:
    """One pass over a problem file; every error names ``<file>: <table>.<key>``."""

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.is_file():
            raise ProblemFileError(f"problem: expected an existing TOML file, got {str(path)!r}")
        try:
            with self.path.open("rb") as fh:
                self.data = tomllib.load(fh)
        except tomllib.TOMLDecodeError as exc:
            raise ProblemFileError(f"{self.path.name}: not valid TOML: {exc}") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ProblemFileError(f"{self.path.name}: cannot read: {exc}") from None

    # errors and typed look-ups
    def error(self, key: str, expected: str, got=None) -> ProblemFileError:
        tail = "" if got is None else f", got {_show(got)}"
        return ProblemFileError(f"{self.path.name}: {key}: expected {expected}{tail}")

    def table(self, name: str, required: bool = True) -> dict:
        if name not in self.data:
            if required:
                raise self.error(f"[{name}]", "a table (missing)")
            return {}
        value = self.data[name]
        if not isinstance(value, dict):
            raise self.error(name, "a table", value)
        return value

    def known(self, table: dict, prefix: str, allowed) -> None:
        allowed = list(allowed)
        for key in table:
            if key not in allowed:
                raise self.error(f"{prefix}{key}", f"one of the keys {allowed} (unknown key)")

    def get(self, table: dict, prefix: str, key: str, kind, default=inspect.Parameter.empty):
        if key not in table:
            if default is inspect.Parameter.empty:
                raise self.error(f"{prefix}{key}", f"{_kind_name(kind)} (missing key)")
            return default
        value = table[key]
        if kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise self.error(f"{prefix}{key}", "a finite number", value)
            return float(value)
        if not isinstance(value, kind):
            raise self.error(f"{prefix}{key}", _kind_name(kind), value)
        return value

    def positive(self, table: dict, prefix: str, key: str, default=inspect.Parameter.empty) -> float:
        value = self.get(table, prefix, key, float, default)
        if value is not None and value <= 0.0:
            raise self.error(f"{prefix}{key}", "a positive number", value)
        return value

    def vector(self, table: dict, prefix: str, key: str, n: int, what: str) -> np.ndarray:
        value = table[key]
        if not _numbers(value) or len(value) != n:
            raise self.error(f"{prefix}{key}", f"a list of {n} finite numbers ({what})", value)
        return np.array(value, dtype=float)

    def strings(self, table: dict, prefix: str, key: str, default: tuple) -> tuple:
        if key not in table:
            return tuple(default)
        value = table[key]
        if not isinstance(value, list) or len(value) != len(default) or not all(isinstance(v, str) for v in value):
            raise self.error(f"{prefix}{key}", f"a list of {len(default)} strings", value)
        return tuple(value)

    # the sections
    def problem(self) -> Problem:
        self.known(self.data, "", SECTIONS)
        config = self.get(self.data, "", "config", str, self.path.stem)
        model = self.model()
        controller, Q, R, kappa, alpha = self.design(model)
        delta, h, N, ocp_options = self.grid(model)
        bounds = {k: ocp_options[k] for k in ("u_min", "u_max", "h_min", "h_max") if k in ocp_options}
        try:
            if controller == "A":
                design = design_A(model, Q, R, alpha, **bounds)
            else:
                design = design_B(model, Q, R, kappa, alpha, **bounds)
        except (TypeError, ValueError) as exc:  # bounds the file gives are [ocp]'s keys
            bound = str(exc).split(":")[0].replace("/", ",").split(",")[0].strip() in bounds
            raise self.wrapped("ocp" if bound else "design", exc) from None
        try:
            ocp = make_ocp(model, design, delta, h, N, **ocp_options)
        except (TypeError, ValueError) as exc:
            raise self.wrapped("ocp", exc) from None
        return Problem(self.path.resolve(), config, controller, ocp, self.options(), self.states(model),
                       self.duration(), self.display(model))

    def wrapped(self, section: str, exc: Exception) -> ProblemFileError:
        """A library error (which names its argument, e.g. "Q: ...") as an error of the section."""
        msg = " ".join(str(exc).split())
        return ProblemFileError(f"{self.path.name}: {section}.{msg}")

    def model(self) -> Model:
        t = self.table("model")
        self.known(t, "model.", ("spec", "name", "params"))
        params = self.get(t, "model.", "params", dict, {})
        for key, value in params.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise self.error(f"model.params.{key}", "a number", value)
        if ("spec" in t) == ("name" in t):
            raise self.error("model", "exactly one of the keys 'spec' (a spec file) and 'name' (a shipped model)")
        try:
            if "spec" in t:
                spec = self.get(t, "model.", "spec", str)
                spec_path = self.path.parent / Path(spec).expanduser()  # an absolute path stays itself
                if spec_path.suffix != ".py" or not spec_path.is_file():
                    raise self.error("model.spec", "an existing .py file defining spec(), relative to the "
                                     "problem file", str(spec_path))
                return Model.from_spec(spec_path, **params)
            from codegen.specs import SPECS

            name = self.get(t, "model.", "name", str)
            if name not in SPECS:
                raise self.error("model.name", f"a shipped model, one of {list(SPECS)}", name)
            return importlib.import_module(f"rti_qih.models.{name}").model(**params)
        except ProblemFileError:
            raise
        except (TypeError, ValueError, SyntaxError, ImportError) as exc:
            raise self.wrapped("model", exc) from None

    def design(self, model: Model):
        t = self.table("design")
        self.known(t, "design.", ("controller", "kappa", "alpha", "Q", "R"))
        controller = self.get(t, "design.", "controller", str)
        if controller not in ("A", "B"):
            raise self.error("design.controller", "'A' (feedback linearisation) or 'B' (Jacobian linearisation)",
                             controller)
        if controller == "A" and not model.has_feedback_linearisation:
            raise self.error("design.controller", f"'B': model {model.name!r} has no feedback-linearising map "
                             "(controller A needs one)", controller)
        if controller == "A" and "kappa" in t:
            raise self.error("design.kappa", "no kappa with controller 'A' (a design B parameter)", t["kappa"])
        kappa = self.positive(t, "design.", "kappa") if controller == "B" else None
        alpha = self.positive(t, "design.", "alpha", None)
        Q = self.weight(t, "Q", model.nx, "nx", model.state_names)
        R = self.weight(t, "R", model.nu, "nu", model.input_names)
        return controller, Q, R, kappa, alpha

    def weight(self, t: dict, key: str, n: int, dim: str, names) -> np.ndarray:
        if key not in t:
            raise self.error(f"design.{key}", f"a list of {n} diagonal weights or a {n}x{n} matrix (missing key)")
        value = t[key]
        if _numbers(value) and len(value) == n:
            return np.diag(np.array(value, dtype=float))
        if isinstance(value, list) and len(value) == n and all(_numbers(row) and len(row) == n for row in value):
            return np.array(value, dtype=float)
        raise self.error(f"design.{key}", f"{n} diagonal weights or a {n}x{n} matrix ({dim} = {n}: "
                         f"{', '.join(names)})", value)

    def grid(self, model: Model):
        t = self.table("ocp")
        keyword = _ocp_keywords()
        self.known(t, "ocp.", ["delta", "h", "horizon"] + keyword)
        delta = self.positive(t, "ocp.", "delta")
        h = self.positive(t, "ocp.", "h")
        horizon = self.positive(t, "ocp.", "horizon")
        N = _horizon_steps(horizon, delta)
        if N is None:
            raise self.error("ocp.horizon", f"a positive multiple of ocp.delta = {delta:g} s", horizon)
        ratio = delta / h
        if round(ratio) < 1 or abs(ratio - round(ratio)) > MULTIPLE_RTOL * max(1.0, ratio):
            raise self.error("ocp.h", f"an RK4 step that divides ocp.delta = {delta:g} s", h)
        options = {}
        sizes = {"u_min": (model.nu, "nu"), "u_max": (model.nu, "nu"), "h_min": (model.nh, "nh"),
                 "h_max": (model.nh, "nh")}
        for key in keyword:
            if key not in t:
                continue
            if key in sizes:
                n, dim = sizes[key]
                options[key] = self.vector(t, "ocp.", key, n, f"{dim} = {n}")
            elif key == "path_on_grid":
                options[key] = self.get(t, "ocp.", key, bool)
            else:
                options[key] = self.positive(t, "ocp.", key)
        return delta, h, N, options

    def options(self) -> RTIOptions:
        t = self.table("rti", required=False)
        fields = {f.name: f for f in dataclasses.fields(RTIOptions)}
        self.known(t, "rti.", fields)
        try:
            return RTIOptions(**t)
        except (TypeError, ValueError) as exc:
            raise self.wrapped("rti", exc) from None

    def states(self, model: Model) -> dict:
        t = self.table("states", required=False)
        return {name: self.vector(t, "states.", name, model.nx, f"nx = {model.nx}: "
                                  f"{', '.join(model.state_names)}") for name in t}

    def duration(self) -> float:
        t = self.table("simulation", required=False)
        self.known(t, "simulation.", ("duration",))
        return self.positive(t, "simulation.", "duration", DEFAULT_DURATION)

    def display(self, model: Model) -> Display:
        t = self.table("display", required=False)
        keys = ("state_names", "state_units", "input_names", "input_units", "scale", "offset")
        self.known(t, "display.", keys)
        units = model.units
        scale = self.vector(t, "display.", "scale", model.nx, "per state") if "scale" in t else np.ones(model.nx)
        if np.any(scale == 0.0):
            raise self.error("display.scale", "non-zero factors", t["scale"])
        offset = self.vector(t, "display.", "offset", model.nx, "per state") if "offset" in t else np.zeros(model.nx)
        return Display(
            self.strings(t, "display.", "state_names", model.state_names),
            self.strings(t, "display.", "state_units", tuple(units.get(n, "") for n in model.state_names)),
            self.strings(t, "display.", "input_names", model.input_names),
            self.strings(t, "display.", "input_units", tuple(units.get(n, "") for n in model.input_names)),
            scale, offset)


def _numbers(value) -> bool:
    """A non-empty list of finite numbers (no booleans)."""
    return (isinstance(value, list) and len(value) > 0
            and all(not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) for v in value))


def _kind_name(kind) -> str:
    return "a number" if kind is float else _TYPE_NAMES.get(kind, kind.__name__)


def _show(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."
